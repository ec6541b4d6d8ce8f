"""Render and inverse-render one view (the paper's R and R^-1), numpy only.

A rendered image is a selection of texels (nearest-texel lookup, no filtering: paper 4.2.1), so
rendering is a gather and inverse rendering is a per-texel mean of the pixels that show a texel.
Both work on a :class:`ViewPlan`, the texture-independent arrays of one view, and touch only the
m texels the view sees (at most h*w of them), never the whole texture. :func:`render` and
:func:`inverse_render_mean` are what :func:`texfusion_rt.sims.sims` runs on its critical path.

Layouts: the texture values of a view are (m, C) float32, row j holding texel ``plan.texels[j]``
(``texture.reshape(-1, C)[plan.texels]``); a rendered latent image is (C, h*w) float32, channel
first, flat pixel index ``row * w + col`` (pixel and texel conventions: :mod:`texfusion_rt.gbuffer`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .gbuffer import ViewBuffers


@dataclass(frozen=True, eq=False)
class ViewPlan:
    """Texture-independent arrays of one view, computed off the critical path.

    buf : the view's :class:`ViewBuffers` (k hit pixels, m distinct texels seen).
    texels : (m,) int64 distinct flat texel indices the view sees, ascending.
    inverse : (k,) int64, position in ``texels`` of each hit pixel (``buf.pix`` order).
    pix_sorted : (k,) int64 hit pixel flat indices grouped by texel (stable order).
    starts : (m,) int64 start of each texel's group in ``pix_sorted``.
    count : (m, 1) float32 pixels per texel, the paper's M_{i,n} > 0.
    quality : (m,) float32, Q_{i,n} = per-texel max of -J (negative Jacobian magnitude).
    background : (b,) int64 flat indices of pixels that miss the mesh, ascending.
    depth : (1, 1, h, w) float32 conditioning, or (1, 1, s h, s w) when the buffers carry an
        image-resolution ``depth_image`` (ControlNet backbone).
    """

    buf: ViewBuffers
    texels: np.ndarray
    inverse: np.ndarray
    pix_sorted: np.ndarray
    starts: np.ndarray
    count: np.ndarray
    quality: np.ndarray
    background: np.ndarray
    depth: np.ndarray


def plan_view(buf: ViewBuffers) -> ViewPlan:
    """Precompute a :class:`ViewPlan` from geometry buffers (pure function of the buffers)."""
    texels, inverse, count = np.unique(buf.pix_texel, return_inverse=True, return_counts=True)
    order = np.argsort(inverse, kind="stable")
    starts = np.zeros(texels.size, dtype=np.int64)
    if texels.size:
        starts[1:] = np.cumsum(count)[:-1]
    pix_sorted = buf.pix[order]
    neg_j = -np.asarray(buf.jacobian, np.float32).reshape(-1)[pix_sorted]
    quality = np.maximum.reduceat(neg_j, starts) if texels.size else np.zeros(0, np.float32)
    miss = np.ones(buf.height * buf.width, dtype=bool)
    miss[buf.pix] = False
    return ViewPlan(
        buf=buf,
        texels=texels.astype(np.int64),
        inverse=inverse.astype(np.int64).reshape(-1),
        pix_sorted=pix_sorted,
        starts=starts,
        count=count.astype(np.float32)[:, None],
        quality=quality.astype(np.float32),
        background=np.flatnonzero(miss),
        depth=np.asarray(buf.depth if buf.depth_image is None else buf.depth_image, np.float32)[None, None],
    )


def render(plan: ViewPlan, z: np.ndarray, background: np.ndarray | None) -> np.ndarray:
    """R(z; C_n): the view's latent image, each hit pixel showing its nearest texel.

    z : (m, C) float32, the texture's values at ``plan.texels``.
    background : (C, b) float32 values of the b pixels that miss the mesh (``plan.background``
        order); None only when b = 0.
    Returns x : (C, h*w) float32, a new array.
    """
    buf = plan.buf
    x = np.empty((z.shape[1], buf.height * buf.width), np.float32)
    if background is not None:
        x[:, plan.background] = background
    elif plan.background.size:
        raise ValueError(f"render: {plan.background.size} pixels miss the mesh and no background was given")
    x[:, buf.pix] = np.take(z, plan.inverse, axis=0).T
    return x


def inverse_render_mean(plan: ViewPlan, x: np.ndarray) -> np.ndarray:
    """R^-1(x; C_n): per texel the mean of the hit pixels that show it.

    x : (C, h*w) float32 image. Returns (m, C) float32, row j the mean over the
    ``plan.count[j]`` pixels of texel ``plan.texels[j]`` (summed in ``plan.pix_sorted`` order).
    Background pixels of x are never read. Equals ``texel_mean(plan, hit_pixels(plan, x))``.
    """
    return texel_mean(plan, hit_pixels(plan, x))


def hit_pixels(plan: ViewPlan, x: np.ndarray) -> np.ndarray:
    """The hit pixels of a (C, h*w) image as (C, k), grouped by texel (``plan.pix_sorted`` order):
    R^-1's gather, so that per-pixel work before the per-texel mean (SIMS's DDIM step) touches
    the k hit pixels only."""
    return np.take(x, plan.pix_sorted, axis=1)


def texel_mean(plan: ViewPlan, hits: np.ndarray) -> np.ndarray:
    """R^-1's reduction: (C, k) hit-pixel values in ``plan.pix_sorted`` order -> (m, C) per-texel means."""
    return np.add.reduceat(hits, plan.starts, axis=1).T / plan.count


