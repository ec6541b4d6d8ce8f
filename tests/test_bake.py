"""Bake: UV rasterization at texel centers (texfusion_rt/uvraster.py), hole fill, island padding
(texfusion_rt/bake.py)."""

from __future__ import annotations

import numpy as np
import pytest

from texfusion_rt import bake, uvraster
from texfusion_rt.errors import ConfigError, MeshError
from texfusion_rt.gbuffer import texel_centers_uv
from texfusion_rt.preview import sample_bilinear

from conftest import shared_mesh_path


def grid_plane(n: int):
    """Plane z = 0 over [0, 1]^2 split into n x n squares, two triangles each; uv = (x, y)."""
    xs = np.linspace(0.0, 1.0, n + 1)
    xx, yy = np.meshgrid(xs, xs)
    v = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], 1)
    i = np.arange(n)
    a = (i[:, None] * (n + 1) + i[None, :]).ravel()  # lower-left corner of each square
    b, c, d = a + 1, a + n + 2, a + n + 1
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return v, faces, v[:, :2].copy()


@pytest.fixture(scope="module")
def rabbit_atlas():
    """A real mesh with an xatlas atlas: (vertices, faces, uv), per-vertex UVs."""
    trimesh = pytest.importorskip("trimesh")
    xatlas = pytest.importorskip("xatlas")
    path = shared_mesh_path("rabbit.obj")
    m = trimesh.load(path, force="mesh", process=False)
    v = np.asarray(m.vertices, np.float64)
    v = (v - (v.min(0) + v.max(0)) / 2) / np.ptp(v, 0).max()
    vmap, faces, uv = xatlas.parametrize(v.astype(np.float32), np.asarray(m.faces, np.uint32))
    return v[vmap], faces.astype(np.int64), uv.astype(np.float64)


def brute_force_owner(uv, faces, tex_shape):
    """Reference rasterizer: for every texel center, the face maximizing its smallest
    barycentric weight (ties to the higher face), if that weight is >= -1e-7."""
    H, W = tex_shape
    c = texel_centers_uv(tex_shape).reshape(-1, 2)
    x, y = c[:, 0] * W, (1.0 - c[:, 1]) * H
    best = np.full(H * W, -np.inf)
    owner = np.full(H * W, -1)
    for fi, tri in enumerate(uv[faces]):
        tx, ty = tri[:, 0] * W, (1.0 - tri[:, 1]) * H
        det = (tx[1] - tx[0]) * (ty[2] - ty[0]) - (tx[2] - tx[0]) * (ty[1] - ty[0])
        if abs(det) < 1e-12:
            continue
        b1 = ((x - tx[0]) * (ty[2] - ty[0]) - (tx[2] - tx[0]) * (y - ty[0])) / det
        b2 = ((tx[1] - tx[0]) * (y - ty[0]) - (x - tx[0]) * (ty[1] - ty[0])) / det
        s = np.minimum(np.minimum(b1, b2), 1 - b1 - b2).astype(np.float32)
        take = (s >= -1e-7) & (s >= best)
        best[take] = s[take]
        owner[take] = fi
    return owner.reshape(H, W)


def test_plane_every_texel_once_at_its_center():
    # 2 x 2 squares on a 16 x 16 texture: the diagonals pass exactly through texel centers, the
    # case a rasterizer loses to rounding; every texel must still be covered.
    v, f, uv = grid_plane(2)
    r = uvraster.rasterize_uv(v, f, uv, (16, 16))
    assert r.face.shape == (16, 16) and r.face.dtype == np.int32
    assert r.mask.all() and r.n_covered == 256
    np.testing.assert_array_equal(r.texel, np.arange(256))
    centers = texel_centers_uv((16, 16)).reshape(-1, 2)
    np.testing.assert_allclose(r.xyz[:, :2], centers, atol=1e-6)
    np.testing.assert_allclose(r.xyz[:, 2], 0.0, atol=1e-7)
    assert np.all(r.bary >= 0) and np.allclose(r.bary.sum(1), 1.0, atol=1e-6)
    # surface point = barycentric blend of the face corners
    corners = v[f[r.texel_face]]
    np.testing.assert_allclose(np.einsum("kc,kcd->kd", r.bary, corners), r.xyz, atol=1e-6)


