"""Bake a surface colour function into a UV texture (paper 4.2.2, last step; DESIGN.md stage 10).

"After optimization, we compute the spatial coordinate of the centers of each pixel in a
high-resolution texture map, and query f_phi to predict RGB values for the texture map."
The texel centers' surface points come from :func:`~texfusion_rt.uvraster.rasterize_uv` (its own
module; re-exported here with :class:`~texfusion_rt.uvraster.UVRaster`). This module does
everything after that query, in numpy and scipy (nearest-neighbour searches, distance transform):

1. :func:`seen_by_samples` -- which of those surface points some camera saw (a decoded-view pixel
   landed near it); its mean is the report's texture coverage.
2. :func:`fill_unseen` -- hole fill: a texel no camera saw takes the colour of the *nearest seen
   surface point in 3D* (Euclidean, scipy cKDTree over the seen texels' surface points). 3D rather
   than texture space because a whole UV island can be unseen (the underside of an object is
   often its own chart), and then nothing in texture space is near; the price is that colour can
   jump across a thin gap in space (between two fingers), which is a better failure than black.
3. :func:`pad_islands` -- dilate every UV island by ``pad_texels`` (default 16, at least 8 is
   what bilinear filtering and the first mipmap levels need) with the colour of the nearest
   island texel in texture space (chessboard distance), so filtering at an island border never
   reads background.
4. :func:`bake_texture` -- 2 then the scatter into the image, then 3, then a flat fill of what is
   left (the mean colour), in that order.

In a run: ``r = rasterize_uv(...)``; ``colors = field.query(r.xyz)``;
``seen = seen_by_samples(r.xyz, training_xyz)`` (report coverage = ``seen.mean()``);
``texture = bake_texture(r, colors, seen=seen)``.

Conventions: those of :mod:`texfusion_rt.uvraster` (``u`` right, ``v`` up, origin at the
bottom-left; textures ``(H, W, C)`` with row 0 at the top; flat texel index ``row * W + col``).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .errors import ConfigError
from .uvraster import UVRaster, rasterize_uv

__all__ = [
    "DEFAULT_PAD_TEXELS",
    "HOLE_FILL_EPS",
    "UVRaster",
    "bake_texture",
    "fill_unseen",
    "pad_islands",
    "rasterize_uv",  # re-exported from texfusion_rt.uvraster, where it lives
    "seen_by_samples",
]

DEFAULT_PAD_TEXELS = 16
#: Hole fill copies from a seen point at most (1 + this) times as far as the nearest one.
HOLE_FILL_EPS = 0.25


def seen_by_samples(
    xyz: np.ndarray,
    sample_xyz: np.ndarray,
    radius: float | None = None,
) -> np.ndarray:
    """Which texel surface points some camera saw.

    A texel counts as seen when a sample -- the surface point of a decoded-view pixel, the
    colour field's training point -- lies within ``radius`` of its surface point in 3D.

    Parameters
    ----------
    xyz : (k, 3) float
        Texel surface points (``UVRaster.xyz``).
    sample_xyz : (n, 3) float
        Surface points of the hit pixels of all views.
    radius : float, optional
        World-space distance. Default: twice the 99th percentile of the distance between a
        sample and its nearest other *distinct* sample (from at most 20 000 samples at a fixed
        stride, so deterministic): the sparsest regularly sampled surface -- seen by one view,
        obliquely -- still counts as seen, with room for a missed pixel. On the bunny with the 9
        object cameras at 512 x 512 this agrees with exact ray visibility on 98% of the texels
        (the median spacing instead would miss 8% of visible texels at grazing angles).
        Samples closer than ``1e-7`` of the samples' extent count as one point: two cameras
        mirrored across a plane hit the same points of it, and with every sample's nearest
        neighbour its own copy the spacing (and with it the radius and the coverage) would be 0.

    Returns
    -------
    (k,) bool
    """
    pts = np.asarray(sample_xyz, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    if pts.shape[0] == 0 or q.shape[0] == 0:
        return np.zeros(q.shape[0], dtype=bool)
    tree = cKDTree(pts, balanced_tree=False, compact_nodes=False)
    if radius is None:
        radius = 2.0 * _sample_spacing(tree, pts)
    radius = float(radius)
    if not np.isfinite(radius) or radius < 0:
        raise ConfigError(f"seen radius {radius} must be a finite distance >= 0")
    d, _ = tree.query(q, k=1, distance_upper_bound=radius * (1.0 + 1e-9) + 1e-12, workers=-1)
    return np.isfinite(d)


def _sample_spacing(tree, pts: np.ndarray, n_probe: int = 20000, tol: float = 1e-7) -> float:
    """99th percentile of the distance from a sample to its nearest distinct sample.

    tree : cKDTree of pts, (n, 3) float64. Probes at most ``n_probe`` samples at a fixed stride.
    Samples within ``tol`` times the samples' extent of each other are the same point
    (coinciding samples of mirrored cameras). 0 when there are no two distinct samples.
    """
    n = pts.shape[0]
    extent = float(np.max(np.ptp(pts, axis=0))) if n else 0.0
    if n < 2 or extent <= 0:
        return 0.0
    same = tol * extent
    probe = pts[:: max(1, n // n_probe)]
    d, _ = tree.query(probe, k=min(8, n))
    nearest = np.where(d > same, d, np.inf).min(axis=1)  # a copy of the probe is no neighbour
    todo = ~np.isfinite(nearest)
    if todo.any():
        # more copies than neighbours asked for: search the distinct points (one per cell of
        # side ``same``; two copies on either side of a cell border are still within 2 cells)
        distinct = np.unique(np.floor((pts - pts.min(axis=0)) / same), axis=0) * same + pts.min(axis=0)
        if distinct.shape[0] > 1:
            d, _ = cKDTree(distinct).query(probe[todo], k=min(8, distinct.shape[0]))
            nearest[todo] = np.where(d > 2.0 * same, d, np.inf).min(axis=1)
    nearest = nearest[np.isfinite(nearest)]
    return float(np.quantile(nearest, 0.99)) if nearest.size else 0.0


def fill_unseen(colors: np.ndarray, xyz: np.ndarray, seen: np.ndarray, *, eps: float = HOLE_FILL_EPS) -> np.ndarray:
    """Hole fill: every unseen texel takes the colour of the nearest seen surface point in 3D.

    The search is approximate by a factor: the chosen seen point is at most ``1 + eps`` times as
    far as the nearest one (scipy's cKDTree ``eps``). Exact search (``eps=0``) is several times
    slower on large holes, whose texels are far from every seen point (the underside of a mesh).

    Parameters
    ----------
    colors : (k, C) float
        Colour of each covered texel (the colour field at ``xyz``).
    xyz : (k, 3) float
        Their surface points.
    seen : (k,) bool
        Seen by some camera (:func:`seen_by_samples`).
    eps : float
        Relative slack of the nearest-point search, >= 0.

    Returns
    -------
    (k, C) float32
        A new array; seen texels keep their colour. With no seen texel at all, the colours are
        returned unchanged (there is nothing to copy from).
    """
    out = np.array(colors, dtype=np.float32, copy=True)
    seen = np.asarray(seen, dtype=bool).reshape(-1)
    pts = np.asarray(xyz).reshape(-1, 3)
    if out.shape[0] != pts.shape[0] or seen.shape[0] != pts.shape[0]:
        raise ValueError(f"colors {out.shape}, xyz {pts.shape} and seen {seen.shape} disagree in length")
    if seen.all() or not seen.any():
        return out
    src = np.flatnonzero(seen)
    dst = np.flatnonzero(~seen)
    tree = cKDTree(pts[src].astype(np.float64), balanced_tree=False, compact_nodes=False)
    _, nearest = tree.query(pts[dst].astype(np.float64), k=1, eps=float(eps), workers=-1)
    del tree
    out[dst] = out[src[nearest]]
    return out


def pad_islands(
    texture: np.ndarray,
    mask: np.ndarray,
    pad_texels: int | None = DEFAULT_PAD_TEXELS,
) -> tuple[np.ndarray, np.ndarray]:
    """Dilate every UV island: background texels near an island take its nearest texel's colour.

    Distances are chessboard (Chebyshev) distances in texels, ``max(|d row|, |d col|)``: a
    background texel within ``pad_texels`` of an island copies the colour of a nearest island
    texel; between two islands the nearer one wins (a Voronoi split of the gap). So any square
    block of up to ``pad_texels + 1`` texels that touches an island -- a bilinear footprint
    (2 x 2), a mipmap texel of level ``log2(pad_texels)`` (16 x 16 for the default) -- reads
    only island colours.

    Parameters
    ----------
    texture : (H, W, C) float
        Valid where ``mask``; other values are ignored.
    mask : (H, W) bool
        Island texels (``UVRaster.mask``).
    pad_texels : int or None
        Dilation radius in texels, >= 0; ``None`` fills the whole background.

    Returns
    -------
    texture : (H, W, C) float32
        A new array, padded.
    filled : (H, W) bool
        ``mask`` or padded.
    """
    img = np.array(texture, dtype=np.float32, copy=True)
    return _pad_islands_inplace(img, mask, pad_texels)


def _pad_islands_inplace(img: np.ndarray, mask: np.ndarray, pad_texels: int | None) -> tuple[np.ndarray, np.ndarray]:
    m = np.asarray(mask, dtype=bool)
    if img.ndim != 3 or m.shape != img.shape[:2]:
        raise ValueError(f"texture {img.shape} must be (H, W, C) and mask {m.shape} (H, W)")
    if pad_texels is not None and (int(pad_texels) != pad_texels or pad_texels < 0):
        raise ConfigError(f"island padding {pad_texels!r} must be a whole number of texels >= 0")
    if not m.any() or m.all() or pad_texels == 0:
        return img, m.copy()
    H, W = m.shape
    # Only the region within pad_texels of an island needs distances: crop to the islands'
    # bounding box grown by the pad (the whole image when it is None).
    rows, cols = np.nonzero(m.any(1))[0], np.nonzero(m.any(0))[0]
    g = H + W if pad_texels is None else int(pad_texels)
    r0, r1 = max(rows[0] - g, 0), min(rows[-1] + g + 1, H)
    c0, c1 = max(cols[0] - g, 0), min(cols[-1] + g + 1, W)
    sub = m[r0:r1, c0:c1]
    # Chessboard distance (exact with a 3 x 3 chamfer, and about 6 x faster than the Euclidean
    # transform at 4096^2), with the index of the nearest island texel.
    dist, (ir, ic) = ndimage.distance_transform_cdt(~sub, metric="chessboard", return_indices=True)
    grow = ~sub if pad_texels is None else (~sub) & (dist <= int(pad_texels))
    del dist
    view = img[r0:r1, c0:c1]
    view[grow] = view[ir[grow], ic[grow]]
    filled = m.copy()
    filled[r0:r1, c0:c1] |= grow
    return img, filled


def bake_texture(
    raster: UVRaster,
    colors: np.ndarray,
    *,
    seen: np.ndarray | None = None,
    pad_texels: int | None = DEFAULT_PAD_TEXELS,
    background: np.ndarray | float | None = None,
) -> np.ndarray:
    """Assemble the texture image from per-texel colours: hole fill, scatter, pad, fill.

    Parameters
    ----------
    raster : UVRaster
    colors : (k, C) float
        Colour of each covered texel, in ``raster.texel`` order (the colour field queried at
        ``raster.xyz``). Values are kept as given (no clipping).
    seen : (k,) bool, optional
        Texels some camera saw; the others are hole-filled from the nearest seen surface point
        (:func:`fill_unseen`). ``None``: all are trusted.
    pad_texels : int or None
        Island dilation (:func:`pad_islands`).
    background : (C,) float or float, optional
        Colour of texels beyond the padding. Default: the mean colour of the covered texels,
        so even deep mipmap levels stay near the object's colours.

    Returns
    -------
    (H, W, C) float32
        Row 0 at the top (module convention).
    """
    H, W = raster.tex_shape
    col = np.asarray(colors, dtype=np.float32)
    if col.ndim != 2 or col.shape[0] != raster.n_covered:
        raise ValueError(f"colors have shape {col.shape}; expected ({raster.n_covered}, C)")
    if seen is not None:
        col = fill_unseen(col, raster.xyz, seen)
    C = col.shape[1]
    if background is None:
        bg = col.mean(0) if col.shape[0] else np.zeros(C, np.float32)
    else:
        bg = np.broadcast_to(np.asarray(background, dtype=np.float32), (C,))
    img = np.empty((H * W, C), dtype=np.float32)
    img[:] = bg
    img[raster.texel] = col
    img, _ = _pad_islands_inplace(img.reshape(H, W, C), raster.mask, pad_texels)
    return img
