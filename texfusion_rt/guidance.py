"""Classifier-free guidance for a depth-conditioned diffusion model (numpy only).

Paper: TexFusion (Cao et al., ICCV 2023), appendix "Algorithm Details", paragraph
"Classifier-free guidance". Three modes:

``joint`` (the paper's formula; its default, ``w_joint = 5``)::

    eps' = (1 - w_joint) * eps(x) + w_joint * eps(x; d, text)

  the unconditional branch drops *both* the text (empty / negative prompt) and the depth (the
  manifest's ``depth.unconditional_value``, 0 for the bundled and exported models; with the
  ControlNet backbone, zero ControlNet residuals).

``text`` (Stable Diffusion 2 depth's own): depth in both branches, guidance on the text only::

    eps' = (1 - w) * eps(x; d) + w * eps(x; d, text)      with w = w_joint

``joint+text`` (the paper's variant for human heads and bodies, ``w_text = 3``)::

    eps' = (1 - w_joint - w_text) * eps(x) + w_joint * eps(x; d, text) + w_text * eps(x; text)

``normal`` / ``guess``: ControlNet's names (paper section 4.3) for ``text`` / ``joint``.

The paper's choice per camera preset (:data:`PRESET_GUIDANCE`): ``object`` -> ``joint`` with
``w_joint = 5``; ``human`` -> ``joint+text`` with ``w_text = 3``.

Notation: ``eps[k]`` -> epsilon_theta^{t_i}(x_{i,n}; branch k), ``x`` -> x_{i,n} (view n's latent
at step i), ``d`` -> d_n (view n's depth), ``coeffs[k]`` -> the formula's weight of branch k
(they sum to 1). The UNet evaluates all branches of all views in one batched call
(:class:`texfusion_rt.models.Denoiser`); this module only says which branches and combines them.
"""

from __future__ import annotations

import typing
from dataclasses import dataclass

import numpy as np

from .config import GuidanceMode, Preset
from .errors import ConfigError

# GuidanceMode (the paper's three modes) is defined in config, which names the choices of
# ``guidance.mode`` with the standard library alone; this module is where it is documented and used.
__all__ = ["GuidanceMode", "MODES", "PRESET_GUIDANCE", "Branch", "branches", "coefficients", "combine",
           "guidance_for"]

# ControlNet's names (paper section 4.3) for two of the modes: "normal mode" guides the text only
# (control in both branches) = ``text``; "guess mode" guides text and depth (no control in the
# unconditional branch: zero residuals) = ``joint``.
CONTROLNET_NAMES: dict[str, str] = {"normal": "text", "guess": "joint"}
MODES: tuple[str, ...] = (*typing.get_args(GuidanceMode), *CONTROLNET_NAMES)

# The paper's denoiser settings per camera preset (appendix): objects use the joint (text and
# depth) guidance with w_joint = 5; human heads and bodies add the text-only term with w_text = 3.
PRESET_GUIDANCE: dict[str, dict] = {
    "object": {"guidance": "joint", "w_joint": 5.0},
    "human": {"guidance": "joint+text", "w_joint": 5.0, "w_text": 3.0},
}


@dataclass(frozen=True)
class Branch:
    """One guidance branch: ``text`` True -> the view's prompt, False -> the negative (empty)
    prompt; ``depth`` True -> the view's depth, False -> the "no depth" value."""

    name: str
    text: bool
    depth: bool


_BRANCHES: dict[str, tuple[Branch, ...]] = {
    "joint": (Branch("uncond", False, False), Branch("depth+text", True, True)),
    "text": (Branch("depth", False, True), Branch("depth+text", True, True)),
    "joint+text": (Branch("uncond", False, False), Branch("depth+text", True, True),
                   Branch("text", True, False)),
}
_BRANCHES.update({name: _BRANCHES[mode] for name, mode in CONTROLNET_NAMES.items()})


def guidance_for(preset: Preset) -> dict:
    """Denoiser settings of the paper for ``preset`` (:data:`PRESET_GUIDANCE`), a new dict: pass it
    to ``Model.make_denoiser(**guidance_for(preset))``."""
    return dict(PRESET_GUIDANCE[preset])


def branches(mode: str) -> tuple[Branch, ...]:
    """Branches of ``mode`` in batch order; the first is the one every coefficient is relative to."""
    if mode not in _BRANCHES:
        raise ConfigError(f"guidance mode {mode!r}: choose one of {', '.join(MODES)}")
    return _BRANCHES[mode]


def coefficients(mode: str, w_joint: float = 5.0, w_text: float = 3.0) -> np.ndarray:
    """Weights of the branches of ``mode`` (same order as :func:`branches`), summing to 1.

    Returns ``(K,)`` float64: ``joint``/``text`` -> ``[1 - w_joint, w_joint]``;
    ``joint+text`` -> ``[1 - w_joint - w_text, w_joint, w_text]``.
    """
    branches(mode)
    if mode == "joint+text":
        return np.array([1.0 - w_joint - w_text, w_joint, w_text])
    # joint, guess: w_joint guides text and depth; text, normal: w_joint is the text guidance weight
    return np.array([1.0 - w_joint, w_joint])


def combine(eps: np.ndarray, coeffs: np.ndarray) -> np.ndarray:
    """Guided epsilon from stacked branch predictions.

    ``eps``: ``(K, V, C, h, w)`` float, branch-major (branch k of view v is ``eps[k, v]``);
    ``coeffs``: ``(K,)`` summing to 1. Returns ``(V, C, h, w)`` float32
    ``= eps[0] + sum_{k>=1} coeffs[k] * (eps[k] - eps[0])``, which equals ``sum_k coeffs[k] eps[k]``
    and is the usual "uncond + w (cond - uncond)" arrangement (less cancellation for large w).
    """
    eps = np.asarray(eps)
    coeffs = np.asarray(coeffs, dtype=np.float64)
    if eps.ndim < 2 or eps.shape[0] != coeffs.shape[0]:
        raise ValueError(f"guidance: {coeffs.shape[0]} weights for eps of shape {eps.shape}")
    if abs(coeffs.sum() - 1.0) > 1e-9:
        raise ValueError(f"guidance: weights {coeffs.tolist()} do not sum to 1")
    base = eps[0].astype(np.float32, copy=True)
    for k in range(1, eps.shape[0]):
        base += np.float32(coeffs[k]) * (eps[k].astype(np.float32) - eps[0])
    return base
