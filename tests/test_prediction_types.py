"""What the UNet predicts, and scheduler settings a folder leaves out.

A ``v_prediction`` (or ``sample``) model's guided output becomes epsilon inside the denoiser; one
DDIM step with it must equal diffusers' ``DDIMScheduler.step`` configured with that prediction
type (DDIM parity, per step, eta 0 and eta 1 with the same noise). The manifest accepts the
prediction types diffusers' DDIM knows, refuses others in one line, and fills diffusers' defaults
for every scheduler key the runtime reads.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from texfusion_rt.errors import ModelError
from texfusion_rt.models import load_model, read_manifest
from texfusion_rt.schedule import ddim_coefficients, ddim_step

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "models" / "tiny-sd2-depth"
SD2 = {"num_train_timesteps": 1000, "beta_start": 0.00085, "beta_end": 0.012, "beta_schedule": "scaled_linear",
       "clip_sample": False, "set_alpha_to_one": False, "steps_offset": 1}


def _edit_manifest(folder: Path, fn) -> None:
    p = folder / "manifest.json"
    data = json.loads(p.read_text())
    fn(data)
    p.write_text(json.dumps(data))


def _with_prediction(data: dict, kind: str) -> None:
    data["prediction_type"] = kind
    data["scheduler"]["prediction_type"] = kind


@pytest.fixture()
def folder_copy(tmp_path):
    dst = tmp_path / "m"
    shutil.copytree(BUNDLED, dst)
    return dst


def _diffusers_step(kind, out, x, t, eta=0.0, noise=None):
    torch = pytest.importorskip("torch")
    diffusers = pytest.importorskip("diffusers")
    sched = diffusers.DDIMScheduler(**SD2, prediction_type=kind)
    sched.set_timesteps(50)
    kw = {"variance_noise": torch.from_numpy(noise)} if noise is not None else {}
    r = sched.step(torch.from_numpy(out), int(t), torch.from_numpy(x), eta=eta, **kw)
    return r.prev_sample.numpy(), r.pred_original_sample.numpy(), int(t) - 1000 // 50


def _ours(eps, x, abar, t, t_prev, eta=0.0, noise=None):
    return ddim_step(x, eps, ddim_coefficients(float(abar[t]), float(abar[t_prev]), eta=eta, tau=1.0), noise)


@pytest.mark.parametrize("kind", ["v_prediction", "sample"])
@pytest.mark.parametrize("eta", [0.0, 1.0])
def test_converted_prediction_steps_like_diffusers_ddim(kind, eta):
    """The conversion alone, on random model outputs: DDIM parity per step at 3 timesteps."""
    from texfusion_rt.schedule import alphas_cumprod, epsilon_from_prediction

    abar = alphas_cumprod(SD2)
    rng = np.random.default_rng(1)
    for t in (981, 501, 321):
        x = rng.standard_normal((2, 4, 8, 8), dtype=np.float32)
        out = rng.standard_normal((2, 4, 8, 8), dtype=np.float32)
        noise = rng.standard_normal((2, 4, 8, 8), dtype=np.float32) if eta else None
        ref_prev, ref_x0, t_prev = _diffusers_step(kind, out, x, t, eta, noise)
        eps = epsilon_from_prediction(out, x, float(abar[t]), kind)
        prev, x0 = _ours(eps, x, abar, t, t_prev, eta, noise)
        np.testing.assert_allclose(x0, ref_x0, atol=1e-5 * max(1.0, np.abs(ref_x0).max()))
        np.testing.assert_allclose(prev, ref_prev, atol=1e-5 * max(1.0, np.abs(ref_prev).max()))


@pytest.mark.parametrize("mode", ["joint", "joint+text"])
def test_v_prediction_model_denoiser_steps_like_diffusers_ddim(folder_copy, mode):
    """The bundled UNet read as a v-prediction model: the guided denoiser returns epsilon, and
    DDIM with it equals diffusers' DDIM step on the guided v (the same UNet's guided output)."""
    _edit_manifest(folder_copy, lambda d: _with_prediction(d, "v_prediction"))
    v_model = load_model(folder_copy, provider="cpu", threads=2)
    eps_model = load_model(BUNDLED, provider="cpu", threads=2)  # same weights: its output is the raw v
    assert v_model.prediction_type == "v_prediction" and eps_model.prediction_type == "epsilon"
    rng = np.random.default_rng(2)
    x = rng.standard_normal((2, 4, 8, 8), dtype=np.float32)
    depth = rng.uniform(-1, 1, (2, 1, 8, 8)).astype(np.float32)
    prompts = ["a teapot, front view", "a teapot, side view"]
    from texfusion_rt.schedule import alphas_cumprod

    abar = alphas_cumprod(v_model.scheduler_config)
    for t in (961, 401):
        v = eps_model.make_denoiser(mode)(x, t, depth, prompts)
        eps = v_model.make_denoiser(mode)(x, t, depth, prompts)
        assert not np.allclose(eps, v)
        ref_prev, ref_x0, t_prev = _diffusers_step("v_prediction", v, x, t)
        prev, x0 = _ours(eps, x, abar, t, t_prev)
        scale = max(1.0, float(np.abs(ref_prev).max()), float(np.abs(ref_x0).max()))
        np.testing.assert_allclose(x0, ref_x0, atol=1e-5 * scale)
        np.testing.assert_allclose(prev, ref_prev, atol=1e-5 * scale)


@pytest.mark.parametrize("kind", ["epsilon", "v_prediction", "sample"])
def test_manifest_accepts_known_prediction_types(folder_copy, kind):
    _edit_manifest(folder_copy, lambda d: _with_prediction(d, kind))
    assert read_manifest(folder_copy, verify_checksums=False).prediction_type == kind


def test_manifest_refuses_an_unknown_prediction_type_in_one_line(folder_copy):
    _edit_manifest(folder_copy, lambda d: _with_prediction(d, "flow"))
    with pytest.raises(ModelError) as err:
        read_manifest(folder_copy, verify_checksums=False)
    msg = str(err.value)
    assert "\n" not in msg and "prediction_type 'flow' is not supported (known: epsilon, v_prediction, sample)" in msg


def test_manifest_refuses_contradicting_prediction_types(folder_copy):
    _edit_manifest(folder_copy, lambda d: d["scheduler"].__setitem__("prediction_type", "v_prediction"))
    with pytest.raises(ModelError, match="scheduler.prediction_type 'v_prediction' contradicts prediction_type 'epsilon'"):
        read_manifest(folder_copy, verify_checksums=False)


def test_missing_scheduler_keys_take_diffusers_defaults(folder_copy):
    """A folder whose scheduler settings leave out what diffusers defaults: the manifest's own
    prediction type, and diffusers' linear 1e-4 .. 2e-2 over 1000 steps."""
    diffusers = pytest.importorskip("diffusers")

    def strip(d):
        for key in ("prediction_type", "num_train_timesteps", "beta_start", "beta_end", "beta_schedule",
                    "trained_betas"):
            d["scheduler"].pop(key, None)

    _edit_manifest(folder_copy, strip)
    model = load_model(folder_copy, provider="cpu")
    sc = model.scheduler_config
    assert sc["prediction_type"] == "epsilon"
    assert (sc["num_train_timesteps"], sc["beta_schedule"], sc["beta_start"], sc["beta_end"]) == (1000, "linear", 0.0001, 0.02)
    from texfusion_rt.schedule import alphas_cumprod

    for cls in (diffusers.DDIMScheduler, diffusers.PNDMScheduler):
        np.testing.assert_allclose(alphas_cumprod(sc), cls().alphas_cumprod.numpy(), rtol=2e-6)
    _edit_manifest(folder_copy, lambda d: d.__setitem__("prediction_type", "v_prediction"))
    assert load_model(folder_copy, provider="cpu").scheduler_config["prediction_type"] == "v_prediction"


def test_scheduler_key_of_the_wrong_type_is_refused(folder_copy):
    _edit_manifest(folder_copy, lambda d: d["scheduler"].__setitem__("beta_schedule", 3))
    with pytest.raises(ModelError, match="'scheduler.beta_schedule' should be str, got int"):
        read_manifest(folder_copy, verify_checksums=False)
