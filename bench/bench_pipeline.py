"""End-to-end benchmarks with the bundled tiny model.

    python bench/bench_pipeline.py [--mesh PATH] [--texture-size N] [--readme]

Default: the full default configuration on bunny (two rounds, 1026 UNet calls, colour field, bake
at 1024), printing the time of each stage and the peak RSS. ``--against KEY=VALUE ...`` runs the
defaults and then with those settings, in one process, and prints both per stage with their ratio
(``--against rounds.footprint1=1 rounds.footprint2=1``: what the footprint write-back costs). ``--texture-size 2048`` measures the
peak RSS at a 2048 output texture (target <= 3 GB). ``--readme`` times the README's main-job
command end to end in a subprocess (target <= 90 s on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MESHES = REPO.parent / "shared" / "meshes"
MODEL = REPO / "models" / "tiny-sd2-depth"


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_pipeline(mesh: Path, texture_size: int, overrides: list[str] = ()) -> dict:
    from texfusion_rt.config import load_config
    from texfusion_rt.pipeline import texture_mesh

    cfg = load_config(None, [f"bake.texture_size={texture_size}", *overrides])
    rss0 = peak_rss_mb()
    t0 = time.perf_counter()
    asset = texture_mesh(mesh, "a ceramic bunny with blue glaze", str(MODEL), config=cfg, seed=0)
    with tempfile.TemporaryDirectory() as d:
        asset.save(Path(d) / "out", cfg)
    total = time.perf_counter() - t0
    rep = asset.report
    print(f"{mesh.name}: texture {texture_size}, {rep['unet_calls']} UNet calls, latent textures "
          f"{rep['layout']['size1']}^2 -> {rep['layout']['size2']}^2, coverage {rep['texture_coverage']:.1%}")
    for stage, secs in rep["timings_s"].items():
        print(f"  {stage:14s} {secs:8.2f} s")
    print(f"  wall (incl. write) {total:.2f} s; peak RSS {peak_rss_mb():.0f} MB (before: {rss0:.0f} MB)")
    return {**rep["timings_s"], "wall": total}


def run_against(mesh: Path, texture_size: int, overrides: list[str]) -> None:
    print("defaults:")
    new = run_pipeline(mesh, texture_size)
    print(f"with {' '.join(overrides)}:")
    old = run_pipeline(mesh, texture_size, overrides)
    print(f"{'stage':14s} {'defaults':>9s} {'against':>9s} {'ratio':>6s}")
    for stage in new:
        if stage in old:
            print(f"{stage:14s} {new[stage]:8.2f}s {old[stage]:8.2f}s {new[stage] / max(old[stage], 1e-9):6.2f}")


def run_readme() -> None:
    with tempfile.TemporaryDirectory() as d:
        cmd = [sys.executable, "-m", "texfusion_rt.cli.main", "texture", "examples/vase.obj", "-p",
               "a blue ceramic vase with white flowers", "-m", "models/tiny-sd2-depth", "-o", str(Path(d) / "vase"), "-q"]
        t0 = time.perf_counter()
        subprocess.run(cmd, cwd=REPO, check=True)
        wall = time.perf_counter() - t0
        rep = json.loads((Path(d) / "vase.json").read_text())
    print(f"README main job (examples/vase.obj, defaults): {wall:.1f} s end to end (target <= 90 s); "
          f"{rep['unet_calls']} UNet calls")
    for stage, secs in rep["timings_s"].items():
        print(f"  {stage:14s} {secs:8.2f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", type=Path, default=MESHES / "bunny.ply")
    ap.add_argument("--texture-size", type=int, default=1024)
    ap.add_argument("--readme", action="store_true", help="time the README's main-job command instead")
    ap.add_argument("--against", nargs="+", metavar="KEY=VALUE", help="also run with these settings and compare")
    args = ap.parse_args()
    if args.readme:
        run_readme()
    elif args.against:
        run_against(args.mesh, args.texture_size, args.against)
    else:
        run_pipeline(args.mesh, args.texture_size)


if __name__ == "__main__":
    main()
