"""Per-view geometry buffers: what a camera sees of the mesh, pixel by pixel (numpy only).

A :class:`ViewBuffers` depends on the mesh, the camera and the texture size only, never on
texture values, so buffers for upcoming cameras can be computed ahead of the sampler.

Conventions (fixed here, used everywhere):

- Image pixel ``(row, col)``: row 0 at the top, col 0 at the left; its center is at screen
  coordinates ``(p, q) = (col + 0.5, row + 0.5)``; ``p`` grows to the right, ``q`` downwards.
  Flat pixel index ``row * w + col``.
- UV: ``u`` to the right, ``v`` up, origin at the bottom-left of the texture image (the OBJ
  convention, which trimesh uses in memory for every format). A texture array is ``(H, W, C)``
  with row 0 at the top, so texel ``(row, col)`` has its center at
  ``u = (col + 0.5) / W``, ``v = 1 - (row + 0.5) / H``; the nearest texel of ``(u, v)`` is
  ``col = floor(u W)``, ``row = floor((1 - v) H)``, clamped to the image. Flat texel index
  ``row * W + col``.
- Jacobian: ``|du/dp dv/dq - du/dq dv/dp|`` with ``u, v`` measured in texels and ``p, q`` in
  pixels, i.e. texels of the texture covered by one pixel (area ratio). Values below 1 mean
  several pixels share a texel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cameras import Camera


@dataclass(frozen=True, eq=False)
class ViewBuffers:
    """Geometry buffers of one camera at one image resolution.

    Attributes
    ----------
    camera : Camera
    height, width : int
        Image resolution (64 x 64 for SD2's latent views).
    tex_shape : (int, int)
        ``(H, W)`` of the texture that ``texel`` indexes.
    hit : (h, w) bool
        Pixel center ray hits the mesh.
    face : (h, w) int32
        Hit face index, -1 on background.
    bary : (h, w, 3) float32
        Barycentric weights of the hit point on ``face`` (zeros on background).
    xyz : (h, w, 3) float32
        Hit point in the normalized world frame.
    normal : (h, w, 3) float32
        Unit geometric face normal, oriented towards the camera.
    uv : (h, w, 2) float32
        Interpolated texture coordinates of the hit point.
    texel : (h, w) int64
        Flat index of the nearest texel, -1 on background.
    jacobian : (h, w) float32
        Texels per pixel (see module doc), 0 on background.
    depth : (h, w) float32
        SD2-depth conditioning: relative inverse depth, near is high, normalized per view to
        [-1, 1], background at -1; supersampled and reduced to this grid.
    pix : (k,) int64
        Flat pixel indices of the hit pixels, ascending.
    pix_texel : (k,) int64
        ``texel.ravel()[pix]``, the texel each hit pixel reads and writes.
    depth_image : (s h, s w) float32 or None
        The same depth map cast at s times the resolution (same supersampling and
        normalization), for a denoiser that reads depth at image resolution (a ControlNet:
        s = the VAE scale factor); None when not asked for.
    """

    camera: Camera
    height: int
    width: int
    tex_shape: tuple[int, int]
    hit: np.ndarray
    face: np.ndarray
    bary: np.ndarray
    xyz: np.ndarray
    normal: np.ndarray
    uv: np.ndarray
    texel: np.ndarray
    jacobian: np.ndarray
    depth: np.ndarray
    pix: np.ndarray
    pix_texel: np.ndarray
    depth_image: np.ndarray | None = None

    @property
    def n_hit(self) -> int:
        return int(self.pix.size)


def uv_to_texel(uv: np.ndarray, tex_shape: tuple[int, int]) -> np.ndarray:
    """Nearest texel of each UV.

    uv : (..., 2) float; tex_shape : (H, W). Returns (...) int64 flat index ``row * W + col``.
    """
    H, W = tex_shape
    col = np.clip(np.floor(uv[..., 0] * W), 0, W - 1).astype(np.int64)
    row = np.clip(np.floor((1.0 - uv[..., 1]) * H), 0, H - 1).astype(np.int64)
    return row * W + col


def texel_centers_uv(tex_shape: tuple[int, int]) -> np.ndarray:
    """UV of every texel center: (H, W, 2) float64, row 0 at the top (v near 1)."""
    H, W = tex_shape
    u = (np.arange(W) + 0.5) / W
    v = 1.0 - (np.arange(H) + 0.5) / H
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv], axis=-1)
