"""Geometry benchmarks: geometry buffers per view, and the UV atlas on a ~65k-face mesh.

    python bench/bench_geometry.py [--repeats N] [--skip-atlas]

Prints medians. Targets: buffers at 64x64 on bunny (Jacobian and depth included) <= 1 ms per
view; atlas for bunny subdivided once (65k faces) <= 3 s. The atlas lines compare xatlas's own
defaults (unbounded charts) with texfusion-rt's (charts bounded to 1/256 of the surface on large
meshes): time, time per face and utilization, the figures ``texfusion_rt/uv.py`` refers to.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from texfusion_rt.cameras import jitter_cameras, object_cameras
from texfusion_rt.mesh import load_mesh, normalize_transform, read_mesh
from texfusion_rt.raycast import RayCaster
from texfusion_rt.texsize import round_layout
from texfusion_rt.uv import DEFAULT_ATLAS, AtlasOptions, build_atlas

MESHES = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"


def bench_buffers(repeats: int) -> None:
    mesh = load_mesh(MESHES / "bunny.ply")
    layout = round_layout(mesh)
    caster = RayCaster.from_mesh(mesh)
    rng = np.random.default_rng(0)
    cams = jitter_cameras(object_cameras(layout.fov1_deg), rng)
    for c in cams:  # warm-up
        caster.buffers(c, layout.tex_shape1, 64)
    full, nodepth, raw = [], [], []
    eye, dirs = cams[0].pixel_rays(64, 64)
    for _ in range(repeats):
        for c in cams:
            t0 = time.perf_counter()
            caster.buffers(c, layout.tex_shape1, 64)
            full.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            caster.buffers(c, layout.tex_shape1, 64, depth=None)
            nodepth.append(time.perf_counter() - t0)
            e, d = c.pixel_rays(64, 64)
            t0 = time.perf_counter()
            caster.backend._scene.run(np.broadcast_to(e, (4096, 3)).astype(np.float32), d.reshape(-1, 3).astype(np.float32), output=1)
            raw.append(time.perf_counter() - t0)
    med = lambda x: 1e3 * float(np.median(x))  # noqa: E731
    print(f"bunny {mesh.n_faces} faces, latent texture {layout.size1}^2, 64x64 views, {len(full)} views")
    print(f"  geometry buffers, with depth    median {med(full):.3f} ms/view  (target <= 1 ms)")
    print(f"  geometry buffers, without depth median {med(nodepth):.3f} ms/view")
    print(f"  raw embreex 4096 rays           median {med(raw):.3f} ms  (buffers / raw = {med(full) / med(raw):.1f}x)")


def bench_atlas() -> None:
    import trimesh

    raw = read_mesh(MESHES / "bunny.ply")
    T = normalize_transform(raw.vertices)  # the pipeline gives xatlas normalized meshes
    v, f = trimesh.remesh.subdivide(raw.vertices @ T[:3, :3].T + T[:3, 3], raw.faces)
    print(f"atlas: bunny subdivided once, {len(f)} faces")
    for label, opts in (
        ("xatlas defaults", AtlasOptions(max_iterations=1, resolution=0, padding=0, bilinear=True,
                                         max_chart_area_fraction=None)),
        ("texfusion-rt default", DEFAULT_ATLAS),
    ):
        t0 = time.perf_counter()
        _, _, _, util = build_atlas(v, f, opts)
        dt = time.perf_counter() - t0
        print(f"  {label:22s} {dt:6.2f} s  ({1e3 * dt / len(f):.4f} ms/face)  utilization {util:.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--skip-atlas", action="store_true")
    args = ap.parse_args()
    bench_buffers(args.repeats)
    if not args.skip_atlas:
        bench_atlas()


if __name__ == "__main__":
    main()
