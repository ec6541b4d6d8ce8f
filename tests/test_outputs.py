"""Output writers: GLB (glTF Validator), OBJ + MTL + texture, PNG/EXR, JSON, views grid, atomicity."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from texfusion_rt import outputs
from texfusion_rt.consistency import srgb_to_linear
from texfusion_rt.errors import OutputError

from conftest import shared_mesh_path, validate_gltf

trimesh = pytest.importorskip("trimesh")
pytest.importorskip("OpenImageIO")


def block_texture(H=64, W=96, block=8, seed=0):
    """Asymmetric test texture: random colour per block x block cell, (H, W, 3) uint8."""
    rng = np.random.default_rng(seed)
    cells = rng.integers(0, 256, size=(H // block, W // block, 3), dtype=np.uint8)
    return np.repeat(np.repeat(cells, block, 0), block, 1)


def nearest_lookup(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    H, W = texture.shape[:2]
    col = np.clip(np.floor(uv[:, 0] * W), 0, W - 1).astype(int)
    row = np.clip(np.floor((1 - uv[:, 1]) * H), 0, H - 1).astype(int)
    return texture[row, col]


@pytest.fixture(scope="module")
def quad_grid():
    """A bent 6 x 6 grid (not planar, so faces are distinct in 3D) with uv = (x, y) per vertex."""
    n = 6
    xs = np.linspace(0, 1, n + 1)
    xx, yy = np.meshgrid(xs, xs)
    v = np.stack([xx.ravel(), yy.ravel(), 0.3 * np.sin(3 * xx.ravel()) * yy.ravel()], 1)
    i = np.arange(n)
    a = (i[:, None] * (n + 1) + i[None, :]).ravel()
    faces = np.concatenate([np.stack([a, a + 1, a + n + 2], 1), np.stack([a, a + n + 2, a + n + 1], 1)])
    return v, faces, v[:, :2].copy()


def reloaded_face_colours(path: Path, v, faces, uv, tex):
    """Colour at each original face's centroid UV, original vs reloaded file (matched by 3D
    centroid), nearest-texel lookup. Returns (original (m, 3), reloaded (m, 3))."""
    from scipy.spatial import cKDTree

    m = trimesh.load(path, force="mesh")
    assert m.visual.uv is not None and len(m.visual.uv) == len(m.vertices)
    mat = m.visual.material
    image = getattr(mat, "baseColorTexture", None) or getattr(mat, "image", None)
    assert image is not None, "no texture image after reload"
    img = np.asarray(image.convert("RGB"))
    assert img.shape == tex.shape
    c_new = m.vertices[m.faces].mean(1)
    dist, match = cKDTree(c_new).query(v[faces].mean(1))
    assert np.all(dist < 1e-5)
    uv_orig = uv[faces].mean(1)
    uv_new = np.asarray(m.visual.uv)[m.faces[match]].mean(1)
    np.testing.assert_allclose(uv_new, uv_orig, atol=1e-6)
    return nearest_lookup(tex, uv_orig), nearest_lookup(img, uv_new)


def test_glb_reopens_with_same_texture_orientation(tmp_path, quad_grid):
    v, f, uv = quad_grid
    tex = block_texture()
    out = outputs.write_glb(tmp_path / "out.glb", v, f, uv, tex)
    assert out == tmp_path / "out.glb" and out.is_file()
    a, b = reloaded_face_colours(out, v, f, uv, tex)
    np.testing.assert_array_equal(a, b)
    # same inputs, same bytes
    again = outputs.write_glb(tmp_path / "again.glb", v, f, uv, tex)
    assert again.read_bytes() == out.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["again.glb", "out.glb"]  # no temporaries


def test_glb_passes_gltf_validator(tmp_path, quad_grid):
    v, f, uv = quad_grid
    out = outputs.write_glb(tmp_path / "out.glb", v, f, uv, block_texture(64, 64))
    report = validate_gltf(out)
    errors = [m for m in report["messages"] if m["severity"] == 0]
    assert report["numErrors"] == 0, errors


def test_glb_of_real_mesh_float_texture_passes_validator(tmp_path):
    path = shared_mesh_path("rabbit.obj")
    m = trimesh.load(path, force="mesh", process=False)
    rng = np.random.default_rng(0)
    uv = rng.uniform(size=(len(m.vertices), 2))
    tex = rng.uniform(size=(128, 128, 3)).astype(np.float32)
    out = outputs.write_glb(tmp_path / "rabbit.glb", m.vertices, m.faces, uv, tex)
    back = trimesh.load(out, force="mesh")
    assert back.faces.shape == m.faces.shape
    np.testing.assert_allclose(np.linalg.norm(back.vertex_normals, axis=1), 1.0, atol=1e-5)
    report = validate_gltf(out)
    assert report["numErrors"] == 0, [x for x in report["messages"] if x["severity"] == 0]


def test_obj_mtl_texture_relative_and_oriented(tmp_path, quad_grid):
    v, f, uv = quad_grid
    tex = block_texture(seed=1)
    obj, mtl, png = outputs.write_obj(tmp_path / "out.obj", v, f, uv, tex)
    assert (obj.name, mtl.name, png.name) == ("out.obj", "out.mtl", "out.png")
    text = obj.read_text()
    assert "mtllib out.mtl\n" in text
    assert text.count("\nf ") == len(f) and text.count("\nvt ") == len(v)
    assert "map_Kd out.png\n" in mtl.read_text()
    a, b = reloaded_face_colours(obj, v, f, uv, tex)
    np.testing.assert_array_equal(a, b)
    # the links are relative: the three files still load together after a move
    moved = tmp_path / "moved"
    moved.mkdir()
    for p in (obj, mtl, png):
        shutil.move(str(p), moved / p.name)
    a, b = reloaded_face_colours(moved / "out.obj", v, f, uv, tex)
    np.testing.assert_array_equal(a, b)


def test_obj_exr_texture_and_bad_names(tmp_path, quad_grid):
    v, f, uv = quad_grid
    tex = np.random.default_rng(0).uniform(size=(16, 16, 3)).astype(np.float32)
    _, mtl, exr = outputs.write_obj(tmp_path / "m.obj", v, f, uv, tex, texture_name="m_color.exr")
    assert "map_Kd m_color.exr" in mtl.read_text()
    np.testing.assert_allclose(outputs.read_image(exr), srgb_to_linear(tex), rtol=1e-6, atol=1e-7)  # EXR is linear
    with pytest.raises(OutputError, match=r"\.obj"):
        outputs.write_obj(tmp_path / "m.ply", v, f, uv, tex)
    with pytest.raises(OutputError, match="plain file name"):
        outputs.write_obj(tmp_path / "n.obj", v, f, uv, tex, texture_name="../n.png")
    assert not (tmp_path / "n.obj").exists()


def test_exr_texture_is_the_srgb_decoded_png(tmp_path):
    """A saved asset's EXR texture holds linear values: the PNG's sRGB values decoded (PNG and the
    GLB's embedded image stay sRGB); alpha is not a colour and stays as given."""
    from texfusion_rt.config import load_config
    from texfusion_rt.mesh import load_mesh
    from texfusion_rt.pipeline import TexturedAsset

    box = trimesh.creation.box()
    mesh = load_mesh(box, uv="xatlas")
    rng = np.random.default_rng(5)
    tex = rng.random((32, 32, 3)).astype(np.float32)
    tex[0, :3] = [[0.0, 0.02, 0.04045], [0.5, 0.75, 1.0], [0.2, 0.4, 0.6]]  # both branches of the curve
    asset = TexturedAsset(mesh=mesh, texture=tex, views=np.zeros((0, 8, 8, 3), np.float32))
    files = {}
    for fmt in ("png16", "exr"):
        cfg = load_config(None, [f"output.texture_format={fmt!r}", "output.formats=['obj']",
                                 "output.views=false", "output.preview=false"])
        asset.save(tmp_path / fmt, cfg)
        files[fmt] = tmp_path / (fmt + (".exr" if fmt == "exr" else ".png"))
    exr = outputs.read_image(files["exr"])
    assert exr.dtype == np.float32
    png16 = outputs.read_image(files["png16"]).astype(np.float64) / 65535.0
    np.testing.assert_allclose(png16, tex, atol=1e-5)  # PNG is the sRGB values as they are
    np.testing.assert_allclose(exr, srgb_to_linear(png16), atol=1e-3)
    np.testing.assert_allclose(exr, srgb_to_linear(tex), rtol=1e-6, atol=1e-7)
    # on the 8-bit grid the 8-bit PNG decodes to the EXR too
    grid = np.floor(tex * 255 + 0.5) / 255
    asset.texture = grid.astype(np.float32)
    cfg = load_config(None, ["output.texture_format='exr'", "output.formats=['obj']", "output.views=false",
                             "output.preview=false"])
    asset.save(tmp_path / "grid", cfg)
    outputs.write_texture(tmp_path / "grid8.png", asset.texture)
    np.testing.assert_allclose(outputs.read_image(tmp_path / "grid.exr"),
                               srgb_to_linear(outputs.read_image(tmp_path / "grid8.png") / 255.0), atol=1e-6)
    rgba = np.concatenate([tex, np.full((32, 32, 1), 0.25, np.float32)], axis=2)
    back = outputs.read_image(outputs.write_texture(tmp_path / "rgba.exr", rgba))
    np.testing.assert_allclose(back[..., :3], srgb_to_linear(tex), rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(back[..., 3], 0.25)


def test_png_8_16_and_exr_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    img = rng.uniform(size=(20, 30, 3)).astype(np.float32)
    img[0, 0] = [1.0, 0.0, 0.0]
    p8 = outputs.write_texture(tmp_path / "t8.png", img)
    back8 = outputs.read_image(p8)
    assert back8.dtype == np.uint8 and back8.shape == (20, 30, 3)
    np.testing.assert_array_equal(back8, np.floor(img * 255 + 0.5).astype(np.uint8))
    # row 0 is the top row of the file (read independently with Pillow)
    from PIL import Image

    assert np.asarray(Image.open(p8))[0, 0].tolist() == [255, 0, 0]
    p16 = outputs.write_texture(tmp_path / "t16.png", img, bits=16)
    back16 = outputs.read_image(p16)
    assert back16.dtype == np.uint16
    np.testing.assert_array_equal(back16, np.floor(img.astype(np.float64) * 65535 + 0.5).astype(np.uint16))
    pexr = outputs.write_texture(tmp_path / "t.exr", img * 3.0)  # EXR keeps values above 1, linear
    np.testing.assert_allclose(outputs.read_image(pexr), srgb_to_linear(img * 3.0), rtol=1e-6, atol=1e-7)
    phalf = outputs.write_texture(tmp_path / "h.exr", img, bits=16)
    np.testing.assert_allclose(outputs.read_image(phalf), srgb_to_linear(img), atol=1e-3)
    grey = outputs.write_texture(tmp_path / "g.png", (img[:, :, 0] * 255).astype(np.uint8))
    assert outputs.read_image(grey).shape == (20, 30, 1)
    with pytest.raises(OutputError, match="unknown extension"):
        outputs.write_texture(tmp_path / "t.bmp", img)
    with pytest.raises(OutputError, match="8 or 16"):
        outputs.write_texture(tmp_path / "t.png", img, bits=32)
    with pytest.raises(ValueError, match="NaN"):
        outputs.write_texture(tmp_path / "nan.png", np.full((2, 2, 3), np.nan, np.float32))
    assert not (tmp_path / "nan.png").exists()


def test_unwritable_destinations_raise_output_error_and_leave_nothing(tmp_path):
    img = np.zeros((4, 4, 3), np.uint8)
    with pytest.raises(OutputError, match="does not exist"):
        outputs.write_texture(tmp_path / "missing" / "t.png", img)
    (tmp_path / "adir.png").mkdir()
    with pytest.raises(OutputError, match="is a folder"):
        outputs.write_texture(tmp_path / "adir.png", img)
    with pytest.raises(OutputError, match="does not exist"):
        outputs.write_json(tmp_path / "missing" / "r.json", {"a": 1})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adir.png"]
    if os.geteuid() != 0:  # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        try:
            with pytest.raises(OutputError, match="not writable"):
                outputs.write_texture(ro / "t.png", img)
        finally:
            ro.chmod(0o700)


def test_interrupted_writes_leave_no_partial_output(tmp_path, monkeypatch, quad_grid):
    v, f, uv = quad_grid
    dest = tmp_path / "t.png"
    dest.write_bytes(b"old contents")
    real = outputs._oiio_write

    def interrupted(tmp, d, *a, **k):
        real(tmp, d, *a, **k)  # a complete temporary exists, then Ctrl-C
        raise KeyboardInterrupt

    monkeypatch.setattr(outputs, "_oiio_write", interrupted)
    with pytest.raises(KeyboardInterrupt):
        outputs.write_texture(dest, np.zeros((4, 4, 3), np.uint8))
    assert dest.read_bytes() == b"old contents"
    with pytest.raises(KeyboardInterrupt):
        outputs.write_obj(tmp_path / "o.obj", v, f, uv, np.zeros((4, 4, 3), np.uint8))
    monkeypatch.undo()

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(trimesh.exchange.gltf, "export_glb", boom)
    with pytest.raises(KeyboardInterrupt):
        outputs.write_glb(tmp_path / "g.glb", v, f, uv, np.zeros((4, 4, 3), np.uint8))
    monkeypatch.setattr(json, "dumps", boom)
    with pytest.raises(KeyboardInterrupt):
        outputs.write_json(tmp_path / "r.json", {})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.png"]


def test_atomic_paths_cleans_up_on_error_and_renames_in_order(tmp_path):
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    with pytest.raises(RuntimeError):
        with outputs.atomic_paths(a, b) as (ta, tb):
            assert ta.parent == tmp_path and ta.name.startswith(".a.") and ta.suffix == ".txt"
            ta.write_text("A")
            raise RuntimeError("writer failed")
    assert list(tmp_path.iterdir()) == []
    with outputs.atomic_paths(a, b) as (ta, tb):
        ta.write_text("A")
        tb.write_text("B")
    assert a.read_text() == "A" and b.read_text() == "B"
    assert a.stat().st_mtime_ns <= b.stat().st_mtime_ns
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.txt"]
    mode = a.stat().st_mode & 0o777
    assert mode == 0o666 & ~outputs._umask()


def test_write_json_numpy_and_non_finite(tmp_path):
    report = {
        "coverage": np.float32(0.75),
        "calls": np.int64(12),
        "shape": (1024, 1024),
        "timing": {"bake": 1.5, "bad": float("nan")},
        "arr": np.arange(3),
        "ok": np.bool_(True),
        "path": tmp_path / "x",
    }
    p = outputs.write_json(tmp_path / "r.json", report)
    back = json.loads(p.read_text())
    assert back == {
        "coverage": 0.75,
        "calls": 12,
        "shape": [1024, 1024],
        "timing": {"bake": 1.5, "bad": None},
        "arr": [0, 1, 2],
        "ok": True,
        "path": str(tmp_path / "x"),
    }
    with pytest.raises(TypeError):
        outputs.write_json(tmp_path / "s.json", {"x": object()})
    assert not (tmp_path / "s.json").exists()


def test_views_grid_layout(tmp_path):
    views = [np.full((10, 12, 3), k * 51, np.uint8) for k in range(5)]
    grid = outputs.tile_images(views, cols=3, gap=2, background=1.0)
    assert grid.shape == (2 * 10 + 3 * 2, 3 * 12 + 4 * 2, 3)
    for k in range(5):
        r, c = divmod(k, 3)
        y, x = 2 + r * 12, 2 + c * 14
        np.testing.assert_array_equal(grid[y : y + 10, x : x + 12], views[k] / np.float32(255))
    assert np.all(grid[2 + 12 :, 2 + 2 * 14 :] == 1.0)  # the empty sixth cell
    p = outputs.write_views_grid(tmp_path / "v.png", views, cols=3, gap=2)
    back = outputs.read_image(p)
    assert back.shape == grid.shape and back.dtype == np.uint8
    np.testing.assert_array_equal(back[2:12, 2:14], views[0])
    np.testing.assert_array_equal(back[14:24, 16:28], views[4])
    assert np.all(back[:2] == 255)
