"""The input is only ever read: an output name that resolves to one of the input's files (the
mesh, its MTL, its images, its glTF buffers and images, the model's files) is refused with one
line and status 2 before anything is written, by the command and by ``TexturedAsset.save``."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import trimesh

from conftest import FAST, MODEL, shared_mesh_path


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


@pytest.fixture
def capsule(tmp_path) -> Path:
    """fuze.obj with its MTL and image copied as capsule.obj, capsule.mtl, capsule0.jpg."""
    src = shared_mesh_path("fuze.obj")
    d = tmp_path / "d"
    d.mkdir()
    obj = src.read_text().replace("mtllib ./fuze.obj.mtl", "mtllib capsule.mtl")
    assert "mtllib capsule.mtl" in obj
    (d / "capsule.obj").write_text(obj)
    mtl = (src.parent / "fuze.obj.mtl").read_text().replace("map_Kd fuze uv.jpg", "map_Kd capsule0.jpg")
    (d / "capsule.mtl").write_text(mtl)
    (d / "capsule0.jpg").write_bytes((src.parent / "fuze uv.jpg").read_bytes())
    return d / "capsule.obj"


def _run(capsys, *argv):
    from texfusion_rt.cli.main import main

    rc = main(list(argv))
    return rc, capsys.readouterr().err


def test_output_named_like_the_input_mesh_is_refused_and_nothing_written(capsule, capsys):
    folder = capsule.parent
    before = _snapshot(folder)
    rc, err = _run(capsys, "texture", str(capsule), "-p", "x", "-m", str(MODEL), "-o", str(folder / "capsule"))
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("texfusion-rt: error: ") and "capsule.obj" in lines[0]
    assert "input" in lines[0]
    assert _snapshot(folder) == before  # same names, same bytes: no lock file, no temporary


@pytest.fixture
def painted(tmp_path) -> Path:
    """m/mesh.obj naming m/looks.mtl, which names m/paint.png (after an option, as MTL allows)."""
    from texfusion_rt.outputs import write_texture

    d = tmp_path / "m"
    d.mkdir()
    (d / "mesh.obj").write_text("mtllib looks.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\n"
                                "usemtl a\nf 1/1 2/2 3/3\n")
    (d / "looks.mtl").write_text("newmtl a\nKd 1 1 1\nmap_Kd -bm 0.5 paint.png\n")
    write_texture(d / "paint.png", np.full((4, 4, 3), 0.5, np.float32), bits=8)
    return d / "mesh.obj"


def test_output_that_would_replace_the_objs_texture_image_is_refused(painted, capsys):
    # the OBJ's image is paint.png; -o paint writes paint.png (the texture of the OBJ output)
    d = painted.parent
    before = _snapshot(d)
    rc, err = _run(capsys, "texture", str(painted), "-p", "x", "-m", str(MODEL), "-o", str(d / "paint"))
    assert rc == 2 and "paint.png" in err and len(err.strip().splitlines()) == 1
    # and through another spelling of the same folder
    rc, err = _run(capsys, "texture", str(painted), "-p", "x", "-m", str(MODEL), "-o", str(d / ".." / "m" / "looks"))
    assert rc == 2 and "looks.mtl" in err
    assert _snapshot(d) == before


def test_output_that_would_replace_a_gltf_image_is_refused(tmp_path, capsys):
    box = trimesh.creation.box()
    box.visual = trimesh.visual.TextureVisuals(uv=np.random.default_rng(0).random((len(box.vertices), 2)))
    files = trimesh.Scene([box]).export(file_type="gltf")
    doc = json.loads(files.pop("model.gltf"))
    doc["images"] = [{"uri": "skin%20tex.png"}]
    d = tmp_path / "g"
    d.mkdir()
    for name, data in files.items():
        (d / name).write_bytes(data)
    (d / "box.gltf").write_text(json.dumps(doc))
    (d / "skin tex.png").write_bytes(b"not really a png")
    before = _snapshot(d)
    rc, err = _run(capsys, "texture", str(d / "box.gltf"), "-p", "x", "-m", str(MODEL), "-o", str(d / "skin tex"))
    assert rc == 2 and "skin tex.png" in err
    assert _snapshot(d) == before


def test_a_hard_link_to_the_input_is_the_input(tmp_path, capsys):
    mesh = tmp_path / "quad.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3\nf 1 3 4\n")
    out = tmp_path / "out"
    out.mkdir()
    os.link(mesh, out / "copy.obj")
    rc, err = _run(capsys, "texture", str(mesh), "-p", "x", "-m", str(MODEL), "-o", str(out / "copy"))
    assert rc == 2 and "copy.obj" in err
    assert mesh.read_text().startswith("v 0 0 0")


def test_output_over_a_model_file_is_refused(tmp_path, capsys):
    import shutil

    model = tmp_path / "model"
    shutil.copytree(MODEL, model)
    mesh = tmp_path / "quad.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3\nf 1 3 4\n")
    manifest = (model / "manifest.json").read_bytes()
    rc, err = _run(capsys, "texture", str(mesh), "-p", "x", "-m", str(model), "-o", str(model / "manifest"))
    assert rc == 2 and "manifest.json" in err
    assert (model / "manifest.json").read_bytes() == manifest


def test_save_refuses_to_replace_the_source_mesh_files(capsule, tmp_path):
    from texfusion_rt.config import load_config
    from texfusion_rt.errors import OutputError
    from texfusion_rt.pipeline import texture_mesh

    cfg = load_config(None, [*FAST, "bake.texture_size=32", "output.views=false", "output.preview=false"])
    asset = texture_mesh(capsule, "a can", str(MODEL), config=cfg, seed=0)
    folder = capsule.parent
    assert set(asset.mesh.source_files) == {str(folder / n) for n in ("capsule.obj", "capsule.mtl", "capsule0.jpg")}
    before = _snapshot(folder)
    with pytest.raises(OutputError, match="capsule.obj.*input"):
        asset.save(folder / "capsule", cfg)
    with pytest.raises(OutputError, match="capsule.obj.*input"):
        asset.save(folder / "capsule.obj", cfg)  # a suffix names the same stem
    assert _snapshot(folder) == before
    # anywhere else is fine, and so is the same stem when no output has an input's name
    written = asset.save(tmp_path / "elsewhere" / "capsule", cfg)
    assert written[-1].name == "capsule.json" and _snapshot(folder) == before
    glb_only = load_config(None, [*FAST, "bake.texture_size=32", "output.views=false", "output.preview=false",
                                  "output.formats=['glb']"])
    asset.save(folder / "capsule", glb_only)
    after = _snapshot(folder)
    assert sorted(set(after) - set(before)) == ["capsule.glb", "capsule.json", "capsule.png"]
    assert all(after[name] == data for name, data in before.items())


def test_preview_refuses_to_write_over_the_meshs_texture(painted, capsys):
    d = painted.parent
    before = _snapshot(d)
    rc, err = _run(capsys, "preview", str(painted), "-o", str(d / "paint.png"), "--views", "1", "--size", "16")
    assert rc == 2 and "input" in err and len(err.strip().splitlines()) == 1
    assert _snapshot(d) == before


def test_file_references_of_obj_gltf_glb_and_ply(tmp_path):
    from texfusion_rt.mesh import file_references, input_files

    (tmp_path / "a b.mtl").write_text("newmtl m\nmap_Kd tex one.png\nbump -bm 2 normal.png\nmap_Ks gone.png\n")
    (tmp_path / "tex one.png").write_bytes(b"x")
    (tmp_path / "normal.png").write_bytes(b"x")
    obj = tmp_path / "m.obj"
    obj.write_text("# comment\nmtllib a b.mtl\nv 0 0 0\n")
    refs = file_references(obj)
    assert ("mtllib", "a b.mtl", tmp_path / "a b.mtl") in refs
    assert ("map", "tex one.png", tmp_path / "tex one.png") in refs
    assert ("map", "normal.png", tmp_path / "normal.png") in refs
    assert ("map", "gone.png", None) in refs  # named, not there
    assert input_files(obj) == tuple(str(tmp_path / n) for n in ("m.obj", "a b.mtl", "tex one.png", "normal.png"))

    doc = {"asset": {"version": "2.0"}, "buffers": [{"uri": "geo%20data.bin", "byteLength": 1},
                                                     {"uri": "data:application/octet-stream;base64,AA==",
                                                      "byteLength": 1}],
           "images": [{"uri": "sub/skin.png"}]}
    (tmp_path / "geo data.bin").write_bytes(b"\0")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "skin.png").write_bytes(b"x")
    gltf = tmp_path / "s.gltf"
    gltf.write_text(json.dumps(doc))
    assert file_references(gltf) == [("buffer", "geo data.bin", tmp_path / "geo data.bin"),
                                     ("image", "sub/skin.png", tmp_path / "sub" / "skin.png")]
    chunk = json.dumps(doc).encode() + b"  "
    chunk += b" " * (-len(chunk) % 4)
    glb = tmp_path / "s.glb"
    glb.write_bytes(b"glTF" + (2).to_bytes(4, "little") + (20 + len(chunk)).to_bytes(4, "little")
                    + len(chunk).to_bytes(4, "little") + b"JSON" + chunk)
    assert file_references(glb) == file_references(gltf)

    ply = tmp_path / "p.ply"
    ply.write_bytes(b"ply\nformat ascii 1.0\ncomment TextureFile skin.png\nelement vertex 0\nend_header\n")
    (tmp_path / "skin.png").write_bytes(b"x")
    assert file_references(ply) == [("texture", "skin.png", tmp_path / "skin.png")]
    assert input_files(tmp_path / "missing.obj") == ()
