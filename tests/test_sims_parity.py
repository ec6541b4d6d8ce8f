"""DDIM parity. One full-frame camera on a quad whose texels map 1:1 onto latent
pixels makes SIMS plain DDIM; its final latents must equal a loop over diffusers' DDIMScheduler
driving the same denoiser, to <= 1e-5, with eta = 0 and with eta > 0 and the same noise.

Tolerance: 1e-5 relative to the latents' scale, ``max|ours - ref| <= 1e-5 * max(1, max|ref|)``.
With the numpy stand-in the latents stay O(1) and this is 1e-5 absolute. The tiny random-weight
UNet drives latents to tens, where one float32 ulp is several 1e-6: the two loops differ only by
rounding (op order, float64 vs float32 alphas) amplified along 20-50 steps. A per-step check
(both sides stepping from the same state) must agree to 1e-6 relative. bench/bench_sims_parity.py
prints the deviations and latent scales these tolerances leave room for.
"""

from __future__ import annotations


import numpy as np
import pytest

from texfusion_rt.models import load_model
from texfusion_rt.oracle import quad_buffers
from texfusion_rt.projection import plan_view
from texfusion_rt.schedule import alphas_cumprod, ddim_schedule, schedule_from_timesteps
from texfusion_rt.sims import draw_view_noise, run_seed, sims

from conftest import MODEL as TINY
from conftest import SD2_SCHEDULER as SD2

torch = pytest.importorskip("torch")
diffusers = pytest.importorskip("diffusers")

SIZE = (16, 16)
C = 4


class NumpyEps:
    """A deterministic nonlinear stand-in for a UNet that keeps latents O(1): it predicts a bounded
    x0 guess (channel mixing, a spatial shift, depth) and returns the epsilon that implies it."""

    def __init__(self):
        r = np.random.default_rng(123)
        self.m = r.standard_normal((C, C)).astype(np.float32) * 0.5
        self.ab = alphas_cumprod(SD2)
        self.prompts = []

    def __call__(self, x, t, depth, prompts):
        self.prompts.extend(prompts)
        ab = self.ab[int(t)]
        mix = np.einsum("ij,bjhw->bihw", self.m, x)
        guess = np.tanh(mix + 0.3 * np.roll(x, 1, axis=-1) + 0.05 * depth)
        return ((x - np.sqrt(ab) * guess) / np.sqrt(1.0 - ab)).astype(np.float32)


def _tiny_unet():
    return load_model(TINY).make_denoiser(guidance="joint", w_joint=5.0)


def _diffusers_loop(eps_fn, x_T, sched, steps_t_prev, eta, noises):
    """x_T (1, C, h, w); steps_t_prev: list of (t, t_prev or None for diffusers' own stride)."""
    x = torch.from_numpy(x_T.copy())
    depth = np.zeros((1, 1) + SIZE, np.float32)
    last = None
    for k, (t, t_prev) in enumerate(steps_t_prev):
        if t_prev is not None:
            sched.num_inference_steps = 1000 // (t - t_prev)
            assert t - 1000 // sched.num_inference_steps == t_prev
        e = torch.from_numpy(eps_fn(x.numpy(), int(t), depth, ["a prompt"]))
        kw = {"variance_noise": torch.from_numpy(noises[k][None])} if eta > 0 else {}
        last = sched.step(e, int(t), x, eta=eta, **kw)
        x = last.prev_sample
    return x.numpy(), last.pred_original_sample.numpy()


def _sims_quad(eps_fn, x_T, schedule, eta, seed):
    buf = quad_buffers(SIZE)
    z_T = x_T[0].transpose(1, 2, 0)  # (h, w, C): texel (row, col) = pixel (row, col)
    res = sims(
        eps_fn, z_T, [[buf.camera]] * schedule.steps, lambda cam: buf, schedule, np.random.default_rng(seed),
        prompt="a prompt", eta=eta, tau=1.0, view_prompts=False, prefetch=2,
    )
    return res


def _injected_noise(seed, schedule):
    """SIMS's own draws on the full-frame quad (:func:`draw_view_noise` owns the contract): the
    run seed from the run's generator, then per step s view 0's varepsilon_{s,0} on the image."""
    base = run_seed(np.random.default_rng(seed))
    plan = plan_view(quad_buffers(SIZE))
    n = SIZE[0] * SIZE[1]
    draws = [draw_view_noise(base, s, 0, plan, texels=n, channels=C, renoise="shared", ddim=True)
             for s in range(schedule.steps)]
    images = []
    for d in draws:  # varepsilon on the image: the quad's hit pixels are all of its pixels
        image = np.zeros((C, SIZE[0] * SIZE[1]), np.float32)
        image[:, plan.pix_sorted] = d.ddim
        images.append(image.reshape((C,) + SIZE))
    return images


def _scheduler():
    return diffusers.DDIMScheduler(**SD2, clip_sample=False, set_alpha_to_one=False, steps_offset=1)


