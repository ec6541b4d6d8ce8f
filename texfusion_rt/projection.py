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
