"""Export parity: every exported graph against its torch original, fp32, max |diff| <= 1e-4, at
batch 1, 2 and 3 and two latent sizes; an fp16 export runs. Needs the ``export`` extra.

Shapes: (1) the bundled tiny model, whose weights are rebuilt in torch from its manifest's seed
(this also shows the committed folder is what ``export random --tiny --seed 0`` makes);
(2) the real SD2-depth channel widths (UNet 320/640 with SD2's heads and 1024-wide context,
VAE 128/256/512/512, CLIP text 1024 wide with 16 heads and the real vocabulary) with one layer
per block and two UNet levels instead of four, exported end to end through ``write_folder`` and
the diffusers tokenizer path, then loaded by the runtime. The full real-size UNet export is in
``bench/bench_models.py --real``: too slow for CI.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")
pytest.importorskip("onnxscript")

from texfusion_rt.models import load_model  # noqa: E402

pytestmark = pytest.mark.export
BUNDLED = Path(__file__).resolve().parents[1] / "models" / "tiny-sd2-depth"
TOL = 1e-4
BATCHES = (1, 2, 3)
LATENTS = (8, 16)

for _name in ("onnx_ir", "onnxscript", "torch.onnx", "torch.export"):
    logging.getLogger(_name).setLevel(logging.WARNING)


def _inputs(batch, size, hidden, seed=0):
    g = torch.Generator().manual_seed(seed + 10 * batch + size)
    return {
        "input_ids": torch.randint(0, 49408, (batch, 77), generator=g),
        "sample": torch.randn(batch, 5, size, size, generator=g),
        "timestep": torch.randint(0, 1000, (batch,), generator=g),
        "context": torch.randn(batch, 77, hidden, generator=g),
        "image": torch.rand(batch, 3, 8 * size, 8 * size, generator=g) * 2 - 1,
        "latent": torch.randn(batch, 4, size, size, generator=g),
    }


def _check_parity(model, comp, latents=LATENTS):
    """Run each of the model's four sessions and the torch modules on the same inputs, at
    batch 1, 2, 3 and each latent size in ``latents`` (images 8x larger)."""
    from texfusion_rt.export.graphs import TextEncoderGraph, UNetGraph, VaeDecoderGraph, VaeEncoderGraph

    te, unet = TextEncoderGraph(comp.text_encoder), UNetGraph(comp.unet)
    enc, dec = VaeEncoderGraph(comp.vae), VaeDecoderGraph(comp.vae)
    worst = {}
    with torch.no_grad():
        for b in BATCHES:
            for s in latents:
                x = _inputs(b, s, model.hidden_size)
                pairs = {
                    "text_encoder": ([te(x["input_ids"])],
                                     model.graphs["text_encoder"].run({"input_ids": x["input_ids"].numpy()})),
                    "unet": ([unet(x["sample"], x["timestep"], x["context"])],
                             model.graphs["unet"].run({"sample": x["sample"].numpy(),
                                                       "timestep": x["timestep"].numpy(),
                                                       "encoder_hidden_states": x["context"].numpy()})),
                    "vae_encoder": (list(enc(x["image"])), model.graphs["vae_encoder"].run({"image": x["image"].numpy()})),
                    "vae_decoder": ([dec(x["latent"])], model.graphs["vae_decoder"].run({"latent": x["latent"].numpy()})),
                }
                for role, (ref, got) in pairs.items():
                    for r, g in zip(ref, got):
                        assert g.shape == tuple(r.shape), (role, b, s)
                        d = float(np.abs(r.numpy() - g).max())
                        worst[role] = max(worst.get(role, 0.0), d)
                        assert d <= TOL, f"{role} batch {b} latent {s}: max |diff| {d:.2e} > {TOL}"
    return worst


def test_bundled_graphs_match_torch_from_seed():
    from texfusion_rt.export.sd2_depth import build_random

    manifest = json.loads((BUNDLED / "manifest.json").read_text())
    src = manifest["exporter"]["source"]
    assert src["kind"] == "random" and src["tiny"] is True
    comp = build_random(src["arch"], tiny=True, seed=src["seed"])
    worst = _check_parity(load_model(BUNDLED, provider="cpu", threads=2), comp)
    assert set(worst) == {"text_encoder", "unet", "vae_encoder", "vae_decoder"}


def test_bundled_graph_export_is_reproducible(tmp_path):
    """Re-exporting a graph from the same seed gives the committed bytes."""
    from texfusion_rt.export.graphs import VaeDecoderGraph, export_graph
    from texfusion_rt.export.sd2_depth import build_random
    from texfusion_rt.models.graphs import sd2_depth_graphs
    from texfusion_rt.models.manifest import sha256_file

    manifest = json.loads((BUNDLED / "manifest.json").read_text())
    comp = build_random("sd2-depth", tiny=True, seed=manifest["exporter"]["source"]["seed"])
    spec = sd2_depth_graphs(manifest["text"]["hidden_size"])["vae_decoder"]
    g = torch.Generator().manual_seed(0)
    export_graph(VaeDecoderGraph(comp.vae), (torch.randn(2, 4, 8, 8, generator=g),), spec, tmp_path / spec.file)
    assert sha256_file(tmp_path / spec.file) == manifest["files"]["vae_decoder.onnx"]


def _real_width_components():
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel

    from texfusion_rt.export import configs
    from texfusion_rt.export.sd2_depth import Components

    real = configs.architecture("sd2-depth", tiny=False)
    u = dict(real["unet"], down_block_types=["CrossAttnDownBlock2D", "DownBlock2D"],
             up_block_types=["UpBlock2D", "CrossAttnUpBlock2D"], block_out_channels=[320, 640],
             attention_head_dim=[5, 10], layers_per_block=1)
    v = dict(real["vae"], layers_per_block=1)
    t = dict(real["text_encoder"], num_hidden_layers=1)
    torch.manual_seed(1)
    return Components(CLIPTextModel(CLIPTextConfig(**t)).eval(), UNet2DConditionModel(**u).eval(),
                      AutoencoderKL(**v).eval(), dict(real["scheduler"]), {"kind": "random", "test": "real-width"})


@pytest.fixture(scope="module")
def real_width(tmp_path_factory):
    from texfusion_rt.export.sd2_depth import write_folder

    root = tmp_path_factory.mktemp("realwidth")
    # a diffusers-layout tokenizer/ folder (vocab.json + merges.txt) made from the bundled one
    tok = json.loads((BUNDLED / "tokenizer.json").read_text(encoding="utf-8"))["model"]
    tdir = root / "tokenizer"
    tdir.mkdir()
    (tdir / "vocab.json").write_text(json.dumps(tok["vocab"]), encoding="utf-8")
    merges = [m if isinstance(m, str) else " ".join(m) for m in tok["merges"]]
    (tdir / "merges.txt").write_text("#version: 0.2\n" + "\n".join(merges) + "\n", encoding="utf-8")
    (tdir / "tokenizer_config.json").write_text(json.dumps({"pad_token": "!"}), encoding="utf-8")
    comp = _real_width_components()
    comp.tokenizer_dir = tdir
    write_folder(comp, root / "model")
    return comp, load_model(root / "model", provider="cpu", threads=2)


def test_real_width_parity(real_width):
    comp, model = real_width
    assert model.hidden_size == 1024 and model.vae_scale_factor == 8
    _check_parity(model, comp, latents=(4, 8))  # smaller sizes: real widths are slow in torch on CPU


def test_real_width_folder_runs_through_runtime(real_width):
    _, model = real_width
    ids = model.tokenizer.encode(["white bunny"])[0]
    assert ids[:4].tolist() == [49406, 1579, 9258, 49407] and (ids[4:] == 0).all()
    rng = np.random.default_rng(0)
    x = rng.standard_normal((2, 4, 8, 8), dtype=np.float32)
    d = rng.uniform(-1, 1, (2, 1, 8, 8)).astype(np.float32)
    eps = model.make_denoiser("joint+text")(x, 400, d, ["white bunny", "white bunny, side view"])
    assert eps.shape == x.shape and np.isfinite(eps).all()
    img = model.vae_decode(x)
    assert img.shape == (2, 3, 64, 64) and np.isfinite(img).all()


def test_fp16_unet_export_runs(tmp_path):
    from texfusion_rt.export.graphs import UNetGraph, export_graph
    from texfusion_rt.export.sd2_depth import build_random
    from texfusion_rt.models.graphs import sd2_depth_graphs
    from texfusion_rt.models.session import Graph

    comp = build_random("sd2-depth", tiny=True, seed=0)
    spec = sd2_depth_graphs(16, float_dtype="float16")["unet"]
    unet16 = comp.unet.half()
    ex = (torch.randn(2, 5, 8, 8).half(), torch.tensor([999, 500]), torch.randn(2, 77, 16).half())
    export_graph(UNetGraph(unet16), ex, spec, tmp_path / "unet.onnx")
    g = Graph(tmp_path / "unet.onnx", spec, "cpu", 2)  # checks float16 signature
    assert g.input_dtypes["sample"] == np.float16
    comp32 = build_random("sd2-depth", tiny=True, seed=0)
    rng = np.random.default_rng(0)
    for b in (1, 3):
        x = rng.standard_normal((b, 5, 16, 16)).astype(np.float32)
        c = rng.standard_normal((b, 77, 16)).astype(np.float32)
        t = np.full(b, 500, np.int64)
        (out,) = g.run({"sample": x, "timestep": t, "encoder_hidden_states": c})
        assert out.dtype == np.float16 and out.shape == (b, 4, 16, 16) and np.isfinite(out).all()
        with torch.no_grad():
            ref = UNetGraph(comp32.unet)(torch.from_numpy(x), torch.from_numpy(t), torch.from_numpy(c)).numpy()
        assert np.abs(out.astype(np.float32) - ref).max() < 0.05 * max(1.0, np.abs(ref).max())


def test_single_file_refuses_pickle(tmp_path):
    from texfusion_rt.errors import ModelError
    from texfusion_rt.export.sd2_depth import load_single_file

    ckpt = tmp_path / "model.ckpt"
    ckpt.write_bytes(b"\x80\x04not really")
    with pytest.raises(ModelError, match="only .safetensors is read"):
        load_single_file(ckpt, tmp_path)


def test_diffusers_source_checks_layout(tmp_path):
    from texfusion_rt.errors import ModelError
    from texfusion_rt.export.sd2_depth import load_diffusers

    with pytest.raises(ModelError, match="no unet/"):
        load_diffusers(tmp_path)


def test_diffusers_source_loads_saved_pipeline_parts(tmp_path):
    """A diffusers-layout folder written by save_pretrained loads back to the same weights, and
    its tokenizer/ folder gives the bundled tokenizer's ids."""
    from transformers import CLIPTokenizer

    from texfusion_rt.export.configs import SCHEDULER
    from texfusion_rt.export.sd2_depth import build_random, load_diffusers
    from texfusion_rt.export.tokenizer import write_tokenizer
    from texfusion_rt.models.text import PromptTokenizer

    comp = build_random("sd2-depth", tiny=True, seed=3)
    comp.unet.save_pretrained(tmp_path / "unet")
    comp.vae.save_pretrained(tmp_path / "vae")
    comp.text_encoder.save_pretrained(tmp_path / "text_encoder")
    (tmp_path / "scheduler").mkdir()
    (tmp_path / "scheduler" / "scheduler_config.json").write_text(
        json.dumps(dict(SCHEDULER, _class_name="PNDMScheduler", skip_prk_steps=True)))
    tok = json.loads((BUNDLED / "tokenizer.json").read_text(encoding="utf-8"))["model"]
    tdir = tmp_path / "tokenizer"
    tdir.mkdir()
    (tdir / "vocab.json").write_text(json.dumps(tok["vocab"]), encoding="utf-8")
    merges = [m if isinstance(m, str) else " ".join(m) for m in tok["merges"]]
    (tdir / "merges.txt").write_text("#version: 0.2\n" + "\n".join(merges) + "\n", encoding="utf-8")
    CLIPTokenizer(str(tdir / "vocab.json"), str(tdir / "merges.txt"), pad_token="!").save_pretrained(tdir)

    loaded = load_diffusers(tmp_path)
    for a, b in ((comp.unet, loaded.unet), (comp.vae, loaded.vae), (comp.text_encoder, loaded.text_encoder)):
        sa, sb = a.state_dict(), b.state_dict()
        assert sa.keys() == sb.keys()
        assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert loaded.scheduler["beta_schedule"] == "scaled_linear" and "_class_name" not in loaded.scheduler
    text = write_tokenizer(tmp_path / "out", diffusers_tokenizer=loaded.tokenizer_dir)
    assert (text["bos_id"], text["eos_id"], text["pad_id"]) == (49406, 49407, 0)
    manifest = json.loads((BUNDLED / "manifest.json").read_text())
    prompts = ["white bunny!!!", "moai stone statue with green moss on top", ""]
    ours = PromptTokenizer(tmp_path / "out" / "tokenizer.json", dict(text, hidden_size=16))
    ref = PromptTokenizer(BUNDLED / "tokenizer.json", manifest["text"])
    np.testing.assert_array_equal(ours.encode(prompts), ref.encode(prompts))

    (tmp_path / "unet" / "config.json").write_text(
        json.dumps(dict(json.loads((tmp_path / "unet" / "config.json").read_text()), in_channels=4)))
    from texfusion_rt.errors import ModelError

    with pytest.raises(ModelError, match="in_channels is 4"):
        load_diffusers(tmp_path)