@dataclass(frozen=True, eq=False)
class FootprintPlan:
    """Where one view writes under a footprint write-back (:func:`footprint_plan`): every texel
    inside the footprint of one of the view's hit pixels, not only the texels its pixel centers
    show, each from one pixel.

    texels : (m,) int64 distinct flat texel indices the view covers, ascending.
    source : (m,) int64 per texel the column, in the view's hit-pixel order
        (``ViewPlan.pix_sorted``, the order of :func:`hit_pixels`), of the pixel that covers most
        of it (the lowest column on a tie).
    pixels : (m,) int64 distinct pixels that cover each texel.
    quality : (m,) float32, per texel the max of -J over the subpixels that cover it (Eq. 4's
        Q_{i,n}, in units of the subpixel grid: comparable between footprint plans of one
        supersampling factor).
    """

    texels: np.ndarray
    source: np.ndarray
    pixels: np.ndarray
    quality: np.ndarray


def footprint_plan(plan: ViewPlan, fine: ViewBuffers) -> FootprintPlan:
    """The :class:`FootprintPlan` of ``plan``'s view from ``fine``, the same camera's buffers at
    an odd integer s times the resolution. A subpixel counts where it hits the mesh and its pixel
    does too (a subpixel past the silhouette of a pixel that misses would take a background
    value); an odd s keeps each pixel's own center ray among its subpixels, so the texels the view
    reads are among those it writes.

    One pixel per texel, not a mean of the pixels that cover it: a texel on the border of two
    pixels would otherwise take the mean of two independent DDIM samples, whose noise has half the
    variance of either, and carry that deficit into every view that reads it later. At s = 1 this
    is the nearest-texel write wherever one pixel shows a texel."""
    buf = plan.buf
    s = fine.height // buf.height
    if fine.height != s * buf.height or fine.width != s * buf.width or s % 2 == 0:
        raise ValueError(f"footprint_plan: fine buffers {fine.height}x{fine.width} are not an odd multiple "
                         f"of {buf.height}x{buf.width}")
    k = plan.pix_sorted.size
    column = np.full(buf.height * buf.width, -1, np.int64)
    column[plan.pix_sorted] = np.arange(k)
    rows, cols = np.divmod(fine.pix, fine.width)
    src = column[(rows // s) * buf.width + cols // s]
    ok = src >= 0
    src, tex = src[ok], fine.pix_texel[ok]
    neg_j = -np.asarray(fine.jacobian, np.float32).reshape(-1)[fine.pix[ok]]
    texels, inverse = np.unique(tex, return_inverse=True)
    inverse = inverse.astype(np.int64).reshape(-1)
    if not texels.size:
        empty = np.zeros(0, np.int64)
        return FootprintPlan(texels=empty, source=empty, pixels=empty, quality=np.zeros(0, np.float32))
    pair, votes = np.unique(inverse * k + src, return_counts=True)  # (texel, pixel) pairs, ascending
    pair_texel, pair_pixel = np.divmod(pair, k)
    pick = np.lexsort((pair_pixel, -votes, pair_texel))  # per texel: most subpixels, then lowest column
    first = np.ones(pick.size, bool)
    first[1:] = pair_texel[pick][1:] != pair_texel[pick][:-1]
    quality = np.full(texels.size, -np.inf, np.float32)
    np.maximum.at(quality, inverse, neg_j)
    return FootprintPlan(texels=texels.astype(np.int64), source=pair_pixel[pick][first],
                         pixels=np.bincount(pair_texel, minlength=texels.size).astype(np.int64), quality=quality)


def footprint_values(fp: FootprintPlan, hits: np.ndarray) -> np.ndarray:
    """(C, k) hit-pixel values in ``ViewPlan.pix_sorted`` order -> (m, C), each covered texel the
    value of its :attr:`FootprintPlan.source` pixel."""
    return np.take(hits, fp.source, axis=1).T
