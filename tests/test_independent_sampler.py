"""The independent per-view sampler (the ablation baseline of ``rounds.sampler``) on a real
mesh: shapes, one batched denoiser call per step, determinism, parity with a hand-written numpy
DDIM loop on one view using the same noise draws, and the field oracle's answer recovered."""

from __future__ import annotations

import numpy as np
import pytest

from texfusion_rt.cameras import object_cameras
from texfusion_rt.errors import ConfigError
from texfusion_rt.oracle import FieldOracle, NullDenoiser, PlaneWaveField
from texfusion_rt.raycast import RayCaster
from texfusion_rt.rounds import (
    IndependentViews,
    RoundsConfig,
    TwoRounds,
    independent_rounds,
    round_schedules,
    run_rounds,
)
from texfusion_rt.schedule import alphas_cumprod
from texfusion_rt.sims import view_prompt
from texfusion_rt.texsize import round_layout

from conftest import SD2_SCHEDULER as SD2

AB = alphas_cumprod(SD2)
C = 4
PROMPT = "a monkey"


@pytest.fixture(scope="module")
def scene(request):
    mesh = request.getfixturevalue("prepared")("suzanne.ply")
    return mesh, round_layout(mesh), RayCaster.from_mesh(mesh)


class GaussianImageDenoiser:
    """Exact MMSE epsilon for a per-pixel prior x0 ~ N(m, s^2) whose mean depends on the depth
    and the prompt (so a call with the wrong view's depth or prompt gives other numbers):
    m[c] = (c + 1) / C * depth + 0.1 * (len(prompt) % 7). Batched over V views; counts calls."""

    s = 0.5

    def __init__(self):
        self.calls = []

    def mean(self, depth, prompts):
        off = np.array([0.1 * (len(p) % 7) for p in prompts])[:, None, None, None]
        scale = ((np.arange(C) + 1.0) / C)[None, :, None, None]
        return scale * np.asarray(depth, np.float64) + off  # (V, C, h, w)

    def __call__(self, x, t, depth, prompts):
        self.calls.append((x.shape, depth.shape, list(prompts)))
        ab = float(AB[int(t)])
        d = np.asarray(x, np.float64) - np.sqrt(ab) * self.mean(depth, prompts)
        return (np.sqrt(1.0 - ab) * d / (ab * self.s**2 + 1.0 - ab)).astype(np.float32)


def test_shapes_calls_and_prompts(scene):
    mesh, lay, rc = scene
    den = GaussianImageDenoiser()
    cfg = RoundsConfig(steps=4, sampler="independent")
    out = independent_rounds(den, mesh, PROMPT, AB, np.random.default_rng(0), cfg, raycaster=rc, layout=lay)
    s1, s2 = out.schedules
    assert (s1.steps, s2.steps) == (4, 1) and out.steps == 5
    assert out.x0_views.shape == (9, C, 64, 64) and out.x0_views.dtype == np.float32
    assert out.x0_round1.shape == out.round2_start.shape == (9, C, 64, 64)
    assert len(out.views) == 9 and all(b.tex_shape == lay.tex_shape2 for b in out.views)
    cams = object_cameras(lay.fov2_deg)
    assert [b.camera for b in out.views] == cams == out.cameras
    # steps1 + steps2 denoiser calls, each with all 9 views, their depth and view prompts
    assert len(den.calls) == 5
    for xs, ds, prompts in den.calls:
        assert xs == (9, C, 64, 64) and ds == (9, 1, 64, 64)
        assert prompts == [view_prompt(PROMPT, c) for c in cams]
    assert np.all(np.isfinite(out.x0_views))


def test_explicit_resolution(scene):
    mesh, lay, rc = scene
    out = independent_rounds(NullDenoiser(AB), mesh, PROMPT, AB, np.random.default_rng(0),
                             RoundsConfig(steps=2, resolution=32), raycaster=rc, layout=lay)
    assert out.x0_views.shape == (9, C, 32, 32) and out.views[0].height == 32


def test_same_seed_same_bytes(scene):
    mesh, lay, rc = scene
    cfg = RoundsConfig(steps=4)

    def run(seed):
        return independent_rounds(GaussianImageDenoiser(), mesh, PROMPT, AB, np.random.default_rng(seed), cfg,
                                  raycaster=rc, layout=lay)

    a, b, c = run(3), run(3), run(4)
    assert a.x0_views.tobytes() == b.x0_views.tobytes()
    assert a.round2_start.tobytes() == b.round2_start.tobytes()
    assert not np.array_equal(a.x0_views, c.x0_views)


