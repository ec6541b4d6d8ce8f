"""SIMS benchmarks and the re-noising marginals table (python bench/bench_sims.py [--only NAME ...]).

Sections (all by default):

- ``overhead``: SIMS critical-path time per camera-step with a null denoiser: 64x64 views,
  bunny's round-1 latent texture size (the texture-size rule of texsize.py), 18 jittered cameras per step,
  50 steps. Critical path = the sampler's own work per camera-step (compose, render, DDIM,
  inverse-render, aggregate), i.e. without the denoiser call and without waiting for the geometry
  worker. Measured twice: buffers precomputed (pure critical path) and live prefetch (the worker
  ray casts concurrently on the other core). Target: <= 0.5 ms median. Both for Algorithm 1's
  nearest-texel write and for the rounds' default footprint write (3 x 3 rays per pixel).
- ``calls``: denoiser (UNet) calls of the default two-round configuration, counted by running it
  with a counting null denoiser on bunny (object preset) and from the schedules (both presets).
- ``tiny``: full two-round SIMS wall time with the bundled tiny model at 32x32 and 64x64 latent
  views (needs ``texfusion_rt.models.load_model`` and models/tiny-sd2-depth).
- ``table``: the re-noising marginals check's standardized spread of the t = 300 texture by writes per texel in the
  last step, renoise shared vs fresh, on bunny and suzanne, nine fixed cameras and 18 jittered.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
MESHES = REPO.parent / "shared" / "meshes"
sys.path.insert(0, str(REPO))

from texfusion_rt.cameras import jitter_cameras, object_cameras  # noqa: E402
from texfusion_rt.mesh import load_mesh  # noqa: E402
from texfusion_rt.oracle import NullDenoiser, OracleDenoiser, WriteTracker, smooth_field  # noqa: E402
from texfusion_rt.raycast import RayCaster  # noqa: E402
from texfusion_rt.guidance import guidance_for  # noqa: E402
from texfusion_rt.rounds import RoundsConfig, footprint_source, round_schedules, texfusion_rounds  # noqa: E402
from texfusion_rt.schedule import alphas_cumprod, ddim_schedule  # noqa: E402
from texfusion_rt.sims import sims  # noqa: E402
from texfusion_rt.texsize import round_layout  # noqa: E402

SD2 = {"num_train_timesteps": 1000, "beta_start": 0.00085, "beta_end": 0.012, "beta_schedule": "scaled_linear"}
AB = alphas_cumprod(SD2)
_SCENES: dict = {}


def scene(name: str, resolution: int = 64):
    key = (name, resolution)
    if key not in _SCENES:
        m = _SCENES.get(name) or load_mesh(MESHES / name)
        _SCENES[name] = m
        _SCENES[key] = (m, round_layout(m, resolution=resolution), RayCaster.from_mesh(m))
    return _SCENES[key]


def bench_overhead() -> None:
    m, lay, rc = scene("bunny.ply")
    tex = lay.tex_shape1
    sched = ddim_schedule(AB)
    base = object_cameras(lay.fov1_deg)
    cam_rng = np.random.default_rng(0)
    plan = [jitter_cameras(base, cam_rng) for _ in range(sched.steps)]
    z_T = np.random.default_rng(1).standard_normal(tex + (4,)).astype(np.float32)
    t0 = time.perf_counter()
    cache = {c: rc.buffers(c, tex, 64) for cams in plan for c in cams}
    t_buf = (time.perf_counter() - t0) / len(cache)
    hits = np.mean([b.n_hit for b in cache.values()])
    print(f"[overhead] bunny round-1 texture {tex}, 64x64 views, {len(plan[0])} jittered cameras x "
          f"{sched.steps} steps; mean hit pixels per view {hits:.0f}; geometry buffers {t_buf * 1e3:.2f} ms/view")
    t0 = time.perf_counter()
    live_fine = footprint_source(rc, tex, 64, 3)
    fine = {c: live_fine(c, b) for c, b in cache.items()}
    print(f"[overhead] footprint buffers (3 x 3 rays per hit pixel, no depth) "
          f"{(time.perf_counter() - t0) / len(fine) * 1e3:.2f} ms/view")
    live = lambda c: rc.buffers(c, tex, 64)  # noqa: E731
    for write, pre, run in (("nearest-texel write", None, None),
                            ("footprint write 3x3", lambda c, b: fine[c], live_fine)):
        for label, source, footprint in (("precomputed buffers", cache.__getitem__, pre),
                                         ("live prefetch (ray casting on the worker)", live, run)):
            for rep in range(2):
                res = sims(NullDenoiser(AB), z_T, plan, source, sched, np.random.default_rng(2), tau=0.5, prefetch=24,
                           footprint=footprint)
                st = res.stats
            per = np.asarray(st.camera_step_s) * 1e3
            print(f"[overhead] {write}, {label}: critical path per camera-step median {np.median(per):.3f} ms, "
                  f"p90 {np.percentile(per, 90):.3f} ms, mean incl. per-step work {st.critical_s / st.camera_steps * 1e3:.3f} ms; "
                  f"total {st.total_s:.2f} s = denoise {st.denoise_s:.2f} + wait {st.wait_s:.2f} + sampler {st.critical_s:.2f}")


def bench_calls() -> None:
    for preset in ("object", "human"):
        s1, s2 = round_schedules(AB, RoundsConfig(preset=preset))
        n1 = 18 if preset == "object" else 24
        n2 = 9 if preset == "object" else 24
        print(f"[calls] {preset}: round 1 {s1.steps} steps x {n1} views = {s1.steps * n1}, round 2 "
              f"{s2.steps} steps (t {s2.timesteps[-1]} -> {s2.timesteps[0]}) x {n2} = {s2.steps * n2}; "
              f"total {s1.steps * n1 + s2.steps * n2} denoiser calls ({guidance_for(preset)['guidance']} guidance: "
              f"{2 if preset == 'object' else 3} UNet branches batched per call)")
    m, lay, rc = scene("bunny.ply")
    den = NullDenoiser(AB)
    t0 = time.perf_counter()
    out = texfusion_rounds(den, m, "a bunny", AB, np.random.default_rng(0), raycaster=rc, layout=lay)
    wall = time.perf_counter() - t0
    st1, st2 = out.round1.stats, out.round2.stats
    print(f"[calls] measured, bunny default two rounds with a null denoiser: {den.unet_calls} calls; textures "
          f"{lay.tex_shape1} -> {lay.tex_shape2}; wall {wall:.2f} s (round 1 {st1.total_s:.2f} s, wait on "
          f"geometry {st1.wait_s:.2f} s; round 2 {st2.total_s:.2f} s)")


def bench_tiny() -> None:
    tiny = REPO / "models" / "tiny-sd2-depth"
    try:
        from texfusion_rt.models import load_model
    except ImportError as err:
        print(f"[tiny] skipped: texfusion_rt.models.load_model not available ({err})")
        return
    if not (tiny / "manifest.json").exists():
        print(f"[tiny] skipped: {tiny} missing")
        return
    model = load_model(tiny)
    abar = alphas_cumprod(model.scheduler_config, source=str(tiny / "manifest.json"))
    for res in (32, 64):
        m, lay, rc = scene("bunny.ply", res)
        den = model.make_denoiser(**guidance_for("object"))
        calls0 = getattr(den, "unet_calls", 0)
        t0 = time.perf_counter()
        out = texfusion_rounds(den, m, "a ceramic bunny", abar, np.random.default_rng(0),
                               RoundsConfig(resolution=res), raycaster=rc, layout=lay)
        wall = time.perf_counter() - t0
        st1, st2 = out.round1.stats, out.round2.stats
        calls = getattr(den, "unet_calls", 0) - calls0
        print(f"[tiny] {res}x{res} latent views, bunny {lay.tex_shape1} -> {lay.tex_shape2}: full two-round SIMS "
              f"{wall:.1f} s, {calls} UNet calls; denoise {st1.denoise_s + st2.denoise_s:.1f} s "
              f"({(st1.denoise_s + st2.denoise_s) / (st1.denoiser_calls + st2.denoiser_calls) * 1e3:.2f} ms/call), "
              f"wait {st1.wait_s + st2.wait_s:.1f} s, sampler {st1.critical_s + st2.critical_s:.1f} s")


def bench_table() -> None:
    s = 0.5
    for name in ("bunny.ply", "suzanne.ply"):
        m, lay, rc = scene(name)
        tex = lay.tex_shape1
        base = object_cameras(lay.fov1_deg)
        sched = ddim_schedule(AB)
        mu = smooth_field(tex, 4, np.random.default_rng(1))
        cam_rng = np.random.default_rng(0)
        plans = {"9 fixed": [base] * sched.steps,
                 "18 jittered": [jitter_cameras(base, cam_rng) for _ in range(sched.steps)]}
        cache: dict = {}

        def source(c):
            if c not in cache:
                cache[c] = rc.buffers(c, tex, 64)
            return cache[c]

        for label, plan in plans.items():
            for mode in ("shared", "fresh"):
                cb = WriteTracker(tex[0] * tex[1])
                z_T = np.random.default_rng(2).standard_normal(tex + (4,)).astype(np.float32)
                res = sims(OracleDenoiser(mu, s, AB), z_T, plan, source, sched, np.random.default_rng(3),
                           eta=1.0, tau=1.0, renoise=mode, callback=cb)
                a0 = sched.abar[0]
                zs = (res.texture.reshape(-1, 4) - np.sqrt(a0) * mu.reshape(-1, 4)) / np.sqrt(a0 * s * s + 1 - a0)
                seen = res.x0_seen.reshape(-1)
                for crit, ok in (("visited every step, single-pixel writes", cb.clean & seen),
                                 ("single-pixel writes, any visits", cb.single & seen)):
                    if ok.sum() < 20:
                        continue
                    cells = []
                    for k in range(1, 6):
                        sel = ok & (cb.writes == k)
                        if sel.sum() >= 20:
                            cells.append(f"{k}: {zs[sel].std():.3f} (n={sel.sum()})")
                    print(f"[table] {name:11s} {label:11s} renoise={mode:6s} [{crit}] texels {ok.sum()}/{seen.sum()}: "
                          f"mean {zs[ok].mean():+.3f} std {zs[ok].std():.3f} | std by writes in last step: "
                          + ", ".join(cells))
                    if label == "9 fixed":
                        break


SECTIONS = {"overhead": bench_overhead, "calls": bench_calls, "tiny": bench_tiny, "table": bench_table}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", choices=sorted(SECTIONS), help="run only these sections")
    args = ap.parse_args()
    for name in args.only or list(SECTIONS):
        SECTIONS[name]()


if __name__ == "__main__":
    main()
