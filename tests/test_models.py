"""Runtime tests of model folders on the bundled tiny model (no torch needed)."""

from __future__ import annotations

import json
import logging
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from texfusion_rt import guidance
from texfusion_rt.errors import ConfigError, ModelError
from texfusion_rt.models import load_model, read_manifest
from texfusion_rt.models.manifest import sha256_file

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "models" / "tiny-sd2-depth"


@pytest.fixture(scope="module")
def model():
    return load_model(BUNDLED, provider="cpu", threads=2)


@pytest.fixture()
def folder_copy(tmp_path):
    dst = tmp_path / "m"
    shutil.copytree(BUNDLED, dst)
    return dst


def _edit_manifest(folder: Path, fn) -> None:
    p = folder / "manifest.json"
    data = json.loads(p.read_text())
    fn(data)
    p.write_text(json.dumps(data))


# ---- facts from the manifest -----------------------------------------------------------------

def test_bundled_model_facts(model):
    assert model.latent_channels == 4
    assert model.vae_scale_factor == 8
    assert model.scaling_factor == pytest.approx(0.18215)
    sc = model.scheduler_config
    assert (sc["num_train_timesteps"], sc["beta_schedule"], sc["prediction_type"]) == (1000, "scaled_linear", "epsilon")
    assert sc["beta_start"] == pytest.approx(0.00085) and sc["beta_end"] == pytest.approx(0.012)
    assert model.manifest_sha256 == sha256_file(BUNDLED / "manifest.json")
    assert model.manifest.backbone == "sd2-depth" and model.manifest["text"]["max_length"] == 77
    total = sum(p.stat().st_size for p in BUNDLED.iterdir())
    assert total < 8.5e6, f"bundled model is {total / 1e6:.1f} MB"


@pytest.mark.parametrize("value,expected", [("3", 3), ("2,1", 2), (" 4 ", 4), ("0", None), ("", None),
                                            ("abc", None), ("-1", None)])
def test_default_threads_follow_omp_num_threads(monkeypatch, value, expected):
    from texfusion_rt.models import default_threads

    monkeypatch.setenv("OMP_NUM_THREADS", value)
    assert default_threads() == expected


def test_sessions_asked_for_no_threads_take_omp_num_threads(monkeypatch):
    """OMP_NUM_THREADS caps a session given no threads; threads asked for win; without either,
    onnxruntime's default (0: one per core)."""
    def intra_op(m):
        return {g.threads for g in m.graphs.values()}, {g.session.get_session_options().intra_op_num_threads
                                                         for g in m.graphs.values()}

    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert intra_op(load_model(BUNDLED, provider="cpu")) == ({1}, {1})
    assert intra_op(load_model(BUNDLED, provider="cpu", threads=2)) == ({2}, {2})
    monkeypatch.delenv("OMP_NUM_THREADS")
    assert intra_op(load_model(BUNDLED, provider="cpu")) == ({None}, {0})


def test_scaling_factor_comes_from_manifest(folder_copy):
    _edit_manifest(folder_copy, lambda d: d.__setitem__("scaling_factor", 0.5))
    m = load_model(folder_copy, provider="cpu")
    assert m.scaling_factor == 0.5
    z = np.full((1, 4, 2, 2), 0.5, np.float32)
    ref = load_model(BUNDLED, provider="cpu")
    # decode(z) under scale 0.5 == decode(z * 0.18215 / 0.5) under the bundled scale
    np.testing.assert_allclose(m.vae_decode(z), ref.vae_decode(z * ref.scaling_factor / 0.5), atol=1e-6)


# ---- text ------------------------------------------------------------------------------------

def test_encode_text_shape_and_cache(model):
    runs0 = model.graphs["text_encoder"].runs
    prompts = ["a red chair, front view", "a red chair, side view", "a red chair, front view"]
    emb = model.encode_text(prompts)
    assert emb.shape == (3, 77, model.hidden_size) and emb.dtype == np.float32
    np.testing.assert_array_equal(emb[0], emb[2])
    assert not np.allclose(emb[0], emb[1])
    assert model.graphs["text_encoder"].runs == runs0 + 1  # both new prompts in one call
    again = model.encode_text(prompts[::-1])
    assert model.graphs["text_encoder"].runs == runs0 + 1  # all cached
    np.testing.assert_array_equal(again, emb[::-1])
    # the cached embedding equals a fresh single-prompt run (batching does not change rows)
    (single,) = model.graphs["text_encoder"].run({"input_ids": model.tokenizer.encode([prompts[1]])})
    np.testing.assert_allclose(emb[1], single[0], atol=1e-6)


