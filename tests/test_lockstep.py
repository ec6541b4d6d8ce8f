"""Several meshes in lockstep (texfusion_rt.lockstep): a group gives each job what texture_mesh
gives it alone; the denoiser answers a batch of views from different meshes as it answers each
view alone; a broken job fails alone; mismatched configs are refused; cancel and early close
leave no worker thread behind."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from conftest import FAST, MODEL, REPO
from texfusion_rt.config import load_config
from texfusion_rt.errors import Cancelled, MeshError
from texfusion_rt.lockstep import GroupJob, group_key, texture_mesh_group
from texfusion_rt.models import load_model
from texfusion_rt.pipeline import start_job, texture_mesh, texture_steps
from texfusion_rt.sims import DenoiseRequest, answer

CNET_MODEL = REPO / "models" / "tiny-sd15-controlnet-depth"
VASE = REPO / "examples" / "vase.obj"


@pytest.fixture(scope="module")
def model():
    return load_model(MODEL)


@pytest.fixture(scope="module")
def cnet_model():
    return load_model(CNET_MODEL)


def _cfg(extra=()):
    return load_config(None, [*FAST, "bake.texture_size=64", *extra])


@pytest.fixture(scope="module")
def meshes(prepared):
    """bunny and suzanne prepared once (bunny's atlas takes seconds), and the example vase's path."""
    return prepared("bunny.ply"), prepared("suzanne.ply"), VASE


def _jobs(cfg, meshes):
    bunny, suzanne, vase = meshes
    return [GroupJob(bunny, "a red bunny", cfg, seed=1), GroupJob(suzanne, "a blue monkey", cfg, seed=2),
            GroupJob(vase, "a green vase", cfg, seed=3)]


def _sampler_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("sims-ahead")]


@pytest.mark.parametrize("settings", [[], ["rounds.sync_steps=1"], ["rounds.sampler=independent"]])
def test_group_gives_each_job_its_texture_mesh_bytes(model, meshes, settings):
    """Three meshes, prompts and seeds in one group against each through texture_mesh, the group
    on a freshly loaded model (its own text-embedding cache, so prompts are encoded in a batch).
    Measured with the tiny model on the CPU provider (onnxruntime 1.x): byte-identical textures
    and decoded views (max abs difference 0.0), so this asserts equality; a provider whose batched
    kernels round differently would show here first. ``unet_calls`` is the same per job: every
    call of the group carried one request of each job. SIMS camera-steps (V = 1 per job), a
    synchronized head and the independent sampler (V = 9 per job)."""
    cfg = _cfg(settings)
    jobs = _jobs(cfg, meshes)
    alone = [texture_mesh(j.mesh, j.prompt, model, config=j.config, seed=j.seed) for j in jobs]
    together = texture_mesh_group(jobs, load_model(MODEL))
    for a, g in zip(alone, together):
        assert not isinstance(g, Exception), g
        np.testing.assert_array_equal(g.texture, a.texture)
        np.testing.assert_array_equal(g.views, a.views)
        assert g.report["unet_calls"] == a.report["unet_calls"] > 0
        assert g.report["lockstep"]["group_size"] == 3
        assert g.report["lockstep"]["shared_calls"] == g.report["unet_calls"]
        assert "lockstep" not in a.report
        same = {k: v for k, v in a.report.items() if k != "timings_s"}
        assert {k: v for k, v in g.report.items() if k in same} == same


@pytest.mark.parametrize("mode", ["joint", "text", "joint+text"])
@pytest.mark.parametrize("backbone", ["sd2-depth", "sd15-controlnet-depth"])
def test_denoiser_answers_a_batch_of_views_as_each_view_alone(model, cnet_model, mode, backbone):
    """V = 3 views with their own prompts and depth in one call against three calls of V = 1,
    under every guidance mode and both backbones (ControlNet with image-resolution depth)."""
    mdl = model if backbone == "sd2-depth" else cnet_model
    den = mdl.make_denoiser(mode, w_joint=5.0, w_text=3.0, negative_prompt="blurry")
    rng = np.random.default_rng(0)
    h = w = 8
    s = mdl.depth_scale
    x = rng.standard_normal((3, 4, h, w), dtype=np.float32)
    depth = rng.uniform(-1, 1, (3, 1, s * h, s * w)).astype(np.float32)
    prompts = ["a red bunny, front view", "a blue monkey, side view", "a green vase, top view"]
    calls0 = den.unet_calls
    batch = answer(den, DenoiseRequest(x, 613, depth, tuple(prompts), (None,) * 3))
    assert den.unet_calls == calls0 + 1
    single = np.concatenate([den(x[n:n + 1], 613, depth[n:n + 1], [prompts[n]]) for n in range(3)])
    np.testing.assert_allclose(batch, single, rtol=0, atol=1e-5)
    assert np.abs(single[0] - single[1]).max() > 1e-3  # the views' inputs do matter


def test_broken_job_fails_alone(model, tmp_path):
    """A mesh file with no faces is a MeshError in its slot; the other jobs finish as they
    would alone."""
    empty = tmp_path / "empty.obj"
    empty.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    cfg = _cfg()
    good = GroupJob(VASE, "a green vase", cfg, seed=3)
    out = texture_mesh_group([GroupJob(empty, "nothing", cfg), good], model)
    assert isinstance(out[0], MeshError)
    alone = texture_mesh(good.mesh, good.prompt, model, config=cfg, seed=good.seed)
    np.testing.assert_array_equal(out[1].texture, alone.texture)
    assert out[1].report["lockstep"]["shared_calls"] == 0  # its partner never asked for a call


def test_job_failing_inside_its_stages_fails_alone(model):
    """An error raised inside one job's SIMS (here its progress callback, in the middle of round
    1) becomes that job's exception, its worker thread stops, and the other job finishes."""
    cfg = _cfg()

    def progress(ev):
        if ev.get("job") == 0 and ev.get("step") == 2:
            raise RuntimeError("job 0 broke")

    jobs = [GroupJob(VASE, "a green vase", cfg, seed=4), GroupJob(VASE, "a green vase", cfg, seed=3)]
    out = texture_mesh_group(jobs, model, progress=progress)
    assert isinstance(out[0], RuntimeError) and str(out[0]) == "job 0 broke"
    alone = texture_mesh(VASE, "a green vase", model, config=cfg, seed=3)
    np.testing.assert_array_equal(out[1].texture, alone.texture)
    assert _sampler_threads() == []