def test_non_square_texture_orientation():
    # One triangle in the top-left corner of UV space (v near 1) covers rows near 0, cols near 0.
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    uv = np.array([[0.0, 1.0], [0.5, 1.0], [0.0, 0.5]])
    f = np.array([[0, 1, 2]])
    H, W = 20, 40
    r = uvraster.rasterize_uv(v, f, uv, (H, W))
    rows, cols = np.nonzero(r.mask)
    assert rows.max() < H // 2 and cols.max() < W // 2
    assert r.mask[0, 0] and not r.mask[H - 1, W - 1]
    # the texel next to uv (0, 1) maps to the 3D corner of that UV
    k = np.searchsorted(r.texel, 0)
    np.testing.assert_allclose(r.xyz[k], [0.5 / W / 0.5, 0.5 / H / 0.5, 0], atol=1e-6)


def test_matches_brute_force_and_chunking():
    rng = np.random.default_rng(3)
    n = 40
    uv = rng.uniform(-0.1, 1.1, size=(3 * n, 2))  # overlapping, some outside [0, 1], mixed winding
    faces = np.arange(3 * n).reshape(n, 3)
    faces[5] = [7, 7, 8]  # a degenerate UV triangle covers nothing
    v = rng.normal(size=(3 * n, 3))
    ref = brute_force_owner(uv, faces, (24, 33))
    r = uvraster.rasterize_uv(v, faces, uv, (24, 33))
    np.testing.assert_array_equal(r.face, ref)
    assert not np.any(r.face == 5)
    small = uvraster.rasterize_uv(v, faces, uv, (24, 33), chunk=37)
    np.testing.assert_array_equal(small.face, r.face)
    np.testing.assert_array_equal(small.xyz, r.xyz)


def test_separate_uv_faces():
    v, f, uv = grid_plane(3)
    # UVs stored in reversed order, indexed by their own triangles
    uv_rev = uv[::-1].copy()
    uv_faces = len(uv) - 1 - f
    a = uvraster.rasterize_uv(v, f, uv, (12, 12))
    b = uvraster.rasterize_uv(v, f, uv_rev, (12, 12), uv_faces=uv_faces)
    np.testing.assert_array_equal(a.face, b.face)
    np.testing.assert_allclose(a.xyz, b.xyz, atol=1e-7)


def test_bad_inputs_raise_project_errors():
    v, f, uv = grid_plane(1)
    with pytest.raises(ConfigError, match="texture size"):
        uvraster.rasterize_uv(v, f, uv, (0, 16))
    with pytest.raises(ConfigError, match="texture size"):
        uvraster.rasterize_uv(v, f, uv, (16, 100000))
    with pytest.raises(MeshError, match="out of range"):
        uvraster.rasterize_uv(v, f + 10, uv, (16, 16))
    with pytest.raises(MeshError, match="expected"):
        uvraster.rasterize_uv(v, f, uv[:, :1], (16, 16))
    bad = v.copy()
    bad[0, 0] = np.nan
    with pytest.raises(MeshError, match="NaN"):
        uvraster.rasterize_uv(bad, f, uv, (16, 16))


