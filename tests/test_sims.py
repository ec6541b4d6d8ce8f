"""SIMS on synthetic views (no mesh): aggregation rule, oracle recovery, re-noising marginals in
miniature, determinism, events and stats, contract errors. The real-mesh versions of oracle
recovery and the re-noising marginals are in test_sims_oracle.py."""

from __future__ import annotations

import numpy as np
import pytest

import texfusion_rt.sims as sims_mod
from texfusion_rt.cameras import orbit_camera
from texfusion_rt.errors import ConfigError
from texfusion_rt.gbuffer import ViewBuffers
from texfusion_rt.oracle import (
    NullDenoiser,
    OracleDenoiser,
    WriteTracker,
    quad_buffers,
    random_view_buffers,
    smooth_field,
)
from texfusion_rt.schedule import alphas_cumprod, ddim_coefficients, ddim_schedule, schedule_from_timesteps
from texfusion_rt.sims import sims

from conftest import SD2_SCHEDULER as SD2

AB = alphas_cumprod(SD2)
TEX = (64, 64)
C = 4


def _views(n=6, coverage=0.5, shared=0.0, seed=0, size=(64, 64)):
    rng = np.random.default_rng(seed)
    cams = [orbit_camera(45.0 * k, 30.0, 40.0) for k in range(n)]
    bufs = {c: random_view_buffers(TEX, size, rng, coverage=coverage, shared_fraction=shared, camera=c) for c in cams}
    return cams, bufs


def _z_T(seed=0):
    return np.random.default_rng(seed).standard_normal(TEX + (C,)).astype(np.float32)


def test_quality_decides_not_order():
    """Eq. 4: a texel seen by two views takes the value of the view with the higher Q, whichever
    comes first; a single 1-step schedule with tau = 0 makes the expected values exact."""
    cam_a, cam_b = orbit_camera(0, 30, 40), orbit_camera(90, 30, 40)
    base = quad_buffers((4, 4))
    texel = np.arange(16)

    def mk(cam, jac):
        return ViewBuffers(**{**base.__dict__, "camera": cam, "jacobian": np.full((4, 4), jac, np.float32),
                                       "pix_texel": texel, "pix": texel})

    bufs = {cam_a: mk(cam_a, 1.0), cam_b: mk(cam_b, 2.0)}  # A has Q = -1 > Q_B = -2

    sched = schedule_from_timesteps(AB, [700, 500])
    coef = ddim_coefficients(sched.abar[1], sched.abar[0], eta=0.0)

    class PerView:
        """Returns the epsilon that makes the DDIM output exactly the view's constant."""

        def observe_view(self, buf):
            self.v = 0.3 if buf.camera == cam_a else -0.6

        def __call__(self, x, t, depth, prompts):
            k = coef.prev_x0 * coef.x0_eps + coef.prev_eps
            return ((self.v - coef.prev_x0 * coef.x0_x * x) / k).astype(np.float32)

    z_T = np.full((4, 4, C), 0.2, np.float32)
    expect_a = 0.3
    for order in ([cam_a, cam_b], [cam_b, cam_a]):
        res = sims(PerView(), z_T, [order], bufs.__getitem__, sched, np.random.default_rng(0), eta=0.0, tau=0.0)
        np.testing.assert_allclose(res.texture, expect_a, rtol=1e-5)


def test_oracle_point_mass_recovers_mu_and_views_agree():
    cams, bufs = _views(shared=0.1)
    mu = smooth_field(TEX, C, np.random.default_rng(4))
    sched = ddim_schedule(AB, steps=20)
    res = sims(OracleDenoiser(mu, 0.0, AB), _z_T(), [cams] * sched.steps, bufs.__getitem__, sched,
               np.random.default_rng(1), eta=1.0, tau=0.5)
    seen = res.x0_seen.reshape(-1)
    assert seen.sum() > 0.8 * TEX[0] * TEX[1]
    err = np.abs(res.x0_texture.reshape(-1, C)[seen] - mu.reshape(-1, C)[seen])
    assert err.max() <= 1e-3
    assert np.all(res.x0_texture.reshape(-1, C)[~seen] == 0)
    # Per-view x0 predictions agree on pixels that map to the same texel (and equal mu there).
    for n, buf in enumerate(res.views):
        vals = res.x0_views[n].reshape(C, -1)[:, buf.pix]
        np.testing.assert_allclose(vals.T, mu.reshape(-1, C)[buf.pix_texel], atol=1e-3)