def test_different_group_keys_are_refused(model):
    a, b = _cfg(), _cfg(["rounds.steps=3"])
    assert group_key(a) == group_key(_cfg(["colorfield.iterations=4"])) != group_key(b)
    with pytest.raises(ValueError, match="group_key"):
        texture_mesh_group([GroupJob(VASE, "a vase", a), GroupJob(VASE, "a vase", b)], model)


def test_cancel_stops_the_group_after_the_current_camera_step(model, meshes):
    cancel = threading.Event()
    seen = []

    def progress(ev):
        if "view" in ev:
            seen.append(ev["job"])
            if len(seen) == 4:
                cancel.set()

    with pytest.raises(Cancelled):
        texture_mesh_group(_jobs(_cfg(), meshes), model, progress=progress, cancel=cancel)
    assert seen[:3] == [0, 1, 2] and len(seen) <= 6
    assert _sampler_threads() == []


def test_closing_a_run_midway_stops_its_worker_thread(model):
    """A pipeline generator closed in the middle of round 1 (a lockstep group that stops early)
    leaves no SIMS worker thread behind."""
    job = start_job(VASE, "a green vase", model, _cfg(), seed=3)
    den = job.make_denoiser()
    steps = texture_steps(job)
    request = next(steps)
    for _ in range(3):
        request = steps.send(answer(den, request))
    assert len(_sampler_threads()) == 1
    steps.close()
    assert _sampler_threads() == []
