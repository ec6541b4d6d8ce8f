"""Schedule, DDIM step and re-noising coefficients (texfusion_rt.schedule)."""

from __future__ import annotations

import numpy as np
import pytest

from texfusion_rt.errors import ConfigError
from texfusion_rt.schedule import (
    alphas_cumprod,
    ddim_coefficients,
    ddim_schedule,
    ddim_step,
    forward_diffuse,
    renoise_coefficients,
    schedule_from_timesteps,
    sigma,
)

from conftest import SD2_SCHEDULER as SD2


def test_alphas_cumprod_scaled_linear_by_hand():
    ab = alphas_cumprod(SD2)
    betas = np.linspace(0.00085**0.5, 0.012**0.5, 1000) ** 2
    assert ab.shape == (1000,)
    assert ab[0] == pytest.approx(1 - 0.00085)
    assert ab[999] == pytest.approx(np.prod(1 - betas), rel=1e-12)
    assert np.all(np.diff(ab) < 0)


@pytest.mark.parametrize("kind", ["scaled_linear", "linear", "squaredcos_cap_v2"])
def test_alphas_cumprod_matches_diffusers(kind):
    diffusers = pytest.importorskip("diffusers")
    cfg = dict(SD2, beta_schedule=kind)
    ref = diffusers.DDIMScheduler(**cfg).alphas_cumprod.numpy().astype(np.float64)
    np.testing.assert_allclose(alphas_cumprod(cfg), ref, rtol=2e-6, atol=1e-7)


def test_bad_scheduler_settings():
    with pytest.raises(ConfigError, match="beta_schedule"):
        alphas_cumprod(dict(SD2, beta_schedule="cosine-ish"), source="manifest.json")
    with pytest.raises(ConfigError, match="manifest.json"):
        alphas_cumprod(dict(SD2, beta_end="lots"), source="manifest.json")
    with pytest.raises(ConfigError):
        alphas_cumprod(dict(SD2, beta_end=2.0))


def test_default_schedule_levels():
    ab = alphas_cumprod(SD2)
    s = ddim_schedule(ab)
    assert s.steps == 50
    assert s.timesteps[0] == 300 and s.timesteps[-1] == 999
    gaps = np.diff(s.timesteps)
    assert set(gaps.tolist()) <= {13, 14}
    np.testing.assert_array_equal(s.abar, ab[s.timesteps])
    r2 = ddim_schedule(ab, steps=14, t_min=300, t_max=500)
    assert r2.timesteps[-1] == 500 and r2.timesteps[0] == 300 and r2.steps == 14


def test_schedule_errors():
    ab = alphas_cumprod(SD2)
    with pytest.raises(ConfigError):
        ddim_schedule(ab, steps=0)
    with pytest.raises(ConfigError):
        ddim_schedule(ab, steps=800)
    with pytest.raises(ConfigError):
        ddim_schedule(ab, t_min=600, t_max=500)


def test_renoise_preserves_marginal_and_paper_ratio_does_not():
    """z_{i-1} at level i-1 carried back with (a, b) has level i's marginal, signal and noise."""
    ab = alphas_cumprod(SD2)
    s = ddim_schedule(ab)
    rng = np.random.default_rng(0)
    n = 400_000
    x0 = 0.7 * rng.standard_normal(n) + 0.3
    for i in (50, 25, 1):
        a_i, a_p = s.abar[i], s.abar[i - 1]
        a, b = renoise_coefficients(a_i, a_p)
        assert a**2 * (1 - a_p) + b**2 == pytest.approx(1 - a_i, rel=1e-12)
        assert a == pytest.approx(np.sqrt(a_i) / np.sqrt(a_p))
        z_prev = forward_diffuse(x0, a_p, rng.standard_normal(n))
        z_i = a * z_prev + b * rng.standard_normal(n)
        noise = z_i - np.sqrt(a_i) * x0
        assert np.mean(noise) == pytest.approx(0.0, abs=5e-3)
        assert np.var(noise) == pytest.approx(1 - a_i, rel=1e-2)
        # The paper's printed ratio sqrt(alpha_{i-1}/alpha_i) amplifies the signal instead.
        paper = np.sqrt(a_p / a_i) * z_prev + b * rng.standard_normal(n)
        slope = np.polyfit(x0, paper, 1)[0]
        assert slope > np.sqrt(a_i) * 1.001
    with pytest.raises(ValueError):
        renoise_coefficients(0.5, 0.4)


def test_sigma_and_step_match_diffusers_formulas():
    torch = pytest.importorskip("torch")
    diffusers = pytest.importorskip("diffusers")
    sch = diffusers.DDIMScheduler(**SD2, clip_sample=False, set_alpha_to_one=False, steps_offset=1)
    ab = alphas_cumprod(SD2)
    rng = np.random.default_rng(1)
    for t, t_prev in [(999, 985), (700, 686), (314, 300), (501, 481)]:
        var = float(sch._get_variance(t, t_prev))
        assert sigma(ab[t], ab[t_prev], 1.0) == pytest.approx(np.sqrt(var), rel=1e-5)
        x = rng.standard_normal((1, 4, 8, 8)).astype(np.float32)
        e = rng.standard_normal((1, 4, 8, 8)).astype(np.float32)
        z = rng.standard_normal((1, 4, 8, 8)).astype(np.float32)
        # diffusers derives prev = t - 1000 // num_inference_steps; pick the count that lands on t_prev.
        sch.num_inference_steps = 1000 // (t - t_prev)
        assert t - 1000 // sch.num_inference_steps == t_prev
        out = sch.step(torch.from_numpy(e), t, torch.from_numpy(x), eta=0.8, variance_noise=torch.from_numpy(z))
        coef = ddim_coefficients(ab[t], ab[t_prev], eta=0.8, tau=1.0)
        mine, x0 = ddim_step(x, e, coef, z)
        np.testing.assert_allclose(mine, out.prev_sample.numpy(), atol=2e-6)
        np.testing.assert_allclose(x0, out.pred_original_sample.numpy(), atol=2e-5, rtol=1e-5)


def test_ddim_temperature_scales_only_noise():
    ab = alphas_cumprod(SD2)
    c1 = ddim_coefficients(ab[700], ab[686], eta=1.0, tau=1.0)
    c5 = ddim_coefficients(ab[700], ab[686], eta=1.0, tau=0.5)
    c0 = ddim_coefficients(ab[700], ab[686], eta=1.0, tau=0.0)
    assert c5.prev_noise == pytest.approx(0.5 * c1.prev_noise) and c0.prev_noise == 0.0
    assert c5.prev_eps == c1.prev_eps == c0.prev_eps
    x = np.ones(3, np.float32)
    with pytest.raises(ValueError):
        ddim_step(x, x, c1, None)
    out, _ = ddim_step(x, x, c0, None)
    assert out.dtype == np.float32


def test_schedule_from_timesteps_final_level():
    ab = alphas_cumprod(SD2)
    s = schedule_from_timesteps(ab, [801, 601, 401, 201, 1], final_abar=ab[0])
    assert s.steps == 5 and s.timesteps[0] == -1 and s.abar[0] == ab[0]
    with pytest.raises(ConfigError):
        schedule_from_timesteps(ab, [1200, 3])
