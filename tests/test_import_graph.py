"""The import graph of ``texfusion_rt``, read from the source with ``ast``: no cycles, and the math
modules import numpy and the standard library only.

Every ``import`` counts, including those inside functions (a cycle hidden in a function is still
a cycle: it only moves the failure to run time); imports under ``if TYPE_CHECKING:`` do not, as
they never run. ``cli/`` is the package ``texfusion_rt.cli`` (pyproject's package-dir).
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PKG = REPO / "texfusion_rt"
ROOTS = {"texfusion_rt": PKG, "texfusion_rt.cli": REPO / "cli"}

# The numpy-only math modules (STYLE.md, habit 3). Every one that exists is checked; the list is
# explicit so that a module that disappears or is renamed fails here instead of going unchecked.
MATH_MODULES = ("schedule", "sims", "projection", "guidance", "colorfield", "hashgrid", "optim", "cameras",
                "geometry")
# What a math module may import from outside the project (besides the standard library).
MATH_THIRD_PARTY = {"numpy"}
# Our modules that import the standard library alone (every module may import them).
STDLIB_ONLY_MODULES = ("config", "errors", "interrupts")
# tomllib's backport on Python 3.10 (config imports it only there): the standard library's part.
STDLIB_BACKPORTS = {"tomli"}


def _modules() -> dict[str, Path]:
    """Dotted module name -> source file, for every module of the package (cli/ included)."""
    out = {}
    for root_name, root in ROOTS.items():
        for path in sorted(root.rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join([root_name, *parts])] = path
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _import_nodes(tree: ast.AST):
    """Every Import/ImportFrom node that can run (anywhere in the file, not under TYPE_CHECKING)."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            stack.extend(node.orelse)
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        stack.extend(ast.iter_child_nodes(node))


def _imports(name: str, path: Path, modules: dict[str, Path]) -> tuple[set[str], set[str]]:
    """(our modules, third-party top-level packages) that module ``name`` imports."""
    is_pkg = path.name == "__init__.py"
    ours, external = set(), set()
    for node in _import_nodes(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
            submodules: list[str] = []
        elif node.level == 0:
            targets = [node.module]
            submodules = [f"{node.module}.{a.name}" for a in node.names]
        else:
            base = name.split(".") if is_pkg else name.split(".")[:-1]
            base = base[: len(base) - (node.level - 1)]
            module = ".".join(base + ([node.module] if node.module else []))
            targets = [module]
            submodules = [f"{module}.{a.name}" for a in node.names]
        for target in targets:
            top = target.split(".")[0]
            if top == "texfusion_rt":
                ours.add(target)
            elif top not in sys.stdlib_module_names and top != "__future__":
                external.add(top)
        # "from . import outputs" imports the module outputs, not (only) the package
        ours.update(s for s in submodules if s in modules)
    return {m for m in ours if m in modules and m != name}, external


@pytest.fixture(scope="module")
def graph():
    modules = _modules()
    edges, external = {}, {}
    for name, path in modules.items():
        edges[name], external[name] = _imports(name, path, modules)
    return edges, external


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_the_graph_is_read(graph):
    edges, _ = graph
    assert "texfusion_rt.config" in edges["texfusion_rt.pipeline"]
    assert "texfusion_rt.guidance" in edges["texfusion_rt.models.model"]  # from .. import guidance
    assert "texfusion_rt.raycast" in edges["texfusion_rt.evaluation"]  # an import inside a function counts


def test_no_import_cycles(graph):
    edges, _ = graph
    assert _cycles(edges) == [], "import cycles among texfusion_rt modules"


def test_the_cycle_detector_finds_a_cycle():
    edges = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(edges) == [["a", "b", "c"]]


def test_every_math_module_exists():
    missing = [m for m in MATH_MODULES if not (PKG / f"{m}.py").exists()]
    assert not missing, f"math modules missing: {missing}"


def _closure(start: str, edges: dict[str, set[str]]) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo.extend(edges[m])
    return seen


@pytest.mark.parametrize("name", MATH_MODULES)
def test_math_modules_import_numpy_only(graph, name):
    """The module and every module of ours it imports, however deep, use numpy and the standard
    library only, so the math can be imported and tested without onnxruntime, embreex or trimesh."""
    edges, external = graph
    module = f"texfusion_rt.{name}"
    bad = {m: sorted(external[m] - MATH_THIRD_PARTY - STDLIB_BACKPORTS)
           for m in sorted(_closure(module, edges))}
    assert {m: b for m, b in bad.items() if b} == {}


@pytest.mark.parametrize("name", STDLIB_ONLY_MODULES)
def test_stdlib_only_modules_import_the_standard_library_only(graph, name):
    edges, external = graph
    bad = {m: sorted(external[m] - STDLIB_BACKPORTS)
           for m in sorted(_closure(f"texfusion_rt.{name}", edges))}
    assert {m: b for m, b in bad.items() if b} == {}

