"""Cameras of the paper (appendix "Additional geometry processing"), numpy only.

World frame: right-handed, +y up, +x front. A camera at azimuth ``a`` and elevation ``e`` sits at
``d * (cos e cos a, sin e, -cos e sin a)`` and looks at its target, so azimuth 0 looks at the
front of the object (from +x towards -x), azimuth 90 sees its left side (from -z), elevation > 0
is above. The image ``up`` is world +y projected; for a camera looking straight down the hint is
-x, the limit of tilting the front camera over the top (front appears at the bottom of the image).

Presets:

- ``object``: 8 azimuths 0..315 step 45 at elevation 30, plus one above looking down -y, all at
  distance 1.5 looking at the origin. Round 1 draws each of the 9 twice with uniform jitter of up to
  10 degrees on elevation and azimuth (18 cameras), anew at every denoising step.
- ``human``: 3 rings of 8 azimuths at heights y = 0.3, 0, -0.3, each camera at distance 1.5 from
  the y axis and looking horizontally at it.

View labels for the prompt ("<prompt>, front view"): ``top`` above 60 degrees elevation, else the
nearest of front (azimuth 0), side (90, 270) and rear (180). Ties at exactly 45 degrees go to
front/rear, since such a camera sees the front or rear at least as much as the side.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property, lru_cache
from typing import Literal, Sequence

import numpy as np

from .config import Preset

CAMERA_DISTANCE = 1.5
TOP_ELEVATION_DEG = 60.0


@dataclass(frozen=True)
class Camera:
    """A square pinhole camera.

    eye, target : (3,) float64 world positions. fov_deg : full field of view (both axes).
    azimuth_deg, elevation_deg : where it sits, for labels and jitter.
    """

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    fov_deg: float
    azimuth_deg: float
    elevation_deg: float

    @property
    def label(self) -> str:
        """View label: ``front``, ``side``, ``rear`` or ``top``."""
        return view_label(self.azimuth_deg, self.elevation_deg)

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit (right, up, forward) vectors, each (3,) float64; forward points at the target."""
        return self._basis

    @cached_property
    def _basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        eye = np.asarray(self.eye, np.float64)
        fwd = np.asarray(self.target, np.float64) - eye
        fwd /= np.linalg.norm(fwd)
        hint = np.array([0.0, 1.0, 0.0])
        if abs(fwd @ hint) > 0.999:
            hint = np.array([-1.0, 0.0, 0.0])
        right = np.cross(fwd, hint)
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        for a in (right, up, fwd):
            a.setflags(write=False)
        return right, up, fwd

    @property
    def tan_half_fov(self) -> float:
        return float(np.tan(np.radians(self.fov_deg) / 2.0))

    def pixel_rays(self, height: int, width: int, offsets: np.ndarray | None = None):
        """Ray origins and (unnormalized) directions through pixel centers.

        offsets : optional (s, 2) sub-pixel offsets in pixels from the center, ``(dp, dq)``.
        Returns origins (3,) float64 and directions (height, width, 3) float64, or
        (height, width, s, 3) with offsets. A direction is ``fwd + x * right - y * up`` with
        ``x, y`` in [-tan, tan], so its ``fwd`` component is exactly 1.
        """
        right, up, fwd = self.basis()
        t = self.tan_half_fov
        q = np.arange(height, dtype=np.float64) + 0.5
        p = np.arange(width, dtype=np.float64) + 0.5
        if offsets is None:
            # one small matrix product: [x, -y, 1] @ [right; up; fwd]
            d = (_screen_grid(height, width, t) @ np.stack([right, up, fwd])).reshape(height, width, 3)
        else:
            off = np.asarray(offsets, np.float64)
            x = (2.0 * (p[None, :, None] + off[:, 0]) / width - 1.0) * t  # (1, w, s)
            y = (2.0 * (q[:, None, None] + off[:, 1]) / height - 1.0) * t  # (h, 1, s)
            d = fwd + x[..., None] * right - y[..., None] * up
        return np.asarray(self.eye, np.float64), d

    def project(self, points: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
        """Screen coordinates of world points.

        points : (n, 3). Returns pq (n, 2) float64 in pixels (p right, q down) and z (n,) float64,
        the distance along the view axis.
        """
        right, up, fwd = self.basis()
        rel = np.asarray(points, np.float64) - np.asarray(self.eye, np.float64)
        z = rel @ fwd
        t = self.tan_half_fov
        x = (rel @ right) / z / t
        y = (rel @ up) / z / t
        pq = np.stack([(x + 1.0) * 0.5 * width, (1.0 - y) * 0.5 * height], axis=-1)
        return pq, z


@lru_cache(maxsize=16)
def _screen_grid(height: int, width: int, tan_half: float) -> np.ndarray:
    """(height * width, 3) rows ``[x, -y, 1]`` of the pixel centers on the image plane at
    distance 1 (``x, y`` in [-tan, tan]), shared by all cameras with the same FOV (read-only)."""
    x = (2.0 * (np.arange(width) + 0.5) / width - 1.0) * tan_half
    y = (2.0 * (np.arange(height) + 0.5) / height - 1.0) * tan_half
    grid = np.empty((height, width, 3))
    grid[:, :, 0] = x[None, :]
    grid[:, :, 1] = -y[:, None]
    grid[:, :, 2] = 1.0
    grid = grid.reshape(-1, 3)
    grid.setflags(write=False)
    return grid


def view_label(azimuth_deg: float, elevation_deg: float) -> str:
    """``top`` above 60 degrees elevation, else the nearest of front/side/rear (ties: front/rear)."""
    if elevation_deg > TOP_ELEVATION_DEG:
        return "top"
    a = float(azimuth_deg) % 360.0
    dist_front = min(a, 360.0 - a)
    if dist_front <= 45.0:
        return "front"
    if abs(a - 180.0) <= 45.0:
        return "rear"
    return "side"


def orbit_camera(
    azimuth_deg: float,
    elevation_deg: float,
    fov_deg: float,
    distance: float = CAMERA_DISTANCE,
    target: Sequence[float] = (0.0, 0.0, 0.0),
) -> Camera:
    """Camera at (azimuth, elevation) on a sphere of ``distance`` around ``target``."""
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    offset = distance * np.array([np.cos(e) * np.cos(a), np.sin(e), -np.cos(e) * np.sin(a)])
    tgt = np.asarray(target, np.float64)
    eye = tgt + offset
    return Camera(
        eye=tuple(float(c) for c in eye),
        target=tuple(float(c) for c in tgt),
        fov_deg=float(fov_deg),
        azimuth_deg=float(azimuth_deg),
        elevation_deg=float(elevation_deg),
    )


def object_cameras(fov_deg: float, distance: float = CAMERA_DISTANCE) -> list[Camera]:
    """The paper's nine: azimuths 0..315 step 45 at elevation 30, then one looking down -y."""
    cams = [orbit_camera(az, 30.0, fov_deg, distance) for az in range(0, 360, 45)]
    cams.append(orbit_camera(0.0, 90.0, fov_deg, distance))
    return cams


def human_cameras(fov_deg: float, distance: float = CAMERA_DISTANCE) -> list[Camera]:
    """Three rings of eight looking horizontally at the y axis, at y = 0.3, 0, -0.3."""
    return [
        orbit_camera(az, 0.0, fov_deg, distance, target=(0.0, y, 0.0))
        for y in (0.3, 0.0, -0.3)
        for az in range(0, 360, 45)
    ]


def preset_cameras(preset: Preset, fov_deg: float, distance: float = CAMERA_DISTANCE) -> list[Camera]:
    """Fixed (unjittered) cameras of a preset."""
    if preset == "object":
        return object_cameras(fov_deg, distance)
    if preset == "human":
        return human_cameras(fov_deg, distance)
    raise ValueError(f"unknown camera preset {preset!r}; expected 'object' or 'human'")


def jitter_cameras(
    cameras: Sequence[Camera],
    rng: np.random.Generator,
    copies: int = 2,
    max_deg: float = 10.0,
) -> list[Camera]:
    """Round-1 cameras: each base camera drawn ``copies`` times with uniform jitter.

    Elevation and azimuth each get an independent uniform offset in [-max_deg, max_deg]. An
    elevation pushed past the pole (90) is reflected back below it. Order: all cameras' first
    draw, then all second draws, so consecutive views stay spread around the object. Draws
    ``2 * copies * len(cameras)`` uniforms from ``rng``.
    """
    out: list[Camera] = []
    for _ in range(copies):
        offs = rng.uniform(-max_deg, max_deg, size=(len(cameras), 2))
        for cam, (d_az, d_el) in zip(cameras, offs):
            el = cam.elevation_deg + d_el
            if el > 90.0:
                el = 180.0 - el
            if el < -90.0:
                el = -180.0 - el
            dist = float(np.linalg.norm(np.subtract(cam.eye, cam.target)))
            out.append(orbit_camera(cam.azimuth_deg + d_az, el, cam.fov_deg, dist, cam.target))
    return out


def with_fov(cameras: Sequence[Camera], fov_deg: float) -> list[Camera]:
    """The same cameras with another field of view."""
    return [replace(c, fov_deg=float(fov_deg)) for c in cameras]


def fit_fov(vertices: np.ndarray, cameras: Sequence[Camera], margin: float = 1.05) -> float:
    """Smallest common FOV (degrees) that keeps every vertex inside every camera's image.

    vertices : (n, 3). The half-angle tangent is the largest ``|x| / z`` or ``|y| / z`` of the
    vertices in camera space, times ``margin``.
    """
    v = np.asarray(vertices, np.float64)
    t_max = 0.0
    for cam in cameras:
        right, up, fwd = cam.basis()
        rel = v - np.asarray(cam.eye)
        z = rel @ fwd
        if np.any(z <= 1e-6):
            raise ValueError("a vertex lies behind or at a camera; is the mesh normalized?")
        t_max = max(t_max, float(np.max(np.abs(rel @ right) / z)), float(np.max(np.abs(rel @ up) / z)))
    return float(np.degrees(2.0 * np.arctan(t_max * margin)))


def sphere_fov(radius: float, distance: float = CAMERA_DISTANCE, margin: float = 1.05) -> float:
    """FOV (degrees) that keeps a sphere of ``radius`` at the target inside the image from any
    direction: half-angle tangent ``margin * tan(asin(r / d))``. Used for jittered cameras."""
    if not 0.0 < radius < distance:
        raise ValueError(f"sphere radius {radius} must lie in (0, {distance})")
    half = np.arcsin(radius / distance)
    return float(np.degrees(2.0 * np.arctan(np.tan(half) * margin)))