@pytest.mark.parametrize("eta", [0.0, 0.7])
@pytest.mark.parametrize("unet", ["numpy", "tiny"])
def test_parity_with_diffusers_own_schedule(eta, unet):
    eps_fn = NumpyEps() if unet == "numpy" else _tiny_unet()
    sched = _scheduler()
    sched.set_timesteps(20)
    ab = alphas_cumprod(SD2)
    schedule = schedule_from_timesteps(ab, sched.timesteps.numpy(), final_abar=float(sched.final_alpha_cumprod))
    x_T = np.random.default_rng(7).standard_normal((1, C) + SIZE).astype(np.float32)
    res = _sims_quad(eps_fn, x_T, schedule, eta, seed=11)
    noises = _injected_noise(11, schedule)
    ref, ref_x0 = _diffusers_loop(eps_fn, x_T, sched, [(t, None) for t in sched.timesteps.numpy()], eta, noises)
    mine = res.texture.transpose(2, 0, 1)[None]
    assert np.max(np.abs(mine - ref)) <= 1e-5 * max(1.0, np.abs(ref).max())
    assert np.max(np.abs(res.x0_views - ref_x0)) <= 1e-5 * max(1.0, np.abs(ref_x0).max())
    np.testing.assert_array_equal(res.x0_seen, np.ones(SIZE, bool))


@pytest.mark.parametrize("eta", [0.0, 1.0])
@pytest.mark.parametrize("unet", ["numpy", "tiny"])
def test_parity_on_truncated_paper_schedule(eta, unet):
    """The default 50-step schedule inside (300, 1000): SIMS vs diffusers stepping the same levels."""
    eps_fn = NumpyEps() if unet == "numpy" else _tiny_unet()
    ab = alphas_cumprod(SD2)
    schedule = ddim_schedule(ab)
    sched = _scheduler()
    sched.set_timesteps(50)
    ts = schedule.timesteps
    pairs = [(int(ts[i]), int(ts[i - 1])) for i in range(schedule.steps, 0, -1)]
    x_T = np.random.default_rng(3).standard_normal((1, C) + SIZE).astype(np.float32)
    res = _sims_quad(eps_fn, x_T, schedule, eta, seed=5)
    ref, ref_x0 = _diffusers_loop(eps_fn, x_T, sched, pairs, eta, _injected_noise(5, schedule))
    if unet == "numpy":
        assert np.max(np.abs(ref)) < 5  # O(1) latents: the tolerance is absolute here
    scale = max(1.0, float(np.abs(ref).max()))
    assert np.max(np.abs(res.texture.transpose(2, 0, 1)[None] - ref)) <= 1e-5 * scale
    assert np.max(np.abs(res.x0_views - ref_x0)) <= 1e-5 * max(1.0, float(np.abs(ref_x0).max()))


@pytest.mark.parametrize("eta", [0.0, 1.0])
def test_per_step_parity_tiny_unet(eta):
    """Every step of the paper's truncated schedule with the tiny UNet: SIMS (a 1-step schedule on
    the quad) and diffusers step from the same state; each element agrees to 1e-6 of
    max(1, |value|), i.e. a few float32 ulps (|x| reaches ~60 with random weights)."""
    den = _tiny_unet()
    ab = alphas_cumprod(SD2)
    full = ddim_schedule(ab)
    sched = _scheduler()
    sched.set_timesteps(50)
    x = np.random.default_rng(3).standard_normal((1, C) + SIZE).astype(np.float32)
    worst = 0.0
    for k, i in enumerate(range(full.steps, 0, -1)):
        t, t_prev = int(full.timesteps[i]), int(full.timesteps[i - 1])
        one = schedule_from_timesteps(ab, [t, t_prev])
        res = _sims_quad(den, x, one, eta, seed=100 + k)
        ref, _ = _diffusers_loop(den, x, sched, [(t, t_prev)], eta, _injected_noise(100 + k, one))
        d = np.abs(res.texture.transpose(2, 0, 1)[None] - ref) / np.maximum(1.0, np.abs(ref))
        worst = max(worst, float(d.max()))
        x = ref
    assert worst <= 1e-6, worst


def test_parity_fails_with_wrong_noise():
    """The comparison is sharp: a different seed for the injected noise breaks it."""
    eps_fn = NumpyEps()
    sched = _scheduler()
    sched.set_timesteps(10)
    schedule = schedule_from_timesteps(
        alphas_cumprod(SD2), sched.timesteps.numpy(), final_abar=float(sched.final_alpha_cumprod)
    )
    x_T = np.random.default_rng(7).standard_normal((1, C) + SIZE).astype(np.float32)
    res = _sims_quad(eps_fn, x_T, schedule, 1.0, seed=11)
    ref, _ = _diffusers_loop(eps_fn, x_T, sched, [(t, None) for t in sched.timesteps.numpy()], 1.0,
                             _injected_noise(12, schedule))
    assert np.max(np.abs(res.texture.transpose(2, 0, 1)[None] - ref)) > 1e-2
