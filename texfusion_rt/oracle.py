"""Denoisers that know the answer: the oracle and the null denoiser (numpy only).

They implement the :class:`texfusion_rt.sims.Denoiser` protocol so that SIMS can be tested
without a trained network (DESIGN.md, "How we know it is right": oracle denoiser).

The oracle's data distribution: a ground-truth latent texture mu (H, W, C) and, independently per
texel, x0 ~ N(mu, s^2); a view shows x0 at the nearest texel of each hit pixel; background pixels
have the prior N(0, 1). For x_t = sqrt(alpha_t) x0 + sqrt(1 - alpha_t) e (paper Section 3) the
exact MMSE noise prediction, per pixel, is

    d = x_t - sqrt(alpha_t) m,      v = alpha_t s^2 + 1 - alpha_t,
    eps_hat = E[e | x_t] = sqrt(1 - alpha_t) d / v,

with (m, s) = (mu[texel], s) on hits and (0, 1) on background. Pixels that read the same texel
carry identical values, so the per-pixel posterior is also the posterior given the whole view.
With s = 0 the x0 prediction ``(x_t - sqrt(1 - alpha_t) eps_hat) / sqrt(alpha_t)`` is exactly mu.

Notation: ``abar_train[t]`` -> alpha_t, ``mu`` -> mu, ``s`` -> s, ``d``/``v`` as above.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .cameras import orbit_camera
from .gbuffer import ViewBuffers, texel_centers_uv


class OracleDenoiser:
    """Exact MMSE epsilon for the per-texel Gaussian prior N(mu, s^2) (module doc).

    mu : (H, W, C) float ground-truth latent texture. s : prior standard deviation (0: point mass).
    abar_train : (N,) float64 ``alphas_cumprod`` indexed by training timestep.
    Call with V = 1 after :meth:`observe_view` (SIMS does it). ``unet_calls`` counts calls.
    """

    def __init__(self, mu: np.ndarray, s: float, abar_train: np.ndarray):
        H, W, C = mu.shape
        self.mu = np.asarray(mu, np.float64).reshape(H * W, C)
        self.tex_shape = (H, W)
        self.s2 = float(s) ** 2
        self.abar_train = np.asarray(abar_train, np.float64)
        self.unet_calls = 0
        self._buf: ViewBuffers | None = None

    def observe_view(self, buf: ViewBuffers) -> None:
        """Remember which texel each pixel of the next call shows."""
        if tuple(buf.tex_shape) != self.tex_shape:
            raise ValueError(f"oracle: view texture {buf.tex_shape} differs from mu's {self.tex_shape}")
        self._buf = buf

    def __call__(self, x: np.ndarray, t: int, depth: np.ndarray, prompts: Sequence[str]) -> np.ndarray:
        """x (1, C, h, w) float32 -> eps_hat (1, C, h, w) float32."""
        buf = self._buf
        if buf is None or x.shape[0] != 1 or x.shape[2:] != (buf.height, buf.width):
            raise ValueError("oracle: call observe_view(buf) for a single view of the buffers' size first")
        self.unet_calls += 1
        ab = float(self.abar_train[int(t)])
        C = x.shape[1]
        xt = np.asarray(x[0], np.float64).reshape(C, -1)
        # Background: prior N(0, 1), v = 1.
        eps = np.sqrt(1.0 - ab) * xt
        # Hits: prior N(mu[texel], s^2).
        m = self.mu[buf.pix_texel].T  # (C, k)
        d = xt[:, buf.pix] - np.sqrt(ab) * m
        v = ab * self.s2 + 1.0 - ab
        eps[:, buf.pix] = np.sqrt(1.0 - ab) * d / v
        return eps.reshape(x.shape).astype(np.float32)


class NullDenoiser:
    """MMSE epsilon of the null data distribution x0 = 0 (a point mass at zero, everywhere):
    ``eps_hat = x_t / sqrt(1 - alpha_t)``, so every x0 prediction is 0 and a DDIM step only
    rescales noise. Cheapest possible denoiser: used for the re-noising marginals and to measure
    the sampler's own overhead. abar_train : (N,) float64 alphas_cumprod."""

    def __init__(self, abar_train: np.ndarray):
        self.abar_train = np.asarray(abar_train, np.float64)
        self.unet_calls = 0

    def __call__(self, x: np.ndarray, t: int, depth: np.ndarray, prompts: Sequence[str]) -> np.ndarray:
        self.unet_calls += 1
        return x * np.float32(1.0 / np.sqrt(1.0 - float(self.abar_train[int(t)])))


