"""Render / inverse-render properties (the paper's R and R^-1) on real buffers, and that SIMS
runs exactly these functions on its critical path."""

from __future__ import annotations

import numpy as np
import pytest

import texfusion_rt.sims as sims_mod
from texfusion_rt.cameras import object_cameras
from texfusion_rt.oracle import NullDenoiser, random_view_buffers
from texfusion_rt.projection import (footprint_plan, footprint_values, hit_pixels, inverse_render_mean, plan_view, render,
                                     texel_mean)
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


@pytest.fixture(scope="module")
def bunny_footprints(prepared):
    """Three of bunny's round-1 views at 16 x 16 pixels (the toy model's latent size, several
    texels per pixel) and, last, the first of them on a coarse 8 x 8 texture (several pixels per
    texel), each as (plan, buffers at 1x, buffers at 3x the resolution)."""
    m = prepared("bunny.ply")
    layout = round_layout(m, resolution=16)
    rc = RayCaster.from_mesh(m)
    cams = object_cameras(layout.fov1_deg)
    out = []
    for cam, tex in [(cams[0], layout.tex_shape1), (cams[1], layout.tex_shape1), (cams[2], layout.tex_shape1),
                     (cams[0], (8, 8))]:
        plan = plan_view(rc.buffers(cam, tex, 16))
        out.append((plan, rc.buffers(cam, tex, 16, depth=None), rc.buffers(cam, tex, 48, depth=None)))
    return out


def test_footprint_at_one_ray_per_pixel_is_the_nearest_texel_write(bunny_footprints):
    """s = 1: the footprint plan writes the texels the pixel centers show, with the same quality;
    a texel one pixel shows takes that pixel's value (texel_mean), one several pixels show takes
    one of theirs."""
    rng = np.random.default_rng(0)
    for plan, same, _ in bunny_footprints:
        fp = footprint_plan(plan, same)
        assert np.array_equal(fp.texels, plan.texels)
        np.testing.assert_array_equal(fp.pixels, plan.count[:, 0].astype(np.int64))
        np.testing.assert_array_equal(fp.quality, plan.quality)
        hits = rng.standard_normal((C, plan.pix_sorted.size)).astype(np.float32)
        got, mean = footprint_values(fp, hits), texel_mean(plan, hits)
        one = fp.pixels == 1
        assert one.any()
        np.testing.assert_allclose(got[one], mean[one], rtol=1e-6)
        group = np.searchsorted(plan.starts, fp.source, side="right") - 1  # the texel group of the source
        assert np.array_equal(group, np.arange(fp.texels.size))
    assert (fp.pixels > 1).mean() > 0.3  # the coarse texture: many texels under several pixels


def test_footprint_rays_inside_the_hit_pixels_give_the_same_plan(prepared, bunny_footprints):
    """The rounds cast a footprint's rays inside the view's hit pixels only (``within``): the
    buffers agree with the full cast on every ray cast, and the footprint plan is the same."""
    m = prepared("bunny.ply")
    rc = RayCaster.from_mesh(m)
    for plan, _, fine in bunny_footprints:
        within = np.repeat(np.repeat(plan.buf.hit, 3, axis=0), 3, axis=1)
        part = rc.buffers(plan.buf.camera, plan.buf.tex_shape, 48, depth=None, within=within)
        assert not part.hit[~within].any() and within.sum() < 0.5 * within.size
        for name in ("hit", "texel", "jacobian", "xyz"):
            np.testing.assert_array_equal(getattr(part, name)[within], getattr(fine, name)[within])
        a, b = footprint_plan(plan, fine), footprint_plan(plan, part)
        for name in ("texels", "source", "pixels", "quality"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    with pytest.raises(ValueError, match="within"):
        rc.buffers(plan.buf.camera, plan.buf.tex_shape, 48, within=within)


def test_footprint_covers_the_texels_between_pixel_centers(bunny_footprints):
    """s = 3: every texel the view reads is written, with more than twice as many besides (at
    this texel density a pixel center shows under half of the texels its pixel covers); each
    texel takes the value of one pixel that covers it, the pixel's own center texel that pixel's
    value when no other pixel shows it."""
    rng = np.random.default_rng(1)
    for plan, _, fine in bunny_footprints[:-1]:
        fp = footprint_plan(plan, fine)
        assert np.isin(plan.texels, fp.texels).all()
        assert fp.texels.size > 2 * plan.texels.size
        assert (fp.pixels >= 1).all() and (fp.pixels > 1).any()
        hits = rng.standard_normal((C, plan.pix_sorted.size)).astype(np.float32)
        got = footprint_values(fp, hits)
        assert got.shape == (fp.texels.size, C)
        # every value is one of the view's pixels, and the pixel covers the texel
        cover = np.zeros((fp.texels.size, plan.pix_sorted.size), bool)
        column = np.full(plan.buf.height * plan.buf.width, -1)
        column[plan.pix_sorted] = np.arange(plan.pix_sorted.size)
        r, c = np.divmod(fine.pix, fine.width)
        src = column[(r // 3) * plan.buf.width + c // 3]
        ok = src >= 0
        cover[np.searchsorted(fp.texels, fine.pix_texel[ok]), src[ok]] = True
        assert cover[np.arange(fp.texels.size), fp.source].all()
        np.testing.assert_array_equal(cover.sum(axis=1), fp.pixels)
        np.testing.assert_array_equal(got, hits[:, fp.source].T)
        alone = np.isin(fp.texels, plan.texels[plan.count[:, 0] == 1]) & (fp.pixels == 1)
        pos = np.searchsorted(plan.texels, fp.texels[alone])
        np.testing.assert_array_equal(got[alone], texel_mean(plan, hits)[pos])
    plan, _, _ = bunny_footprints[0]
    with pytest.raises(ValueError, match="odd multiple"):
        footprint_plan(plan, random_view_buffers(plan.buf.tex_shape, (32, 32), np.random.default_rng(2)))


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
