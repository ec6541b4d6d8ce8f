"""Latent texture sizes and the two rounds' fields of view (paper 4.2.1 and 4.2.3), numpy only.

Round 1's cameras cover the whole object from any jittered direction: their FOV fits the object's
bounding sphere (:func:`~texfusion_rt.cameras.sphere_fov`). Round 2's nine fixed cameras are
narrower: their FOV fits the object's actual projection in those nine views
(:func:`~texfusion_rt.cameras.fit_fov`), times ``round2_fov_scale`` (1 = tight fit).
The ``human`` preset's rings look horizontally at the y axis and keep the tight fit in both rounds.

Texture size. The paper sets the latent texture's resolution so that no view's image-space
derivative falls below one texel per pixel (``max Q < -1``), since several pixels reading one texel
make flat blocks that the denoiser cannot handle. A pixel at distance ``z`` from a camera with
half-FOV tangent ``tan`` covers ``a(z) = (2 z tan / res)^2`` of a surface facing it; a face with UV
area ``A_uv`` and surface area ``A`` on a ``S x S`` texture has ``S^2 A_uv / A`` texels per unit area,
so the Jacobian is at least ``S^2 rho a(z_min)`` with ``rho = A_uv / A``. Solving ``J >= 1`` with
the nearest surface distance ``z_min`` over the cameras and a low quantile of ``rho`` (area-weighted
``rho_quantile``, so a few tiny charts do not blow the size up) gives
``S = sqrt(1 / (rho_q a(z_min)))``, rounded up to a multiple of 8. Round 2's size is round 1's
times ``tan(fov1 / 2) / tan(fov2 / 2)``: the texel count follows the squared tangent ratio, the
relative change in surface area a camera covers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cameras import CAMERA_DISTANCE, Preset, fit_fov, preset_cameras, sphere_fov
from .geometry import triangle_areas

MAX_LATENT_TEXTURE = 2048


@dataclass(frozen=True)
class RoundLayout:
    """Cameras' FOV and latent texture side of both rounds."""

    fov1_deg: float
    fov2_deg: float
    size1: int
    size2: int

    @property
    def tex_shape1(self) -> tuple[int, int]:
        return (self.size1, self.size1)

    @property
    def tex_shape2(self) -> tuple[int, int]:
        return (self.size2, self.size2)


def round_fovs(
    vertices: np.ndarray,
    preset: Preset = "object",
    distance: float = CAMERA_DISTANCE,
    margin: float = 1.05,
    round2_fov_scale: float = 1.0,
) -> tuple[float, float]:
    """(fov1, fov2) in degrees for the preset's two rounds; vertices (n, 3) normalized."""
    v = np.asarray(vertices, np.float64)
    if preset == "human":
        fov = fit_fov(v, preset_cameras("human", 60.0, distance), margin)
        return fov, fov * round2_fov_scale
    radius = float(np.max(np.linalg.norm(v, axis=1)))
    fov1 = sphere_fov(radius, distance, margin)
    fov2 = fit_fov(v, preset_cameras(preset, fov1, distance), margin) * round2_fov_scale
    return fov1, min(fov1, fov2)


def _round8(x: float) -> int:
    return int(8 * np.ceil(max(x, 8.0) / 8.0))


def latent_texture_size(
    vertices: np.ndarray,
    faces: np.ndarray,
    uv: np.ndarray,
    fov_deg: float,
    resolution: int = 64,
    distance: float = CAMERA_DISTANCE,
    rho_quantile: float = 0.02,
    max_size: int = MAX_LATENT_TEXTURE,
) -> int:
    """Side S of a square latent texture with at least one texel per pixel (module doc).

    vertices (n, 3), faces (m, 3), uv (n, 2); fov_deg of the round's cameras at ``distance``.
    """
    v = np.asarray(vertices, np.float64)
    area = triangle_areas(v[faces])
    uv_area = triangle_areas(np.asarray(uv, np.float64)[faces])
    ok = area > 0
    rho = uv_area[ok] / area[ok]
    order = np.argsort(rho)
    cum = np.cumsum(area[ok][order]) / area[ok].sum()
    rho_q = float(rho[order][min(np.searchsorted(cum, rho_quantile), rho.size - 1)])
    rho_q = max(rho_q, 1e-12)
    z_min = max(distance - float(np.max(np.linalg.norm(v, axis=1))), 1e-3)
    tan = np.tan(np.radians(fov_deg) / 2.0)
    pixel_area = (2.0 * z_min * tan / resolution) ** 2
    return min(_round8(np.sqrt(1.0 / (rho_q * pixel_area))), max_size)


def round_layout(
    mesh,
    preset: Preset = "object",
    resolution: int = 64,
    round2_fov_scale: float = 1.0,
    max_size: int = MAX_LATENT_TEXTURE,
) -> RoundLayout:
    """FOVs and latent texture sizes of both rounds for a :class:`~texfusion_rt.mesh.PreparedMesh`."""
    fov1, fov2 = round_fovs(mesh.vertices, preset, round2_fov_scale=round2_fov_scale)
    s1 = latent_texture_size(mesh.vertices, mesh.faces, mesh.uv, fov1, resolution, max_size=max_size)
    ratio = np.tan(np.radians(fov1) / 2.0) / np.tan(np.radians(fov2) / 2.0)
    s2 = min(_round8(s1 * ratio), max_size)
    return RoundLayout(fov1_deg=fov1, fov2_deg=fov2, size1=s1, size2=s2)