class PlaneWaveField:
    """A smooth random latent field on the UV square, defined at any texture size: per channel a
    sum of ``waves`` plane waves ``cos(2 pi (f_u u + f_v v) + phi)`` with integer frequencies in
    [-max_freq, max_freq] (not both 0), scaled by sqrt(2 / waves) to about unit variance.
    Draws (channels, waves, 2) integers, then (channels, waves) phases, from ``rng``."""

    def __init__(self, channels: int, rng: np.random.Generator, waves: int = 12, max_freq: int = 4):
        f = rng.integers(-max_freq, max_freq + 1, size=(channels, waves, 2))
        zero = np.all(f == 0, axis=-1)
        f[zero, 0] = 1
        self.freqs = f
        self.phase = rng.uniform(0.0, 2.0 * np.pi, size=(channels, waves))
        self.scale = float(np.sqrt(2.0 / waves))

    def at(self, uv: np.ndarray) -> np.ndarray:
        """Field values at UVs: uv (..., 2) -> (..., C) float64."""
        uv = np.asarray(uv, np.float64)
        arg = 2.0 * np.pi * (uv[..., None, None, 0] * self.freqs[..., 0] + uv[..., None, None, 1] * self.freqs[..., 1])
        return self.scale * np.cos(arg + self.phase).sum(-1)

    def texture(self, tex_shape: tuple[int, int]) -> np.ndarray:
        """The field at the texel centers: (H, W, C) float32."""
        return self.at(texel_centers_uv(tex_shape)).astype(np.float32)


def smooth_field(
    tex_shape: tuple[int, int], channels: int, rng: np.random.Generator, waves: int = 12, max_freq: int = 4
) -> np.ndarray:
    """``PlaneWaveField(channels, rng, waves, max_freq).texture(tex_shape)``: (H, W, C) float32."""
    return PlaneWaveField(channels, rng, waves, max_freq).texture(tex_shape)


class FieldOracle:
    """:class:`OracleDenoiser` whose ground truth is a field on the UV square, so one denoiser
    serves textures of any size (both rounds): for a view on an (H, W) texture, mu is the field at
    that texture's texel centers. field : object with ``texture(tex_shape) -> (H, W, C)``."""

    def __init__(self, field, s: float, abar_train: np.ndarray):
        self.field = field
        self.s = float(s)
        self.abar_train = abar_train
        self._by_shape: dict[tuple[int, int], OracleDenoiser] = {}
        self._cur: OracleDenoiser | None = None

    @property
    def unet_calls(self) -> int:
        return sum(o.unet_calls for o in self._by_shape.values())

    def observe_view(self, buf: ViewBuffers) -> None:
        key = tuple(buf.tex_shape)
        if key not in self._by_shape:
            self._by_shape[key] = OracleDenoiser(self.field.texture(key), self.s, self.abar_train)
        self._cur = self._by_shape[key]
        self._cur.observe_view(buf)

    def __call__(self, x: np.ndarray, t: int, depth: np.ndarray, prompts: Sequence[str]) -> np.ndarray:
        if self._cur is None:
            raise ValueError("oracle: call observe_view(buf) first")
        return self._cur(x, t, depth, prompts)


# ---------------------------------------------------------------------------------------------
# Synthetic geometry for tests and benchmarks (no mesh, no ray caster).

def _dummy_camera(index: int = 0):
    return orbit_camera(45.0 * index, 30.0, 40.0)


