"""A diffusers folder exactly as the hub lays out stable-diffusion-2-depth, built locally with
diffusers' and transformers' own classes (tiny random widths, no network), through
``texfusion-rt export diffusers``, ``load_model`` and one texture run.

The hub layout: ``model_index.json``, ``unet/ vae/ text_encoder/`` (save_pretrained),
``tokenizer/`` as ``vocab.json`` + ``merges.txt`` + ``special_tokens_map.json`` +
``tokenizer_config.json`` (SD2's: the special tokens map pads with ``"!"``),
``scheduler/scheduler_config.json`` of a PNDMScheduler, and the pipeline's own depth estimator
(``depth_estimator/``, a DPT, here a tiny one) and ``feature_extractor/``, which the export
ignores. The folder as saved is exported, loaded and checked. Older folders' scheduler configs
have no ``prediction_type``; that variant differs from it in that file alone, so it is checked
where the export reads the file: it gives the same scheduler settings, epsilon included, and so
the same manifest (exporting its identical graphs again would only repeat the export's 50 s).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")
pytest.importorskip("onnxscript")

from conftest import REPO  # noqa: E402

pytestmark = pytest.mark.export
BUNDLED = REPO / "models" / "tiny-sd2-depth"
FAST = ["rounds.steps=2", "rounds.round2_steps=1", "rounds.resolution=32", "colorfield.iterations=8",
        "bake.texture_size=128", "bake.pad_texels=8", "output.preview_size=64"]
_ADDED = {"lstrip": False, "normalized": True, "rstrip": False, "single_word": False}


def _hub_tokenizer(folder: Path) -> None:
    """SD2's ``tokenizer/`` files; the CLIP BPE list comes from the bundled tokenizer.json."""
    bpe = json.loads((BUNDLED / "tokenizer.json").read_text(encoding="utf-8"))["model"]
    folder.mkdir(parents=True)
    (folder / "vocab.json").write_text(json.dumps(bpe["vocab"]), encoding="utf-8")
    merges = [m if isinstance(m, str) else " ".join(m) for m in bpe["merges"]]
    (folder / "merges.txt").write_text("#version: 0.2\n" + "\n".join(merges) + "\n", encoding="utf-8")
    start, end = dict(_ADDED, content="<|startoftext|>"), dict(_ADDED, content="<|endoftext|>")
    (folder / "special_tokens_map.json").write_text(json.dumps(
        {"bos_token": start, "eos_token": end, "pad_token": "!", "unk_token": end}, indent=2))
    (folder / "tokenizer_config.json").write_text(json.dumps(
        {"add_prefix_space": False, "bos_token": dict(start, __type="AddedToken"), "do_lower_case": True,
         "eos_token": dict(end, __type="AddedToken"), "errors": "replace", "model_max_length": 77,
         "pad_token": "<|endoftext|>", "special_tokens_map_file": "./special_tokens_map.json",
         "tokenizer_class": "CLIPTokenizer", "unk_token": dict(end, __type="AddedToken")}, indent=2))


def _hub_folder(root: Path) -> Path:
    from diffusers import PNDMScheduler, StableDiffusionDepth2ImgPipeline
    from transformers import CLIPTokenizer, DPTConfig, DPTForDepthEstimation, DPTImageProcessor

    from texfusion_rt.export.sd2_depth import build_random

    _hub_tokenizer(root / "bpe")
    tokenizer = CLIPTokenizer.from_pretrained(str(root / "bpe"), local_files_only=True)
    comp = build_random("sd2-depth", tiny=True, seed=11)
    scheduler = PNDMScheduler(beta_start=0.00085, beta_end=0.012, beta_schedule="scaled_linear",
                              skip_prk_steps=True, set_alpha_to_one=False, steps_offset=1)
    dpt = DPTConfig(hidden_size=16, num_hidden_layers=4, num_attention_heads=2, intermediate_size=32,
                    image_size=32, patch_size=16, backbone_out_indices=[0, 1, 2, 3],
                    neck_hidden_sizes=[8, 8, 8, 8], fusion_hidden_size=8)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        depth_estimator = DPTForDepthEstimation(dpt).eval()
    pipe = StableDiffusionDepth2ImgPipeline(
        vae=comp.vae, text_encoder=comp.text_encoder, tokenizer=tokenizer, unet=comp.unet,
        scheduler=scheduler, depth_estimator=depth_estimator,
        feature_extractor=DPTImageProcessor(size={"height": 32, "width": 32}))
    src = root / "stable-diffusion-2-depth"
    pipe.save_pretrained(src)
    # the hub's tokenizer/ holds the BPE files themselves, not a fast-tokenizer tokenizer.json
    shutil.rmtree(src / "tokenizer")
    shutil.copytree(root / "bpe", src / "tokenizer")
    return src


