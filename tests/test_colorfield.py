"""Colour field (paper 4.2.2): hash encoding properties, gradients, known-colour fit, determinism."""

from __future__ import annotations

import ast
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from texfusion_rt import colorfield as cf
from texfusion_rt import hashgrid, optim
from texfusion_rt.cameras import fit_fov, object_cameras
from texfusion_rt.colorfield import ColorFieldConfig, fit_color_field
from texfusion_rt.hashgrid import hash_corners
from texfusion_rt.errors import ConfigError, TexFusionError

from conftest import known_colour, shared_mesh_path

def _views_of(mesh, cameras, size, offset=0.0):
    """Per camera: xyz (size, size, 3) float32 and mask (size, size) bool of the first hits."""
    from texfusion_rt.raycast import RayCaster

    caster = RayCaster(mesh.vertices, mesh.faces)
    off = None if offset == 0 else (offset, offset)
    views = [caster.surface_points(cam, size, off) for cam in cameras]
    return [v[0] for v in views], [v[1] for v in views]


@pytest.fixture(scope="module")
def bunny_views():
    """9 object-preset views of the normalized bunny at 160x160, and held-out points.

    Held-out points are the hits of rays through the pixel corners of the same cameras: surface
    points that some camera sees but that are not training pixels.
    """
    trimesh = pytest.importorskip("trimesh")
    path = shared_mesh_path("bunny.ply")
    mesh = trimesh.load(path, force="mesh")
    v = np.asarray(mesh.vertices, np.float64)
    v = v - (v.max(0) + v.min(0)) / 2
    v = v / (v.max(0) - v.min(0)).max()
    mesh = trimesh.Trimesh(v, mesh.faces, process=False)
    cams = object_cameras(fit_fov(v, object_cameras(40.0)))
    xyz, mask = _views_of(mesh, cams, 160)
    hxyz, hmask = _views_of(mesh, cams, 160, offset=0.5)
    rgb = []
    for x, m in zip(xyz, mask):
        c = np.zeros(x.shape, np.float32)
        c[m] = known_colour(x[m])
        rgb.append(c)
    held = np.concatenate([x[m] for x, m in zip(hxyz, hmask)])
    return xyz, rgb, mask, held


def _psnr(a, b):
    return 10 * np.log10(1.0 / float(np.mean((np.asarray(a, np.float64) - b) ** 2)))


# ------------------------------------------------------------------ known colour, the must-show


def test_known_colour_on_bunny_gives_psnr_above_30_db_at_held_out_points(bunny_views):
    xyz, rgb, mask, held = bunny_views
    config = ColorFieldConfig()
    seen = []
    field = fit_color_field(xyz, rgb, mask, config, np.random.default_rng(0),
                            callback=lambda i, loss: seen.append((i, loss)))
    assert [i for i, _ in seen] == list(range(config.iterations))
    assert field.loss_history.shape == (config.iterations,)
    assert np.allclose([loss for _, loss in seen], field.loss_history)
    assert field.loss_history[-10:].mean() < 0.05 * field.loss_history[:3].mean()
    pred = field.query(held)
    assert pred.dtype == np.float32 and pred.shape == held.shape
    assert pred.min() >= 0.0 and pred.max() <= 1.0
    psnr = _psnr(pred, known_colour(held))
    assert psnr >= 30.0, f"held-out PSNR {psnr:.2f} dB"


def test_ssim_structure_term_also_fits(bunny_views):
    xyz, rgb, mask, held = bunny_views
    # every hit pixel: the structure term on exact views, where the silhouette margin can only
    # drop exact samples (margin 1 costs this fit 2.3 dB, the default fit 1.8: colorfield module doc)
    config = ColorFieldConfig(structure="ssim", patch=8, ssim_window=8, perceptual_weight=0.2, iterations=60,
                              log2_table=16, silhouette_margin=0)
    field = fit_color_field(xyz, rgb, mask, config, np.random.default_rng(1))
    assert field.structure_history[-1] < field.structure_history[0]
    assert _psnr(field.query(held), known_colour(held)) >= 30.0


