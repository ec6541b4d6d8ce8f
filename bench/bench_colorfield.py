"""Benchmark of the colour field (paper 4.2.2): fit on 9 views at 512x512, then bake 1024^2 points.

Setup (not timed): ``../shared/meshes/bunny.ply`` normalized into the unit cube, the 9 cameras of
the ``object`` preset at 512x512 with a field of view narrowed until about 130k pixels per view
hit the mesh (round 2's narrower cameras), one ray per pixel (trimesh's Embree ray caster), and a
known smooth colour function painted on the hit points. Timed, each ``--repeats`` times:

- ``fit``: :func:`fit_color_field` with the default config (100 Adam iterations, including the
  one-off encoding of the ~1.2 M training points);
- ``query``: :meth:`ColorField.query` at 1024^2 surface points (ordered by face, like texel
  centers of a UV atlas).

Prints each run, the medians, their sum against the 10 s target, and the PSNR of the fitted
field against the known colour at held-out surface points (rays through the pixel corners of the
same cameras, so every held-out point is seen by a camera). Wall-clock and CPU times are both
printed: on a machine shared with other work, CPU time is the steadier figure.

With ``--ablations`` it then re-measures the figures behind the defaults of
:mod:`texfusion_rt.colorfield` (its module doc gives the reasons, this script the numbers): the
held-out PSNR of one fit (seed 0) of each alternative configuration on the same views, the cost
per element of the table gathers and ``bincount`` scatter-adds, the thin MLP products as one
(possibly threaded) BLAS call against the single-threaded row blocks the field uses, and 1 - SSIM
of a smooth 8x8 patch under pixel noise. Each line shows the figure as last quoted (9 views at
512x512, 100 iterations, a 2-core machine) beside the one measured now.

Usage: ``python bench/bench_colorfield.py [--repeats 3] [--size 512] [--query 1024] [--ablations]
[--set key=value ...]``.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from dataclasses import fields, replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from texfusion_rt.cameras import fit_fov, object_cameras  # noqa: E402
from texfusion_rt import colorfield  # noqa: E402  (private helpers, measured as the field runs them)
from texfusion_rt.colorfield import ColorFieldConfig, fit_color_field  # noqa: E402
from texfusion_rt.hashgrid import gather_rows  # noqa: E402
from texfusion_rt.raycast import RayCaster  # noqa: E402

MESH = ROOT.parent / "shared" / "meshes" / "bunny.ply"
TARGET_S = 10.0

# alternative configurations against the default, with the known-colour PSNR (dB) last quoted for
# each at 9 views of 512x512 and 100 iterations (re-measured with the silhouette margin, all rows)
ABLATIONS = (
    ("default: gradient term, weight 1", {}, 41.0),
    ("silhouette_margin=0 (every hit pixel, the paper)", dict(silhouette_margin=0), 40.7),
    ("structure=ssim, 8x8 windows, weight 0.2", dict(structure="ssim", patch=8, ssim_window=8,
                                                     perceptual_weight=0.2), 34.4),
    ("L2 only (perceptual_weight=0, uniform pixels)", dict(perceptual_weight=0.0), 44.5),
    ("log2_table=19 (twice the rows)", dict(log2_table=19), 41.3),
    ("layers=2", dict(layers=2), 41.6),
    ("hidden=32", dict(hidden=32), 38.5),
    ("batch=16384, 4x4 patches", dict(batch=16384), 43.0),
    ("batch=16384, 8x8 patches", dict(batch=16384, patch=8), 38.9),
    ("batch=16384, 32x32 patches", dict(batch=16384, patch=32), 29.7),
    ("batch=16384, uniform pixels (L2 only)", dict(batch=16384, perceptual_weight=0.0), 45.1),
)
QUOTED_NS_PER_ELEMENT = (10, 20)  # numpy gathers and bincount, one core
QUOTED_BLAS_SLOWDOWN = (5, 20)  # one threaded OpenBLAS call against single-threaded row blocks
QUOTED_SSIM_NOISE = 0.02  # 1 - SSIM of a smooth 8x8 patch at noise sigma 0.005


def known_colour(p: np.ndarray) -> np.ndarray:
    """A smooth colour function of position: (n, 3) float -> (n, 3) float32 in [0.15, 0.85]."""
    p = np.asarray(p, np.float64)
    r = 0.5 + 0.35 * np.sin(2 * np.pi * (1.3 * p[:, 0] + 0.4 * p[:, 1]) + 0.3)
    g = 0.5 + 0.35 * np.sin(2 * np.pi * (1.1 * p[:, 1] - 0.7 * p[:, 2]) + 1.1)
    b = 0.5 + 0.35 * np.cos(2 * np.pi * (0.9 * p[:, 2] + 0.8 * p[:, 0] - 0.5 * p[:, 1]))
    return np.stack([r, g, b], axis=-1).astype(np.float32)


def load_mesh():
    import trimesh

    mesh = trimesh.load(MESH, force="mesh")
    v = np.asarray(mesh.vertices, np.float64)
    v = v - (v.max(0) + v.min(0)) / 2
    v = v / (v.max(0) - v.min(0)).max()
    return trimesh.Trimesh(v, mesh.faces, process=False)


def cast_views(mesh, cameras, size: int, offset: float = 0.0):
    """Per camera: xyz (size, size, 3) float32 and mask (size, size) bool of the first hits."""
    caster = RayCaster(mesh.vertices, mesh.faces)
    off = None if offset == 0 else (offset, offset)
    views = [caster.surface_points(cam, size, off) for cam in cameras]
    return [v[0] for v in views], [v[1] for v in views]


def parse_set(items):
    known = {f.name: f.type for f in fields(ColorFieldConfig)}
    out = {}
    for item in items:
        key, _, value = item.partition("=")
        if key not in known:
            raise SystemExit(f"--set {item}: unknown key; expected one of {sorted(known)}")
        out[key] = float(value) if known[key] in (float, "float") else int(value)
    return out


def psnr_of(field, held: np.ndarray) -> float:
    err = field.query(held) - known_colour(held)
    return 10 * np.log10(1.0 / float(np.mean(err.astype(np.float64) ** 2)))


def _best_of(fn, repeats: int = 5) -> float:
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def ablations(xyz, rgb, mask, held, base: ColorFieldConfig) -> None:
    """Print the figures behind the colour field's defaults, re-measured (module doc)."""
    print("ablations: held-out PSNR of one fit (seed 0) per configuration; quoted -> measured")
    for name, over, quoted in ABLATIONS:
        config = replace(base, **over)
        t0 = time.perf_counter()
        field = fit_color_field(xyz, rgb, mask, config, np.random.default_rng(0))
        dt = time.perf_counter() - t0
        print(f"  {name:48s} {quoted:5.1f} -> {psnr_of(field, held):5.1f} dB  (fit {dt:.1f} s)")

    rng = np.random.default_rng(0)
    table = rng.random((base.levels * base.table_size, base.features), dtype=np.float32)
    n = 8 * base.levels * base.batch  # the corner rows of one batch
    rows = rng.integers(0, table.shape[0], n).astype(np.int32)
    weights = rng.random(n)
    t_gather = _best_of(lambda: gather_rows(table, rows))
    t_bincount = _best_of(lambda: np.bincount(rows, weights=weights, minlength=table.shape[0]))
    lo, hi = QUOTED_NS_PER_ELEMENT
    print(f"  ns per element, {n} elements: gather {1e9 * t_gather / n:.1f}, bincount "
          f"{1e9 * t_bincount / n:.1f} (quoted {lo}-{hi})")

    m, k, h = base.batch, base.levels * base.features, base.hidden
    x = rng.random((m, k), dtype=np.float32)
    w = rng.random((k, h), dtype=np.float32)
    dz = rng.random((m, h), dtype=np.float32)
    one = _best_of(lambda: (x @ w, x.T @ dz))
    blocked = _best_of(lambda: (colorfield._matmul(x, w), colorfield._matmul_tn(x, dz)))
    lo, hi = QUOTED_BLAS_SLOWDOWN
    print(f"  MLP products ({m}x{k} @ {k}x{h} and its weight gradient): one BLAS call {1e3 * one:.2f} ms, "
          f"row blocks {1e3 * blocked:.2f} ms, ratio {one / blocked:.1f}x (quoted {lo}-{hi}x on a loaded "
          f"2-core machine; about 1x where BLAS has the cores to itself)")

    ramp = np.linspace(0.0, 0.02, 8)
    patch = (0.5 + ramp[:, None] + ramp[None, :])[None, :, :, None].repeat(3, axis=3)
    noisy = patch + 0.005 * rng.standard_normal(patch.shape)
    d_ssim, _ = colorfield._ssim_loss(noisy, patch, np.ones(patch.shape[:3], bool), 8)
    print(f"  1 - SSIM of a smooth 8x8 patch (0.04 contrast) at noise sigma 0.005: {d_ssim:.3f} "
          f"(quoted {QUOTED_SSIM_NOISE})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--size", type=int, default=512, help="view side in pixels")
    ap.add_argument("--query", type=int, default=1024, help="bake side: query N^2 points")
    ap.add_argument("--ablations", action="store_true", help="re-measure the figures behind the defaults")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="ColorFieldConfig overrides")
    args = ap.parse_args()
    config = replace(ColorFieldConfig(), **parse_set(args.set))

    mesh = load_mesh()
    cams = object_cameras(40.0)
    fov = fit_fov(mesh.vertices, cams)
    # round 2 narrows the field of view; 0.8 x the fitted tangent gives ~130k hit pixels per view
    fov = float(np.degrees(2 * np.arctan(0.8 * np.tan(np.radians(fov) / 2))))
    cams = object_cameras(fov)
    t0 = time.perf_counter()
    xyz, mask = cast_views(mesh, cams, args.size)
    held_xyz, held_mask = cast_views(mesh, cams, args.size, offset=0.5)
    rgb = []
    for x, m in zip(xyz, mask):
        c = np.zeros(x.shape, np.float32)
        c[m] = known_colour(x[m])
        rgb.append(c)
    held = np.concatenate([x[m] for x, m in zip(held_xyz, held_mask)])
    n_q = args.query * args.query
    qpts, qface = mesh.sample(n_q, return_index=True, seed=7)
    qpts = qpts[np.argsort(qface, kind="stable")].astype(np.float32)
    n_fg = [int(m.sum()) for m in mask]
    print(f"setup: {len(cams)} views {args.size}x{args.size}, fov {fov:.1f} deg, foreground pixels per view "
          f"{min(n_fg)}..{max(n_fg)} (total {sum(n_fg)}), {len(held)} held-out points, "
          f"{n_q} query points, ray casting {time.perf_counter() - t0:.1f} s")
    print(f"config: {config}")
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at start")

    fit_w, fit_c, q_w, q_c, psnrs = [], [], [], [], []
    for r in range(args.repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        field = fit_color_field(xyz, rgb, mask, config, np.random.default_rng(r))
        w1, c1 = time.perf_counter(), time.process_time()
        field.query(qpts)
        w2, c2 = time.perf_counter(), time.process_time()
        psnr = psnr_of(field, held)
        fit_w.append(w1 - w0)
        fit_c.append(c1 - c0)
        q_w.append(w2 - w1)
        q_c.append(c2 - c1)
        psnrs.append(psnr)
        print(f"run {r}: fit {w1 - w0:.2f} s (cpu {c1 - c0:.2f}), query {w2 - w1:.2f} s (cpu {c2 - c1:.2f}), "
              f"loss {field.loss_history[0]:.4f} -> {field.loss_history[-1]:.4f}, held-out PSNR {psnr:.2f} dB")
    med = statistics.median
    total = med(fit_w) + med(q_w)
    print(f"median fit {med(fit_w):.2f} s (cpu {med(fit_c):.2f}), median query {med(q_w):.2f} s "
          f"(cpu {med(q_c):.2f}); total {total:.2f} s (cpu {med(fit_c) + med(q_c):.2f}) vs target "
          f"{TARGET_S:.0f} s: ratio {total / TARGET_S:.2f}")
    print(f"median held-out PSNR {med(psnrs):.2f} dB (min {min(psnrs):.2f}; target >= 30)")
    if args.ablations:
        ablations(xyz, rgb, mask, held, config)
    print(f"machine load average {os.getloadavg()[0]:.2f} at end")


if __name__ == "__main__":
    main()
