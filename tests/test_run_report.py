"""What a run reports and how it is started: effective settings instead of null, the absolute
source path, a total that includes the write, one warning for a long prompt, no numpy/trimesh
warnings on the terminal, cancellation from Python, and the default model (TEXFUSION_MODEL or the
one shipped inside the package)."""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
import threading
import types
import zipfile
from pathlib import Path

import numpy as np
import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from conftest import FAST, MODEL, REPO, shared_mesh_path

SETS = [x for s in [*FAST, "bake.texture_size=64", "output.views=false"] for x in ("--set", s)]


@pytest.fixture(scope="module")
def model():
    from texfusion_rt.models import load_model

    return load_model(MODEL)


def _config(extra=()):
    from texfusion_rt.config import load_config

    return load_config(None, [*FAST, "bake.texture_size=64", "output.views=false", *extra])


def _cli(*args, env=None):
    full_env = {k: v for k, v in os.environ.items() if k != "TEXFUSION_MODEL"}
    full_env.update(env or {})
    return subprocess.run([sys.executable, "-m", "texfusion_rt.cli.main", *args], capture_output=True, text=True,
                          env=full_env, timeout=600)


# ----------------------------------------------------------------------------- the report


def test_report_has_effective_values_absolute_source_and_total_with_write(tmp_path, model, monkeypatch):
    from texfusion_rt.pipeline import texture_mesh

    mesh = shared_mesh_path("suzanne.ply")
    monkeypatch.chdir(mesh.parent)
    cfg = _config()
    asset = texture_mesh(mesh.name, "a toy", model, config=cfg, seed=0)  # a relative path
    rep = asset.report
    source = Path(rep["mesh"]["source"])
    assert source.is_absolute() and source.resolve() == mesh.resolve()
    assert rep["config"]["guidance"]["mode"] == "joint"  # the object preset's choice, not null
    assert rep["config"]["runtime"]["provider"] == rep["model"]["provider"] == model.active_provider == "cpu"
    before = rep["timings_s"]["total"]
    asset.save(tmp_path / "toy", cfg)
    saved = json.loads((tmp_path / "toy.json").read_text())["timings_s"]
    assert saved["write"] > 0 and saved["total"] == pytest.approx(before + saved["write"], abs=0.002)
    asset.save(tmp_path / "again", cfg)  # a second save counts its own write, not both
    again = json.loads((tmp_path / "again.json").read_text())["timings_s"]
    assert again["total"] == pytest.approx(before + again["write"], abs=0.002)


def test_human_preset_reports_its_guidance_mode(model):
    from texfusion_rt.pipeline import texture_mesh

    asset = texture_mesh(shared_mesh_path("suzanne.ply"), "a toy", model, config=_config(["rounds.preset='human'"]))
    assert asset.report["config"]["guidance"]["mode"] == "joint+text"


def test_active_provider_is_what_onnxruntime_runs_not_what_was_asked():
    from texfusion_rt.models.session import Graph

    g = Graph.__new__(Graph)
    g.provider = "cuda"  # asked for; onnxruntime fell back
    g.session = types.SimpleNamespace(get_providers=lambda: ["CPUExecutionProvider"])
    assert g.active_provider == "cpu"
    g.session = types.SimpleNamespace(get_providers=lambda: ["CUDAExecutionProvider", "CPUExecutionProvider"])
    assert g.active_provider == "cuda"


def test_a_long_prompt_warns_once(model, caplog):
    from texfusion_rt.pipeline import texture_mesh

    long = "a very detailed painted wooden toy with stripes and dots " * 8
    with caplog.at_level(logging.WARNING):
        texture_mesh(shared_mesh_path("suzanne.ply"), long, model, config=_config(), seed=0)
    dropped = [r for r in caplog.records if "the rest is dropped" in r.getMessage()]
    assert len(dropped) == 1, [r.getMessage() for r in dropped]
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        texture_mesh(shared_mesh_path("suzanne.ply"), "another " + long, model, config=_config(), seed=0)
    assert len([r for r in caplog.records if "the rest is dropped" in r.getMessage()]) == 1


WARNING_DRIVER = """
import sys, warnings
import numpy as np
import texfusion_rt.bake as bake
from texfusion_rt.cli.main import main

real = bake.bake_texture

def noisy(*a, **k):
    np.float64(1.0) / np.float64(0.0)          # numpy: RuntimeWarning divide by zero
    warnings.warn("degenerate face normals", RuntimeWarning)   # as trimesh does
    return real(*a, **k)

bake.bake_texture = noisy
sys.exit(main(sys.argv[1:]))
"""


