"""Shared test data and fixtures: the shared real meshes, the bundled tiny model and the fast
config that runs it, SD2's scheduler settings, the known-colour function, the glTF Validator,
and prepared meshes cached per session.

Test modules take these from here (``from conftest import ...``) and never import each other.

The shared meshes live in ``../shared/meshes`` beside the checkout. Without them the tests that
need them skip, except when ``CI`` is set: there a missing mesh fails the suite, so that a CI run
cannot pass by skipping its real-mesh tests.

Each pytest-xdist worker runs with ``OMP_NUM_THREADS`` set to its share of the cores (unless the
environment sets it), before numpy loads: numpy's BLAS, torch, and the runtime's onnxruntime
sessions (:func:`texfusion_rt.models.default_threads`) follow it, here and in the commands the
tests start, so that two workers on two cores do not run four spinning thread pools
(``bench/bench_threads.py``: 0.63-0.83 x the time per texture run, the same bytes; the suite
565 s against 728-786 s on two cores).
"""

from __future__ import annotations

import os

if "PYTEST_XDIST_WORKER_COUNT" in os.environ and "OMP_NUM_THREADS" not in os.environ:
    os.environ["OMP_NUM_THREADS"] = str(max(1, (os.cpu_count() or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"])))

import ast  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from texfusion_rt.mesh import load_mesh  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED_MESHES = REPO.parent / "shared" / "meshes"
MESH_FILES = ["bunny.ply", "Duck.glb", "BoxTextured.glb", "fandisk.obj", "suzanne.ply", "rabbit.obj", "fuze.obj"]

# The bundled tiny SD2-depth model (random weights) and the settings that run it in seconds.
MODEL = REPO / "models" / "tiny-sd2-depth"
FAST = [
    "rounds.steps=2",
    "rounds.round2_steps=1",
    "rounds.resolution=32",
    "colorfield.iterations=8",
    "bake.texture_size=128",
    "bake.pad_texels=8",
    "output.preview_size=64",
]

# Stable Diffusion 2's training noise schedule (diffusers' scheduler_config.json keys).
SD2_SCHEDULER = {"num_train_timesteps": 1000, "beta_start": 0.00085, "beta_end": 0.012,
                 "beta_schedule": "scaled_linear"}


def modules_loaded_by(module: str, after: str | None = None) -> list[str]:
    """Top-level packages outside the standard library (ours as dotted names) that importing
    ``module`` loads in a fresh interpreter; with ``after``, those it adds to what importing
    ``after`` already loaded."""
    code = ("import sys\n"
            + (f"import {after}\n" if after else "")
            + "before = set(sys.modules)\n"
            + f"import {module}\n"
            + "new = set(sys.modules) - before\n"
            + "print(sorted({m if m.startswith('texfusion_rt') else m.split('.')[0] for m in new "
            + "if m.split('.')[0] not in sys.stdlib_module_names}))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    return ast.literal_eval(res.stdout.strip())


def _missing(what: str) -> None:
    """Skip the test for a missing shared fixture, or fail it when ``CI`` is set."""
    if os.environ.get("CI"):
        pytest.fail(f"{what} (CI is set: the shared meshes must be there)")
    pytest.skip(what)


def shared_mesh_path(name: str) -> Path:
    path = SHARED_MESHES / name
    if not path.exists():
        _missing(f"shared mesh {path} is not present (expected ../shared/meshes beside the checkout)")
    return path


@pytest.fixture(scope="session")
def meshes_dir() -> Path:
    if not SHARED_MESHES.is_dir():
        _missing(f"{SHARED_MESHES} is not present")
    return SHARED_MESHES


_PREPARED: dict = {}


@pytest.fixture(scope="session")
def prepared():
    """``prepared(name)`` -> PreparedMesh of a shared mesh, loaded once per session."""

    def get(name: str):
        if name not in _PREPARED:
            _PREPARED[name] = load_mesh(shared_mesh_path(name))
        return _PREPARED[name]

    return get


def known_colour(p: np.ndarray) -> np.ndarray:
    """Smooth colour of position, (..., 3) -> (..., 3) float32 in [0.15, 0.85] (the colour field
    benchmark's, bench/bench_colorfield.py)."""
    p = np.asarray(p, np.float64)
    r = 0.5 + 0.35 * np.sin(2 * np.pi * (1.3 * p[..., 0] + 0.4 * p[..., 1]) + 0.3)
    g = 0.5 + 0.35 * np.sin(2 * np.pi * (1.1 * p[..., 1] - 0.7 * p[..., 2]) + 1.1)
    b = 0.5 + 0.35 * np.cos(2 * np.pi * (0.9 * p[..., 2] + 0.8 * p[..., 0] - 0.5 * p[..., 1]))
    return np.stack([r, g, b], axis=-1).astype(np.float32)


# ------------------------------------------------------------------------------ glTF Validator

_VALIDATE_JS = r"""
const fs = require('fs');
const [modulePath, file] = process.argv.slice(-2);
const validator = require(modulePath);
validator.validateBytes(new Uint8Array(fs.readFileSync(file)), {maxIssues: 200})
  .then((r) => { process.stdout.write(JSON.stringify(r.issues)); })
  .catch((e) => { process.stderr.write(String(e)); process.exit(3); });
"""


def gltf_validator_module() -> str | None:
    """Path of the gltf-validator package: $TEXFUSION_GLTF_VALIDATOR_DIR/node_modules/gltf-validator
    (an npm --prefix folder) or the global npm root's gltf-validator; None when absent."""
    cands = []
    env = os.environ.get("TEXFUSION_GLTF_VALIDATOR_DIR")
    if env:
        cands.append(Path(env) / "node_modules" / "gltf-validator")
    if shutil.which("npm"):
        try:
            root = subprocess.run(["npm", "root", "-g"], capture_output=True, text=True, timeout=30).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            root = ""
        if root:
            cands.append(Path(root) / "gltf-validator")
    for c in cands:
        if (c / "package.json").is_file():
            return str(c)
    return None


def validate_gltf(path: Path) -> dict:
    """The glTF Validator's report of ``path`` (its ``issues`` object); skips without the validator."""
    node = shutil.which("node")
    module = gltf_validator_module()
    if node is None or module is None:
        pytest.skip(
            "glTF Validator not available: install it with "
            "`npm install --prefix DIR gltf-validator` and set TEXFUSION_GLTF_VALIDATOR_DIR=DIR "
            "(or `npm install -g gltf-validator`); node/npm are needed"
        )
    res = subprocess.run([node, "-e", _VALIDATE_JS, module, str(path)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)
