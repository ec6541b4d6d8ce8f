"""DDIM parity, measured: how far SIMS on the full-frame quad is from diffusers' DDIMScheduler
loop, and the latent scale that sets the tolerance of ``tests/test_sims_parity.py``.

    python bench/bench_sims_parity.py

Runs the parity test's own loops (its numpy stand-in and the bundled tiny random-weight UNet,
diffusers' 20-step schedule and the paper's truncated 50-step one, eta 0 and > 0) and prints
max|ours - ref|, max|ref| and their ratio; then the worst per-step deviation (both sides stepping
from the same state) relative to max(1, |value|). Needs torch and diffusers.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

import test_sims_parity as parity  # noqa: E402  (the test's loops, not a copy of them)
from texfusion_rt.schedule import alphas_cumprod, ddim_schedule, schedule_from_timesteps  # noqa: E402


def whole_runs() -> None:
    ab = alphas_cumprod(parity.SD2)
    print("run                              unet    eta   max|ours-ref|   max|ref|   ratio")
    for unet in ("numpy", "tiny"):
        eps_fn = parity.NumpyEps() if unet == "numpy" else parity._tiny_unet()
        for label, eta in (("diffusers 20 steps", 0.0), ("diffusers 20 steps", 0.7),
                           ("paper 50 steps in (300, 1000)", 0.0), ("paper 50 steps in (300, 1000)", 1.0)):
            sched = parity._scheduler()
            if label.startswith("diffusers"):
                sched.set_timesteps(20)
                schedule = schedule_from_timesteps(ab, sched.timesteps.numpy(),
                                                   final_abar=float(sched.final_alpha_cumprod))
                pairs = [(t, None) for t in sched.timesteps.numpy()]
                x_T, seed = np.random.default_rng(7).standard_normal((1, parity.C) + parity.SIZE), 11
            else:
                sched.set_timesteps(50)
                schedule = ddim_schedule(ab)
                ts = schedule.timesteps
                pairs = [(int(ts[i]), int(ts[i - 1])) for i in range(schedule.steps, 0, -1)]
                x_T, seed = np.random.default_rng(3).standard_normal((1, parity.C) + parity.SIZE), 5
            x_T = x_T.astype(np.float32)
            res = parity._sims_quad(eps_fn, x_T, schedule, eta, seed)
            ref, _ = parity._diffusers_loop(eps_fn, x_T, sched, pairs, eta, parity._injected_noise(seed, schedule))
            d = float(np.abs(res.texture.transpose(2, 0, 1)[None] - ref).max())
            scale = float(np.abs(ref).max())
            print(f"{label:32s} {unet:6s} {eta:4.1f}   {d:13.2e}   {scale:8.2f}   {d / max(1.0, scale):.2e}")


def per_step() -> None:
    ab = alphas_cumprod(parity.SD2)
    full = ddim_schedule(ab)
    den = parity._tiny_unet()
    for eta in (0.0, 1.0):
        sched = parity._scheduler()
        sched.set_timesteps(50)
        x = np.random.default_rng(3).standard_normal((1, parity.C) + parity.SIZE).astype(np.float32)
        worst = 0.0
        for k, i in enumerate(range(full.steps, 0, -1)):
            t, t_prev = int(full.timesteps[i]), int(full.timesteps[i - 1])
            one = schedule_from_timesteps(ab, [t, t_prev])
            res = parity._sims_quad(den, x, one, eta, seed=100 + k)
            ref, _ = parity._diffusers_loop(den, x, sched, [(t, t_prev)], eta, parity._injected_noise(100 + k, one))
            d = np.abs(res.texture.transpose(2, 0, 1)[None] - ref) / np.maximum(1.0, np.abs(ref))
            worst = max(worst, float(d.max()))
            x = ref
        print(f"per step, tiny UNet, eta {eta:.1f}: worst |ours - ref| / max(1, |ref|) = {worst:.2e}")


if __name__ == "__main__":
    whole_runs()
    per_step()
