"""The toy-model toolchain (``texfusion-rt export toy``) on a few pictures and a few steps, so the
script cannot rot: procedural shapes in the runtime's frame, pictures and depth in the runtime's
convention, captions of the documented grammar, and a model folder written through the diffusers
export path that the runtime loads and runs. It never trains the bundled model (that takes tens of
minutes: ``models/README.md``). Needs the ``export`` extra."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("diffusers")

from texfusion_rt.consistency import NAMED_COLOURS  # noqa: E402

pytestmark = pytest.mark.export
REPO = Path(__file__).resolve().parents[1]
TOKENIZER = REPO / "models" / "tiny-sd2-depth" / "tokenizer.json"


def test_procedural_shapes_are_normalized_and_varied():
    from texfusion_rt.export.toy import procedural_mesh

    rng = np.random.default_rng(3)
    extents, faces = [], []
    for _ in range(12):
        v, f = procedural_mesh(rng)
        lo, hi = v.min(axis=0), v.max(axis=0)
        assert np.allclose(0.5 * (lo + hi), 0.0, atol=1e-9)  # bounding box centred
        assert np.isclose(np.max(hi - lo), 1.0)  # largest side 1
        extents.append(tuple(np.round(hi - lo, 2)))
        faces.append(len(f))
    assert len(set(extents)) == 12 and len(set(faces)) > 3


def test_pictures_follow_the_runtime_conventions():
    from texfusion_rt.cameras import orbit_camera
    from texfusion_rt.export.toy import BACKGROUND, example_mesh, render_view
    from texfusion_rt.raycast import RayCaster

    v, f = example_mesh()
    caster = RayCaster(v, f)
    cam = orbit_camera(0.0, 30.0, 50.0)
    upper, lower = np.array(NAMED_COLOURS["red"]), np.array(NAMED_COLOURS["blue"])
    img, depth = render_view(caster, cam, 128, 16, upper, lower)
    assert img.shape == (128, 128, 3) and img.dtype == np.uint8 and depth.shape == (16, 16)
    # background white, depth -1 there; the object's depth in (-1, 1], near high
    assert tuple(img[0, 0]) == (round(255 * BACKGROUND),) * 3
    assert depth[0, 0] == -1.0 and depth.max() <= 1.0 and depth.max() > 0.9
    # two-tone split at world mid-height: red pixels above blue pixels in the picture
    px = img.reshape(-1, 3).astype(float) / 255
    rows = np.repeat(np.arange(128), 128)
    red = np.linalg.norm(px - upper, axis=1) < 0.05
    blue = np.linalg.norm(px - lower, axis=1) < 0.05
    assert red.sum() > 50 and blue.sum() > 50
    assert rows[red].mean() < rows[blue].mean()


def test_caption_grammar():
    from texfusion_rt.export.toy import NOUNS, random_caption

    rng = np.random.default_rng(0)
    mix = {"named": 1.0, "two_tone": 1.0, "free": 1.0}
    seen = {"named": 0, "two_tone": 0, "free": 0}
    for _ in range(300):
        text, upper, lower = random_caption(rng, mix)
        words = text.split()
        assert words[0] in ("a", "an") and words[-1] in NOUNS
        if " and " in text:
            seen["two_tone"] += 1
            assert words[1] in NAMED_COLOURS and words[3] in NAMED_COLOURS and words[1] != words[3]
            assert np.abs(upper - np.array(NAMED_COLOURS[words[1]])).max() <= 0.05 + 1e-9
            assert np.abs(lower - np.array(NAMED_COLOURS[words[3]])).max() <= 0.05 + 1e-9
        elif len(words) == 3:
            seen["named"] += 1
            assert words[1] in NAMED_COLOURS and np.array_equal(upper, lower)
        else:
            seen["free"] += 1
            assert np.array_equal(upper, lower) and upper.max() - upper.min() > 0.2  # saturated
    assert min(seen.values()) > 50


def test_export_toy_writes_a_model_the_runtime_runs(tmp_path):
    from texfusion_rt.models import load_model

    out = tmp_path / "toy"
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
    # the CLIP BPE list from a model folder's tokenizer.json (no wheel needed)
    cmd = [sys.executable, "-m", "texfusion_rt.cli.main", "export", "toy", str(out), "--meshes", "3",
           "--views-per-mesh", "4", "--vae-steps", "2", "--unet-steps", "2", "--seed", "5", "-q",
           "--clip-vocab", str(TOKENIZER)]
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["sample_size"] == 16
    tr = manifest["training"]
    assert tr["data"]["pictures"] == 12 and tr["vae"]["steps"] == 2 and tr["unet"]["steps"] == 2
    assert manifest["exporter"]["source"]["kind"] == "toy"
    assert manifest["sampling"]["guidance"] == "text"
    assert 0.0 < manifest["scaling_factor"] == pytest.approx(tr["vae"]["scaling_factor"], rel=1e-4)
    model = load_model(out)
    assert model.guidance == "text"
    rng = np.random.default_rng(0)
    x = rng.standard_normal((1, 4, 16, 16)).astype(np.float32)
    depth = np.zeros((1, 1, 16, 16), np.float32)
    eps = model.make_denoiser()(x, 500, depth, ["a red object, front view"])
    assert eps.shape == x.shape and np.isfinite(eps).all()
    img = model.vae_decode(x)
    assert img.shape == (1, 3, 128, 128)


def test_export_toy_bad_option_is_one_line(tmp_path):
    res = subprocess.run([sys.executable, "-m", "texfusion_rt.cli.main", "export", "toy", str(tmp_path / "m"),
                          "--unet-steps", "0"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    assert len(res.stderr.strip().splitlines()) == 1 and "--unet-steps" in res.stderr
    assert not (tmp_path / "m").exists()
