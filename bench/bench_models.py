"""Model runtime benchmarks (python bench/bench_models.py [--threads N] [--real]).

Default: per-call latency (median of repeated calls, ms) of the bundled tiny model's graphs on
CPU: text encoder (one prompt, and 4 distinct prompts), UNet at batch 2 and 3 (the guidance
batch of one view: joint / joint+text) and VAE decode of one view, at 16, 32 and 64 latent
pixels; also the guided denoiser end to end (tokenize + cached text + UNet + combine) and the
projected UNet time of 1000 calls at 64x64; and the bundled ControlNet model's guided denoise
in normal and guess mode.

``--real`` (not in CI; minutes, ~10 GB RAM, ~3.5 GB disk): export the real-size random-weight
SD2-depth UNet (865 M parameters, external data), print export time, file size and the latency
of one CPU UNet call at batch 2, 64x64.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from texfusion_rt.models import load_model  # noqa: E402

BUNDLED = REPO / "models" / "tiny-sd2-depth"


def median_ms(fn, reps: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(ts)


def bench_tiny(threads: int) -> None:
    m = load_model(BUNDLED, provider="cpu", threads=threads)
    rng = np.random.default_rng(0)
    print(f"bundled model {BUNDLED.name}, CPU, {threads} intra-op threads; median ms per call")
    te = m.graphs["text_encoder"]
    ids1 = m.tokenizer.encode(["a wooden chair, front view"])
    ids4 = m.tokenizer.encode([f"a wooden chair, {v} view" for v in ("front", "side", "rear", "top")])
    print(f"  text encoder  batch 1: {median_ms(lambda: te.run({'input_ids': ids1}), 30):7.2f}"
          f"   batch 4: {median_ms(lambda: te.run({'input_ids': ids4}), 30):7.2f}")
    unet, dec = m.graphs["unet"], m.graphs["vae_decoder"]
    ctx = m.encode_text(["a wooden chair", "", "x"])
    rows = {}
    for s in (16, 32, 64):
        feeds = {b: {"sample": rng.standard_normal((b, 5, s, s), dtype=np.float32),
                     "timestep": np.full(b, 500, np.int64), "encoder_hidden_states": ctx[:b]}
                 for b in (2, 3)}
        u2 = median_ms(lambda: unet.run(feeds[2]), 40 if s < 64 else 30)
        u3 = median_ms(lambda: unet.run(feeds[3]), 40 if s < 64 else 30)
        z = rng.standard_normal((1, 4, s, s), dtype=np.float32)
        d1 = median_ms(lambda: dec.run({"latent": z}), 10 if s == 64 else 20)
        rows[s] = (u2, u3, d1)
        print(f"  latent {s:2d}x{s:<2d}  UNet batch 2: {u2:7.2f}   batch 3: {u3:7.2f}   (ratio {u3 / u2:.2f})"
              f"   VAE decode 1 view -> {8 * s}px: {d1:8.2f}")
    den = m.make_denoiser("joint")
    x = rng.standard_normal((1, 4, 64, 64), dtype=np.float32)
    d = rng.uniform(-1, 1, (1, 1, 64, 64)).astype(np.float32)
    g = median_ms(lambda: den(x, 500, d, ["a wooden chair, front view"]), 30)
    print(f"  guided denoiser (joint, 1 view, 64x64, text cached): {g:.2f} ms "
          f"= {g / rows[64][0]:.2f} x the bare UNet call")
    print(f"  projected: 1000 UNet calls at batch 2, 64x64 = {rows[64][0]:.1f} s; "
          f"decode 9 views at 512px = {9 * rows[64][2] / 1e3:.2f} s")


def bench_controlnet(threads: int) -> None:
    m = load_model(REPO / "models" / "tiny-sd15-controlnet-depth", provider="cpu", threads=threads)
    rng = np.random.default_rng(0)
    x = rng.standard_normal((1, 4, 64, 64), dtype=np.float32)
    d = rng.uniform(-1, 1, (1, 1, 64, 64)).astype(np.float32)
    print("bundled tiny-sd15-controlnet-depth, 1 view at 64x64 (UNet batch 2); median ms per denoise")
    for mode in ("normal", "guess"):
        den = m.make_denoiser(mode)
        ms = median_ms(lambda: den(x, 500, d, ["a wooden chair, front view"]), 20)
        print(f"  {mode:6s} mode (ControlNet on {2 if mode == 'normal' else 1} of 2 branches + UNet): {ms:7.2f}")


def bench_real(threads: int) -> None:
    import logging

    import torch

    from texfusion_rt.export.configs import architecture
    from texfusion_rt.export.graphs import UNetGraph, export_graph
    from texfusion_rt.models.graphs import sd2_depth_graphs
    from texfusion_rt.models.session import Graph

    for name in ("onnx_ir", "onnxscript", "torch.onnx"):
        logging.getLogger(name).setLevel(logging.WARNING)
    from diffusers import UNet2DConditionModel

    cfg = architecture("sd2-depth", tiny=False)["unet"]
    torch.manual_seed(0)
    t0 = time.perf_counter()
    unet = UNet2DConditionModel(**cfg).eval()
    n = sum(p.numel() for p in unet.parameters())
    print(f"real SD2-depth UNet: {n / 1e6:.0f} M parameters (built in {time.perf_counter() - t0:.1f} s)")
    spec = sd2_depth_graphs(1024)["unet"]
    with tempfile.TemporaryDirectory() as td:
        path = Path(td) / "unet.onnx"
        ex = (torch.randn(2, 5, 16, 16), torch.tensor([999, 500]), torch.randn(2, 77, 1024))  # lowest level 2x2
        t0 = time.perf_counter()
        files = export_graph(UNetGraph(unet), ex, spec, path)
        t_exp = time.perf_counter() - t0
        size = sum(f.stat().st_size for f in files)
        print(f"  export (dynamo, opset 18): {t_exp:.1f} s; files {', '.join(f.name for f in files)}: "
              f"{size / 1e9:.2f} GB")
        t0 = time.perf_counter()
        g = Graph(path, spec, "cpu", threads)
        print(f"  onnxruntime session load: {time.perf_counter() - t0:.1f} s")
        rng = np.random.default_rng(0)
        feeds = {"sample": rng.standard_normal((2, 5, 64, 64), dtype=np.float32),
                 "timestep": np.array([500, 500], np.int64),
                 "encoder_hidden_states": rng.standard_normal((2, 77, 1024), dtype=np.float32)}
        t0 = time.perf_counter()
        (out,) = g.run(feeds)
        first = time.perf_counter() - t0
        ms = median_ms(lambda: g.run(feeds), 3, warmup=0)
        with torch.no_grad():
            ref = UNetGraph(unet)(*(torch.from_numpy(feeds[k]) for k in ("sample", "timestep", "encoder_hidden_states")))
        diff = float(np.abs(ref.numpy() - out).max())
        print(f"  one CPU UNet call, batch 2, 64x64: first {first:.1f} s, median of 3 {ms / 1e3:.2f} s; "
              f"max |ONNX - torch| = {diff:.2e}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--real", action="store_true", help="also export and time the real-size UNet")
    args = ap.parse_args()
    bench_tiny(args.threads)
    bench_controlnet(args.threads)
    if args.real:
        bench_real(args.threads)


if __name__ == "__main__":
    main()