def test_silhouette_interior_drops_the_margin_along_the_background_only():
    mask = np.zeros((10, 12), bool)
    mask[:, :7] = True  # touches the frame's top, bottom and left edges; background from column 7
    mask[4, 7] = True  # a one-pixel bump into the background
    inner = cf.silhouette_interior(mask, 2)
    expect = np.zeros_like(mask)
    expect[:, :5] = True  # columns 5 and 6 are within 2 steps of column 7; the frame is not background
    expect[4, 5] = True  # the bump itself is 1 step from the background; behind it, column 5 is 3
    assert np.array_equal(inner, expect)
    assert np.array_equal(cf.silhouette_interior(mask, 0), mask)
    blob = np.zeros((9, 9), bool)
    blob[3:6, 3:6] = True  # no pixel is 3 steps inside: the view keeps all of it
    assert np.array_equal(cf.silhouette_interior(blob, 2), blob)
    assert cf.silhouette_interior(blob, 1).sum() == 1


def test_silhouette_margin_keeps_the_background_tint_out_of_the_field(bunny_views):
    """Views whose pixels next to the background are blended half-way to white, as a decoder
    blends them: fitted with the margin, the field keeps the surface's own colour where those
    pixels land; fitted with every hit pixel (the paper's fit), it is paler there."""
    xyz, rgb, mask, held = bunny_views
    edges = [m & ~cf.silhouette_interior(m, 1) for m in mask]
    tinted = []
    for c, edge in zip(rgb, edges):
        t = c.copy()
        t[edge] = 0.5 * t[edge] + 0.5
        tinted.append(t)
    edge_points = np.concatenate([x[edge] for x, edge in zip(xyz, edges)])
    psnr = {}
    for name, config in (("paper", ColorFieldConfig(silhouette_margin=0)), ("default", ColorFieldConfig())):
        field = fit_color_field(xyz, tinted, mask, config, np.random.default_rng(0))
        psnr[name] = (_psnr(field.query(held), known_colour(held)),
                      _psnr(field.query(edge_points), known_colour(edge_points)))
    assert psnr["default"][0] >= 30.0 and psnr["default"][1] >= psnr["paper"][1] + 3.0, psnr


# ------------------------------------------------------------------ encoding properties


def test_weights_are_trilinear_and_rows_stay_in_their_level():
    config = ColorFieldConfig(levels=5, log2_table=12, base_resolution=4, finest_resolution=64)
    rng = np.random.default_rng(3)
    pts = rng.uniform(-0.6, 0.6, (5000, 3))  # some outside the cube: clamped
    rows, w = hash_corners(pts, config)
    L, T = config.levels, config.table_size
    assert rows.shape == (8, L, 5000) and rows.dtype == np.int32
    assert w.shape == (8, L, 5000) and w.dtype == np.float32
    assert np.all(w >= 0) and np.allclose(w.sum(axis=0), 1.0, atol=1e-6)
    level = np.arange(L)[None, :, None]
    assert np.all(rows >= level * T) and np.all(rows < (level + 1) * T)
    # dense levels ((N+1)^3 <= T): 4 and 8 here; the others hash
    res = np.asarray(config.resolutions())
    assert res[0] == 4 and res[-1] == 64
    assert ((res + 1) ** 3 <= T).tolist() == [True, True, False, False, False]


def test_dense_levels_reproduce_a_linear_function_exactly():
    # Trilinear interpolation is exact for a function linear in x, y, z: fill a dense level's
    # vertex rows with a*x + b*y + c*z and the encoding must return it at any point.
    config = ColorFieldConfig(levels=2, features=1, log2_table=12, base_resolution=8, finest_resolution=12)
    T = config.table_size
    table = np.zeros((2 * T, 1), np.float64)
    for l, res in enumerate(config.resolutions()):
        g = np.arange(res + 1)
        x, y, z = np.meshgrid(g, g, g, indexing="ij")
        row = x + y * (res + 1) + z * (res + 1) ** 2
        table[l * T + row.ravel(), 0] = (0.3 * x - 0.7 * y + 1.1 * z).ravel() / res
    pts = np.random.default_rng(4).uniform(-0.5, 0.5, (1000, 3))
    rows, w = hash_corners(pts, config)
    feat = hashgrid.encode(table, rows, w.astype(np.float64))
    u = np.clip(pts.astype(np.float32) + 0.5, 0, 1)
    expect = 0.3 * u[:, 0] - 0.7 * u[:, 1] + 1.1 * u[:, 2]
    assert np.allclose(feat[:, 0], expect, atol=1e-5) and np.allclose(feat[:, 1], expect, atol=1e-5)


def test_hashed_level_uses_the_instant_ngp_spatial_hash():
    config = ColorFieldConfig(levels=1, log2_table=10, base_resolution=100, finest_resolution=100)
    p = np.array([[0.1234, -0.2871, 0.4013]])  # away from cell boundaries
    rows, _ = hash_corners(p, config)
    cell = np.floor((p[0] + 0.5) * 100).astype(np.int64)
    for k in range(8):
        c = cell + [(k & 1), (k >> 1) & 1, (k >> 2) & 1]
        h = (c[0] * 1) ^ ((c[1] * 2654435761) % 2**32) ^ ((c[2] * 805459861) % 2**32)
        assert rows[k, 0, 0] == h % 1024