def test_pad_islands_nearest_within_chessboard_radius():
    H, W = 64, 80
    mask = np.zeros((H, W), bool)
    mask[10:20, 10:25] = True  # island A
    mask[40:50, 50:60] = True  # island B
    rng = np.random.default_rng(0)
    tex = rng.random((H, W, 3)).astype(np.float32)
    out, filled = bake.pad_islands(tex, mask, pad_texels=8)
    rr, cc = np.mgrid[0:H, 0:W]
    ir, ic = np.nonzero(mask)
    d2 = np.maximum(np.abs(rr[..., None] - ir), np.abs(cc[..., None] - ic))  # chessboard
    dist = d2.min(-1)
    np.testing.assert_array_equal(filled, dist <= 8)
    np.testing.assert_array_equal(out[mask], tex[mask])  # islands untouched
    far = dist > 8
    np.testing.assert_array_equal(out[far], tex[far])  # beyond the pad: left as given
    # padded texels copy a nearest island texel (ties between equidistant ones are either)
    band = filled & ~mask
    nearest_d2 = d2.min(-1)
    for r, c in zip(*np.nonzero(band)):
        cands = np.flatnonzero(d2[r, c] == nearest_d2[r, c])
        assert any(np.array_equal(out[r, c], tex[ir[k], ic[k]]) for k in cands)
    full, filled_all = bake.pad_islands(tex, mask, pad_texels=None)
    assert filled_all.all()
    np.testing.assert_array_equal(full[filled], out[filled])
    with pytest.raises(ConfigError):
        bake.pad_islands(tex, mask, pad_texels=-1)


def test_fill_unseen_takes_nearest_seen_surface_point():
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(500, 3))
    colors = rng.random((500, 3)).astype(np.float32)
    seen = xyz[:, 0] > 0.3
    out = bake.fill_unseen(colors, xyz, seen, eps=0.0)
    np.testing.assert_array_equal(out[seen], colors[seen])
    src = np.flatnonzero(seen)
    for k in np.flatnonzero(~seen):
        j = src[np.argmin(np.linalg.norm(xyz[src] - xyz[k], axis=1))]
        np.testing.assert_array_equal(out[k], colors[j])
    # default: approximate search, the source is at most (1 + eps) times as far as the nearest
    approx = bake.fill_unseen(colors, xyz, seen)
    np.testing.assert_array_equal(approx[seen], colors[seen])
    for k in np.flatnonzero(~seen):
        d = np.linalg.norm(xyz[src] - xyz[k], axis=1)
        used = src[np.flatnonzero(np.all(colors[src] == approx[k], axis=1))]
        assert used.size and np.linalg.norm(xyz[used[0]] - xyz[k]) <= (1 + bake.HOLE_FILL_EPS) * d.min() + 1e-12
    # nothing seen: nothing to copy from, colours unchanged
    np.testing.assert_array_equal(bake.fill_unseen(colors, xyz, np.zeros(500, bool)), colors)


def test_seen_by_samples_radius():
    rng = np.random.default_rng(2)
    xyz = rng.uniform(size=(400, 3))
    samples = rng.uniform(size=(300, 3))
    seen = bake.seen_by_samples(xyz, samples, radius=0.1)
    d = np.linalg.norm(xyz[:, None] - samples[None], axis=-1).min(1)
    np.testing.assert_array_equal(seen, d <= 0.1)
    # default radius: the texel points themselves as samples are all seen, far points are not
    assert bake.seen_by_samples(xyz, xyz).all()
    assert not bake.seen_by_samples(xyz + 5.0, xyz).any()
    assert not bake.seen_by_samples(xyz, np.zeros((0, 3))).any()


def test_seen_radius_ignores_samples_that_coincide():
    # two cameras mirrored across a plane hit the same points of it: every sample comes twice
    # (to rounding), and the nearest other sample of each is its own copy
    rng = np.random.default_rng(3)
    xs = np.linspace(0.0, 1.0, 60)
    grid = np.stack(np.meshgrid(xs, xs), -1).reshape(-1, 2)
    samples = np.concatenate([grid, np.zeros((len(grid), 1))], 1)
    twice = np.concatenate([samples, samples + rng.normal(scale=1e-16, size=samples.shape)])
    texels = np.concatenate([rng.uniform(size=(500, 2)), np.zeros((500, 1))], 1)
    once = bake.seen_by_samples(texels, samples)
    assert once.mean() > 0.99
    np.testing.assert_array_equal(bake.seen_by_samples(texels, twice), once)
    np.testing.assert_array_equal(bake.seen_by_samples(texels, np.repeat(samples, 70, axis=0)), once)
    # all samples one point: no spacing, only that point is seen
    assert not bake.seen_by_samples(texels, np.zeros((10, 3)) + 0.5).any()


