"""Render and inverse-render on geometry buffers (the paper's R and R^-1), numpy only.

A rendered image is a selection of texels (nearest-texel lookup, no filtering: paper 4.2.1), so
rendering is a gather and inverse rendering is a scatter. The compact functions touch only the
texels one view sees (at most h*w of them); the full-texture versions exist for tests and tools.

Shapes: textures (H, W, C) or flat (H*W, C); images (h, w, C).
"""

from __future__ import annotations

import numpy as np

from .gbuffer import ViewBuffers


def render(texture: np.ndarray, buf: ViewBuffers, background: np.ndarray | None = None) -> np.ndarray:
    """Gather texels into the view.

    texture : (H, W, C) or (H*W, C). background : optional (h, w, C) values for the pixels that miss
    the mesh (zeros otherwise; it is not modified). Returns (h, w, C) of texture's dtype.
    """
    C = texture.shape[-1]
    flat = texture.reshape(-1, C)
    if background is None:
        out = np.zeros((buf.height * buf.width, C), dtype=texture.dtype)
    else:
        out = np.array(background, dtype=texture.dtype, copy=True).reshape(-1, C)
    out[buf.pix] = flat[buf.pix_texel]
    return out.reshape(buf.height, buf.width, C)


def scatter_mean(buf: ViewBuffers, values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse-render: mean of the hit pixels that land on each texel this view sees.

    values : (h, w, C). Returns texels (m,) int64 ascending flat indices, mean (m, C) float of
    values' dtype, count (m,) int64 pixels per texel (the paper's M_{i,n}).
    """
    C = values.shape[-1]
    texels, inverse, count = np.unique(buf.pix_texel, return_inverse=True, return_counts=True)
    vals = values.reshape(-1, C)[buf.pix]
    m = texels.size
    sums = np.empty((m, C), dtype=np.float64)
    for c in range(C):
        sums[:, c] = np.bincount(inverse, weights=vals[:, c], minlength=m)
    mean = (sums / count[:, None]).astype(values.dtype, copy=False)
    return texels, mean, count


def scatter_max(buf: ViewBuffers, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse-render a per-pixel scalar by its maximum per texel.

    values : (h, w). Returns texels (m,) int64 ascending, maxima (m,) of values' dtype.
    """
    texels, inverse = np.unique(buf.pix_texel, return_inverse=True)
    out = np.full(texels.size, -np.inf, dtype=values.dtype)
    np.maximum.at(out, inverse, values.reshape(-1)[buf.pix])
    return texels, out


def inverse_render_sum_count(
    buf: ViewBuffers, values: np.ndarray, tex_shape: tuple[int, int] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Full-texture scatter: per-texel sum (H, W, C) float64 and pixel count (H, W) int64."""
    H, W = tex_shape or buf.tex_shape
    C = values.shape[-1]
    vals = values.reshape(-1, C)[buf.pix].astype(np.float64)
    sums = np.stack([np.bincount(buf.pix_texel, weights=vals[:, c], minlength=H * W) for c in range(C)], -1)
    count = np.bincount(buf.pix_texel, minlength=H * W)
    return sums.reshape(H, W, C), count.reshape(H, W)


def inverse_render_max(buf: ViewBuffers, values: np.ndarray, tex_shape: tuple[int, int] | None = None) -> np.ndarray:
    """Full-texture scatter of a per-pixel scalar by maximum: (H, W), -inf where no pixel lands."""
    H, W = tex_shape or buf.tex_shape
    out = np.full(H * W, -np.inf, dtype=np.float64)
    np.maximum.at(out, buf.pix_texel, values.reshape(-1)[buf.pix].astype(np.float64))
    return out.reshape(H, W)