def test_bundled_controlnet_graphs_match_torch_from_seed():
    """ControlNet backbone (paper 4.3): the ControlNet graph and the residual-taking UNet against
    torch, chained (the UNet gets the torch ControlNet's residuals)."""
    from texfusion_rt.export.graphs import ControlNetGraph, UNetResidualGraph
    from texfusion_rt.export.sd2_depth import build_random

    folder = BUNDLED.parent / "tiny-sd15-controlnet-depth"
    src = json.loads((folder / "manifest.json").read_text())["exporter"]["source"]
    assert src["arch"] == "sd15-controlnet-depth"
    comp = build_random(src["arch"], tiny=True, seed=src["seed"])
    model = load_model(folder, provider="cpu", threads=2)
    cnet, unet = ControlNetGraph(comp.controlnet), UNetResidualGraph(comp.unet)
    names = model.graphs["controlnet"].outputs
    with torch.no_grad():
        for b in BATCHES:
            for s in LATENTS:
                x = _inputs(b, s, model.hidden_size)
                sample = x["sample"][:, :4].contiguous()
                cond = (x["image"] + 1) / 2
                res = cnet(sample, x["timestep"], x["context"], cond)
                got = model.graphs["controlnet"].run({"sample": sample.numpy(), "timestep": x["timestep"].numpy(),
                                                      "encoder_hidden_states": x["context"].numpy(),
                                                      "controlnet_cond": cond.numpy()})
                assert len(got) == len(res) == len(names)
                for r, g in zip(res, got):
                    assert np.abs(r.numpy() - g).max() <= TOL
                assert max(float(r.abs().max()) for r in res) > 1e-3  # the control is not all zero
                ref = unet(sample, x["timestep"], x["context"], *res)
                feeds = {"sample": sample.numpy(), "timestep": x["timestep"].numpy(),
                         "encoder_hidden_states": x["context"].numpy()}
                feeds.update({n: r.numpy() for n, r in zip(names, res)})
                (out,) = model.graphs["unet"].run(feeds)
                assert np.abs(ref.numpy() - out).max() <= TOL, (b, s)