@pytest.mark.parametrize("renoise", ["fresh", "shared"])
def test_oracle_gaussian_prior_marginal(renoise):
    """Re-noising marginals in miniature: standardized texture at the last level over single-pixel texels."""
    cams, bufs = _views(n=6, coverage=0.5)
    s = 0.5
    mu = smooth_field(TEX, C, np.random.default_rng(4))
    sched = ddim_schedule(AB)
    track = WriteTracker(TEX[0] * TEX[1])
    res = sims(OracleDenoiser(mu, s, AB), _z_T(2), [cams] * sched.steps, bufs.__getitem__, sched,
               np.random.default_rng(3), eta=1.0, tau=1.0, renoise=renoise, callback=track)
    a0 = sched.abar[0]
    zs = (res.texture.reshape(-1, C) - np.sqrt(a0) * mu.reshape(-1, C)) / np.sqrt(a0 * s * s + 1 - a0)
    stds = {k: zs[track.clean & (track.writes == k)].std() for k in (1, 2, 3)}
    if renoise == "fresh":
        assert abs(zs[track.clean].mean()) < 0.05
        assert abs(zs[track.clean].std() - 1) < 0.05
        assert all(abs(v - 1) < 0.05 for v in stds.values()), stds
    else:  # the paper's shared eps_i: fine for 1-2 writes, inflated for 3 (scalar theory ~1.18)
        assert abs(stds[1] - 1) < 0.05 and abs(stds[2] - 1) < 0.05, stds
        assert 1.10 < stds[3] < 1.26, stds


def _marginal_ratios(renoise, monkeypatch=None, steps=None):
    """Null data distribution: pooled over steps and views, variance of composed texels that were
    re-noised (visited earlier in the step) and of unvisited ones, each over 1 - alpha_i."""
    cams, bufs = _views(n=6, coverage=0.5)
    sched = ddim_schedule(AB, steps=steps or 50)
    acc = {"re": [0.0, 0], "un": [0.0, 0]}

    def cb(ev):
        v = 1.0 - sched.abar[ev.level]
        for key, sel in (("re", ev.renoised), ("un", ~ev.renoised)):
            vals = ev.z_in[sel]
            acc[key][0] += float(np.sum(vals.astype(np.float64) ** 2) / v)
            acc[key][1] += vals.size

    sims(NullDenoiser(AB), _z_T(5), [cams] * sched.steps, bufs.__getitem__, sched, np.random.default_rng(6),
         eta=1.0, tau=1.0, renoise=renoise, callback=cb)
    return acc["re"][0] / acc["re"][1], acc["un"][0] / acc["un"][1]


def test_marginals_visited_equal_unvisited():
    """Re-noised marginals: with the null distribution, re-noised texels have the variance of unvisited
    ones at the same step, within 2 % (both equal 1 - alpha_i)."""
    re, un = _marginal_ratios("fresh")
    assert abs(re / un - 1) < 0.02 and abs(re - 1) < 0.02 and abs(un - 1) < 0.02


def test_marginals_catch_the_papers_ratio(monkeypatch):
    """The check is sharp: the paper's printed sqrt(alpha_{i-1}/alpha_i) fails it."""

    def paper(abar_i, abar_prev):
        return float(np.sqrt(abar_prev / abar_i)), float(np.sqrt(1 - abar_i / abar_prev))

    monkeypatch.setattr(sims_mod, "renoise_coefficients", paper)
    re, un = _marginal_ratios("fresh", steps=20)
    assert abs(re / un - 1) > 0.05


def test_determinism_and_prefetch_independence():
    cams, bufs = _views(n=4, shared=0.1)
    mu = smooth_field(TEX, C, np.random.default_rng(4))
    sched = ddim_schedule(AB, steps=8)

    def run(seed, prefetch):
        return sims(OracleDenoiser(mu, 0.5, AB), _z_T(), [cams] * sched.steps, bufs.__getitem__, sched,
                    np.random.default_rng(seed), eta=1.0, tau=0.5, prefetch=prefetch)

    a, b, c = run(9, 24), run(9, 0), run(10, 24)
    assert a.texture.tobytes() == b.texture.tobytes()
    assert a.x0_views.tobytes() == b.x0_views.tobytes()
    assert not np.array_equal(a.texture, c.texture)
    assert not np.array_equal(a.x0_views, c.x0_views)


def test_events_prompts_and_jittered_plans():
    """A different camera set every step (round-1 style): one event per camera-step, view
    prompts carry the label, buffers are asked for each camera once."""
    rng = np.random.default_rng(0)
    sched = ddim_schedule(AB, steps=4)
    plan = [[orbit_camera(rng.uniform(0, 360), rng.uniform(-10, 70), 40.0) for _ in range(3)] for _ in range(4)]
    calls = []

    def source(cam):
        calls.append(cam)
        return random_view_buffers(TEX, (32, 32), np.random.default_rng(len(calls)), camera=cam)

    seen_prompts = []

    class Spy(NullDenoiser):
        def __call__(self, x, t, depth, prompts):
            seen_prompts.extend(prompts)
            assert x.shape == (1, C, 32, 32) and depth.shape == (1, 1, 32, 32)
            return super().__call__(x, t, depth, prompts)

    events = []
    res = sims(Spy(AB), _z_T(), plan, source, sched, np.random.default_rng(1), prompt="a cat",
               callback=events.append, round_label=2)
    assert len(events) == 12 and {e.round for e in events} == {2}
    assert [e.level for e in events[::3]] == [4, 3, 2, 1]
    assert len(calls) == 12 and set(calls) == {c for cams in plan for c in cams}
    assert seen_prompts[0] == f"a cat, {plan[0][0].label} view"
    assert res.x0_views.shape == (3, C, 32, 32) and res.cameras == plan[-1]
    st = res.stats
    assert st.camera_steps == 12 and st.denoiser_calls == 12 and len(st.camera_step_s) == 12
    assert all(s >= 0 for s in st.camera_step_s) and st.denoise_s > 0 and st.wait_s >= 0
    assert st.total_s >= st.denoise_s + st.wait_s and st.critical_s >= sum(st.camera_step_s) * 0.999


