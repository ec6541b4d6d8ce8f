"""Reading the meshes people have: text that is not UTF-8, a stray huge coordinate, more faces
than the atlas limit, a mesh already loaded with trimesh, and a preview whose MTL or image is
missing (a warning, not a silent black render)."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from conftest import FAST, MODEL, REPO, shared_mesh_path
from texfusion_rt.errors import MeshError
from texfusion_rt.mesh import load_mesh

QUAD = b"v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nf 1/1 2/2 3/3\nf 1/1 3/3 4/4\n"


@pytest.fixture
def no_charset_normalizer(monkeypatch):
    """As in an install without charset-normalizer: importing it fails."""
    monkeypatch.setitem(sys.modules, "charset_normalizer", None)


def test_obj_with_a_latin1_comment_loads_without_charset_normalizer(tmp_path, no_charset_normalizer):
    path = tmp_path / "caf\u00e9.obj"
    path.write_bytes(b"# mod\xe8le cr\xe9\xe9 \xe0 Montr\xe9al\n" + QUAD)
    m = load_mesh(path)
    assert m.n_faces == 2 and m.uv_source == "kept"


def test_latin1_mtl_keeps_its_texture_in_the_preview(tmp_path, no_charset_normalizer):
    from texfusion_rt.outputs import write_texture
    from texfusion_rt.preview import load_textured

    write_texture(tmp_path / "red.png", np.tile([1.0, 0.0, 0.0], (4, 4, 1)).astype(np.float32), bits=8)
    (tmp_path / "m.mtl").write_bytes(b"# mat\xe9riau\nnewmtl rouge\nKd 1 1 1\nmap_Kd red.png\n")
    (tmp_path / "m.obj").write_bytes(b"# \xe9\nmtllib m.mtl\nusemtl rouge\n" + QUAD)
    parts = load_textured(tmp_path / "m.obj")
    assert parts[0].texture is not None and np.allclose(parts[0].texture[0, 0], [1, 0, 0])


def test_pyproject_declares_what_trimesh_needs_for_non_utf8_text():
    deps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    assert any(d.replace("_", "-").lower().startswith("charset-normalizer") for d in deps)


def test_a_vertex_at_1e38_is_reported_as_out_of_range(tmp_path):
    path = tmp_path / "far.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nv 0 1e38 0\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 5\n")
    with pytest.raises(MeshError) as exc:
        load_mesh(path)
    msg = str(exc.value)
    assert "far.obj" in msg and "vertex 4" in msg and "y = 1e+38" in msg and "out of range" in msg
    assert "degenerate" not in msg and "\n" not in msg


def test_a_large_but_sane_scale_still_loads(tmp_path):
    path = tmp_path / "big.obj"
    path.write_text("v 0 0 0\nv 1e12 0 0\nv 0 1e12 0\nf 1 2 3\n")
    assert load_mesh(path).n_faces == 1


def test_face_limit_names_the_setting_that_raises_it():
    from texfusion_rt.config import load_config

    with pytest.raises(MeshError, match=r"--set mesh\.max_faces=\d+"):
        load_mesh(shared_mesh_path("bunny.ply"), max_faces=1000)
    # the setting it names is one
    assert load_config(None, ["mesh.max_faces=2000000"]).mesh.max_faces == 2000000


def test_texture_mesh_takes_a_loaded_trimesh_and_a_scene():

    from texfusion_rt.config import load_config
    from texfusion_rt.models import load_model
    from texfusion_rt.pipeline import texture_mesh

    cfg = load_config(None, [*FAST, "bake.texture_size=32", "output.views=false"])
    model = load_model(MODEL)
    box = trimesh.creation.box(extents=[2.0, 1.0, 1.0])
    asset = texture_mesh(box, "a box", model, config=cfg)
    assert asset.mesh.n_faces == 12 and asset.report["mesh"]["source"] == "<trimesh.Trimesh>"
    assert asset.mesh.source_files == ()
    moved = trimesh.Scene()
    moved.add_geometry(box, transform=trimesh.transformations.translation_matrix([5.0, 0, 0]))
    a2 = texture_mesh(moved, "a box", model, config=cfg)
    assert a2.mesh.n_faces == 12 and a2.report["mesh"]["source"] == "<trimesh.Scene>"
    assert np.allclose(a2.mesh.input_frame_vertices().mean(0), [5.0, 0, 0], atol=1e-6)  # scene transform kept


def test_a_trimesh_loaded_from_a_file_keeps_the_files_it_came_from(tmp_path):
    path = tmp_path / "q.obj"
    path.write_bytes(QUAD)
    loaded = trimesh.load(path, process=False)
    m = load_mesh(loaded)
    assert m.source == str(path) and m.source_files == (str(path),)


def test_preview_warns_when_the_mtl_or_its_image_is_missing(tmp_path, caplog):
    from texfusion_rt.preview import load_textured

    (tmp_path / "a.obj").write_bytes(b"mtllib a.mtl\nusemtl m\n" + QUAD)
    with caplog.at_level(logging.WARNING, logger="texfusion_rt"):
        load_textured(tmp_path / "a.obj")
    assert any("a.obj" in r.getMessage() and "a.mtl" in r.getMessage() and "not found" in r.getMessage()
               for r in caplog.records)
    caplog.clear()
    (tmp_path / "a.mtl").write_text("newmtl m\nKd 1 1 1\nmap_Kd paint.png\n")
    with caplog.at_level(logging.WARNING, logger="texfusion_rt"):
        load_textured(tmp_path / "a.obj")
    assert any("paint.png" in r.getMessage() and "not found" in r.getMessage() for r in caplog.records)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="texfusion_rt"):
        load_textured(shared_mesh_path("fuze.obj"))  # everything it names is there
    assert not caplog.records


def test_preview_command_prints_the_warning_on_stderr(tmp_path):
    import subprocess

    (tmp_path / "a.obj").write_bytes(b"mtllib gone.mtl\nusemtl m\n" + QUAD)
    r = subprocess.run([sys.executable, "-m", "texfusion_rt.cli.main", "preview", str(tmp_path / "a.obj"), "-o",
                        str(tmp_path / "p.png"), "--views", "1", "--size", "16", "--ssaa", "1"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "gone.mtl" in r.stderr and "not found" in r.stderr
    assert Path(tmp_path / "p.png").is_file()
