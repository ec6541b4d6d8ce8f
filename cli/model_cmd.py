"""``texfusion-rt model verify DIR``: manifest, checksums, graph signatures, then one tiny
end-to-end run (encode a prompt, one guided denoise at 8x8 latents, decode, encode)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from texfusion_rt.errors import ModelError
from texfusion_rt.models import load_model


def verify(folder: Path, provider: str | None = None, threads: int | None = None, seed: int = 0) -> list[str]:
    """Check ``folder`` fully; returns human-readable report lines. Raises ModelError."""
    t0 = time.perf_counter()
    model = load_model(folder, provider=provider, threads=threads)
    lines = [f"manifest   {model.manifest.folder / 'manifest.json'} (sha256 {model.manifest_sha256[:16]})",
             f"backbone   {model.manifest.backbone}, {model.manifest.precision}, provider {model.provider}",
             f"checksums  {len(model.manifest.files)} files ok",
             "graphs     " + ", ".join(f"{r} ok" for r in model.graphs)]
    rng = np.random.default_rng(seed)
    h = w = 8
    x = rng.standard_normal((1, model.latent_channels, h, w), dtype=np.float32)
    depth = np.linspace(-1, 1, h * w, dtype=np.float32).reshape(1, 1, h, w)
    den = model.make_denoiser("joint")
    eps = den(x, 500, depth, ["a wooden chair, front view"])
    img = model.vae_decode(x - 0.1 * eps)
    z = model.vae_encode(img, rng)
    s = model.vae_scale_factor
    checks = {"eps": (eps, (1, model.latent_channels, h, w)), "image": (img, (1, 3, h * s, w * s)),
              "latent": (z, (1, model.latent_channels, h, w))}
    for name, (arr, shape) in checks.items():
        if arr.shape != shape:
            raise ModelError(f"{folder}: {name} came out {arr.shape}, expected {shape}")
        if not np.isfinite(arr).all():
            raise ModelError(f"{folder}: {name} has NaN or infinite values")
    lines.append(f"end to end denoise {eps.shape} -> decode {img.shape} -> encode {z.shape}: finite "
                 f"({time.perf_counter() - t0:.2f} s in all)")
    return lines


def _run_verify(args) -> int:
    for line in verify(args.dir, provider=args.provider, threads=args.threads):
        print(line)
    print("ok")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("model", help="model folder tools")
    sub = p.add_subparsers(dest="model_command", metavar="ACTION", parser_class=type(p))
    v = sub.add_parser("verify", help="check a model folder and run it once")
    v.add_argument("dir", type=Path, help="model folder (with manifest.json)")
    v.add_argument("--provider", choices=["cpu", "cuda"], default=None,
                   help="execution provider (default: CUDA when available, else CPU)")
    v.add_argument("--threads", type=int, default=None, help="intra-op threads per session")
    v.set_defaults(func=_run_verify)