def test_numpy_and_trimesh_runtime_warnings_stay_off_the_terminal(tmp_path):
    mesh = str(shared_mesh_path("suzanne.ply"))
    args = ["texture", mesh, "-p", "a toy", "-m", str(MODEL), "-o", str(tmp_path / "toy"), "-q", *SETS]
    r = subprocess.run([sys.executable, "-c", WARNING_DRIVER, *args], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "Warning" not in r.stderr and r.stderr.strip() == "", r.stderr
    # -v shows them, as debug lines
    r = subprocess.run([sys.executable, "-c", WARNING_DRIVER, "-v", *args], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and "RuntimeWarning: divide by zero" in r.stderr, r.stderr


# ----------------------------------------------------------------------------- the Python API


def test_cancel_event_stops_the_run_after_the_current_camera_step(tmp_path, model, monkeypatch):
    from texfusion_rt.errors import Cancelled, TexFusionError
    from texfusion_rt.pipeline import texture_mesh

    monkeypatch.chdir(tmp_path)
    cancel = threading.Event()
    steps = []

    def progress(ev):
        if "view" in ev:
            steps.append(ev)
            if len(steps) == 3:
                cancel.set()

    with pytest.raises(Cancelled):
        texture_mesh(shared_mesh_path("suzanne.ply"), "a toy", model, config=_config(), progress=progress,
                     cancel=cancel)
    assert len(steps) == 3 and not issubclass(Cancelled, TexFusionError)
    assert list(tmp_path.iterdir()) == []

    stages = []
    with pytest.raises(Cancelled):  # already set: nothing starts
        texture_mesh(shared_mesh_path("suzanne.ply"), "a toy", model, config=_config(), progress=stages.append,
                     cancel=cancel)
    assert stages == []


def test_cancel_from_another_thread(model):
    from texfusion_rt.errors import Cancelled
    from texfusion_rt.pipeline import texture_mesh

    mesh = shared_mesh_path("suzanne.ply")  # here, not in the thread: a missing mesh skips the test
    cancel = threading.Event()
    started = threading.Event()
    outcome = []

    def run():
        try:
            texture_mesh(mesh, "a toy", model, config=_config(["rounds.steps=200"]),
                         progress=lambda ev: started.set() if "view" in ev else None, cancel=cancel)
            outcome.append("finished")
        except Cancelled:
            outcome.append("cancelled")

    t = threading.Thread(target=run)
    t.start()
    assert started.wait(timeout=300)
    cancel.set()
    t.join(timeout=300)
    assert outcome == ["cancelled"]


def test_mesh_argument_of_the_wrong_type_is_a_config_error(model):
    from texfusion_rt.errors import ConfigError
    from texfusion_rt.pipeline import texture_mesh

    with pytest.raises(ConfigError, match="mesh is a ndarray; expected a mesh file path, a trimesh.Trimesh"):
        texture_mesh(np.zeros((3, 3)), "a toy", model, config=_config())


# ----------------------------------------------------------------------------- the default model


def test_texture_without_model_uses_the_bundled_one(tmp_path):
    from texfusion_rt.models import DEFAULT_MODEL_NAME

    r = _cli("texture", str(shared_mesh_path("suzanne.ply")), "-p", "a toy", "-o", str(tmp_path / "toy"), "-q", *SETS)
    assert r.returncode == 0, r.stderr
    folder = Path(json.loads((tmp_path / "toy.json").read_text())["model"]["folder"])
    assert (folder / "manifest.json").read_bytes() == (REPO / "models" / DEFAULT_MODEL_NAME / "manifest.json").read_bytes()


def test_texfusion_model_names_the_default_model(tmp_path):
    copy = tmp_path / "my-model"
    shutil.copytree(MODEL, copy)
    r = _cli("texture", str(shared_mesh_path("suzanne.ply")), "-p", "a toy", "-o", str(tmp_path / "toy"), "-q", *SETS,
             env={"TEXFUSION_MODEL": str(copy)})
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "toy.json").read_text())["model"]["folder"] == str(copy)

    out = tmp_path / "out"
    out.mkdir()
    r = _cli("texture", str(shared_mesh_path("suzanne.ply")), "-p", "a toy", "-o", str(out / "toy"), *SETS,
             env={"TEXFUSION_MODEL": str(tmp_path / "nowhere")})
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "TEXFUSION_MODEL" in lines[0] and "nowhere" in lines[0], r.stderr
    assert list(out.iterdir()) == []


def test_doctor_says_where_the_default_model_is(tmp_path):
    from texfusion_rt.models import default_model

    r = _cli("doctor")
    assert r.returncode == 0, r.stderr
    (line,) = [ln for ln in r.stdout.splitlines() if ln.startswith("default model")]
    folder, origin = default_model()
    assert origin == "bundled" and str(folder) in line and "bundled" in line
    r = _cli("doctor", env={"TEXFUSION_MODEL": str(tmp_path)})
    (line,) = [ln for ln in r.stdout.splitlines() if ln.startswith("default model")]
    assert str(tmp_path) in line and "TEXFUSION_MODEL" in line


def test_pyproject_ships_the_default_model_folder():
    from texfusion_rt.models import DEFAULT_MODEL_NAME

    tool = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert tool["package-dir"]["texfusion_rt.default_model"] == f"models/{DEFAULT_MODEL_NAME}"
    assert "texfusion_rt.default_model" in tool["packages"]
    assert tool["package-data"]["texfusion_rt.default_model"] == ["*"]


def test_a_built_wheel_contains_the_default_model_and_finds_it(tmp_path):
    """A non-editable install (the wheel, unpacked with pip --target) finds its model inside."""
    pytest.importorskip("setuptools", reason="building a wheel here needs setuptools in the environment")
    from texfusion_rt.models import DEFAULT_MODEL_NAME

    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in ("texfusion_rt", "cli", "export", "examples"):
        shutil.copytree(REPO / name, src / name, ignore=ignore)
    shutil.copytree(REPO / "models" / DEFAULT_MODEL_NAME, src / "models" / DEFAULT_MODEL_NAME)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                        str(tmp_path / "dist"), str(src)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    (wheel,) = (tmp_path / "dist").glob("*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    manifest = json.loads((REPO / "models" / DEFAULT_MODEL_NAME / "manifest.json").read_text())
    wanted = {"manifest.json", *manifest["files"]}
    assert {f"texfusion_rt/default_model/{n}" for n in wanted} <= names
    r = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(tmp_path / "site"),
                        str(wheel)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    env = dict(os.environ, PYTHONPATH=str(tmp_path / "site"), PYTHONSAFEPATH="1")
    env.pop("TEXFUSION_MODEL", None)
    r = subprocess.run([sys.executable, "-c", "from texfusion_rt.models import default_model; print(default_model()[0])"],
                       capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr
    assert Path(r.stdout.strip()) == (tmp_path / "site" / "texfusion_rt" / "default_model").resolve()
