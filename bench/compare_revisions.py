"""One benchmark at two git revisions, measured in the same run (alternating, so that load on the
machine falls on both alike).

    python bench/compare_revisions.py OLD NEW [--rounds 2] -- bench/bench_sims.py --only overhead

Checks each revision out as a detached git worktree beside this checkout (so ``../shared`` resolves
as it does here), then runs the benchmark script with that worktree first on ``PYTHONPATH``,
``--rounds`` times per revision in the order OLD, NEW, OLD, NEW, ..., and prints every run's output
under a header naming the revision. The worktrees are removed afterwards.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _git(*args: str) -> str:
    return subprocess.run(["git", "-C", str(REPO), *args], check=True, capture_output=True, text=True).stdout.strip()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("old")
    ap.add_argument("new")
    ap.add_argument("--rounds", type=int, default=2)
    argv = sys.argv[1:]
    if "--" not in argv or argv.index("--") == len(argv) - 1:
        ap.error("name the benchmark after --: ... -- SCRIPT [ARGS ...] (SCRIPT relative to the repository)")
    cut = argv.index("--")
    args = ap.parse_args(argv[:cut])
    bench = argv[cut + 1:]
    trees = {}
    try:
        for label in (args.old, args.new):
            sha = _git("rev-parse", "--verify", f"{label}^{{commit}}")
            tree = REPO.parent / f".compare-{sha[:10]}"
            if not tree.exists():
                _git("worktree", "add", "--detach", str(tree), sha)
            trees[label] = (sha, tree)
        for r in range(args.rounds):
            for label, (sha, tree) in trees.items():
                env = dict(os.environ, PYTHONPATH=str(tree) + os.pathsep + os.environ.get("PYTHONPATH", ""))
                res = subprocess.run([sys.executable, str(tree / bench[0]), *bench[1:]], cwd=tree, env=env,
                                     capture_output=True, text=True)
                print(f"==== {label} ({sha[:10]}), round {r + 1}: exit {res.returncode}", flush=True)
                print(res.stdout.rstrip() or res.stderr.strip()[-2000:], flush=True)
    finally:
        for _, tree in trees.values():
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(tree)], capture_output=True)


if __name__ == "__main__":
    main()