class Record(NullDenoiser):
    """A null denoiser that keeps each view's input latent image, (C, h*w), in call order."""

    def __init__(self, abar):
        super().__init__(abar)
        self.xs = []

    def __call__(self, x, t, depth, prompts):
        self.xs.append(x[0].reshape(C, -1).copy())
        return super().__call__(x, t, depth, prompts)


def test_a_view_that_joins_later_starts_from_the_lead_views_carried_background():
    """background="carry": a view slot that first appears at step 1 renders the background view 0
    carried into step 1 (the lead-view head, ``rounds.lead_steps``); where both views miss the
    mesh they show the same values, which a view present from step 0 (its own fresh background)
    does not."""
    cams, bufs = _views(n=2, coverage=0.4)
    sched = ddim_schedule(AB, steps=2)
    both_bg = (~bufs[cams[0]].hit.reshape(-1)) & (~bufs[cams[1]].hit.reshape(-1))
    assert both_bg.sum() > 20

    def step1_views(plan):
        den = Record(AB)
        sims(den, _z_T(), plan, bufs.__getitem__, sched, np.random.default_rng(3), background="carry")
        return den.xs[-2], den.xs[-1]  # view 0 and view 1 of step 1

    lead, joined = step1_views([cams[:1], cams])
    np.testing.assert_array_equal(joined[:, both_bg], lead[:, both_bg])
    own0, own1 = step1_views([cams, cams])
    assert not np.allclose(own1[:, both_bg], own0[:, both_bg])


def test_lead_background_every_view_renders_the_lead_views_carried_image():
    """background="lead": from step 1 on, every view shows at its background pixels the image view
    0 carried into the step, so where two views both miss the mesh they show the same values at
    every step after the first; under "carry" each view shows its own carried image there."""
    cams, bufs = _views(n=3, coverage=0.4)
    steps = 3
    sched = ddim_schedule(AB, steps=steps)
    bg = [~bufs[c].hit.reshape(-1) for c in cams]

    def inputs(mode):
        den = Record(AB)
        sims(den, _z_T(), [cams] * steps, bufs.__getitem__, sched, np.random.default_rng(3), background=mode)
        assert len(den.xs) == steps * len(cams)
        return [den.xs[s * len(cams):(s + 1) * len(cams)] for s in range(steps)]

    lead, carry = inputs("lead"), inputs("carry")
    for n in (1, 2):
        shared = bg[0] & bg[n]
        assert shared.sum() > 20
        assert not np.allclose(lead[0][n][:, shared], lead[0][0][:, shared])  # first step: own draws
        for s in range(1, steps):
            np.testing.assert_array_equal(lead[s][n][:, shared], lead[s][0][:, shared])
            assert not np.allclose(carry[s][n][:, shared], carry[s][0][:, shared])
        # The lead's image moves from step to step (its own DDIM steps), the others follow it.
        assert not np.allclose(lead[2][n][:, shared], lead[1][n][:, shared])


def test_contract_errors():
    """Inconsistent arguments from the calling code are bugs (ValueError with a traceback); a
    project error raised by the buffer source passes through unchanged."""
    cams, bufs = _views(n=2)
    sched = ddim_schedule(AB, steps=3)
    den = NullDenoiser(AB)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="renoise"):
        sims(den, _z_T(), [cams] * 3, bufs.__getitem__, sched, rng, renoise="twice")
    with pytest.raises(ValueError, match="camera sets"):
        sims(den, _z_T(), [cams] * 2, bufs.__getitem__, sched, rng)
    with pytest.raises(ValueError, match="tex_shape"):
        sims(den, np.zeros((32, 32, C), np.float32), [cams] * 3, bufs.__getitem__, sched, rng)
    with pytest.raises(ValueError, match="background"):
        sims(den, _z_T(), [cams] * 3, bufs.__getitem__, sched, rng, background="white")
    with pytest.raises(ValueError, match="background_latent"):
        sims(den, _z_T(), [cams] * 3, bufs.__getitem__, sched, rng, background="latent")
    for bad in (dict(renoise="twice"), dict(background="latent")):
        with pytest.raises(ValueError) as info:
            sims(den, _z_T(), [cams] * 3, bufs.__getitem__, sched, rng, **bad)
        assert not isinstance(info.value, ConfigError)

    def broken(cam):
        raise ConfigError("mesh.ply: broken buffers")

    with pytest.raises(ConfigError, match="broken buffers"):
        sims(den, _z_T(), [cams] * 3, broken, sched, rng)
