"""Throughput of ``texfusion-rt batch`` with the bundled toy model on this machine.

    python bench/bench_batch.py [--jobs 8] [--steps 10] [--texture-size 512] [--model DIR]

Runs the same jobs (the shared meshes, cycled, with the toy model's colour prompts) four ways,
each into a fresh folder: ``--workers 1``, ``--workers 2``, ``--batch 2``, ``--batch 4``; prints
meshes per hour and each as a ratio to ``--workers 1``. Then runs ``--workers 1`` again over its
finished folder (resume: every job skipped) and prints that run's time as a fraction of the
first. ``--steps`` lowers round 1's DDIM steps (the default config's 50) to keep the run short;
the figures say which steps they ran at. Figures only, no assertions.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MESHES = REPO.parent / "shared" / "meshes"
MESH_NAMES = ["bunny.ply", "suzanne.ply", "Duck.glb", "fuze.obj", "fandisk.obj", "rabbit.obj", "BoxTextured.glb"]
COLOURS = ["red", "green", "blue", "yellow", "purple", "orange", "cyan", "pink"]
MODES = (("--workers 1", {"workers": 1}), ("--workers 2", {"workers": 2}), ("--batch 2", {"batch": 2}),
         ("--batch 4", {"batch": 4}))


def write_jobs(folder: Path, n: int) -> Path:
    path = folder / "jobs.tsv"
    rows = [f"{MESHES / MESH_NAMES[i % len(MESH_NAMES)]}\ta {COLOURS[i % len(COLOURS)]} object\t{i}\n"
            for i in range(n)]
    path.write_text("mesh\tprompt\tseed\n" + "".join(rows))
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--jobs", type=int, default=8)
    ap.add_argument("--steps", type=int, default=10, help="round-1 DDIM steps (default config: 50)")
    ap.add_argument("--texture-size", type=int, default=512)
    ap.add_argument("--model", default=str(REPO / "models" / "toy-sd2-depth"))
    args = ap.parse_args()

    from texfusion_rt.batch import run_batch

    overrides = [f"rounds.steps={args.steps}", f"bake.texture_size={args.texture_size}"]
    print(f"{args.jobs} jobs over {len(MESH_NAMES)} shared meshes, model {Path(args.model).name}, "
          f"rounds.steps={args.steps}, texture {args.texture_size}, {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory() as tmp:
        jobs = write_jobs(Path(tmp), args.jobs)
        rates, first_out = {}, None
        for name, kw in MODES:
            out = Path(tmp) / name.strip("-").replace(" ", "")
            t0 = time.perf_counter()
            records = run_batch(jobs, out, model=args.model, overrides=overrides, **kw)
            wall = time.perf_counter() - t0
            ok = sum(r.status == "ok" for r in records)
            rates[name] = ok / wall * 3600
            first_out = first_out or (out, wall)
            base = rates["--workers 1"]
            print(f"  {name:12s} {wall:7.1f} s  {rates[name]:7.1f} meshes/h  x{rates[name] / base:.2f}  "
                  f"({ok}/{len(records)} ok)", flush=True)
        out, wall1 = first_out
        t0 = time.perf_counter()
        records = run_batch(jobs, out, model=args.model, overrides=overrides)
        again = time.perf_counter() - t0
        skipped = sum(r.status == "skipped" for r in records)
        print(f"  resume: second --workers 1 run over the finished folder {again:.2f} s = "
              f"{again / wall1:.4f} of the first ({skipped}/{len(records)} skipped)")


if __name__ == "__main__":
    sys.exit(main())