# ------------------------------------------------------------------ gradients


def _small_problem(structure, layers, seed=0):
    """Two 12x12 views of a random patch of points, a tiny float64 field and one batch."""
    rng = np.random.default_rng(seed)
    config = ColorFieldConfig(levels=3, features=2, log2_table=7, base_resolution=3, finest_resolution=9,
                              hidden=6, layers=layers, batch=64, patch=4, ssim_window=4,
                              perceptual_weight=0.7, structure=structure, iterations=0)
    xyz, rgb, mask = [], [], []
    for _ in range(2):
        g = np.linspace(-0.4, 0.4, 12)
        x = np.stack(list(np.meshgrid(g, g, indexing="ij")) + [np.full((12, 12), rng.uniform(-0.3, 0.3))], -1)
        x = (x + 0.02 * rng.standard_normal(x.shape)).astype(np.float32)
        m = np.ones((12, 12), bool)
        m[:3, :2] = False
        xyz.append(x)
        rgb.append(rng.uniform(0, 1, (12, 12, 3)).astype(np.float32))
        mask.append(m)
    views = cf._Views(xyz, rgb, mask, config)
    batch = views.sample(config, rng)
    p32 = cf._init_params(config, rng)
    params = cf._Params(
        rng.uniform(-0.5, 0.5, p32.table.shape),  # large enough that features matter
        [w.astype(np.float64) for w in p32.weights],
        [rng.uniform(-0.1, 0.1, b.shape) for b in p32.biases],
    )
    return config, params, batch


@pytest.mark.parametrize("structure,layers", [("gradient", 1), ("gradient", 2), ("ssim", 1), ("gradient", 0)])
def test_gradients_match_central_differences(structure, layers):
    config, params, batch = _small_problem(structure, layers)
    loss, l2, struct, (touched, g_rows), dWs, dbs = cf._loss_and_grads(params, batch, config)
    assert struct > 0 and touched.size > 0
    assert np.isclose(loss, l2 + config.perceptual_weight * struct)
    eps = 1e-6

    def numeric(arr, idx):
        old = arr[idx]
        arr[idx] = old + eps
        up = cf._loss_and_grads(params, batch, config)[0]
        arr[idx] = old - eps
        down = cf._loss_and_grads(params, batch, config)[0]
        arr[idx] = old
        return (up - down) / (2 * eps)

    rng = np.random.default_rng(1)
    checks = []
    for i in rng.choice(touched.size, size=min(12, touched.size), replace=False):
        for f in range(params.table.shape[1]):
            checks.append((numeric(params.table, (touched[i], f)), g_rows[i, f]))
    # a row no batch pixel reaches has zero gradient
    untouched = np.setdiff1d(np.arange(params.table.shape[0]), touched)[:3]
    for r in untouched:
        assert numeric(params.table, (r, 0)) == pytest.approx(0.0, abs=1e-12)
    for W, dW, b, db in zip(params.weights, dWs, params.biases, dbs):
        for _ in range(6):
            idx = tuple(rng.integers(0, n) for n in W.shape)
            checks.append((numeric(W, idx), dW[idx]))
        idx = (int(rng.integers(0, b.shape[0])),)
        checks.append((numeric(b, idx), db[idx]))
    num, ana = np.array(checks).T
    assert np.abs(ana).max() > 1e-6
    np.testing.assert_allclose(ana, num, rtol=1e-5, atol=1e-9)


def test_structure_losses_vanish_for_a_perfect_prediction():
    rng = np.random.default_rng(2)
    target = rng.uniform(0, 1, (3, 8, 8, 3))
    mask = rng.uniform(size=(3, 8, 8)) > 0.2
    target *= mask[..., None]
    for fn in (lambda p: cf._gradient_loss(p, target, mask), lambda p: cf._ssim_loss(p, target, mask, 4)):
        loss, g = fn(target.copy())
        assert loss == pytest.approx(0.0, abs=1e-12) and np.abs(g).max() < 1e-9
        loss, g = fn(target + 0.05 * rng.standard_normal(target.shape) * mask[..., None])
        assert loss > 1e-4
        assert np.all(g[~mask] == 0)  # background pixels get no gradient


