"""Noise schedule, DDIM step and re-noising coefficients for SIMS (numpy only).

Paper: TexFusion (Cao et al., ICCV 2023), Section 3 (Eq. 2, DDIM) and appendix "Algorithm
Details" ("Adapting DDIM schedule", Algorithm 1). DDIM itself: Song et al., ICLR 2021, Eq. 12
and 16.

Notation (code name -> paper symbol):

- ``alphas_cumprod[t]`` -> alpha_t (the paper writes alpha for the *cumulative* product, "abar"
  in DDPM notation; we write ``abar`` everywhere in code)
- ``Schedule.timesteps[i]`` -> t_i, ``Schedule.abar[i]`` -> alpha_i = alpha_{t_i}; level
  ``i = T`` is the first (noisiest) level, ``i = 0`` the level the last step lands on (t = 300)
- ``sigma`` -> sigma_i = eta sqrt((1 - alpha_{i-1}) / (1 - alpha_i)) sqrt(1 - alpha_i / alpha_{i-1})
- ``tau`` -> the temperature tau that scales the DDIM noise term
- ``renoise_coefficients`` -> the forward diffusion term that carries a texel from level i-1 back
  to level i inside one SIMS step

The re-noising formula, derived (the paper's Eq. 3 and Algorithm 1 have the ratio upside down):
a value at level i-1 is ``z_{i-1} = sqrt(alpha_{i-1}) x0 + sqrt(1 - alpha_{i-1}) e``. The forward
transition q(z_i | z_{i-1}) of a variance-preserving process is

    z_i = sqrt(alpha_i / alpha_{i-1}) z_{i-1} + sqrt(1 - alpha_i / alpha_{i-1}) eps_i,

which gives ``z_i = sqrt(alpha_i) x0 + n`` with noise variance
``alpha_i / alpha_{i-1} (1 - alpha_{i-1}) + 1 - alpha_i / alpha_{i-1} = 1 - alpha_i``: exactly
level i's marginal. Since alpha_i < alpha_{i-1} (level i is noisier), the paper's factor
``sqrt(alpha_{i-1} / alpha_i)`` would be > 1 and amplify the signal; Algorithm 1's noise factor
``sqrt(1 - alpha_t / alpha_{t-1})`` is already the right one. ``tests/test_schedule.py`` checks the
marginal numerically.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from .config import DEFAULT_STEPS, DEFAULT_T_MAX, DEFAULT_T_MIN  # the paper's 50 steps in (300, 1000)
from .errors import ConfigError

# The scheduler settings the runtime reads, with diffusers' defaults (DDIMScheduler and
# PNDMScheduler ``__init__`` agree on all of them): a scheduler_config.json that leaves one out
# means this value to diffusers, so exporter and loader fill it in the same way.
SCHEDULER_DEFAULTS = {
    "num_train_timesteps": 1000,
    "beta_start": 0.0001,
    "beta_end": 0.02,
    "beta_schedule": "linear",
    "trained_betas": None,
    "prediction_type": "epsilon",
}
# What the network predicts: the noise, the velocity v = sqrt(alpha_t) e - sqrt(1 - alpha_t) x0
# (Salimans & Ho 2022; SD2 768-v and its fine-tunes), or x0 itself.
PREDICTION_TYPES = ("epsilon", "v_prediction", "sample")


def alphas_cumprod(config: Mapping, source: str = "scheduler settings") -> np.ndarray:
    """``alphas_cumprod`` of a diffusers-style scheduler configuration.

    config : mapping with ``num_train_timesteps``, ``beta_start``, ``beta_end``, ``beta_schedule``
    in {"scaled_linear", "linear", "squaredcos_cap_v2"} or ``trained_betas``; a missing key has
    diffusers' default (:data:`SCHEDULER_DEFAULTS`).
    SD2-depth uses scaled_linear 0.00085 .. 0.012 over 1000 steps. ``source`` names where the
    settings came from, for the error message.

    Returns (num_train_timesteps,) float64: ``abar[t] = prod_{s <= t} (1 - beta_s)``.
    Betas are computed in float64 (diffusers uses float32; the two agree to ~1e-7).
    """
    config = {**SCHEDULER_DEFAULTS, **config}
    try:
        n = int(config["num_train_timesteps"])
        trained = config["trained_betas"]
        if trained is not None:
            betas = np.asarray(trained, dtype=np.float64)
            n = betas.size
        else:
            kind = config["beta_schedule"]
            b0 = float(config["beta_start"])
            b1 = float(config["beta_end"])
            if kind == "scaled_linear":
                betas = np.linspace(b0**0.5, b1**0.5, n, dtype=np.float64) ** 2
            elif kind == "linear":
                betas = np.linspace(b0, b1, n, dtype=np.float64)
            elif kind == "squaredcos_cap_v2":
                f = lambda s: np.cos((s + 0.008) / 1.008 * np.pi / 2) ** 2  # noqa: E731
                s = np.arange(n, dtype=np.float64)
                betas = np.minimum(1.0 - f((s + 1) / n) / f(s / n), 0.999)
            else:
                raise ConfigError(
                    f"{source}: beta_schedule {kind!r} is not supported; expected scaled_linear, "
                    "linear or squaredcos_cap_v2"
                )
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{source}: invalid scheduler settings ({err})") from None
    if n < 2 or betas.shape != (n,) or not np.all((betas > 0) & (betas < 1)):
        raise ConfigError(f"{source}: betas must be {n} values inside (0, 1)")
    return np.cumprod(1.0 - betas)


@dataclass(frozen=True, eq=False)
class Schedule:
    """The levels one SIMS run walks through, noisiest last in the arrays.

    timesteps : (T+1,) int64. ``timesteps[i]`` is t_i; step i (i = T .. 1) goes from level i to
        level i-1. ``timesteps[0]`` may be -1 for a final level that is not a training timestep
        (diffusers' ``final_alpha_cumprod``); the denoiser is never called there.
    abar : (T+1,) float64, alpha_{t_i}, strictly increasing towards level 0 (less noise).
    """

    timesteps: np.ndarray
    abar: np.ndarray

    @property
    def steps(self) -> int:
        """Number of denoising steps T."""
        return int(self.timesteps.size - 1)

    def __post_init__(self) -> None:
        if self.timesteps.ndim != 1 or self.timesteps.shape != self.abar.shape or self.timesteps.size < 2:
            raise ConfigError("schedule: timesteps and abar must be 1-D arrays of equal length >= 2")
        if not np.all(np.diff(self.abar) < 0):
            raise ConfigError("schedule: abar must decrease from level 0 to level T (noise increases)")
        if not np.all((self.abar > 0) & (self.abar <= 1)):
            raise ConfigError("schedule: abar must lie in (0, 1]")


def ddim_schedule(
    abar_train: np.ndarray,
    steps: int = DEFAULT_STEPS,
    t_min: int = DEFAULT_T_MIN,
    t_max: int = DEFAULT_T_MAX,
) -> Schedule:
    """Uniformly spaced DDIM levels inside the training range (paper appendix).

    abar_train : (N,) float64 from :func:`alphas_cumprod`. Levels are
    ``round(linspace(t_min, min(t_max, N - 1), steps + 1))``: ``t_0 = t_min`` is where the last
    step aggregates (300 in the paper) and ``t_T`` the noisiest level (t = 1000 does not exist in
    a 1000-step model, so it is clamped to 999). For the defaults the spacing is 13.98 (13 or 14).
    Returns a :class:`Schedule` with ``steps + 1`` levels.
    """
    n = int(abar_train.size)
    t_hi = min(int(t_max), n - 1)
    if not (0 <= int(t_min) < t_hi):
        raise ConfigError(f"schedule: need 0 <= t_min < t_max <= {n}; got t_min={t_min}, t_max={t_max}")
    if not 1 <= int(steps) <= t_hi - int(t_min):
        raise ConfigError(
            f"schedule: {steps} steps do not fit between t={t_min} and t={t_hi}; "
            f"expected 1 .. {t_hi - int(t_min)}"
        )
    ts = np.rint(np.linspace(float(t_min), float(t_hi), int(steps) + 1)).astype(np.int64)
    return Schedule(timesteps=ts, abar=np.asarray(abar_train, np.float64)[ts])


def schedule_from_timesteps(
    abar_train: np.ndarray, timesteps: Sequence[int], final_abar: float | None = None
) -> Schedule:
    """A schedule from explicit denoising timesteps, noisiest first (diffusers order).

    timesteps : (T,) ints, decreasing, e.g. ``DDIMScheduler.timesteps``. The level after the last
    one is ``final_abar`` (diffusers' ``final_alpha_cumprod``) with timestep -1; without it the
    last given timestep is the final level and T - 1 steps remain.
    """
    ts = np.asarray(timesteps, dtype=np.int64)[::-1]
    if np.any(ts < 0) or np.any(ts >= abar_train.size):
        raise ConfigError(f"schedule: timesteps must lie in [0, {abar_train.size - 1}]")
    abar = np.asarray(abar_train, np.float64)[ts]
    if final_abar is not None:
        ts = np.concatenate([[-1], ts])
        abar = np.concatenate([[float(final_abar)], abar])
    return Schedule(timesteps=ts, abar=abar)


def sigma(abar_t: float, abar_prev: float, eta: float) -> float:
    """DDIM noise scale (DDIM Eq. 16; paper appendix):
    ``sigma_i = eta sqrt((1 - alpha_{i-1}) / (1 - alpha_i)) sqrt(1 - alpha_i / alpha_{i-1})``."""
    return float(eta * np.sqrt((1.0 - abar_prev) / (1.0 - abar_t)) * np.sqrt(1.0 - abar_t / abar_prev))


@dataclass(frozen=True)
class DDIMCoefficients:
    """Scalars of one DDIM step from level i (alpha_i) to level i-1 (alpha_{i-1}), Algorithm 1:

    ``x0 = (x - sqrt(1 - alpha_i) eps) / sqrt(alpha_i)``
    ``x_prev = sqrt(alpha_{i-1}) x0 + sqrt(1 - alpha_{i-1} - sigma_i^2) eps + tau sigma_i noise``

    Fields are Python floats (so float32 arrays stay float32): ``x0_x = 1 / sqrt(alpha_i)``,
    ``x0_eps = -sqrt(1 - alpha_i) / sqrt(alpha_i)``, ``prev_x0 = sqrt(alpha_{i-1})``,
    ``prev_eps = sqrt(1 - alpha_{i-1} - sigma_i^2)``, ``prev_noise = tau sigma_i``, ``sigma``.
    """

    x0_x: float
    x0_eps: float
    prev_x0: float
    prev_eps: float
    prev_noise: float
    sigma: float


def ddim_coefficients(abar_t: float, abar_prev: float, eta: float = 0.0, tau: float = 1.0) -> DDIMCoefficients:
    """Coefficients of the DDIM step with noise scale eta and temperature tau (see the class)."""
    s = sigma(abar_t, abar_prev, eta)
    return DDIMCoefficients(
        x0_x=float(1.0 / np.sqrt(abar_t)),
        x0_eps=float(-np.sqrt(1.0 - abar_t) / np.sqrt(abar_t)),
        prev_x0=float(np.sqrt(abar_prev)),
        prev_eps=float(np.sqrt(max(1.0 - abar_prev - s * s, 0.0))),
        prev_noise=float(tau * s),
        sigma=s,
    )


def ddim_step(
    x: np.ndarray,
    eps: np.ndarray,
    coef: DDIMCoefficients,
    noise: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """One DDIM step (Algorithm 1, "Perform denoising" and "x0 prediction").

    x, eps : arrays of one shape and dtype (any layout; SIMS passes (C, h*w) float32).
    noise : the standard normal varepsilon_{i,n}, same shape; required when
    ``coef.prev_noise > 0``, ignored otherwise.
    Returns (x_prev, x0), both of x's shape and dtype.
    """
    x0 = x0_prediction(x, eps, coef)
    x_prev = coef.prev_x0 * x0 + coef.prev_eps * eps
    if coef.prev_noise > 0.0:
        if noise is None:
            raise ValueError("ddim_step: tau * sigma > 0 needs a noise array")
        x_prev += coef.prev_noise * noise
    return x_prev, x0


def x0_prediction(x: np.ndarray, eps: np.ndarray, coef: DDIMCoefficients) -> np.ndarray:
    """hat x_0 = (x - sqrt(1 - alpha_i) eps) / sqrt(alpha_i), as ``coef.x0_x x + coef.x0_eps eps``."""
    return coef.x0_x * x + coef.x0_eps * eps


def renoise_coefficients(abar_i: float, abar_prev: float) -> tuple[float, float]:
    """Coefficients (a, b) that carry a value from level i-1 back to level i (module doc):
    ``z_i = a z_{i-1} + b eps`` with ``a = sqrt(alpha_i / alpha_{i-1})``,
    ``b = sqrt(1 - alpha_i / alpha_{i-1})``; ``a^2 (1 - alpha_{i-1}) + b^2 = 1 - alpha_i``."""
    r = abar_i / abar_prev
    if not 0.0 < r <= 1.0:
        raise ValueError(f"renoise: level i must be noisier than level i-1 (alpha ratio {r})")
    return float(np.sqrt(r)), float(np.sqrt(1.0 - r))


def forward_diffuse(x0: np.ndarray, abar: float, noise: np.ndarray) -> np.ndarray:
    """Stochastic encoding q(x_t | x_0) (paper Section 3): ``sqrt(alpha_t) x0 + sqrt(1 - alpha_t) noise``.
    x0, noise : same shape; returns that shape in x0's dtype."""
    return (float(np.sqrt(abar)) * x0 + float(np.sqrt(1.0 - abar)) * noise).astype(x0.dtype, copy=False)


def epsilon_from_prediction(pred: np.ndarray, x: np.ndarray, abar_t: float, prediction_type: str) -> np.ndarray:
    """The noise epsilon implied by a network output, for a DDIM step written in epsilon.

    pred, x : arrays of one shape (model output and x_t, e.g. (V, C, h, w) float32); abar_t :
    alpha_t of x's timestep; prediction_type : one of :data:`PREDICTION_TYPES`. With
    x_t = sqrt(alpha_t) x0 + sqrt(1 - alpha_t) e:

    - ``epsilon``: e = pred;
    - ``v_prediction`` (v = sqrt(alpha_t) e - sqrt(1 - alpha_t) x0): e = sqrt(alpha_t) v + sqrt(1 - alpha_t) x_t,
      so that x0 = sqrt(alpha_t) x_t - sqrt(1 - alpha_t) v (diffusers' DDIMScheduler.step);
    - ``sample`` (pred = x0): e = (x_t - sqrt(alpha_t) x0) / sqrt(1 - alpha_t).

    Each is affine in ``pred`` with weights summing to 1 across guidance branches, so guiding
    the raw outputs and converting, or converting and guiding, give the same result.
    Returns float32 of ``pred``'s shape.
    """
    a, b = np.float32(np.sqrt(abar_t)), np.float32(np.sqrt(1.0 - abar_t))
    pred = np.asarray(pred, np.float32)
    if prediction_type == "epsilon":
        return pred
    x = np.asarray(x, np.float32)
    if prediction_type == "v_prediction":
        return a * pred + b * x
    if prediction_type == "sample":
        return (x - a * pred) / b
    raise ConfigError(f"prediction_type {prediction_type!r} is not supported; expected one of "
                      f"{', '.join(PREDICTION_TYPES)}")
