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

Usage: ``python bench/bench_colorfield.py [--repeats 3] [--size 512] [--set key=value ...]``.
"""

from __future__ import annotations

import argparse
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
from texfusion_rt.colorfield import ColorFieldConfig, fit_color_field  # noqa: E402
from texfusion_rt.raycast import RayCaster  # noqa: E402

MESH = ROOT.parent / "shared" / "meshes" / "bunny.ply"
TARGET_S = 10.0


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--size", type=int, default=512, help="view side in pixels")
    ap.add_argument("--query", type=int, default=1024, help="bake side: query N^2 points")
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
        err = field.query(held) - known_colour(held)
        psnr = 10 * np.log10(1.0 / float(np.mean(err.astype(np.float64) ** 2)))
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
    print(f"machine load average {os.getloadavg()[0]:.2f} at end")


if __name__ == "__main__":
    main()