# ------------------------------------------------------------------ determinism, sparsity, chunking


def _quick(views, **kw):
    xyz, rgb, mask, _ = views
    return replace(ColorFieldConfig(iterations=15, log2_table=16), **kw), xyz, rgb, mask


def test_same_seed_gives_identical_bytes(bunny_views):
    config, xyz, rgb, mask = _quick(bunny_views)
    a = fit_color_field(xyz, rgb, mask, config, np.random.default_rng(11))
    b = fit_color_field(xyz, rgb, mask, config, np.random.default_rng(11))
    c = fit_color_field(xyz, rgb, mask, config, np.random.default_rng(12))
    pts = bunny_views[3][:5000]
    assert a.table.tobytes() == b.table.tobytes()
    assert all(x.tobytes() == y.tobytes() for x, y in zip(a.weights + a.biases, b.weights + b.biases))
    assert a.loss_history.tobytes() == b.loss_history.tobytes()
    assert a.query(pts).tobytes() == b.query(pts).tobytes()
    assert a.table.tobytes() != c.table.tobytes()


def test_precomputed_and_per_batch_encodings_give_the_same_fit(bunny_views):
    xyz, rgb, mask, _ = bunny_views
    n = sum(int(m.sum()) for m in mask)
    # iterations * batch >= 2n precomputes the encoding of every point; below, batches hash theirs
    big = ColorFieldConfig(iterations=8, batch=-(-2 * n // 8))
    small = replace(big, batch=big.batch - 1)
    assert cf._Views(xyz, rgb, mask, big).rows is not None
    assert cf._Views(xyz, rgb, mask, small).rows is None
    va, vb = cf._Views(xyz, rgb, mask, big), cf._Views(xyz, rgb, mask, small)
    ba = va.sample(big, np.random.default_rng(5))
    bb = vb.sample(big, np.random.default_rng(5))
    assert ba.rows.tobytes() == bb.rows.tobytes() and ba.w.tobytes() == bb.w.tobytes()
    assert ba.target.tobytes() == bb.target.tobytes() and ba.slot.tobytes() == bb.slot.tobytes()


def test_rows_no_training_point_reaches_keep_their_initial_value(bunny_views):
    config, xyz, rgb, mask = _quick(bunny_views, iterations=10)
    fitted = fit_color_field(xyz, rgb, mask, config, np.random.default_rng(3))
    start = fit_color_field(xyz, rgb, mask, replace(config, iterations=0), np.random.default_rng(3))
    pts = np.concatenate([x[m] for x, m in zip(xyz, mask)])
    rows, _ = hash_corners(pts, config)
    reachable = np.zeros(fitted.table.shape[0], bool)
    reachable[rows.ravel()] = True
    assert np.array_equal(fitted.table[~reachable], start.table[~reachable])
    assert (fitted.table[reachable] != start.table[reachable]).any(axis=1).mean() > 0.5


def test_query_is_chunk_independent_and_bounded(bunny_views):
    config, xyz, rgb, mask = _quick(bunny_views, iterations=5)
    field = fit_color_field(xyz, rgb, mask, config, np.random.default_rng(0))
    pts = np.random.default_rng(1).uniform(-0.7, 0.7, (3001, 3))
    full = field.query(pts)
    assert full.shape == (3001, 3) and full.dtype == np.float32
    # BLAS may round a row differently with another block height: equal to float32 precision
    np.testing.assert_allclose(field.query(pts, chunk=7), full, rtol=0, atol=1e-6)
    assert full.tobytes() == field.query(pts).tobytes()
    assert np.all((full >= 0) & (full <= 1))
    assert field.query(np.zeros((0, 3))).shape == (0, 3)


# ------------------------------------------------------------------ optimizers


def _adam_reference(theta, grads, lr, betas, eps):
    """Textbook Adam (Kingma and Ba 2015, Algorithm 1) in float64, one step per gradient."""
    theta = np.asarray(theta, np.float64).copy()
    m = np.zeros_like(theta)
    v = np.zeros_like(theta)
    for t, g in enumerate(grads, start=1):
        m = betas[0] * m + (1 - betas[0]) * g
        v = betas[1] * v + (1 - betas[1]) * g * g
        theta -= lr * (m / (1 - betas[0] ** t)) / (np.sqrt(v / (1 - betas[1] ** t)) + eps)
    return theta


def test_adam_and_sparse_row_adam_take_textbook_adam_steps():
    rng = np.random.default_rng(8)
    start = rng.uniform(-1, 1, (6, 2)).astype(np.float32)
    grads = [rng.standard_normal((6, 2)).astype(np.float32) for _ in range(5)]
    kw = dict(lr=0.01, betas=(0.9, 0.99), eps=1e-15)
    expect = _adam_reference(start, grads, **kw)
    dense = start.copy()
    opt = optim.Adam([dense], **kw)
    for g in grads:
        opt.step([g])
    np.testing.assert_allclose(dense, expect, rtol=0, atol=1e-6)
    # sparse: rows 0..3 get every step, rows 4 and 5 none, and keep value and moments
    table = start.copy()
    sparse = optim.SparseRowAdam(table, max_steps=len(grads), **kw)
    for g in grads:
        sparse.step(np.arange(4), g[:4])
    np.testing.assert_allclose(table[:4], expect[:4], rtol=0, atol=1e-6)
    assert table[4:].tobytes() == start[4:].tobytes()
    assert not sparse.m[4:].any() and not sparse.v[4:].any()
    assert sparse.steps.tolist() == [5, 5, 5, 5, 0, 0]


def test_sparse_row_adam_corrects_each_row_by_its_own_step_count():
    # a row's first step moves it by about lr whatever other rows did before (bias correction
    # with t = 1 for that row, not the iteration count)
    kw = dict(lr=0.01, betas=(0.9, 0.99), eps=1e-15)
    table = np.zeros((2, 2), np.float32)
    opt = optim.SparseRowAdam(table, max_steps=4, **kw)
    for _ in range(3):
        opt.step(np.array([0]), np.ones((1, 2), np.float32))
    opt.step(np.array([1]), np.ones((1, 2), np.float32))
    np.testing.assert_allclose(table[1], [-0.01, -0.01], rtol=1e-5)
    assert opt.steps.tolist() == [3, 1]


# ------------------------------------------------------------------ bad input


@pytest.mark.parametrize("kw", [
    {"levels": 0}, {"features": 0}, {"log2_table": 30}, {"finest_resolution": 8}, {"lr": 0.0},
    {"lr": float("nan")}, {"perceptual_weight": -1.0}, {"batch": 0}, {"iterations": 1.5},
    {"structure": "vgg"}, {"structure": "ssim", "patch": 12, "ssim_window": 8}, {"layers": -1},
    {"hidden": True}, {"silhouette_margin": -1}, {"silhouette_margin": 1.5},
])
def test_bad_config_raises_config_error(kw):
    with pytest.raises(ConfigError, match="colorfield"):
        ColorFieldConfig(**kw)


def test_bad_views_raise_project_errors():
    rng = np.random.default_rng(0)
    cfg = ColorFieldConfig(iterations=1)
    x = rng.uniform(-0.5, 0.5, (8, 8, 3)).astype(np.float32)
    c = rng.uniform(0, 1, (8, 8, 3)).astype(np.float32)
    m = np.ones((8, 8), bool)
    with pytest.raises(TexFusionError, match="same number"):
        fit_color_field([x], [c, c], [m], cfg, rng)
    with pytest.raises(TexFusionError, match="shape"):
        fit_color_field([x[:, :4]], [c], [m], cfg, rng)
    with pytest.raises(TexFusionError, match="bool"):
        fit_color_field([x], [c], [m.astype(np.uint8)], cfg, rng)
    with pytest.raises(TexFusionError, match=r"\[0, 1\]"):
        fit_color_field([x], [c * 2], [m], cfg, rng)
    bad = x.copy()
    bad[2, 2] = np.nan
    with pytest.raises(TexFusionError, match="NaN"):
        fit_color_field([bad], [c], [m], cfg, rng)
    with pytest.raises(TexFusionError, match="no foreground"):
        fit_color_field([x], [c], [~m], cfg, rng)
    field = fit_color_field([x], [c], [m], cfg, rng)
    with pytest.raises(TexFusionError, match="shape"):
        field.query(np.zeros((4, 2)))
    with pytest.raises(TexFusionError, match="NaN"):
        field.query(np.full((4, 3), np.inf))


@pytest.mark.parametrize("module", [cf, hashgrid, optim], ids=lambda m: m.__name__)
def test_module_imports_numpy_and_stdlib_only(module):
    import sys

    tree = ast.parse(Path(module.__file__).read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            names.add(node.module.split(".")[0])
        elif isinstance(node, ast.ImportFrom):
            assert node.module in ("config", "errors", "hashgrid", "optim"), \
                "only the project's config, errors, hashgrid and optim modules may be imported"
    assert names - {"numpy"} <= set(sys.stdlib_module_names), names