def test_diffusers_source_with_controlnet(tmp_path):
    """--backbone sd15-controlnet-depth: an SD1.5 folder plus a ControlNet folder load back."""
    from texfusion_rt.errors import ModelError
    from texfusion_rt.export.configs import SCHEDULER
    from texfusion_rt.export.sd2_depth import build_random, load_diffusers

    comp = build_random("sd15-controlnet-depth", tiny=True, seed=5)
    src = tmp_path / "sd15"
    comp.unet.save_pretrained(src / "unet")
    comp.vae.save_pretrained(src / "vae")
    comp.text_encoder.save_pretrained(src / "text_encoder")
    (src / "tokenizer").mkdir()
    (src / "scheduler").mkdir()
    (src / "scheduler" / "scheduler_config.json").write_text(json.dumps(SCHEDULER))
    comp.controlnet.save_pretrained(tmp_path / "cnet")
    loaded = load_diffusers(src, controlnet=tmp_path / "cnet")
    sa, sb = comp.controlnet.state_dict(), loaded.controlnet.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    assert loaded.source["controlnet"] == "cnet"
    with pytest.raises(ModelError, match="in_channels is 4"):
        load_diffusers(src)  # without --controlnet a 4-channel UNet is not SD2-depth
    with pytest.raises(ModelError, match="no config.json"):
        load_diffusers(src, controlnet=tmp_path)