def test_long_prompt_is_truncated_with_warning(model, caplog):
    long = " ".join(["wooden"] * 100)
    with caplog.at_level(logging.WARNING, logger="texfusion_rt.models.text"):
        ids = model.tokenizer.encode([long])
    assert "dropped" in caplog.text
    assert ids.shape == (1, 77) and ids[0, 0] == 49406 and ids[0, -1] == 49407
    assert (ids[0, 1:-1] == ids[0, 1]).all()


def test_padding_is_sd2s(model):
    ids = model.tokenizer.encode(["a cat"])[0]
    assert ids[0] == 49406 and ids[3] == 49407 and (ids[4:] == 0).all()  # SD2 pads with "!" = 0


# ---- denoiser ----------------------------------------------------------------------------------

def _inputs(v=2, h=8, w=8, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((v, 4, h, w), dtype=np.float32)
    depth = rng.uniform(-1, 1, (v, 1, h, w)).astype(np.float32)
    return x, depth


def _unet(model, x, depth_channel, ctx, t):
    sample = np.concatenate([x, depth_channel], axis=1)
    (eps,) = model.graphs["unet"].run({"sample": sample, "timestep": np.full(len(x), t, np.int64),
                                       "encoder_hidden_states": ctx})
    return eps


@pytest.mark.parametrize("mode", ["joint", "text", "joint+text"])
def test_denoiser_matches_branchwise_formula(model, mode):
    x, depth = _inputs(v=2, h=8, w=16)
    prompts = ["a stone statue, front view", "a stone statue, rear view"]
    neg = "blurry"
    den = model.make_denoiser(mode, w_joint=5.0, w_text=3.0, negative_prompt=neg)
    runs0 = model.graphs["unet"].runs
    eps = den(x, 721, depth, prompts)
    assert eps.shape == x.shape and eps.dtype == np.float32
    assert den.unet_calls == 1 and model.graphs["unet"].runs == runs0 + 1  # one batched call
    cond = model.encode_text(prompts)
    unc = np.repeat(model.encode_text([neg]), 2, axis=0)
    nod = np.full_like(depth, model.unconditional_depth)
    e_u = _unet(model, x, nod, unc, 721)        # eps(x)
    e_dt = _unet(model, x, depth, cond, 721)    # eps(x; d, text)
    e_t = _unet(model, x, nod, cond, 721)       # eps(x; text)
    e_d = _unet(model, x, depth, unc, 721)      # eps(x; d)
    if mode == "joint":
        ref = (1 - 5.0) * e_u + 5.0 * e_dt
    elif mode == "text":
        ref = (1 - 5.0) * e_d + 5.0 * e_dt
    else:
        ref = (1 - 5.0 - 3.0) * e_u + 5.0 * e_dt + 3.0 * e_t
    np.testing.assert_allclose(eps, ref, atol=2e-4, rtol=1e-4)


def test_denoiser_depth_is_last_channel_and_matters(model):
    x, depth = _inputs(v=1)
    den = model.make_denoiser("text", w_joint=1.0)  # w=1: eps(x; d, text) only
    a = den(x, 500, depth, ["a vase"])
    b = den(x, 500, -depth, ["a vase"])
    assert np.abs(a - b).max() > 1e-4
    cond = model.encode_text(["a vase"])
    np.testing.assert_allclose(a, _unet(model, x, depth, cond, 500), atol=1e-5)


def test_negative_prompt_and_no_depth_value_change_output(model):
    x, depth = _inputs(v=1)
    a = model.make_denoiser("joint")(x, 300, depth, ["a vase"])
    b = model.make_denoiser("joint", negative_prompt="ugly")(x, 300, depth, ["a vase"])
    c = model.make_denoiser("joint", unconditional_depth=-1.0)(x, 300, depth, ["a vase"])
    assert np.abs(a - b).max() > 1e-5 and np.abs(a - c).max() > 1e-5


def test_denoiser_rejects_bad_shapes(model):
    x, depth = _inputs(v=2)
    den = model.make_denoiser()
    with pytest.raises(ConfigError, match="prompts"):
        den(x, 10, depth, ["only one"])
    with pytest.raises(ConfigError, match="depth"):
        den(x, 10, depth[:1], ["a", "b"])
    with pytest.raises(ConfigError, match="x has shape"):
        den(x[:, :3], 10, depth, ["a", "b"])
    with pytest.raises(ConfigError, match="guidance mode"):
        model.make_denoiser("both")


def test_guidance_combine_is_the_papers_sum():
    rng = np.random.default_rng(1)
    eps = rng.standard_normal((3, 2, 4, 5, 5)).astype(np.float32)
    c = guidance.coefficients("joint+text", 5.0, 3.0)
    np.testing.assert_allclose(c, [-7.0, 5.0, 3.0])
    np.testing.assert_allclose(guidance.combine(eps, c), np.tensordot(c, eps, axes=1), atol=1e-5)
    assert [b.depth for b in guidance.branches("text")] == [True, True]
    assert [(b.text, b.depth) for b in guidance.branches("joint")] == [(False, False), (True, True)]
    with pytest.raises(ValueError, match="do not sum to 1"):  # an internal contract, not user input
        guidance.combine(eps, np.array([0.5, 0.6, 0.1]))


# ---- VAE ---------------------------------------------------------------------------------------

def test_vae_decode_batches_and_range(model):
    rng = np.random.default_rng(2)
    z = rng.standard_normal((3, 4, 8, 8), dtype=np.float32)
    full = model.vae_decode(z)
    assert full.shape == (3, 3, 64, 64) and full.dtype == np.float32
    assert full.min() >= -1 and full.max() <= 1
    np.testing.assert_allclose(model.vae_decode(z, batch=2), full, atol=1e-6)
    np.testing.assert_allclose(model.vae_decode(z[1:2]), full[1:2], atol=1e-5)


def test_decode_views_is_vae_decode_as_srgb_channel_last(model):
    z = np.random.default_rng(4).standard_normal((2, 4, 4, 6)).astype(np.float32) * 3
    views = model.decode_views(z)
    assert views.shape == (2, 32, 48, 3) and views.dtype == np.float32
    assert views.min() >= 0 and views.max() <= 1
    np.testing.assert_array_equal(views, (model.vae_decode(z).transpose(0, 2, 3, 1) + 1) / 2)


def test_vae_encode_samples_posterior_with_rng(model):
    rng = np.random.default_rng(3)
    img = rng.uniform(-1, 1, (2, 3, 32, 48)).astype(np.float32)
    a = model.vae_encode(img, np.random.default_rng(7))
    b = model.vae_encode(img, np.random.default_rng(7))
    c = model.vae_encode(img, np.random.default_rng(8))
    assert a.shape == (2, 4, 4, 6)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 0
    mean, logvar = model.graphs["vae_encoder"].run({"image": img})
    noise = np.random.default_rng(7).standard_normal(mean.shape, dtype=np.float32)
    np.testing.assert_allclose(a, model.scaling_factor * (mean + np.exp(0.5 * logvar) * noise), atol=1e-5)
    np.testing.assert_allclose(model.vae_encode(img, None), model.scaling_factor * mean, atol=1e-6)
    with pytest.raises(ConfigError, match="multiples of 8"):
        model.vae_encode(img[:, :, :30], rng)


# ---- bad model folders -------------------------------------------------------------------------

def test_missing_folder_and_manifest(tmp_path):
    with pytest.raises(ModelError, match="does not exist"):
        load_model(tmp_path / "nope")
    with pytest.raises(ModelError, match="manifest.json: not found"):
        load_model(tmp_path)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(ModelError, match="not valid JSON"):
        load_model(tmp_path)


def test_unknown_version(folder_copy):
    _edit_manifest(folder_copy, lambda d: d.__setitem__("format_version", 99))
    with pytest.raises(ModelError, match=r"manifest.json: format_version 99 is not supported"):
        load_model(folder_copy)


@pytest.mark.parametrize("key", ["scaling_factor", "graphs", "files", "scheduler"])
def test_missing_key(folder_copy, key):
    _edit_manifest(folder_copy, lambda d: d.pop(key))
    with pytest.raises(ModelError, match=f"manifest.json: missing key '{key}'"):
        load_model(folder_copy)


def test_missing_nested_key(folder_copy):
    _edit_manifest(folder_copy, lambda d: d["text"].pop("pad_id"))
    with pytest.raises(ModelError, match="missing key 'text.pad_id'"):
        load_model(folder_copy)


@pytest.mark.parametrize("bad", ["../unet.onnx", "/etc/passwd", "sub/../../x.onnx"])
def test_file_path_leaving_folder(folder_copy, bad):
    def edit(d):
        d["graphs"]["unet"]["file"] = bad
        d["files"][bad] = "0" * 64
    _edit_manifest(folder_copy, edit)
    with pytest.raises(ModelError, match="outside the model folder|not a path relative"):
        load_model(folder_copy)


def test_checksum_mismatch(folder_copy):
    with open(folder_copy / "unet.onnx", "ab") as fh:
        fh.write(b"\0")
    with pytest.raises(ModelError, match=r"unet.onnx: sha256 mismatch"):
        load_model(folder_copy)


def test_missing_file(folder_copy):
    (folder_copy / "vae_encoder.onnx").unlink()
    with pytest.raises(ModelError, match="vae_encoder.onnx: listed in manifest.json but missing"):
        load_model(folder_copy)


@pytest.mark.parametrize("change,match", [
    (lambda g: g["inputs"][0].__setitem__("name", "latents"), "graph inputs are"),
    (lambda g: g["inputs"][1].__setitem__("dtype", "float32"), "input 'timestep' is int64, manifest says float32"),
    (lambda g: g["inputs"][0]["shape"].__setitem__(1, 4), "input 'sample' has shape"),
    (lambda g: g["outputs"][0].__setitem__("name", "eps"), "graph outputs are"),
])
def test_graph_signature_differs_from_manifest(folder_copy, change, match):
    _edit_manifest(folder_copy, lambda d: change(d["graphs"]["unet"]))
    with pytest.raises(ModelError, match=match) as err:
        load_model(folder_copy)
    assert "unet.onnx" in str(err.value)


def test_corrupt_graph_with_matching_checksum(folder_copy):
    (folder_copy / "unet.onnx").write_bytes(b"not an onnx file")
    _edit_manifest(folder_copy, lambda d: d["files"].__setitem__("unet.onnx", sha256_file(folder_copy / "unet.onnx")))
    with pytest.raises(ModelError, match="unet.onnx: onnxruntime cannot load"):
        load_model(folder_copy)


def test_provider_choice():
    with pytest.raises(ConfigError, match="--provider 'tpu'"):
        load_model(BUNDLED, provider="tpu")
    import onnxruntime as ort

    if "CUDAExecutionProvider" not in ort.get_available_providers():
        with pytest.raises(ConfigError, match="--provider cuda"):
            load_model(BUNDLED, provider="cuda")
        assert load_model(BUNDLED).provider == "cpu"


def test_read_manifest_without_checksums(folder_copy):
    with open(folder_copy / "tokenizer.json", "ab") as fh:
        fh.write(b" ")
    assert read_manifest(folder_copy, verify_checksums=False).backbone == "sd2-depth"


# ---- CLI ---------------------------------------------------------------------------------------

def _cli(*args):
    return subprocess.run([sys.executable, "-m", "texfusion_rt.cli.main", *args],
                          capture_output=True, text=True, cwd=REPO, timeout=120)


def test_cli_model_verify(folder_copy):
    ok = _cli("model", "verify", str(BUNDLED), "--threads", "2")
    assert ok.returncode == 0, ok.stderr
    assert "checksums  5 files ok" in ok.stdout and ok.stdout.strip().endswith("ok")
    (folder_copy / "tokenizer.json").write_text("{}")
    bad = _cli("model", "verify", str(folder_copy))
    assert bad.returncode == 2
    lines = bad.stderr.strip().splitlines()
    assert len(lines) == 1 and "tokenizer.json: sha256 mismatch" in lines[0]


def test_cli_doctor(monkeypatch):
    r = _cli("doctor")
    assert r.returncode == 0 and "CPUExecutionProvider" in r.stdout and "onnxruntime" in r.stdout
    for value, says in (("3", "threads         3 per session (from OMP_NUM_THREADS"),
                        (None, "threads         onnxruntime's default")):
        if value is None:
            monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
        else:
            monkeypatch.setenv("OMP_NUM_THREADS", value)
        assert says in _cli("doctor").stdout


# ---- ControlNet backbone (paper section 4.3) ---------------------------------------------------

CONTROLNET = REPO / "models" / "tiny-sd15-controlnet-depth"


@pytest.fixture(scope="module")
def cnet_model():
    return load_model(CONTROLNET, provider="cpu", threads=2)


def test_controlnet_model_facts(cnet_model):
    assert cnet_model.manifest.backbone == "sd15-controlnet-depth"
    assert set(cnet_model.graphs) == {"text_encoder", "unet", "controlnet", "vae_encoder", "vae_decoder"}
    assert cnet_model.manifest.text["pad_id"] == 49407  # SD1.5's CLIP pads with the end token
    ids = cnet_model.tokenizer.encode(["a cat"])[0]
    assert ids[:4].tolist() == [49406, 320, 2368, 49407] and (ids[4:] == 49407).all()


def _cnet_eps(model, x, depth, ctx, t, with_control, guess=False):
    """ControlNet + UNet graphs by hand; in guess mode residual k of n is scaled by
    logspace(-1, 0, n)[k] (diffusers' ControlNetModel(guess_mode=True))."""
    v, _, h, w = x.shape
    s = model.vae_scale_factor
    img = np.repeat(np.repeat(np.clip((depth + 1) / 2, 0, 1), s, 2), s, 3)
    img = np.broadcast_to(img, (v, 3, h * s, w * s)).astype(np.float32)
    feeds = {"sample": x, "timestep": np.full(v, t, np.int64), "encoder_hidden_states": ctx}
    res = model.graphs["controlnet"].run(dict(feeds, controlnet_cond=img))
    scales = np.logspace(-1, 0, len(res)) if guess else np.ones(len(res))
    for name, r, k in zip(model.graphs["controlnet"].outputs, res, scales):
        feeds[name] = r * np.float32(k) if with_control else np.zeros_like(r)
    return model.graphs["unet"].run(feeds)[0]


@pytest.mark.parametrize("mode", ["normal", "guess"])
def test_controlnet_modes_match_branchwise_formula(cnet_model, mode):
    m = cnet_model
    x, depth = _inputs(v=2, h=8, w=8, seed=4)
    prompts = ["white fox", "white fox, side view"]
    den = m.make_denoiser(mode, w_joint=5.0)
    eps = den(x, 640, depth, prompts)
    assert den.unet_calls == 1 and den.controlnet_calls == 1
    cond = m.encode_text(prompts)
    unc = np.repeat(m.encode_text([""]), 2, axis=0)
    e_c = _cnet_eps(m, x, depth, cond, 640, True, guess=mode == "guess")
    e_u = _cnet_eps(m, x, depth, unc, 640, mode == "normal")  # guess: no control in uncond
    np.testing.assert_allclose(eps, (1 - 5.0) * e_u + 5.0 * e_c, atol=2e-4, rtol=1e-4)


def test_controlnet_depth_matters_and_image_resolution_depth(cnet_model):
    m = cnet_model
    x, depth = _inputs(v=1, h=8, w=8, seed=5)
    den = m.make_denoiser("normal", w_joint=1.0)
    a = den(x, 500, depth, ["a vase"])
    b = den(x, 500, -depth, ["a vase"])
    assert np.abs(a - b).max() > 1e-5
    assert not np.allclose(m.make_denoiser("guess")(x, 500, depth, ["a vase"]),
                           m.make_denoiser("normal")(x, 500, depth, ["a vase"]))


def test_sample_size_comes_from_manifest(folder_copy, model):
    assert model.sample_size == 64  # a folder without the key: SD2's latent side
    _edit_manifest(folder_copy, lambda d: d.__setitem__("sample_size", 16))
    assert load_model(folder_copy, provider="cpu").sample_size == 16


def test_sampling_guidance_comes_from_manifest(folder_copy, model):
    assert model.guidance is None  # no "sampling" section: the preset's (paper's) guidance
    _edit_manifest(folder_copy, lambda d: d.__setitem__("sampling", {"guidance": "text", "reason": "measured"}))
    assert load_model(folder_copy, provider="cpu").guidance == "text"


def test_depth_normalization_comes_from_manifest(folder_copy, model):
    assert model.depth_options.normalize == "view"  # no key: SD2-depth's per-view normalization
    _edit_manifest(folder_copy, lambda d: d["depth"].__setitem__("normalize", "object"))
    assert load_model(folder_copy, provider="cpu").depth_options.normalize == "object"


@pytest.mark.parametrize("bad", ["absolute", 1, None])
def test_bad_depth_normalization(folder_copy, bad):
    _edit_manifest(folder_copy, lambda d: d["depth"].__setitem__("normalize", bad))
    with pytest.raises(ModelError, match=r"manifest.json: 'depth.normalize' is .*; expected one of view, object"):
        read_manifest(folder_copy, verify_checksums=False)


@pytest.mark.parametrize("bad, message", [
    ({"guidance": "both"}, r"'sampling.guidance' is 'both'; expected one of joint, text, joint\+text"),
    ("text", r"'sampling' should be an object, got str"),
])
def test_bad_sampling_guidance(folder_copy, bad, message):
    _edit_manifest(folder_copy, lambda d: d.__setitem__("sampling", bad))
    with pytest.raises(ModelError, match=r"manifest.json: " + message):
        read_manifest(folder_copy, verify_checksums=False)


@pytest.mark.parametrize("bad", [12, 0, -8, "64", True, 64.0])
def test_bad_sample_size(folder_copy, bad):
    _edit_manifest(folder_copy, lambda d: d.__setitem__("sample_size", bad))
    with pytest.raises(ModelError, match=r"manifest.json: 'sample_size' is .*expected a positive multiple of 8"):
        read_manifest(folder_copy, verify_checksums=False)
