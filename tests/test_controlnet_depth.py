"""The ControlNet-depth backbone (paper 4.3) reads depth as ControlNet does: at image resolution.

Depth is cast at the image resolution (VAE scale factor x the latent views) by the same rule as
the latent-resolution map (supersampling, normalization), inside the geometry buffers that the
worker thread computes ahead of SIMS, and the ControlNet gets it as its cond image directly.
Guess mode scales the ControlNet residuals as diffusers' ``ControlNetModel(guess_mode=True)``
does (checked against it on the tiny model, rebuilt in torch from its seed, to 1e-5), and
``guidance.controlnet_scale`` multiplies them.
"""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from conftest import REPO
from texfusion_rt.cameras import object_cameras
from texfusion_rt.errors import ConfigError
from texfusion_rt.models import load_model

CONTROLNET = REPO / "models" / "tiny-sd15-controlnet-depth"


@pytest.fixture(scope="module")
def cnet_model():
    return load_model(CONTROLNET, provider="cpu", threads=2)


@pytest.fixture(scope="module")
def bunny(prepared):
    from texfusion_rt.texsize import round_layout

    m = prepared("bunny.ply")
    return m, round_layout(m, resolution=16)


def test_depth_image_is_the_depth_map_cast_at_image_resolution(bunny):
    """Image-resolution depth = the latent-resolution rule applied at 8x the resolution (not the
    latent map upsampled: it has detail inside every 8 x 8 block)."""
    from texfusion_rt.raycast import RayCaster

    m, lay = bunny
    plain = RayCaster.from_mesh(m)
    caster = RayCaster.from_mesh(m, depth_scale=8)
    for cam in object_cameras(lay.fov1_deg)[:3]:
        buf = caster.buffers(cam, lay.tex_shape1, 16)
        ref = plain.buffers(cam, lay.tex_shape1, 16)
        assert ref.depth_image is None
        np.testing.assert_array_equal(buf.depth, ref.depth)  # the latent map is unchanged
        assert buf.depth_image.shape == (128, 128) and buf.depth_image.dtype == np.float32
        full = plain.buffers(cam, lay.tex_shape1, 128).depth  # refined hits at 128 x 128
        np.testing.assert_allclose(buf.depth_image, full, atol=1e-4)
        assert buf.depth_image.min() == -1.0 and 0.9 < buf.depth_image.max() <= 1.0
        blocks = buf.depth_image.reshape(16, 8, 16, 8)
        spread = blocks.max(axis=(1, 3)) - blocks.min(axis=(1, 3))
        assert (spread[buf.hit] > 1e-3).mean() > 0.5  # detail inside most object blocks
    assert caster.with_depth(1).buffers(cam, lay.tex_shape1, 16).depth_image is None
    with pytest.raises(ValueError, match="positive integer"):
        RayCaster.from_mesh(m, depth_scale=0)


def test_sims_hands_the_denoiser_image_resolution_depth_cast_ahead(bunny):
    """SIMS passes the plan's depth; with an image-resolution caster it is the 128 x 128 map,
    computed on the worker thread with the rest of the view's buffers."""
    from texfusion_rt.oracle import NullDenoiser
    from texfusion_rt.raycast import RayCaster
    from texfusion_rt.schedule import alphas_cumprod, ddim_schedule
    from texfusion_rt.sims import sims

    m, lay = bunny
    caster = RayCaster.from_mesh(m, depth_scale=8)
    threads = []

    def buffers(cam):
        threads.append(threading.current_thread().name)
        return caster.buffers(cam, lay.tex_shape1, 16)

    abar = alphas_cumprod({"beta_start": 0.00085, "beta_end": 0.012, "beta_schedule": "scaled_linear"})
    null = NullDenoiser(abar)
    seen = []

    def denoiser(x, t, depth, prompts):
        seen.append(depth)
        return null(x, t, depth, prompts)

    cams = object_cameras(lay.fov1_deg)[:3]
    z_T = np.random.default_rng(0).standard_normal(tuple(lay.tex_shape1) + (4,), dtype=np.float32)
    sims(denoiser, z_T, [cams] * 2, buffers, ddim_schedule(abar, steps=2), np.random.default_rng(1), prefetch=4)
    assert len(seen) == 6 and all(d.shape == (1, 1, 128, 128) for d in seen)
    for n, cam in enumerate(cams):
        np.testing.assert_array_equal(seen[n][0, 0], caster.depth_map(cam, 128))
    assert threads and all(name.startswith("sims-ahead") for name in threads)


def _cnet_reference(model, x, ctx, t, cond, residual_scale):
    """eps of the ControlNet + UNet graphs with the ControlNet residuals scaled as given."""
    feeds = {"sample": x, "timestep": np.full(len(x), t, np.int64), "encoder_hidden_states": ctx}
    res = model.graphs["controlnet"].run(dict(feeds, controlnet_cond=cond))
    for name, r, s in zip(model.graphs["controlnet"].outputs, res, residual_scale):
        feeds[name] = r * np.float32(s)
    return model.graphs["unet"].run(feeds)[0]