def test_bake_real_atlas_padding_reaches_every_filter_footprint(rabbit_atlas):
    v, f, uv = rabbit_atlas
    S = 256
    r = uvraster.rasterize_uv(v, f, uv, (S, S))
    assert r.n_covered > 0.3 * S * S
    # the colour function, known on the surface: a smooth function of position
    def colour(p):
        return (0.5 + 0.45 * np.sin(np.stack([3 * p[:, 0], 4 * p[:, 1] + 1, 5 * p[:, 2] + 2], 1))).astype(np.float32)

    seen = r.xyz[:, 0] > -0.2
    img = bake.bake_texture(r, colour(r.xyz), seen=seen, pad_texels=16)
    assert img.shape == (S, S, 3) and img.dtype == np.float32 and np.all(np.isfinite(img))
    _, filled = bake.pad_islands(img, r.mask, 16)
    # bilinear lookups at random points inside every triangle read only filled texels, and so
    # does each 16 x 16 block (mipmap level 4) that contains a covered texel
    rng = np.random.default_rng(0)
    b = rng.dirichlet(np.ones(3), size=len(f))
    q = np.einsum("kc,kcd->kd", b, uv[f])
    x = np.clip(q[:, 0] * S - 0.5, 0, S - 1)
    y = np.clip((1 - q[:, 1]) * S - 0.5, 0, S - 1)
    for dy in (0, 1):
        for dx in (0, 1):
            rows = np.minimum(np.floor(y).astype(int) + dy, S - 1)
            cols = np.minimum(np.floor(x).astype(int) + dx, S - 1)
            assert filled[rows, cols].all()
    blocks_cov = r.mask.reshape(S // 16, 16, S // 16, 16).any(axis=(1, 3))
    blocks_full = filled.reshape(S // 16, 16, S // 16, 16).all(axis=(1, 3))
    assert np.all(blocks_full[blocks_cov])
    # seen surface: the texture gives the colour function back at surface points (bilinear)
    p = np.einsum("kc,kcd->kd", b, v[f])
    keep = p[:, 0] > -0.1
    got = sample_bilinear(img, q[keep])
    err = got - colour(p[keep])
    psnr = 10 * np.log10(1.0 / np.mean(err**2))
    assert psnr > 30.0, psnr
    # unseen texels were filled from seen ones: their values occur among the seen colours
    unseen_vals = img.reshape(-1, 3)[r.texel[~seen]]
    seen_vals = {tuple(c) for c in img.reshape(-1, 3)[r.texel[seen]]}
    assert unseen_vals.size and all(tuple(c) in seen_vals for c in unseen_vals[:200])
    # deterministic
    again = bake.bake_texture(uvraster.rasterize_uv(v, f, uv, (S, S)), colour(r.xyz), seen=seen)
    assert again.tobytes() == img.tobytes()


def test_bake_background_is_mean_colour():
    v, f, uv = grid_plane(1)
    uv = uv * 0.25 + 0.1  # a small island
    r = uvraster.rasterize_uv(v, f, uv, (64, 64))
    col = np.tile(np.array([[0.2, 0.4, 0.6]], np.float32), (r.n_covered, 1))
    col[: r.n_covered // 2] = [0.6, 0.4, 0.2]
    img = bake.bake_texture(r, col, pad_texels=4)
    np.testing.assert_allclose(img[63, 63], col.mean(0), atol=1e-6)
    img2 = bake.bake_texture(r, col, pad_texels=4, background=0.0)
    np.testing.assert_array_equal(img2[63, 63], [0, 0, 0])


def test_bake_keeps_the_rasterizer_importable():
    assert bake.rasterize_uv is uvraster.rasterize_uv and bake.UVRaster is uvraster.UVRaster
