"""``texfusion-rt doctor``: what this install can run on — providers, versions, threads."""

from __future__ import annotations

import importlib.metadata as md
import os
import platform
import sys

from texfusion_rt.models import (MODEL_ENV, THREADS_ENV, available_providers, default_model, default_threads,
                                 resolve_provider)

PACKAGES = ("texfusion-rt", "numpy", "onnxruntime", "onnxruntime-gpu", "tokenizers", "trimesh",
            "embreex", "xatlas", "OpenImageIO", "scipy", "pillow", "torch", "diffusers",
            "transformers", "onnx", "onnxscript")


def report() -> list[str]:
    """Lines of the doctor report (imports onnxruntime; never torch)."""
    lines = [f"python          {platform.python_version()} ({sys.executable})",
             f"platform        {platform.platform()}",
             f"cpu cores       {os.cpu_count()}"]
    for var in (THREADS_ENV, "MKL_NUM_THREADS", "CUDA_VISIBLE_DEVICES"):
        if var in os.environ:
            lines.append(f"{var:<15} {os.environ[var]}")
    threads = default_threads()
    if threads:
        lines.append(f"threads         {threads} per session (from {THREADS_ENV}; texture --threads overrides)")
    else:
        lines.append(f"threads         onnxruntime's default, one per physical core "
                     f"({THREADS_ENV} or texture --threads sets it)")
    for name in PACKAGES:
        try:
            ver = md.version(name)
        except md.PackageNotFoundError:
            ver = "-"
        lines.append(f"{name:<15} {ver}")
    try:  # these load onnxruntime
        lines.append(f"providers       {', '.join(available_providers())}")
        lines.append(f"default         {resolve_provider(None)} (texture --provider overrides)")
    except Exception as exc:  # report, do not fail: doctor is for diagnosing broken installs
        lines.append(f"providers       unavailable ({exc})")
    folder, origin = default_model()
    if folder is None:
        where = f"none (no bundled model in this install; set {MODEL_ENV} or pass texture -m)"
    elif origin == MODEL_ENV:
        where = f"{folder} (from {MODEL_ENV}{'' if folder.is_dir() else '; folder not found'})"
    else:
        where = f"{folder} (bundled; {MODEL_ENV} overrides)"
    lines.append(f"default model   {where}")
    return lines


def _run(args) -> int:
    for line in report():
        print(line)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("doctor", help="print providers, versions and threads")
    p.set_defaults(func=_run)