def test_parity_with_plain_ddim_on_one_view(scene):
    """View 0 of the batched sampler equals a hand-written float64 DDIM loop (DDIM Eq. 12 with
    sigma of Eq. 16, tau on the noise term) fed the same noise draws, in the documented order."""
    mesh, lay, rc = scene
    cfg = RoundsConfig(steps=6, eta=1.0, tau1=0.5, tau2=0.3)
    den = GaussianImageDenoiser()
    out = independent_rounds(den, mesh, PROMPT, AB, np.random.default_rng(11), cfg, raycaster=rc, layout=lay)

    cam = object_cameras(lay.fov2_deg)[0]
    depth = rc.buffers(cam, lay.tex_shape2, 64).depth.astype(np.float64)[None, None]
    prompts = [view_prompt(PROMPT, cam)]
    ref = GaussianImageDenoiser()
    s1, s2 = round_schedules(AB, cfg)
    rng = np.random.default_rng(11)
    shape = (9, C, 64, 64)
    x = rng.standard_normal(shape, dtype=np.float32)[:1].astype(np.float64)

    def ddim(x, sched, tau):
        for i in range(sched.steps, 0, -1):
            a, ap = sched.abar[i], sched.abar[i - 1]
            eps = ref(x, int(sched.timesteps[i]), depth, prompts).astype(np.float64)
            x0 = (x - np.sqrt(1 - a) * eps) / np.sqrt(a)
            sig = cfg.eta * np.sqrt((1 - ap) / (1 - a)) * np.sqrt(1 - a / ap)
            x = np.sqrt(ap) * x0 + np.sqrt(1 - ap - sig**2) * eps
            if tau * sig > 0:
                x = x + tau * sig * rng.standard_normal(shape, dtype=np.float32)[:1]
        return x0

    x0_1 = ddim(x, s1, cfg.tau1)
    a2 = AB[cfg.round2_t]
    x = np.sqrt(a2) * x0_1 + np.sqrt(1 - a2) * rng.standard_normal(shape, dtype=np.float32)[:1]
    x0_2 = ddim(x, s2, cfg.tau2)
    np.testing.assert_allclose(out.x0_round1[:1], x0_1, atol=2e-4)
    np.testing.assert_allclose(out.x0_views[:1], x0_2, atol=2e-4)
    # the denoiser's answer is reached: x0 near its prior mean, within the prior's spread
    assert abs(float(np.mean(out.x0_views[:1] - den.mean(depth, prompts)))) < 0.1


def test_field_oracle_answer_in_every_view(scene):
    """With the point-mass field oracle (called per view, after observe_view) every view's
    round-2 x0 is the field at the texel its hit pixels show."""
    mesh, lay, rc = scene
    field = PlaneWaveField(C, np.random.default_rng(5))
    oracle = FieldOracle(field, 0.0, AB)
    out = independent_rounds(oracle, mesh, PROMPT, AB, np.random.default_rng(6), RoundsConfig(steps=4),
                             raycaster=rc, layout=lay)
    assert oracle.unet_calls == out.steps * 9
    mu2 = field.texture(lay.tex_shape2).reshape(-1, C)
    for n, buf in enumerate(out.views):
        got = out.x0_views[n].reshape(C, -1)[:, buf.pix].T
        assert np.abs(got - mu2[buf.pix_texel]).max() <= 1e-3


def test_run_rounds_dispatches_on_the_sampler(scene):
    mesh, lay, rc = scene
    a = run_rounds(NullDenoiser(AB), mesh, PROMPT, AB, np.random.default_rng(0),
                   RoundsConfig(steps=2, sampler="independent"), raycaster=rc, layout=lay)
    b = run_rounds(NullDenoiser(AB), mesh, PROMPT, AB, np.random.default_rng(0), RoundsConfig(steps=2),
                   raycaster=rc, layout=lay)
    assert isinstance(a, IndependentViews) and isinstance(b, TwoRounds)
    assert a.x0_views.shape == b.x0_views.shape and len(a.views) == len(b.views)
    with pytest.raises(ConfigError, match="rounds.sampler"):
        run_rounds(NullDenoiser(AB), mesh, PROMPT, AB, np.random.default_rng(0),
                   RoundsConfig(steps=2, sampler="parallel"), raycaster=rc, layout=lay)
