"""What batching meshes buys: UNet latency per call against the views it carries, the UNet's share
of one run, and K meshes in lockstep against one.

    python bench/bench_unet_batch.py [--model DIR] [--steps N] [--calls N] [--ks 1,2,4]

With the bundled toy model (``models/toy-sd2-depth``, its own latent side and guidance) prints:
(1) the median wall time of one guided denoiser call carrying V = 1, 2, 4, 8 views (UNet batch
2V under two-branch guidance), per call and per view; (2) one run of examples/vase.obj (the
model's own rounds with ``rounds.steps=N``) through ``texture_mesh``: its stages and the share
of its wall time spent in denoiser calls (measured as a lockstep group of one, whose report has
``lockstep.denoiser_s``); (3) ``texture_mesh_group`` with K = 1, 2, 4 jobs (the vase with different
prompts and seeds): wall and CPU time (all threads), per job, and against K separate runs (K x
the K = 1 time), and the time spent in the group's denoiser calls.
Figures only; nothing here asserts on time.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from texfusion_rt.config import load_config  # noqa: E402
from texfusion_rt.lockstep import GroupJob, texture_mesh_group  # noqa: E402
from texfusion_rt.models import load_model  # noqa: E402
from texfusion_rt.pipeline import texture_mesh  # noqa: E402

VASE = REPO / "examples" / "vase.obj"
# lockstep jobs: one mesh, so K runs cost K times one run without lockstep; prompts and seeds differ
PROMPTS = ["a red vase", "a blue vase", "a green vase", "a yellow vase"]


def call_latency(model, views: int, calls: int) -> tuple[float, int]:
    """(median seconds of one guided denoiser call with ``views`` views after one warm-up, its
    guidance branches)."""
    g = load_config(None, []).guidance
    den = model.make_denoiser(guidance=g.mode or model.guidance or "joint", w_joint=g.w_joint, w_text=g.w_text)
    s = int(model.sample_size)
    rng = np.random.default_rng(0)
    x = rng.standard_normal((views, model.latent_channels, s, s), dtype=np.float32)
    depth = rng.uniform(-1, 1, (views, 1, s, s)).astype(np.float32)
    prompts = [f"a vase, view {n}" for n in range(views)]
    den(x, 500, depth, prompts)
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        den(x, 500, depth, prompts)
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), len(den.branches)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", type=Path, default=REPO / "models" / "toy-sd2-depth")
    ap.add_argument("--steps", type=int, default=10, help="rounds.steps of the runs (round 2 keeps the spacing)")
    ap.add_argument("--calls", type=int, default=7, help="calls per batch size (median)")
    ap.add_argument("--ks", default="1,2,4")
    args = ap.parse_args()
    model = load_model(args.model)
    print(f"model {args.model.name}: latents {model.latent_channels}x{model.sample_size}x{model.sample_size}, "
          f"provider {model.active_provider}")

    print("(1) one guided denoiser call, median of", args.calls)
    base = None
    for v in (1, 2, 4, 8):
        sec, k = call_latency(model, v, args.calls)
        base = base or sec
        print(f"    V={v} (UNet batch {k * v:2d}): {sec * 1e3:7.2f} ms/call, {sec / v * 1e3:7.2f} ms/view, "
              f"{base * v / sec:4.2f}x the views/s of V=1")

    cfg = load_config(None, [f"rounds.steps={args.steps}"])
    mesh, prompt = VASE, PROMPTS[0]
    t0 = time.perf_counter()
    alone = texture_mesh(mesh, prompt, model, config=cfg, seed=0)
    wall1 = time.perf_counter() - t0
    (one,) = texture_mesh_group([GroupJob(mesh, prompt, cfg, 0)], model)
    rep = one.report
    den_s, total = rep["lockstep"]["denoiser_s"], rep["timings_s"]["total"]
    print(f"(2) one run, {mesh.name}, rounds.steps={args.steps}: {alone.report['unet_calls']} UNet calls, "
          f"texture_mesh {wall1:.2f} s")
    print("    stages: " + ", ".join(f"{k} {v:.2f}" for k, v in alone.report["timings_s"].items()))
    print(f"    denoiser calls {den_s:.2f} s of {total:.2f} s = {den_s / total:.0%} of the run "
          f"({den_s / rep['timings_s']['sims']:.0%} of the sims stage; group of one)")

    print("(3) texture_mesh_group, K jobs in lockstep")
    first = None
    for k in [int(s) for s in args.ks.split(",")]:
        jobs = [GroupJob(VASE, PROMPTS[j % len(PROMPTS)], cfg, seed=j) for j in range(k)]
        t0, c0 = time.perf_counter(), time.process_time()
        out = texture_mesh_group(jobs, model)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        bad = [r for r in out if isinstance(r, Exception)]
        first = first or (wall, cpu)
        ok = [r for r in out if not isinstance(r, Exception)]
        den = sum(r.report["lockstep"]["denoiser_s"] for r in ok) / max(len(ok), 1)
        print(f"    K={k}: wall {wall:6.2f} s ({wall / k:5.2f} s/job, {wall / (k * first[0]):.2f} x K runs of K=1), "
              f"CPU {cpu:6.1f} s ({cpu / k:5.1f} s/job, {cpu / (k * first[1]):.2f} x); "
              f"{ok[0].report['unet_calls']} UNet calls of {k} views, {den:.2f} s in them"
              + (f"; {len(bad)} failed" if bad else ""))


if __name__ == "__main__":
    main()
