"""The SD2-depth map convention (DESIGN.md, "Conventions to fix once"), numpy only.

What the depth-conditioned UNet reads, as the depth2img pipeline of diffusers prepares it from a
monocular depth estimate: relative inverse depth ``1 / z`` (z along the view axis), near is high,
normalized per view to [-1, 1]. Per view, the nearest surface maps to 1, the farthest to
``-1 + 2 * gap`` and background to -1 (a gap keeps the far side of the object apart from the
background, as monocular depth of a rendered object on an empty background would).

A model folder may declare ``depth.normalize = "object"`` instead (``export toy --depth-normalize
object`` trains such a model; the bundled one reads depth per view): inverse depth is then mapped
over a range fixed by the camera, not by what the view shows. The runtime
normalizes every mesh to a bounding box centred on the origin with largest side 1, so every
surface point lies within ``OBJECT_RADIUS`` = sqrt(3) / 2 of it; z-depths ``[c - OBJECT_RADIUS,
c + OBJECT_RADIUS]``, c the z-depth of the origin (the object preset's camera distance), map to
``[-1 + 2 * gap, 1]``. The map then
says how far each pixel is, not only which pixel is nearer, and so, with the camera's elevation,
at what world height a pixel lies (from the top view, height is depth alone). SD2-depth was trained
on per-image normalized monocular depth, so exported checkpoints keep ``"view"``.

Supersampling is adaptive: inverse depth is linear in screen space on a plane, so a pixel that one
plane covers has its exact pixel mean at the center; only pixels at silhouettes and depth
discontinuities (a 4-neighbour differs in hit, or the second difference of inverse depth is
large) get 2 (or 4, rotated grid) extra sub-pixel rays, averaged with their center sample.

:func:`sd2_depth` takes the pixel-center hits and a ray-cast function for the extra rays, so it
works with any ray backend (:class:`~texfusion_rt.raycast.RayCaster` passes its own).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Callable

import numpy as np

from .cameras import Camera

#: ``cast(origins (3,) float64, directions (r, 3) float64) -> (face (r,) int64, t (r,), u, v)``:
#: hits where float32 precision of ``t`` is enough.
CastFn = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class DepthOptions:
    """SD2-depth map settings: ``supersample`` extra rays per edge pixel (0, 2 or 4), averaged
    with the pixel center's sample, ``gap`` between the
    farthest surface and the background (normalized units), ``edge_jump`` second difference of inverse
    depth, relative to the view's inverse-depth range, that marks a depth discontinuity."""

    supersample: int = 2
    gap: float = 0.1
    edge_jump: float = 0.1
    normalize: str = "view"  # or "object" (module docstring)

    def __post_init__(self):
        if self.normalize not in NORMALIZATIONS:
            raise ValueError(f"depth normalize {self.normalize!r} must be one of {', '.join(map(repr, NORMALIZATIONS))}")


#: how inverse depth is mapped to [-1, 1] (module docstring)
NORMALIZATIONS = ("view", "object")
#: the largest distance of a normalized mesh's surface from the camera target (half the diagonal
#: of a unit cube)
OBJECT_RADIUS = math.sqrt(3.0) / 2.0


