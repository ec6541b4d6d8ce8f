"""Turntable preview: bilinear lookup, rendered orientation, real textured meshes, the CLI."""

from __future__ import annotations

import numpy as np
import pytest

from texfusion_rt import outputs, preview
from texfusion_rt.cameras import orbit_camera
from texfusion_rt.errors import MeshError

from conftest import shared_mesh_path

pytest.importorskip("embreex")
trimesh = pytest.importorskip("trimesh")

RED, GREEN, BLUE, WHITE = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (1.0, 1.0, 1.0)


def quadrant_texture(n=32):
    """(n, n, 3): top-left red, top-right green, bottom-left blue, bottom-right white."""
    t = np.zeros((n, n, 3), np.float32)
    h = n // 2
    t[:h, :h], t[:h, h:], t[h:, :h], t[h:, h:] = RED, GREEN, BLUE, WHITE
    return t


def front_quad():
    """Unit quad in the plane x = 0.3 facing +x (the front camera), UV (0, 0) at its bottom-left as
    that camera sees it: the camera's right is -z, its up +y."""
    v = np.array([[0.3, -0.5, 0.5], [0.3, -0.5, -0.5], [0.3, 0.5, -0.5], [0.3, 0.5, 0.5]])
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    return v, f, uv


def test_sample_bilinear_texel_centers_and_midpoints():
    rng = np.random.default_rng(0)
    tex = rng.random((5, 7, 3)).astype(np.float32)
    rows, cols = np.mgrid[0:5, 0:7]
    centers = np.stack([(cols + 0.5) / 7, 1 - (rows + 0.5) / 5], -1)
    np.testing.assert_allclose(preview.sample_bilinear(tex, centers), tex, atol=1e-6)
    # halfway between texel (2, 3) and (2, 4); and between rows 1 and 2
    mid = np.array([[4.0 / 7, 1 - 2.5 / 5], [3.5 / 7, 1 - 2.0 / 5]])
    got = preview.sample_bilinear(tex, mid)
    np.testing.assert_allclose(got[0], (tex[2, 3] + tex[2, 4]) / 2, atol=1e-6)
    np.testing.assert_allclose(got[1], (tex[1, 3] + tex[2, 3]) / 2, atol=1e-6)
    # clamped at the border: uv (0, 1) is the top-left texel
    np.testing.assert_allclose(preview.sample_bilinear(tex, np.array([0.0, 1.0])), tex[0, 0], atol=1e-6)


def quadrant_colours(img):
    n = img.shape[0]
    q = n // 4
    return [img[q, q], img[q, 3 * q], img[3 * q, q], img[3 * q, 3 * q]]


def assert_quadrants(img):
    """The quad fills the middle of the view: its image quadrants show the texture quadrants."""
    for got, want in zip(quadrant_colours(img), (RED, GREEN, BLUE, WHITE)):
        assert got.max() > 0.5, (got, want)  # lit, not background-dark
        assert np.all(np.abs(got / got.max() - np.asarray(want)) < 0.05), (got, want)


def test_render_shows_texture_the_right_way_up():
    v, f, uv = front_quad()
    part = preview.TexturedPart(v, f, uv, quadrant_texture())
    cam = orbit_camera(0.0, 0.0, 60.0)  # from +x, looking at the origin
    (img,) = preview.render_views([part], [cam], size=64, ssaa=1)
    assert img.shape == (64, 64, 3) and img.dtype == np.float32
    assert_quadrants(img)
    # background where the quad is not
    assert np.all(img[0, 0] == 1.0)


def test_glb_written_by_outputs_renders_the_same(tmp_path):
    v, f, uv = front_quad()
    tex = quadrant_texture()
    path = outputs.write_glb(tmp_path / "q.glb", v, f, uv, tex)
    parts = preview.load_textured(path)
    assert len(parts) == 1 and parts[0].texture.shape == tex.shape
    cam = orbit_camera(0.0, 0.0, 60.0)
    (img,) = preview.render_views(parts, [cam], size=64, ssaa=1)
    assert_quadrants(img)
    obj, _, _ = outputs.write_obj(tmp_path / "q.obj", v, f, uv, tex)
    (img2,) = preview.render_views(preview.load_textured(obj), [cam], size=64, ssaa=1)
    assert_quadrants(img2)


def test_turntable_of_real_textured_mesh():
    parts = preview.load_textured(shared_mesh_path("Duck.glb"))
    assert any(p.texture is not None for p in parts)
    grid = preview.render_turntable(parts, n_views=4, size=64, ssaa=1)
    assert grid.shape == (2 * 64 + 3 * 4, 2 * 64 + 3 * 4, 3)
    assert np.all((grid >= 0) & (grid <= 1))
    fg = grid[np.any(grid < 0.99, axis=-1)]
    assert len(fg) > 0.1 * grid.shape[0] * grid.shape[1]
    # the duck's texture is mostly yellow: red and green well above blue on the object
    yellow = (fg[:, 0] > 1.5 * fg[:, 2]) & (fg[:, 1] > 1.5 * fg[:, 2])
    assert yellow.mean() > 0.5
    again = preview.render_turntable(preview.load_textured(shared_mesh_path("Duck.glb")), n_views=4, size=64, ssaa=1)
    assert again.tobytes() == grid.tobytes()


def test_untextured_mesh_and_bad_files(tmp_path):
    parts = preview.load_textured(shared_mesh_path("bunny.ply"))
    assert parts[0].texture is None
    grid = preview.render_turntable(parts, n_views=2, size=32, ssaa=1)
    assert grid.shape[1] == 2 * 32 + 3 * 4
    with pytest.raises(MeshError, match="no such file"):
        preview.load_textured(tmp_path / "none.glb")
    bad = tmp_path / "bad.obj"
    bad.write_text("this is not an obj\n")
    with pytest.raises(MeshError, match="bad.obj"):
        preview.load_textured(bad)


def test_cli_preview(tmp_path, capsys):
    from texfusion_rt.cli.main import main

    out = tmp_path / "p.png"
    rc = main(["preview", str(shared_mesh_path("BoxTextured.glb")), "-o", str(out), "--views", "4", "--size", "48"])
    assert rc == 0
    img = outputs.read_image(out)
    assert img.shape == (2 * 48 + 12, 2 * 48 + 12, 3) and img.dtype == np.uint8
    assert main(["preview", str(shared_mesh_path("BoxTextured.glb")), "-o", str(tmp_path / "no" / "p.png")]) == 2
    assert main(["preview", str(tmp_path / "missing.glb"), "-o", str(tmp_path / "m.png")]) == 2
    assert main(["preview", str(shared_mesh_path("BoxTextured.glb")), "-o", str(tmp_path / "v.png"), "--views", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("texfusion-rt: error: ") for line in err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.png"]
