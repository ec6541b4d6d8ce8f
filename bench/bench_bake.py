"""Benchmark of the bake stage (texfusion_rt/bake.py) on the Stanford bunny with an xatlas atlas.

    python bench/bench_bake.py [--repeats N] [--sizes 1024,2048] [--memory-sizes 2048,4096]

Per texture size: UV rasterization at texel centers, "seen" test against the surface points of
9 camera views at 512 x 512 (the colour field's training points: the paper's object cameras,
ray cast with Embree here), and ``bake_texture`` = 3D hole fill + scatter + island padding
(16 texels) + background fill. The colour field query itself is not timed (a cheap stand-in
colour function is used). Each size runs in a fresh subprocess so that its peak RSS
(``resource.getrusage(RUSAGE_SELF).ru_maxrss``) is its own; RSS before the bake (mesh, atlas
and samples loaded) is printed beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
BUNNY = REPO.parent / "shared" / "meshes" / "bunny.ply"


def rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def current_rss_mib() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def prepare(atlas_path: Path) -> dict:
    """Bunny normalized to the unit cube, xatlas atlas, 9 views' hit points. Saved to an npz."""
    import trimesh
    import xatlas
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh

    from texfusion_rt.cameras import fit_fov, object_cameras

    m = trimesh.load(BUNNY, force="mesh", process=False)
    v = np.asarray(m.vertices, np.float64)
    v = (v - (v.min(0) + v.max(0)) / 2) / np.ptp(v, 0).max()
    f = np.asarray(m.faces, np.int64)
    t0 = time.perf_counter()
    vmap, faces, uv = xatlas.parametrize(v.astype(np.float32), f.astype(np.uint32))
    t_atlas = time.perf_counter() - t0
    cams = object_cameras(60.0)
    fov = fit_fov(v, cams)
    cams = object_cameras(fov)
    scene = rtcore_scene.EmbreeScene()
    TriangleMesh(scene, v.astype(np.float32), f.astype(np.int32))
    pts = []
    for cam in cams:
        eye, d = cam.pixel_rays(512, 512)
        d = d.reshape(-1, 3)
        hit = scene.run(np.broadcast_to(eye, d.shape).astype(np.float32), d.astype(np.float32), output=1)
        on = hit["primID"] >= 0
        pts.append(eye + d[on] * hit["tfar"][on, None].astype(np.float64))
    samples = np.concatenate(pts).astype(np.float32)
    np.savez(atlas_path, vertices=v[vmap], faces=faces.astype(np.int64), uv=uv, samples=samples)
    return {"faces": int(len(f)), "atlas_s": t_atlas, "samples": int(len(samples)), "fov": fov}


def colour(xyz: np.ndarray) -> np.ndarray:
    """Stand-in for the colour field: (k, 3) float32 smooth colours of surface points."""
    return (0.5 + 0.45 * np.sin(xyz * np.array([7.0, 9.0, 11.0], np.float32))).astype(np.float32)


def worker(size: int, atlas_path: Path, repeats: int) -> dict:
    from texfusion_rt import bake

    d = np.load(atlas_path)
    v, faces, uv, samples = d["vertices"], d["faces"], d["uv"], d["samples"]
    rss_before = current_rss_mib()
    times: dict[str, list[float]] = {"rasterize": [], "seen": [], "bake": [], "total": []}
    for _ in range(repeats):
        t0 = time.perf_counter()
        r = bake.rasterize_uv(v, faces, uv, (size, size))
        t1 = time.perf_counter()
        seen = bake.seen_by_samples(r.xyz, samples)
        t2 = time.perf_counter()
        col = colour(r.xyz)  # not timed: the colour field's query
        t3 = time.perf_counter()
        img = bake.bake_texture(r, col, seen=seen, pad_texels=16)
        t4 = time.perf_counter()
        times["rasterize"].append(t1 - t0)
        times["seen"].append(t2 - t1)
        times["bake"].append(t4 - t3)
        times["total"].append((t2 - t0) + (t4 - t3))
        assert np.all(np.isfinite(img))
        del r, seen, col, img
    return {
        "size": size,
        "median_s": {k: statistics.median(x) for k, x in times.items()},
        "repeats": repeats,
        "rss_before_mib": rss_before,
        "peak_rss_mib": rss_mib(),
    }


def run_worker(size: int, atlas_path: Path, repeats: int) -> dict:
    out = subprocess.run(
        [sys.executable, __file__, "--worker", str(size), "--atlas", str(atlas_path), "--repeats", str(repeats)],
        check=True,
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--sizes", default="1024,2048")
    ap.add_argument("--memory-sizes", default="2048,4096")
    ap.add_argument("--worker", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--atlas", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(worker(args.worker, args.atlas, args.repeats)))
        return
    if not BUNNY.exists():
        sys.exit(f"bench_bake: {BUNNY} not found")
    with tempfile.TemporaryDirectory() as tmp:
        atlas_path = Path(tmp) / "bunny_atlas.npz"
        info = prepare(atlas_path)
        print(
            f"bunny: {info['faces']} faces, xatlas {info['atlas_s']:.2f} s; "
            f"9 views 512x512 -> {info['samples']} surface samples (fov {info['fov']:.1f} deg)"
        )
        print(f"{'size':>6} {'rasterize':>10} {'seen':>8} {'fill+pad':>9} {'total':>8}   (median of N, seconds)")
        results = {}
        for s in [int(x) for x in args.sizes.split(",") if x]:
            res = run_worker(s, atlas_path, args.repeats)
            results[s] = res
            m = res["median_s"]
            print(
                f"{s:>6} {m['rasterize']:>10.3f} {m['seen']:>8.3f} {m['bake']:>9.3f} {m['total']:>8.3f}   N={res['repeats']}"
            )
        if 1024 in results and 2048 in results:
            ratio = results[2048]["median_s"]["total"] / results[1024]["median_s"]["total"]
            print(f"ratio total 2048/1024: {ratio:.2f} (texel count ratio 4)")
        print(f"{'size':>6} {'peak RSS MiB':>13} {'RSS before bake MiB':>20}")
        for s in [int(x) for x in args.memory_sizes.split(",") if x]:
            res = results.get(s) or run_worker(s, atlas_path, 1)
            extra = "" if s in results else f"   (one run: total {res['median_s']['total']:.2f} s)"
            print(f"{s:>6} {res['peak_rss_mib']:>13.0f} {res['rss_before_mib']:>20.0f}{extra}")


if __name__ == "__main__":
    main()