def sd2_depth(camera: Camera, h: int, w: int, hit: np.ndarray, t: np.ndarray, cast: CastFn,
              opt: DepthOptions) -> np.ndarray:
    """SD2-depth map (h, w) float32 of one view (module docstring).

    hit : (h * w,) bool and t : (h * w,) float64, the pixel-center rays' hits and ray parameters
    (:meth:`~texfusion_rt.cameras.Camera.pixel_rays` directions, whose forward component is 1, so
    ``t`` is the z-depth). cast : casts the extra sub-pixel rays of edge pixels.
    """
    if not hit.any():
        return np.full((h, w), -1.0, np.float32)
    # t is the z-depth: pixel directions have a unit forward component
    disp = np.where(hit, 1.0 / np.where(hit, t, 1.0), 0.0).reshape(h, w)
    hit2 = hit.reshape(h, w)
    lo, hi = disp[hit2].min(), disp[hit2].max()
    # pixels whose 3x3 neighbourhood changes hit status, or where inverse depth is not locally
    # linear (second difference along a row or column: zero on a plane, large at a jump)
    # silhouette: a pixel whose 4-neighbourhood changes hit status (on either side of it)
    edge = np.zeros((h, w), bool)
    diff_x = hit2[:, 1:] != hit2[:, :-1]
    diff_y = hit2[1:, :] != hit2[:-1, :]
    edge[:, 1:] |= diff_x
    edge[:, :-1] |= diff_x
    edge[1:, :] |= diff_y
    edge[:-1, :] |= diff_y
    thr = opt.edge_jump * max(hi - lo, 1e-12)
    d2 = np.zeros((h, w))
    d2[:, 1:-1] = np.abs(disp[:, 2:] + disp[:, :-2] - 2.0 * disp[:, 1:-1])
    d2[1:-1, :] = np.maximum(d2[1:-1, :], np.abs(disp[2:, :] + disp[:-2, :] - 2.0 * disp[1:-1, :]))
    edge |= hit2 & (d2 > thr)
    ss = int(opt.supersample)
    sub = None
    if ss > 0 and edge.any():
        rows, cols = np.nonzero(edge)
        off = _extra_offsets(ss)  # (s, 2) (dp, dq)
        right, up, fwd = camera.basis()
        tanh = camera.tan_half_fov
        x = (2.0 * (cols[:, None] + 0.5 + off[None, :, 0]) / w - 1.0) * tanh
        y = (2.0 * (rows[:, None] + 0.5 + off[None, :, 1]) / h - 1.0) * tanh
        dirs = fwd + x[..., None] * right - y[..., None] * up  # (e, s, 3)
        f2, t2, _, _ = cast(np.asarray(camera.eye, np.float64), dirs.reshape(-1, 3))
        hit_s = f2 >= 0
        disp_s = np.where(hit_s, 1.0 / np.where(hit_s, t2, 1.0), 0.0)
        if hit_s.any():
            lo = min(lo, disp_s[hit_s].min())
            hi = max(hi, disp_s[hit_s].max())
        sub = (rows, cols, hit_s.reshape(len(rows), -1), disp_s.reshape(len(rows), -1))

    if opt.normalize == "object":
        # z-depth of the object's centre (the origin of the normalized frame; the target of the
        # object preset's cameras, not of the human preset's rings)
        centre = -float(np.dot(np.asarray(camera.eye, np.float64), camera.basis()[2]))
        n_lo = 1.0 / (centre + OBJECT_RADIUS)
        n_hi = 1.0 / max(centre - OBJECT_RADIUS, 1e-6)
    else:
        n_lo, n_hi = lo, hi

    def norm(dv, hv):
        span = n_hi - n_lo
        scaled = np.clip((dv - n_lo) / span, 0.0, 1.0) if span > 0 else np.ones_like(dv)
        val = (-1.0 + 2.0 * opt.gap) + (2.0 - 2.0 * opt.gap) * scaled
        return np.where(hv, val, -1.0)

    out = norm(disp, hit2)
    if sub is not None:
        rows, cols, hs, ds = sub
        out[rows, cols] = (out[rows, cols] + norm(ds, hs).sum(axis=1)) / (1.0 + ds.shape[1])
    return out.astype(np.float32)


_EXTRA_SAMPLES = {
    # extra sub-pixel offsets (dp, dq) of an edge pixel; the pixel center is always sample 0
    2: ((-0.25, -0.25), (0.25, 0.25)),
    4: ((-0.125, -0.375), (0.375, -0.125), (0.125, 0.375), (-0.375, 0.125)),  # rotated grid
}


@lru_cache(maxsize=8)
def _extra_offsets(n: int) -> np.ndarray:
    """(n, 2) extra sub-pixel offsets (dp, dq) for depth supersampling (2 or 4 of them)."""
    if n not in _EXTRA_SAMPLES:
        raise ValueError(f"depth supersample {n} must be one of {sorted(_EXTRA_SAMPLES)} (or 0 for none)")
    off = np.array(_EXTRA_SAMPLES[n], np.float64)
    off.setflags(write=False)
    return off