def quad_buffers(size: tuple[int, int], camera=None) -> ViewBuffers:
    """A full-frame camera on a quad whose texels map 1:1 onto pixels: every pixel hits,
    pixel (row, col) shows texel (row, col), Jacobian 1, depth 0. size : (h, w) = tex_shape.
    With this single view SIMS is plain DDIM (DDIM parity)."""
    h, w = size
    n = h * w
    idx = np.arange(n, dtype=np.int64)
    uv = texel_centers_uv((h, w)).astype(np.float32)
    return ViewBuffers(
        camera=camera if camera is not None else _dummy_camera(),
        height=h, width=w, tex_shape=(h, w),
        hit=np.ones((h, w), bool), face=np.zeros((h, w), np.int32),
        bary=np.full((h, w, 3), 1.0 / 3.0, np.float32), xyz=np.zeros((h, w, 3), np.float32),
        normal=np.tile(np.array([0, 0, 1], np.float32), (h, w, 1)), uv=uv,
        texel=idx.reshape(h, w), jacobian=np.ones((h, w), np.float32),
        depth=np.zeros((h, w), np.float32), pix=idx, pix_texel=idx.copy(),
    )


def random_view_buffers(
    tex_shape: tuple[int, int],
    size: tuple[int, int],
    rng: np.random.Generator,
    coverage: float = 0.6,
    shared_fraction: float = 0.0,
    camera=None,
) -> ViewBuffers:
    """Synthetic view: a random ``coverage`` fraction of the (h, w) pixels hit; each hit pixel
    shows a distinct random texel, except a ``shared_fraction`` of them that repeat the texel of
    another hit pixel (several pixels per texel, Jacobian < 1). Jacobians are uniform in [1, 4]
    (0.5 on shared pixels). Only the fields SIMS uses are meaningful. Draws from ``rng``."""
    h, w = size
    H, W = tex_shape
    n_pix = h * w
    k = int(round(coverage * n_pix))
    pix = np.sort(rng.choice(n_pix, size=k, replace=False)).astype(np.int64)
    tex = rng.choice(H * W, size=k, replace=False).astype(np.int64)
    jac = rng.uniform(1.0, 4.0, size=k).astype(np.float32)
    n_shared = int(round(shared_fraction * k))
    if n_shared:
        dup = rng.choice(k, size=n_shared, replace=False)
        src = rng.choice(k, size=n_shared, replace=True)
        tex[dup] = tex[src]
        jac[dup] = 0.5
        jac[src] = 0.5
    texel = np.full(n_pix, -1, np.int64)
    texel[pix] = tex
    hit = texel >= 0
    jacobian = np.zeros(n_pix, np.float32)
    jacobian[pix] = jac
    depth = np.where(hit, 0.0, -1.0).astype(np.float32)
    z3 = np.zeros((h, w, 3), np.float32)
    return ViewBuffers(
        camera=camera if camera is not None else _dummy_camera(),
        height=h, width=w, tex_shape=(H, W), hit=hit.reshape(h, w),
        face=np.where(hit, 0, -1).astype(np.int32).reshape(h, w), bary=z3, xyz=z3, normal=z3,
        uv=np.zeros((h, w, 2), np.float32), texel=texel.reshape(h, w), jacobian=jacobian.reshape(h, w),
        depth=depth.reshape(h, w), pix=pix, pix_texel=tex,
    )


class WriteTracker:
    """A SIMS callback that records, per texel (flat index), for the re-noising marginals:

    clean : (H*W,) bool, visited at every step and only ever written from a single pixel;
    single : (H*W,) bool, only ever written from a single pixel (visited or not);
    writes : (H*W,) int64, number of views that wrote it in the last step.
    """

    def __init__(self, n_texels: int):
        self.clean = np.ones(n_texels, bool)
        self.single = np.ones(n_texels, bool)
        self.writes = np.zeros(n_texels, np.int64)

    def __call__(self, ev) -> None:
        tx = ev.write_texels
        if ev.view == 0:
            self._w = np.zeros_like(self.writes)
            self._seen = np.zeros_like(self.clean)
        self._w[tx[ev.written]] += 1
        self._seen[tx] = True
        multi = tx[ev.written & (ev.write_pixels > 1)]
        self.clean[multi] = False
        self.single[multi] = False
        if ev.view == ev.views - 1:
            self.clean &= self._seen
            self.writes = self._w