def test_controlnet_reads_image_resolution_depth_as_given(cnet_model, monkeypatch):
    m = cnet_model
    rng = np.random.default_rng(3)
    x = rng.standard_normal((1, 4, 8, 8), dtype=np.float32)
    yy, xx = np.mgrid[0:64, 0:64] / 63.0
    depth = np.clip(np.sin(7 * xx) * np.cos(5 * yy), -1, 1).astype(np.float32)[None, None]  # detail below 8 px
    graph = m.graphs["controlnet"]
    run, conds = graph.run, []
    monkeypatch.setattr(graph, "run", lambda feeds: conds.append(feeds["controlnet_cond"]) or run(feeds))
    den = m.make_denoiser("normal", w_joint=1.0)  # weight 1 on the conditional branch: eps = its output
    eps = den(x, 500, depth, ["a vase"])
    cond = np.ascontiguousarray(np.broadcast_to((depth + 1) / 2, (1, 3, 64, 64)), np.float32)
    np.testing.assert_array_equal(conds[-1], np.concatenate([cond, cond]))  # both branches see depth
    ref = _cnet_reference(m, x, m.encode_text(["a vase"]), 500, cond, np.ones(7))
    np.testing.assert_allclose(eps, ref, atol=2e-5)
    # latent-resolution depth (8 x 8) is still read, nearest-upsampled
    low = depth[:, :, 4::8, 4::8]
    den(x, 500, low, ["a vase"])
    up = np.repeat(np.repeat(np.repeat((low + 1) / 2, 8, 2), 8, 3), 3, 1)
    np.testing.assert_array_equal(conds[-1], np.concatenate([up, up]))
    with pytest.raises(ConfigError, match=r"expected \(1, 1, 8, 8\) or \(1, 1, 64, 64\)"):
        den(x, 500, depth[:, :, :32, :32], ["a vase"])


@pytest.mark.parametrize("mode,scale", [("guess", 1.0), ("guess", 0.6), ("normal", 0.6)])
def test_residuals_match_diffusers_controlnet_guess_mode(cnet_model, monkeypatch, mode, scale):
    """The residuals the UNet receives equal diffusers' ``ControlNetModel(..., conditioning_scale,
    guess_mode)`` on the torch original, to 1e-5; guess mode's unconditional branch gets zeros."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("diffusers")
    from texfusion_rt.export.sd2_depth import build_random

    m = cnet_model
    src = json.loads((CONTROLNET / "manifest.json").read_text())["exporter"]["source"]
    cnet = build_random(src["arch"], tiny=True, seed=src["seed"]).controlnet
    rng = np.random.default_rng(4)
    x = rng.standard_normal((2, 4, 8, 8), dtype=np.float32)
    depth = rng.uniform(-1, 1, (2, 1, 64, 64)).astype(np.float32)
    prompts = ["a red fox", "a red fox, side view"]
    fed = {}
    unet = m.graphs["unet"]
    run = unet.run
    monkeypatch.setattr(unet, "run", lambda feeds: fed.update(feeds) or run(feeds))
    den = m.make_denoiser(mode, w_joint=5.0, controlnet_scale=scale)
    assert den.guess_mode == (mode == "guess")
    den(x, 640, depth, prompts)

    cond = np.ascontiguousarray(np.broadcast_to((depth + 1) / 2, (2, 3, 64, 64)), np.float32)
    branches = [m.encode_text([""] * 2), m.encode_text(prompts)]  # branch order: uncond, conditional
    names = m.graphs["controlnet"].outputs
    for b, ctx in enumerate(branches):
        rows = slice(2 * b, 2 * b + 2)
        with torch.no_grad():
            down, mid = cnet(torch.from_numpy(x), torch.tensor([640, 640]), encoder_hidden_states=torch.from_numpy(ctx),
                             controlnet_cond=torch.from_numpy(cond), conditioning_scale=scale,
                             guess_mode=mode == "guess", return_dict=False)
        ref = [r.numpy() for r in (*down, mid)]
        assert len(ref) == len(names) == 7
        for name, r in zip(names, ref):
            got = fed[name][rows]
            if mode == "guess" and b == 0:
                assert not got.any(), name  # no control without depth
            else:
                np.testing.assert_allclose(got, r, atol=1e-5, rtol=0, err_msg=name)
    ramp = np.logspace(-1, 0, 7) if mode == "guess" else np.ones(7)
    np.testing.assert_allclose(den.residual_scales(7), scale * ramp, rtol=1e-6)


def test_controlnet_scale_setting(bunny, cnet_model, monkeypatch):
    """guidance.controlnet_scale is a setting (default 1), reaches the denoiser, and a texture
    run with the ControlNet model hands it image-resolution depth."""
    from texfusion_rt.config import load_config
    from texfusion_rt.models.model import Denoiser
    from texfusion_rt.pipeline import texture_mesh

    assert load_config().guidance.controlnet_scale == 1.0
    with pytest.raises(ConfigError, match="guidance.controlnet_scale"):
        load_config(None, ["guidance.controlnet_scale=-1"])
    calls = []
    call = Denoiser.__call__

    def spy(self, x, t, depth, prompts):
        calls.append((self.controlnet_scale, x.shape, depth.shape))
        return call(self, x, t, depth, prompts)

    monkeypatch.setattr(Denoiser, "__call__", spy)
    cfg = load_config(None, ["rounds.steps=1", "rounds.round2_steps=1", "rounds.resolution=16",
                             "colorfield.iterations=2", "bake.texture_size=64", "guidance.controlnet_scale=0.5"])
    texture_mesh(bunny[0], "a red vase", cnet_model, config=cfg, seed=0)
    assert calls and all(c == (0.5, (1, 4, 16, 16), (1, 1, 128, 128)) for c in calls)
