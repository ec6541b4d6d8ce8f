"""Threads per session when processes share the cores: onnxruntime's default against
``OMP_NUM_THREADS`` set to each process's share.

    python bench/bench_threads.py [--runs 3] [--steps 20] [--mesh bunny.ply] [--model DIR]

Textures one shared mesh ("a red object", the bundled toy model, ``--steps`` round-1 steps) in one
process alone, then in two processes at once (as two batch workers, or two test workers, run side
by side), each way at onnxruntime's default (a thread per physical core, spinning while it waits)
and with ``OMP_NUM_THREADS`` at the cores split between the processes, which the runtime's
sessions take where no thread count is asked for (:func:`texfusion_rt.models.default_threads`)
and numpy's BLAS follows. Prints the median seconds per run of each way, the ratio of the two
settings, and whether every run of one seed baked the same texture bytes. Figures only, no
assertions.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MESHES = REPO.parent / "shared" / "meshes"


def worker(args) -> None:
    """One process: ``--runs`` texture runs; prints 'seconds sha' per run."""
    from texfusion_rt.evaluation import texture_figures
    from texfusion_rt.mesh import load_mesh
    from texfusion_rt.models import load_model

    model = load_model(args.model)
    mesh = load_mesh(MESHES / args.mesh)
    for _ in range(args.runs):
        t0 = time.perf_counter()
        f = texture_figures(mesh, "a red object", model, seed=0, overrides=[f"rounds.steps={args.steps}"])
        sha = hashlib.sha256(f.asset.texture.tobytes()).hexdigest()[:16]
        print(f"{time.perf_counter() - t0:.3f} {sha}", flush=True)


def run_side_by_side(args, processes: int, omp: str | None) -> tuple[list[float], set[str]]:
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    if omp is not None:
        env["OMP_NUM_THREADS"] = omp
    cmd = [sys.executable, __file__, "--worker", "--runs", str(args.runs), "--steps", str(args.steps),
           "--mesh", args.mesh, "--model", str(args.model)]
    procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
             for _ in range(processes)]
    seconds, shas = [], set()
    for p in procs:
        out, _ = p.communicate()
        if p.returncode != 0:
            raise SystemExit(f"bench_threads: a worker failed (exit {p.returncode})")
        for line in out.split("\n"):
            if line.strip():
                s, sha = line.split()
                seconds.append(float(s))
                shas.add(sha)
    return seconds, shas


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3, help="texture runs per process (3)")
    ap.add_argument("--steps", type=int, default=20, help="round-1 DDIM steps (20)")
    ap.add_argument("--mesh", default="bunny.ply", help="a mesh of ../shared/meshes (bunny.ply)")
    ap.add_argument("--model", type=Path, default=REPO / "models" / "toy-sd2-depth")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args)
        return
    cores = os.cpu_count() or 1
    print(f"{args.mesh}, {args.model.name}, {args.steps} steps, {args.runs} runs per process, {cores} cores")
    shas = set()
    for processes in (1, 2):
        share = str(max(1, cores // processes))
        medians = {}
        for label, omp in (("onnxruntime's default", None), (f"OMP_NUM_THREADS={share}", share)):
            seconds, got = run_side_by_side(args, processes, omp)
            shas |= got
            medians[label] = statistics.median(seconds)
            print(f"  {processes} at once, {label:<22} median {medians[label]:6.2f} s a run "
                  f"({', '.join(f'{s:.1f}' for s in seconds)})")
        default, capped = medians.values()
        print(f"  {processes} at once: the capped runs take {capped / default:.2f} x the default's time")
    print(f"texture bytes: {'the same in every run' if len(shas) == 1 else f'{len(shas)} different'}")


if __name__ == "__main__":
    main()
