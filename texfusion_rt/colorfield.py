"""Neural colour field: distil decoded views into a texture (paper 4.2.2, "From Latent to RGB Textures").

TexFusion decodes the per-view latents of its second SIMS round into RGB images
``{x_0,n}_{n=1..N}``, casts a ray per pixel to get its surface point ``xyz_n``, and fits a
field ``rgb = f_phi(hash(xyz))``: a multiresolution hash encoding (instant-NGP, Mueller et al.
2022, :mod:`texfusion_rt.hashgrid`) followed by a shallow MLP, with no view dependence, trained
by Adam (lr 0.01, about 100 iterations, :mod:`texfusion_rt.optim`) on an L2 loss plus a
perceptual term. The texture is then baked by querying the field at the surface point of every
texel center. This module is that field, numpy only, float32, with a hand-written backward pass.
:func:`fit_color_field` reads as its loop: sample a batch -> loss and gradients -> Adam step.

Figures behind the choices below are re-measured by ``python bench/bench_colorfield.py
--ablations`` (known-colour PSNR of each alternative, gather / bincount cost per element,
threaded against single-threaded BLAS, SSIM's sensitivity to noise).

Model (notation: code name -> paper / instant-NGP symbol)
---------------------------------------------------------
``xyz``      -> xyz, a surface point in the normalized mesh frame (inside [-0.5, 0.5]^3)
``table``    -> theta, the L hash tables of T feature vectors of F entries each
``feat``     -> y = hash(xyz), the encoding, (L * F) values (:func:`~texfusion_rt.hashgrid.encode`)
``W, b``     -> the MLP weights of f_phi; ReLU hidden layers, sigmoid output
``rgb``      -> f_phi(hash(xyz)) in [0, 1]

Loss (the paper: L2 + VGG perceptual, between f_phi and the views)
-------------------------------------------------------------------
``loss = mean_pixels,channels (rgb - x_0)^2 + perceptual_weight * S``

with ``S`` a structure term on small image patches that the field renders from the views
themselves (each training pixel keeps its place in its view, so neighbours are known):

- ``structure="gradient"`` (default): the gradient difference loss of Mathieu, Couprie and
  LeCun (2016), introduced to stop an L2-trained predictor from blurring: the mean squared
  difference between predicted and target first differences over every horizontal and vertical
  pair of neighbouring foreground pixels. It rewards matching edges and local contrast, which
  is what the VGG term buys the paper over L2 when inconsistent views would otherwise average
  into flat colour; it has the same minimum as L2 for consistent views, is quadratic (so 100
  Adam steps converge), and costs four passes over the batch.
- ``structure="ssim"``: 1 - SSIM (Wang et al. 2004) with masked moments on square windows, as
  3D Gaussian Splatting pairs D-SSIM with L1 for multi-view photometric fitting.

Why not VGG: no pretrained VGG weights can be fetched on our machines, a feature network and
its backward through onnxruntime would cost more than the whole 10 s budget on 2 CPU cores, and
this module stays numpy-only. Why the gradient term by default: on the known-colour benchmark
(9 views of the bunny at 512x512, 100 iterations), SSIM on 8x8 windows costs PSNR -- it is very
sensitive to pixel-level noise in low-contrast windows, and the few Adam steps that each fine
hash row receives leave exactly such noise -- while the gradient term does not, and costs little
against L2 alone on a colour that no view contradicts (where a structure term can only cost).

Pixels left out: the silhouette margin (beyond the paper)
---------------------------------------------------------
The paper discards background pixels and fits every pixel whose ray hits the mesh. A decoded
view's pixels just inside its silhouette are not the object's colour: the decoder blends the
background into them (each latent pixel carries an 8 x 8 patch), and they see the surface at
grazing angles, so each covers much surface. Fitted, they paint the places where one view's
silhouette runs over the surface with dotted arcs of background-tinted texels, the views' pixel
grids interleaving there. ``silhouette_margin=1`` leaves out the hit pixels next to a background
pixel (4-neighbours; ``n`` leaves out those within ``n`` steps); the frame's edge is not
background, and a view whose margin would leave none keeps all its hit pixels. The texels only
those pixels saw still take the field's value, from the neighbouring surface, and that is the
cost. Measured on the bundled toy model (128-pixel views; "a red / blue / green object" at 20
steps on the example vase, bunny and suzanne, 9 textures), the share of texels more than 10 L*
lighter than the texture's median, and the single-colour fraction (Delta E 25):

==========  ===============  ======================
margin      lighter texels   single-colour fraction
==========  ===============  ======================
0 (paper)   0.018-0.051      0.91-0.98
1           0.008-0.024      0.93-0.99
2           0.002-0.013      0.95-1.00
3           0.000-0.006      0.96-1.00
==========  ===============  ======================

and what is lost where a surface is seen near silhouettes only: suzanne's lower half, a sliver
at grazing angles in all nine views, baked from the exact two-tone views keeps the lower colour
on 0.955 of its texels at margin 0, 0.916 at 1 and 0.812 at 2 (``tests/test_toy_model.py``, the
exact-split bake, whose bar is 0.9; bunny 0.994-0.998 at all three). Hence 1: half the lighter
texels, and the sliver kept. Weighing the margin's pixels down (0.05 in the L2 term) instead of
leaving them out keeps the chin (0.953) but not the texture clean (lighter texels 0.012-0.036):
where those pixels are a fine hash cell's only samples, their weight does not matter. On
exact views the margin can only drop exact samples: the known-colour bunny fit (9 views at 160
pixels, ``tests/test_colorfield.py``) gives 39.2 dB at held-out points at margin 1 against 41.0
at 0 (36.7 at 2); at 512 pixels, a real model's view size, 41.0 against 40.7, within a run's noise
(``bench/bench_colorfield.py --ablations``). ``silhouette_margin=0`` is the paper's fit.

Training batches
----------------
Each iteration draws ``batch // patch^2`` patches of ``patch x patch`` pixels around random
foreground pixels (about ``batch`` pixel slots, of which only foreground ones reach the field)
and takes one Adam step. Patches must be small: with few large patches a batch covers a few
spots of the object and the fit chases them (PSNR falls as the patch grows; uniformly drawn
pixels are best for L2 alone). Scatter-adds into the tables use ``np.bincount``.
Hash-table rows whose gradient is exactly zero skip their Adam step (instant-NGP, section 4),
and each row's bias correction counts its own steps.

The training points are fixed, so their corner rows and trilinear weights are computed once
when each point is drawn about twice or more (see :class:`_Views`); with fewer draws (the
default fit of ~1 M pixels draws 0.8 M) storing them would cost more than hashing each batch.

Default configuration and why (fit of 9 views at 512x512, ~1 M foreground pixels, 2 CPU cores)
------------------------------------------------------------------------------------------------
numpy's gathers and ``bincount`` run on one core, and one iteration touches about
``12 * batch * levels * 8`` elements; the defaults keep 100 iterations plus a 1024^2 bake inside
the 10 s budget of ``bench/bench_colorfield.py``:

- ``levels=8, features=2``: instant-NGP's per-level width with half its 16 levels (each level is
  a linear cost); the levels are spaced by b = 1.64 between N_min and N_max.
- ``base_resolution=16, finest_resolution=512``: 512 cells across the unit cube is about the
  pixel footprint of a 512x512 view of the whole object; a finer level would memorize pixels.
- ``log2_table=18``: levels up to N_l = 63 are dense, finer ones hash; every iteration scans the
  L * T rows once, so doubling T doubles that scan (the bench measures what it gains).
- ``batch=8192`` pixel slots per iteration: 100 iterations draw about 0.8 M pixels, close to one
  pass over the views; doubling it gains a little PSNR on the known colour for twice the
  iteration time, which the 10 s budget does not leave.
- ``patch=4`` (``ssim_window=8`` applies to ``structure="ssim"`` only, which needs ``patch`` to
  be a multiple of it), ``perceptual_weight=1.0`` for the gradient term.
- ``hidden=64, layers=1``: one hidden layer of 64 ReLU units as in instant-NGP's small MLPs
  (the bench compares 32 units and a second layer on the known colour).

BLAS: the MLP products are thin; they run in row blocks small enough for OpenBLAS to keep them on
the calling thread (see ``_GEMM_BLOCK``), because its threaded path is several times slower on a
2-core machine shared with other work.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from .config import ColorFieldConfig
from .errors import TexFusionError
from .hashgrid import encode, encode_backward, hash_corners, init_table
from .optim import Adam, SparseRowAdam

__all__ = ["ColorFieldConfig", "ColorField", "fit_color_field", "hash_corners", "silhouette_interior"]

_SSIM_C1 = 0.01**2  # (K1 L)^2 with K1 = 0.01 and data range L = 1 (Wang et al. 2004)
_SSIM_C2 = 0.03**2  # (K2 L)^2 with K2 = 0.03
_ADAM_BETAS = (0.9, 0.99)  # instant-NGP's Adam settings
_ADAM_EPS = 1e-15


# --------------------------------------------------------------------------------------------
# Parameters, forward and backward
# --------------------------------------------------------------------------------------------


@dataclass
class _Params:
    """table (L*T, F); weights[i] (d_i, d_{i+1}); biases[i] (d_{i+1},). All one float dtype."""

    table: np.ndarray
    weights: list[np.ndarray]
    biases: list[np.ndarray]


def _init_params(config: ColorFieldConfig, rng: np.random.Generator) -> _Params:
    L, F = config.levels, config.features
    table = init_table(L * config.table_size, F, rng)
    dims = [L * F] + [config.hidden] * config.layers + [3]
    weights, biases = [], []
    for i in range(len(dims) - 1):
        # He-uniform for ReLU layers, Glorot-uniform for the output layer
        if i < len(dims) - 2:
            bound = math.sqrt(6.0 / dims[i])
        else:
            bound = math.sqrt(6.0 / (dims[i] + dims[i + 1]))
        weights.append(rng.uniform(-bound, bound, size=(dims[i], dims[i + 1])).astype(np.float32))
        biases.append(np.zeros(dims[i + 1], np.float32))
    return _Params(table, weights, biases)



# OpenBLAS runs a GEMM on the calling thread when m * n * k <= 65536 * 4, and on all cores
# above that; on a 2-core machine shared with other work its threaded path is several times
# slower than one thread for these thin products (``bench/bench_colorfield.py --ablations``
# measures both). Splitting them into blocks under that size keeps every BLAS call
# single-threaded (and costs nothing measurable elsewhere).
_GEMM_BLOCK = 65536 * 4


def _matmul(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``x @ y`` for x (m, k), y (k, n), in row blocks of at most _GEMM_BLOCK multiply-adds."""
    m, k = x.shape
    n = y.shape[1]
    step = max(1, _GEMM_BLOCK // max(1, k * n))
    if step >= m:
        return x @ y
    out = np.empty((m, n), np.result_type(x, y))
    for s in range(0, m, step):
        np.matmul(x[s:s + step], y, out=out[s:s + step])
    return out


def _matmul_tn(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``x.T @ y`` for x (r, m), y (r, n), summed over blocks of rows (fixed order: deterministic)."""
    r, m = x.shape
    n = y.shape[1]
    step = max(1, _GEMM_BLOCK // max(1, m * n))
    out = x[:step].T @ y[:step]
    for s in range(step, r, step):
        out += x[s:s + step].T @ y[s:s + step]
    return out


def _mlp_forward(params: _Params, feat: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """Returns rgb (n, 3) and the layer inputs [feat, h_1, ..., h_layers] for the backward."""
    acts = [feat]
    h = feat
    last = len(params.weights) - 1
    for i, (W, b) in enumerate(zip(params.weights, params.biases)):
        z = _matmul(h, W)
        z += b
        if i < last:
            h = np.maximum(z, 0, out=z)
            acts.append(h)
        else:
            h = z
    rgb = 0.5 + 0.5 * np.tanh(0.5 * h)  # sigmoid, without overflow
    return rgb.astype(feat.dtype, copy=False), acts


def _mlp_backward(params: _Params, acts: list[np.ndarray], rgb: np.ndarray, d_rgb: np.ndarray):
    """Backward of :func:`_mlp_forward`: d_rgb (n, 3) -> (d_feat (n, L*F), dW list, db list)."""
    dz = d_rgb * rgb * (1.0 - rgb)  # sigmoid'
    dWs: list[np.ndarray] = [None] * len(params.weights)  # type: ignore[list-item]
    dbs: list[np.ndarray] = [None] * len(params.weights)  # type: ignore[list-item]
    for i in range(len(params.weights) - 1, -1, -1):
        dWs[i] = _matmul_tn(acts[i], dz)
        dbs[i] = dz.sum(axis=0)
        dh = _matmul(dz, params.weights[i].T)
        if i > 0:
            dh *= acts[i] > 0  # ReLU'
        dz = dh
    return dz, dWs, dbs


def _gradient_loss(pred: np.ndarray, target: np.ndarray, mask: np.ndarray):
    """Gradient-difference structure loss on patches, and its gradient.

    pred, target : (P, s, s, 3), mask (P, s, s) bool. Over every horizontal and vertical pair of
    neighbouring pixels that are both foreground (``v_ij = m_i m_j``), with first differences
    ``dx = x_j - x_i`` and ``dy = y_j - y_i`` (the gradient difference loss of Mathieu et al.
    2016 with alpha = 2, on signed differences):

        G = sum_pairs,channels v (dx - dy)^2 / (3 * number of pairs)

    Returns G and dG/dpred (P, s, s, 3): ``+-2 v (dx - dy) / N`` on the pair's two pixels.
    (0, zeros) when no pair is valid.
    """
    g = np.zeros_like(pred)
    vh = (mask[:, :, 1:] & mask[:, :, :-1])[..., None]
    vv = (mask[:, 1:, :] & mask[:, :-1, :])[..., None]
    count = 3 * (int(vh.sum()) + int(vv.sum()))
    if count == 0:
        return 0.0, g
    eh = ((pred[:, :, 1:] - pred[:, :, :-1]) - (target[:, :, 1:] - target[:, :, :-1])) * vh
    ev = ((pred[:, 1:] - pred[:, :-1]) - (target[:, 1:] - target[:, :-1])) * vv
    loss = float((np.sum(eh * eh) + np.sum(ev * ev)) / count)
    eh *= pred.dtype.type(2.0 / count)
    ev *= pred.dtype.type(2.0 / count)
    g[:, :, 1:] += eh
    g[:, :, :-1] -= eh
    g[:, 1:] += ev
    g[:, :-1] -= ev
    return loss, g


def _ssim_loss(pred: np.ndarray, target: np.ndarray, mask: np.ndarray, window: int):
    """Masked D-SSIM on square windows and its gradient.

    pred, target : (P, s, s, 3), zero outside ``mask`` (P, s, s) bool; ``s`` a multiple of
    ``window``. Per window ``w`` and channel with ``n_w = sum m_i >= window^2 / 2`` foreground
    pixels (Wang et al. 2004, with masked moments):

        mu_x = sum m x / n, sigma_x^2 = sum m x^2 / n - mu_x^2, sigma_xy = sum m x y / n - mu_x mu_y
        S = (2 mu_x mu_y + C1)(2 sigma_xy + C2) / ((mu_x^2 + mu_y^2 + C1)(sigma_x^2 + sigma_y^2 + C2))
          = A1 A2 / (B1 B2)

    Returns ``D = mean over valid windows and channels of (1 - S)`` and dD/dpred (P, s, s, 3);
    ``dS/dx_i = (2 m_i / n) S (mu_y / A1 - mu_x / B1 + (y_i - mu_y) / A2 - (x_i - mu_x) / B2)``.
    (0, zeros) when no window is valid.
    """
    P, s, _, C = pred.shape
    a = s // window
    shp = (P, a, window, a, window, C)
    m = mask.astype(pred.dtype)[..., None]
    x = pred.reshape(shp)
    y = target.reshape(shp)
    mm = np.broadcast_to(m, pred.shape).reshape(shp)
    n = mm.sum(axis=(2, 4))  # (P, a, a, C)
    valid = n >= 0.5 * window * window
    count = int(valid.sum())
    if count == 0:
        return 0.0, np.zeros_like(pred)
    inv_n = np.where(valid, 1.0 / np.maximum(n, 1.0), 0.0).astype(pred.dtype)
    mu_x = x.sum(axis=(2, 4)) * inv_n
    mu_y = y.sum(axis=(2, 4)) * inv_n
    sxx = (x * x).sum(axis=(2, 4)) * inv_n - mu_x * mu_x
    syy = (y * y).sum(axis=(2, 4)) * inv_n - mu_y * mu_y
    sxy = (x * y).sum(axis=(2, 4)) * inv_n - mu_x * mu_y
    A1 = 2 * mu_x * mu_y + _SSIM_C1
    A2 = 2 * sxy + _SSIM_C2
    B1 = mu_x * mu_x + mu_y * mu_y + _SSIM_C1
    B2 = sxx + syy + _SSIM_C2
    S = (A1 * A2) / (B1 * B2)
    loss = float(np.sum(np.where(valid, 1.0 - S, 0.0)) / count)
    # dD/dS = -1 / count on valid windows
    scale = np.where(valid, -2.0 * inv_n * S / count, 0.0)
    k0 = scale * (mu_y / A1 - mu_x / B1 - mu_y / A2 + mu_x / B2)
    k1 = scale / A2
    k2 = scale / B2
    e = lambda t: t[:, :, None, :, None, :]  # noqa: E731  window value -> its pixels
    grad = mm * (e(k0) + e(k1) * y - e(k2) * x)
    return loss, grad.reshape(pred.shape).astype(pred.dtype, copy=False)


@dataclass
class _Batch:
    """One iteration's pixels.

    rows (8, L, k) int32 and w (8, L, k) float32 of the k foreground pixels, target (k, 3); for the
    structure term: slot (k,) int64, flat index of each pixel into ``(P, s, s)`` patches,
    patch_mask (P, s, s) bool (None without a structure term).
    """

    rows: np.ndarray
    w: np.ndarray
    target: np.ndarray
    slot: np.ndarray | None
    patch_mask: np.ndarray | None


def _loss_and_grads(params: _Params, batch: _Batch, config: ColorFieldConfig):
    """Total loss (module doc) and its gradient with respect to every parameter.

    Works in the dtype of ``params`` (float32 in training; float64 for finite-difference tests).
    Returns (loss, l2, struct, (touched, g_rows), dWs, dbs): the table gradient is zero except on
    rows ``touched`` (u,) int64, ascending, where it is ``g_rows`` (u, F).
    """
    dt = params.table.dtype
    w = batch.w.astype(dt, copy=False)
    feat = encode(params.table, batch.rows, w)
    rgb, acts = _mlp_forward(params, feat)
    diff = rgb - batch.target.astype(dt, copy=False)
    l2 = float(np.mean(diff * diff))
    d_rgb = diff * dt.type(2.0 / diff.size)
    struct = 0.0
    if config.perceptual_weight > 0 and batch.patch_mask is not None:
        pm = batch.patch_mask
        img = np.zeros(pm.shape + (3,), dt)
        tgt = np.zeros(pm.shape + (3,), dt)
        img.reshape(-1, 3)[batch.slot] = rgb
        tgt.reshape(-1, 3)[batch.slot] = batch.target
        if config.structure == "ssim":
            struct, g_img = _ssim_loss(img, tgt, pm, config.ssim_window)
        else:
            struct, g_img = _gradient_loss(img, tgt, pm)
        d_rgb += dt.type(config.perceptual_weight) * g_img.reshape(-1, 3)[batch.slot]
    loss = l2 + config.perceptual_weight * struct
    d_feat, dWs, dbs = _mlp_backward(params, acts, rgb, d_rgb)
    # encoding backward; rows with an exactly zero gradient are left out (they take no Adam step)
    touched, g_rows = encode_backward(params.table, batch.rows, w, d_feat)
    return loss, l2, struct, (touched, g_rows), dWs, dbs


# --------------------------------------------------------------------------------------------
# The field and its fit
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ColorField:
    """A fitted colour field ``rgb = f_phi(hash(xyz))``.

    config : the :class:`ColorFieldConfig` it was fitted with.
    table : (L * T, F) float32, the stacked level tables (level ``l`` is rows ``l*T .. (l+1)*T``).
    weights, biases : MLP layers, ``weights[i]`` (d_i, d_{i+1}) float32, ``biases[i]`` (d_{i+1},).
    loss_history : (iterations,) float64, the total loss of each iteration's batch.
    l2_history, structure_history : (iterations,) float64, its two terms (the structure term
        before ``perceptual_weight``).
    """

    config: ColorFieldConfig
    table: np.ndarray
    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    loss_history: np.ndarray = field(default_factory=lambda: np.zeros(0))
    l2_history: np.ndarray = field(default_factory=lambda: np.zeros(0))
    structure_history: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def query(self, points: np.ndarray, chunk: int | None = None) -> np.ndarray:
        """Colour at surface points: (n, 3) float in the normalized mesh frame -> (n, 3) float32 in [0, 1].

        Evaluated ``chunk`` points at a time (default ``config.query_chunk``), so memory stays
        bounded for a 4096^2 texture.
        """
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise TexFusionError(f"colour field query: points have shape {pts.shape}; expected (n, 3)")
        step = int(chunk or self.config.query_chunk)
        params = _Params(self.table, list(self.weights), list(self.biases))
        out = np.empty((pts.shape[0], 3), np.float32)
        for start in range(0, pts.shape[0], step):
            p = pts[start:start + step]
            if not np.isfinite(p).all():
                raise TexFusionError(f"colour field query: points {start}..{start + len(p) - 1} contain NaN or inf")
            rows, w = hash_corners(p, self.config)
            feat = encode(self.table, rows, w)
            out[start:start + step] = _mlp_forward(params, feat)[0]
        return out


def silhouette_interior(mask: np.ndarray, margin: int) -> np.ndarray:
    """(h, w) bool: the True pixels of ``mask`` more than ``margin`` 4-neighbour steps from a
    False pixel (the frame's edge does not count as False); all of ``mask`` when that would
    leave none, or when ``margin`` is 0."""
    mask = np.asarray(mask, bool)
    inner = mask
    for _ in range(margin):
        padded = np.pad(inner, 1, mode="edge")
        inner = (inner & padded[:-2, 1:-1] & padded[2:, 1:-1] & padded[1:-1, :-2] & padded[1:-1, 2:])
    return inner if inner.any() else mask


def _check_views(xyz, rgb, mask) -> None:
    if not (len(xyz) == len(rgb) == len(mask)) or len(xyz) == 0:
        raise TexFusionError(
            f"colour field: got {len(xyz)} xyz, {len(rgb)} rgb and {len(mask)} mask views; "
            "expected the same number, at least one")
    for i, (p, c, m) in enumerate(zip(xyz, rgb, mask)):
        m = np.asarray(m)
        if m.ndim != 2 or m.dtype != np.bool_:
            raise TexFusionError(f"colour field: mask of view {i} is {m.dtype} {m.shape}; expected (h, w) bool")
        for name, a in (("xyz", p), ("rgb", c)):
            a = np.asarray(a)
            if a.shape != m.shape + (3,):
                raise TexFusionError(
                    f"colour field: {name} of view {i} has shape {a.shape}; expected {m.shape + (3,)}")
        if not np.isfinite(np.asarray(p)[m]).all():
            raise TexFusionError(f"colour field: xyz of view {i} has NaN or inf on foreground pixels")
        cm = np.asarray(c)[m]
        if not np.isfinite(cm).all() or (cm.size and (cm.min() < 0.0 or cm.max() > 1.0)):
            raise TexFusionError(f"colour field: rgb of view {i} leaves [0, 1] on foreground pixels")


class _Views:
    """Foreground pixels of all views, flattened, with their encoding.

    pid (sum h*w,) int32: point id of each pixel of the concatenated flat views, -1 on background.
    offset[v], shapes[v]: where view v starts in pid and its (h, w). view_of (n,) int32, pix (n,)
    int64: view and flat in-view pixel index of each point. points (n, 3) float32, target (n, 3)
    float32.

    The training points are fixed, so their corner rows and trilinear weights (8, L, n) are
    computed once (``rows``, ``weights``) when the fit draws each point about twice or more
    (``iterations * batch >= 2 n``). Below that, storing them costs more than it saves (8 L * 8
    bytes per point, 0.5 GB for 1 M points at L = 8, whose first touch alone takes longer than
    hashing the points a batch draws), and each batch hashes its own points. The numbers are
    the same either way: :func:`hash_corners` treats every point on its own.
    """

    def __init__(self, xyz, rgb, mask, config: ColorFieldConfig):
        self.shapes = [np.asarray(m).shape for m in mask]
        sizes = [h * w for h, w in self.shapes]
        self.offset = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        flat_mask = np.concatenate([np.asarray(m).reshape(-1) for m in mask])
        n = int(flat_mask.sum())
        if n == 0:
            raise TexFusionError("colour field: no foreground pixel in any view; nothing to fit")
        self.pid = np.full(flat_mask.size, -1, np.int32)
        self.pid[flat_mask] = np.arange(n, dtype=np.int32)
        counts = [int(np.count_nonzero(m)) for m in mask]
        self.view_of = np.repeat(np.arange(len(mask), dtype=np.int32), counts)
        self.pix = np.flatnonzero(flat_mask) - self.offset[self.view_of]
        self.points = np.concatenate([np.asarray(p, np.float32)[np.asarray(m)] for p, m in zip(xyz, mask)])
        self.target = np.concatenate([np.asarray(c, np.float32)[np.asarray(m)] for c, m in zip(rgb, mask)])
        self.n = n
        self.rows = self.weights = None
        if config.iterations * config.batch >= 2 * n:
            self.rows, self.weights = hash_corners(self.points, config)

    def _batch(self, sel: np.ndarray, config: ColorFieldConfig, slot=None, pmask=None) -> _Batch:
        if self.rows is None:
            rows, w = hash_corners(self.points[sel], config)
        else:
            rows, w = np.take(self.rows, sel, axis=2), np.take(self.weights, sel, axis=2)
        return _Batch(rows, w, self.target[sel], slot, pmask)

    def sample(self, config: ColorFieldConfig, rng: np.random.Generator) -> _Batch:
        """Patches around random foreground pixels, or plain random pixels without a structure term."""
        s = min([config.patch] + [min(sh) for sh in self.shapes])
        unit = config.ssim_window if config.structure == "ssim" else 2
        s -= s % unit
        if config.perceptual_weight == 0 or s < unit:
            sel = rng.integers(0, self.n, size=config.batch)
            sel.sort()
            return self._batch(sel, config)
        P = max(1, config.batch // (s * s))
        centre = rng.integers(0, self.n, size=P)
        v = self.view_of[centre]
        hw = np.asarray(self.shapes, np.int64)[v]  # (P, 2)
        r0 = np.clip(self.pix[centre] // hw[:, 1] - s // 2, 0, hw[:, 0] - s)
        c0 = np.clip(self.pix[centre] % hw[:, 1] - s // 2, 0, hw[:, 1] - s)
        ar = np.arange(s)
        flat = (self.offset[v][:, None, None] + (r0[:, None, None] + ar[None, :, None]) * hw[:, 1, None, None]
                + c0[:, None, None] + ar[None, None, :])  # (P, s, s)
        ids = self.pid[flat]
        pmask = ids >= 0
        slot = np.flatnonzero(pmask)
        sel = ids.reshape(-1)[slot]
        order = np.argsort(sel, kind="stable")  # ascending point ids: cache-friendly gathers
        return self._batch(sel[order], config, slot[order], pmask)


def fit_color_field(
    xyz: Sequence[np.ndarray],
    rgb: Sequence[np.ndarray],
    mask: Sequence[np.ndarray],
    config: ColorFieldConfig,
    rng: np.random.Generator,
    callback: Callable[[int, float], None] | None = None,
) -> ColorField:
    """Distil per-view images into a colour field (paper 4.2.2; Adam, L2 + structure term, module doc).

    xyz : per view (h, w, 3) float32, surface point of each pixel in the normalized mesh frame.
    rgb : per view (h, w, 3) float32 in [0, 1], the decoded view ``x_0,n``.
    mask : per view (h, w) bool, pixels whose ray hit the mesh (the others are dropped, and so
        are those within ``config.silhouette_margin`` of them: :func:`silhouette_interior`).
    config : :class:`ColorFieldConfig`. rng : draws the initial parameters and the patches.
    callback : called as ``callback(iteration, loss)`` after each Adam step (iteration from 0).

    Views may differ in size. Same inputs, config and rng state -> identical parameters.

    Each iteration samples a batch, computes the loss and its gradients, and takes one Adam
    step (:mod:`texfusion_rt.optim`; beta_1, beta_2 = 0.9, 0.99, epsilon = 1e-15 as in
    instant-NGP): sparse on the table rows with a non-zero gradient, each row counting its own
    steps (instant-NGP section 4), dense on the MLP.
    """
    _check_views(xyz, rgb, mask)
    views = _Views(xyz, rgb, [silhouette_interior(m, config.silhouette_margin) for m in mask], config)
    params = _init_params(config, rng)
    # sparse Adam on the table rows with a non-zero gradient (instant-NGP section 4), dense on the MLP
    table_opt = SparseRowAdam(params.table, lr=config.lr, betas=_ADAM_BETAS, eps=_ADAM_EPS,
                              max_steps=config.iterations)
    mlp_opt = Adam(params.weights + params.biases, lr=config.lr, betas=_ADAM_BETAS, eps=_ADAM_EPS)
    hist = np.zeros((config.iterations, 3))
    for it in range(config.iterations):
        batch = views.sample(config, rng)
        loss, l2, struct, (touched, g), dWs, dbs = _loss_and_grads(params, batch, config)
        hist[it] = loss, l2, struct
        table_opt.step(touched, g)
        mlp_opt.step(dWs + dbs)
        if callback is not None:
            callback(it, loss)
    return ColorField(
        config=config,
        table=params.table,
        weights=tuple(params.weights),
        biases=tuple(params.biases),
        loss_history=hist[:, 0].copy(),
        l2_history=hist[:, 1].copy(),
        structure_history=hist[:, 2].copy(),
    )