def _export(src: Path, out: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "texfusion_rt.cli.main", "export", "diffusers", str(src), str(out)],
                          capture_output=True, text=True, cwd=REPO, timeout=600)


@pytest.fixture(scope="module")
def hub(tmp_path_factory):
    """(source folder as saved, a copy whose scheduler config has no ``prediction_type``, the
    source's exported model folder)."""
    root = tmp_path_factory.mktemp("hub")
    src = _hub_folder(root)
    old = root / "older" / src.name
    shutil.copytree(src, old)
    cfg_path = old / "scheduler" / "scheduler_config.json"
    sched = json.loads(cfg_path.read_text())
    del sched["prediction_type"]
    cfg_path.write_text(json.dumps(sched, indent=2))
    r = _export(src, root / "model")
    assert r.returncode == 0, r.stderr[-2000:]
    return src, old, root / "model"


def test_hub_layout_is_what_diffusers_writes(hub):
    src, _, _ = hub
    index = json.loads((src / "model_index.json").read_text())
    assert index["_class_name"] == "StableDiffusionDepth2ImgPipeline"
    assert {"unet", "vae", "text_encoder", "tokenizer", "scheduler", "depth_estimator", "feature_extractor"} <= set(index)
    assert index["scheduler"] == ["diffusers", "PNDMScheduler"]
    assert sorted(p.name for p in (src / "tokenizer").iterdir()) == [
        "merges.txt", "special_tokens_map.json", "tokenizer_config.json", "vocab.json"]
    assert (src / "depth_estimator" / "config.json").is_file() and (src / "feature_extractor").is_dir()
    assert "prediction_type" in json.loads((src / "scheduler" / "scheduler_config.json").read_text())


def test_exported_folder_loads_with_diffusers_scheduler_defaults(hub):
    from texfusion_rt.models import load_model

    _, _, folder = hub
    model = load_model(folder, provider="cpu", threads=2)
    sc = model.scheduler_config
    assert model.prediction_type == sc["prediction_type"] == "epsilon"
    assert (sc["num_train_timesteps"], sc["beta_schedule"]) == (1000, "scaled_linear")
    assert sc["beta_start"] == pytest.approx(0.00085) and sc["beta_end"] == pytest.approx(0.012)
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["scheduler"]["prediction_type"] == "epsilon"
    assert not any("depth" in name or "feature" in name for name in manifest["files"])
    # SD2's tokenizer: the special tokens map's "!" pads (id 0), not the config's end token
    assert (model.manifest.text["pad_id"], model.manifest.text["pad_token"]) == (0, "!")
    ids = model.tokenizer.encode(["a red vase"])[0]
    assert ids[0] == 49406 and (ids[ids.tolist().index(49407) + 1:] == 0).all()


def test_older_scheduler_config_without_prediction_type_reads_as_epsilon(hub):
    """The older folder as the export reads it: diffusers' default (epsilon) where its scheduler
    config leaves ``prediction_type`` out, every other setting and every weight as the folder
    saved with it, so its export writes the same manifest and graphs."""
    from texfusion_rt.export.sd2_depth import load_diffusers

    src, old, _ = hub
    assert "prediction_type" not in json.loads((old / "scheduler" / "scheduler_config.json").read_text())
    saved, older = load_diffusers(src), load_diffusers(old)
    assert older.scheduler["prediction_type"] == "epsilon"
    assert older.scheduler == saved.scheduler
    for a, b in ((saved.unet, older.unet), (saved.vae, older.vae), (saved.text_encoder, older.text_encoder)):
        sa, sb = a.state_dict(), b.state_dict()
        assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_exported_folder_textures_a_mesh(hub, prepared):
    from texfusion_rt.config import load_config
    from texfusion_rt.models import load_model
    from texfusion_rt.pipeline import texture_mesh

    _, _, folder = hub
    model = load_model(folder, provider="cpu", threads=2)
    asset = texture_mesh(prepared("bunny.ply"), "a red vase", model, config=load_config(None, FAST), seed=0)
    assert asset.texture.shape == (128, 128, 3) and np.isfinite(asset.texture).all()
    assert asset.report["unet_calls"] > 0 and asset.report["texture_coverage"] > 0


def test_unknown_prediction_type_is_refused_at_export_in_one_line(hub, tmp_path):
    src, _, _ = hub
    bad = tmp_path / "bad"
    shutil.copytree(src, bad, ignore=shutil.ignore_patterns("depth_estimator", "feature_extractor"))
    cfg_path = bad / "scheduler" / "scheduler_config.json"
    cfg_path.write_text(json.dumps(dict(json.loads(cfg_path.read_text()), prediction_type="flow")))
    r = _export(bad, tmp_path / "out")
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr[-2000:]
    assert "prediction_type 'flow' is not supported (known: epsilon, v_prediction, sample)" in lines[0]
