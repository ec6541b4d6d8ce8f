"""Output bytes of fast-config runs on the shared meshes, for work that must change no result.

    python bench/output_hashes.py [--out DIR] [--meshes bunny.ply,suzanne.ply,fuze.obj,Duck.glb]

Runs ``texfusion-rt texture`` (the command a user runs) with a fast configuration on each mesh,
with the random tiny model and with the bundled toy model, and prints the sha256 of every file it
writes. The run report's wall times and machine facts are left out of its hash (they differ run to
run); everything else in it is hashed. Compare the printed lines of two commits: a refactor that
changes no result prints the same lines.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MESHES = REPO.parent / "shared" / "meshes"
FAST = ["rounds.steps=3", "rounds.round2_steps=2", "colorfield.iterations=20", "bake.texture_size=128",
        "bake.pad_texels=8", "output.preview_size=64"]
RUNS = (
    ("tiny", REPO / "models" / "tiny-sd2-depth", "a red chair", FAST + ["rounds.resolution=32"]),
    ("toy", REPO / "models" / "toy-sd2-depth", "a blue object", FAST),
)
# report keys that measure the run rather than describe its result
VOLATILE = {"versions"}


def _stable(obj):
    if isinstance(obj, dict):
        return {k: _stable(v) for k, v in obj.items() if k not in VOLATILE and not k.endswith("_s")}  # *_s: seconds
    if isinstance(obj, list):
        return [_stable(v) for v in obj]
    return obj


def digest(path: Path) -> str:
    data = path.read_bytes()
    if path.suffix == ".json":
        report = _stable(json.loads(data))
        report.get("mesh", {}).pop("source", None)  # absolute paths: this run's checkout and folder
        report.get("model", {}).pop("folder", None)
        data = json.dumps(report, sort_keys=True).encode()
    return hashlib.sha256(data).hexdigest()[:16]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--meshes", default="bunny.ply,suzanne.ply,fuze.obj,Duck.glb")
    ap.add_argument("--out", type=Path, default=None, help="keep the outputs here (default: a temporary folder)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as td:
        root = args.out or Path(td)
        for label, model, prompt, settings in RUNS:
            for name in args.meshes.split(","):
                out = root / f"{label}-{Path(name).stem}"
                out.mkdir(parents=True, exist_ok=True)
                cmd = [sys.executable, "-m", "texfusion_rt.cli.main", "texture", str(MESHES / name), "-p", prompt,
                       "-m", str(model), "-o", str(out / "out"), "--seed", "3", "-q"]
                for s in settings:
                    cmd += ["--set", s]
                res = subprocess.run(cmd, capture_output=True, text=True)
                if res.returncode != 0:
                    print(f"{label} {name}: exit {res.returncode}: {res.stderr.strip()[-300:]}")
                    continue
                for f in sorted(out.iterdir()):
                    print(f"{label:4s} {name:12s} {f.name:18s} {digest(f)}", flush=True)


if __name__ == "__main__":
    main()
