"""``texfusion-rt doctor``: what this install can run on — providers, versions, threads."""

from __future__ import annotations

import importlib.metadata as md
import os
import platform
import sys
from pathlib import Path

PACKAGES = ("texfusion-rt", "numpy", "onnxruntime", "onnxruntime-gpu", "tokenizers", "trimesh",
            "embreex", "xatlas", "OpenImageIO", "scipy", "pillow", "torch", "diffusers",
            "transformers", "onnx", "onnxscript")


def report() -> list[str]:
    """Lines of the doctor report (imports onnxruntime; never torch)."""
    lines = [f"python          {platform.python_version()} ({sys.executable})",
             f"platform        {platform.platform()}",
             f"cpu cores       {os.cpu_count()}"]
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "CUDA_VISIBLE_DEVICES"):
        if var in os.environ:
            lines.append(f"{var:<15} {os.environ[var]}")
    for name in PACKAGES:
        try:
            ver = md.version(name)
        except md.PackageNotFoundError:
            ver = "-"
        lines.append(f"{name:<15} {ver}")
    try:
        from texfusion_rt.models import available_providers, resolve_provider

        lines.append(f"providers       {', '.join(available_providers())}")
        lines.append(f"default         {resolve_provider(None)} (texture --provider overrides)")
    except Exception as exc:  # report, do not fail: doctor is for diagnosing broken installs
        lines.append(f"providers       unavailable ({exc})")
    bundled = Path(__file__).resolve().parents[1] / "models" / "tiny-sd2-depth"
    lines.append(f"bundled model   {bundled if bundled.is_dir() else 'not found next to the package'}")
    return lines


def _run(args) -> int:
    for line in report():
        print(line)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("doctor", help="print providers, versions and threads")
    p.set_defaults(func=_run)
