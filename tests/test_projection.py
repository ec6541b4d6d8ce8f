"""Render / inverse-render properties (the paper's R and R^-1) on real buffers, and that SIMS
runs exactly these functions on its critical path."""

from __future__ import annotations

import numpy as np
import pytest

import texfusion_rt.sims as sims_mod
from texfusion_rt.cameras import object_cameras
from texfusion_rt.oracle import NullDenoiser, random_view_buffers
from texfusion_rt.projection import hit_pixels, inverse_render_mean, plan_view, render, texel_mean
from texfusion_rt.raycast import RayCaster
from texfusion_rt.schedule import alphas_cumprod, ddim_schedule
from texfusion_rt.texsize import round_layout

C = 4


@pytest.fixture(scope="module")
def bunny_plans(prepared):
    """Views of bunny at round 1's texture size (about one texel per pixel) and, last, one view
    with a coarse 24 x 24 texture (many pixels per texel)."""
    m = prepared("bunny.ply")
    layout = round_layout(m)
    rc = RayCaster.from_mesh(m)
    cams = object_cameras(layout.fov1_deg)
    plans = [plan_view(rc.buffers(c, layout.tex_shape1, 64)) for c in cams]
    return plans + [plan_view(rc.buffers(cams[0], (24, 24), 64))]


def _background(plan, rng):
    return rng.standard_normal((C, plan.background.size)).astype(np.float32)


def test_constant_texture_splats_and_gathers_back(bunny_plans):
    """Render a constant texture, inverse-render the image: the constant comes back on every
    texel the view sees, every hit pixel shows it, the background is what was given."""
    plan = bunny_plans[1]
    z = np.full((plan.texels.size, C), 0.37, np.float32)
    bg = _background(plan, np.random.default_rng(0))
    x = render(plan, z, bg)
    assert x.shape == (C, plan.buf.height * plan.buf.width) and x.dtype == np.float32
    assert np.all(x[:, plan.buf.pix] == np.float32(0.37))
    assert np.array_equal(x[:, plan.background], bg)
    back = inverse_render_mean(plan, x)
    assert back.shape == (plan.texels.size, C) and back.dtype == np.float32
    np.testing.assert_allclose(back, 0.37, rtol=1e-6)
    assert plan.count.sum() == plan.buf.n_hit == int(plan.buf.hit.sum())


def test_inverse_render_of_a_render_returns_the_texels(bunny_plans):
    rng = np.random.default_rng(0)
    for plan in bunny_plans:
        H, W = plan.buf.tex_shape
        tex = rng.standard_normal((H * W, C)).astype(np.float32)
        x = render(plan, tex[plan.texels], _background(plan, rng))
        assert np.array_equal(x[:, plan.buf.pix].T, tex[plan.buf.pix_texel])  # nearest texel, exact
        np.testing.assert_allclose(inverse_render_mean(plan, x), tex[plan.texels], atol=1e-6)


def test_inverse_render_is_the_per_texel_mean_of_its_pixels(bunny_plans):
    """R^-1 of an arbitrary image against a float64 bincount mean over the pixels of each texel;
    background pixels are never read."""
    rng = np.random.default_rng(1)
    plan = bunny_plans[-1]
    buf = plan.buf
    x = rng.standard_normal((C, buf.height * buf.width)).astype(np.float32)
    got = inverse_render_mean(plan, x)
    _, inverse = np.unique(buf.pix_texel, return_inverse=True)
    count = np.bincount(inverse)
    assert (count > 1).any()  # some texels are shared by several pixels
    ref = np.stack([np.bincount(inverse, weights=x[c, buf.pix].astype(np.float64)) for c in range(C)], -1)
    np.testing.assert_allclose(got, ref / count[:, None], rtol=1e-5, atol=1e-6)
    x[:, plan.background] = np.nan
    np.testing.assert_array_equal(inverse_render_mean(plan, x), got)


def test_plan_matches_the_buffers(bunny_plans):
    """The plan's arrays against brute force on the buffers: texels, pixel grouping, M_{i,n},
    Q_{i,n} (per-texel max of -J) and the background pixels."""
    for plan in bunny_plans:
        buf = plan.buf
        assert np.array_equal(plan.texels, np.unique(buf.pix_texel))
        assert np.array_equal(plan.texels[plan.inverse], buf.pix_texel)
        assert np.array_equal(np.sort(plan.pix_sorted), buf.pix)
        texel_of = buf.texel.reshape(-1)[plan.pix_sorted]
        ends = plan.starts + plan.count[:, 0].astype(np.int64)
        for j in range(0, plan.texels.size, 97):
            assert np.all(texel_of[plan.starts[j]:ends[j]] == plan.texels[j])
        H, W = buf.tex_shape
        q = np.full(H * W, -np.inf, np.float32)
        np.maximum.at(q, buf.pix_texel, -buf.jacobian.reshape(-1)[buf.pix])
        assert np.array_equal(plan.quality, q[plan.texels])
        assert np.array_equal(plan.count[:, 0], np.bincount(buf.pix_texel, minlength=H * W)[plan.texels])
        assert np.array_equal(plan.background, np.flatnonzero(~buf.hit.reshape(-1)))


def test_render_needs_a_background_when_pixels_miss(bunny_plans):
    plan = bunny_plans[0]
    with pytest.raises(ValueError, match="miss the mesh"):
        render(plan, np.zeros((plan.texels.size, C), np.float32), None)


def test_inverse_render_is_gather_then_texel_mean(bunny_plans):
    rng = np.random.default_rng(5)
    for plan in bunny_plans[:3]:
        x = rng.standard_normal((C, plan.buf.height * plan.buf.width)).astype(np.float32)
        hits = hit_pixels(plan, x)
        assert hits.shape == (C, plan.buf.pix.size)
        np.testing.assert_array_equal(texel_mean(plan, hits), inverse_render_mean(plan, x))


def test_sims_runs_these_functions(monkeypatch):
    """One R and one R^-1: every camera-step of SIMS renders once through
    :func:`projection.render` and inverse-renders through :func:`projection.inverse_render_mean`'s
    two halves (:func:`projection.hit_pixels`, then :func:`projection.texel_mean`)."""
    calls = {"render": 0, "inverse": 0}

    def spy(name, fn):
        def wrapped(*args):
            calls[name] += 1
            return fn(*args)
        return wrapped

    monkeypatch.setattr(sims_mod, "render", spy("render", render))
    monkeypatch.setattr(sims_mod, "texel_mean", spy("inverse", texel_mean))
    ab = alphas_cumprod({"num_train_timesteps": 1000, "beta_start": 0.00085, "beta_end": 0.012,
                         "beta_schedule": "scaled_linear"})
    sched = ddim_schedule(ab, steps=3)
    tex = (32, 32)
    rng = np.random.default_rng(0)
    cams = object_cameras(40.0)[:2]
    bufs = {c: random_view_buffers(tex, (16, 16), rng, coverage=0.5, camera=c) for c in cams}
    z_T = rng.standard_normal(tex + (C,)).astype(np.float32)
    res = sims_mod.sims(NullDenoiser(ab), z_T, [cams] * 3, bufs.__getitem__, sched, np.random.default_rng(1))
    assert res.stats.camera_steps == 6
    assert calls["render"] == 6
    assert calls["inverse"] == 6 + 2  # z'_{i-1,n} every camera-step, the x0 means in the last step
