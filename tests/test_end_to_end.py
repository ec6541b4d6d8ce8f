"""End to end with the bundled tiny model: every shared mesh textured at a fast test config,
outputs re-opened and checked; determinism; bad inputs through the CLI leave nothing behind."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from conftest import FAST, MESH_FILES, MODEL, shared_mesh_path, validate_gltf


@pytest.fixture(scope="module")
def model():
    from texfusion_rt.models import load_model

    return load_model(MODEL)


def _fast_config(extra=()):
    from texfusion_rt.config import load_config

    return load_config(None, FAST + list(extra))


@pytest.mark.parametrize("name", MESH_FILES)
def test_every_shared_mesh_end_to_end(tmp_path, model, prepared, name):
    from texfusion_rt.bake import rasterize_uv
    from texfusion_rt.pipeline import texture_mesh

    cfg = _fast_config()
    mesh = prepared(name)
    asset = texture_mesh(mesh, "a colourful toy", model, config=cfg, seed=1)
    out = tmp_path / "asset"
    written = asset.save(out, cfg)
    names = {p.name for p in written}
    for suffix in (".glb", ".obj", ".mtl", ".png", ".views.png", ".preview.png", ".json"):
        assert "asset" + suffix in names, suffix
    tex = asset.texture
    assert tex.shape == (128, 128, 3) and np.all(np.isfinite(tex)) and tex.min() >= 0 and tex.max() <= 1
    # every atlas texel is covered: the asset's atlas is the UV rasterization of the mesh, and
    # each of its texels holds either its own colour (some view saw it) or, filled by the bake,
    # exactly the colour of a texel a view saw
    raster = rasterize_uv(mesh.vertices, mesh.faces, mesh.uv, (128, 128))
    atlas = np.zeros(128 * 128, bool)
    atlas[raster.texel] = True
    np.testing.assert_array_equal(asset.texel_xyz.reshape(-1, 3)[raster.texel], raster.xyz)
    assert not asset.texel_xyz.reshape(-1, 3)[~atlas].any()
    seen = asset.seen.reshape(-1)[raster.texel]
    assert seen.any()
    colours = tex.reshape(-1, 3)[raster.texel]
    seen_colours = {c.tobytes() for c in colours[seen]}
    assert all(c.tobytes() in seen_colours for c in colours[~seen])
    rep = json.loads((tmp_path / "asset.json").read_text())
    assert rep["unet_calls"] > 0 and rep["seed"] == 1 and 0 < rep["texture_coverage"] <= 1
    assert rep["model"]["manifest_sha256"] and rep["config"]["rounds"]["steps"] == 2
    assert rep["config"]["rounds"]["resolution"] == 32 and asset.views.shape[1:] == (256, 256, 3)
    assert asset.seen.shape == (128, 128) and asset.texel_xyz.shape == (128, 128, 3)
    assert not asset.seen.reshape(-1)[np.setdiff1d(np.arange(128 * 128), raster.texel)].any()
    for stage in ("prepare mesh", "sims", "decode", "colour field", "bake", "total"):
        assert stage in rep["timings_s"]
    # re-open: GLB and OBJ come back with UVs and an image
    for fname in ("asset.glb", "asset.obj"):
        loaded = trimesh.load(tmp_path / fname, force="mesh")
        assert loaded.visual.uv is not None and len(loaded.visual.uv) == len(loaded.vertices)
        img = getattr(loaded.visual.material, "baseColorTexture", None) or getattr(loaded.visual.material, "image", None)
        assert img is not None and img.size == (128, 128)
        assert len(loaded.faces) == mesh.n_faces
    report = validate_gltf(tmp_path / "asset.glb")
    assert report["numErrors"] == 0, [m for m in report["messages"] if m["severity"] == 0][:3]


def test_same_seed_same_bytes_and_other_seed_differs(model, prepared, tmp_path):
    from texfusion_rt.pipeline import texture_mesh

    cfg = _fast_config()
    mesh = prepared("rabbit.obj")
    a = texture_mesh(mesh, "a wooden rabbit", model, config=cfg, seed=7)
    b = texture_mesh(mesh, "a wooden rabbit", model, config=cfg, seed=7)
    c = texture_mesh(mesh, "a wooden rabbit", model, config=cfg, seed=8)
    assert a.texture.tobytes() == b.texture.tobytes()
    assert a.views.tobytes() == b.views.tobytes()
    assert a.texture.tobytes() != c.texture.tobytes()
    a.save(tmp_path / "a", cfg)
    b.save(tmp_path / "b", cfg)
    assert (tmp_path / "a.png").read_bytes() == (tmp_path / "b.png").read_bytes()


@pytest.mark.parametrize("normal", ["z", "y"])
def test_a_two_triangle_quad_is_seen(tmp_path, model, normal):
    """A plane facing a pair of cameras mirrored across it (normal +z: azimuths +a and -a) is hit
    at the same points by both; the texels the views saw must still count as seen."""
    from texfusion_rt.pipeline import texture_mesh

    corners = {"z": [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], "y": [[0, 0, 0], [1, 0, 0], [1, 0, 1], [0, 0, 1]]}
    path = tmp_path / "quad.obj"
    trimesh.Trimesh(np.array(corners[normal], float), [[0, 1, 2], [0, 2, 3]], process=False).export(path)
    asset = texture_mesh(path, "a painting", model, config=_fast_config(["bake.texture_size=64"]), seed=0)
    assert asset.mesh.n_faces == 2
    assert asset.report["texture_coverage"] > 0.95
    atlas = asset.texel_xyz.any(axis=-1)
    assert asset.seen[atlas].mean() > 0.95


def test_latent_resolution_comes_from_the_model(model, prepared, tmp_path):
    """rounds.resolution unset: the model's sample_size (the bundled folder has no key: 64, as
    before); the report shows the effective value and an explicit setting still wins."""
    import shutil

    from texfusion_rt.models import load_model
    from texfusion_rt.pipeline import texture_mesh

    assert model.sample_size == 64
    folder = tmp_path / "m16"
    shutil.copytree(MODEL, folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["sample_size"] = 16
    (folder / "manifest.json").write_text(json.dumps(manifest))
    m16 = load_model(folder)
    mesh = prepared("suzanne.ply")
    unset = [s for s in FAST if not s.startswith("rounds.resolution")]
    a = texture_mesh(mesh, "a toy", m16, config=_fast_config_from(unset), seed=4)
    assert a.report["config"]["rounds"]["resolution"] == 16 and a.views.shape[1:] == (128, 128, 3)
    b = texture_mesh(mesh, "a toy", m16, config=_fast_config_from(unset + ["rounds.resolution=16"]), seed=4)
    assert a.texture.tobytes() == b.texture.tobytes() and a.views.tobytes() == b.views.tobytes()
    c = texture_mesh(mesh, "a toy", m16, config=_fast_config_from(FAST), seed=4)
    assert c.report["config"]["rounds"]["resolution"] == 32 and c.views.shape[1:] == (256, 256, 3)


def test_guidance_mode_comes_from_the_model(model, prepared, tmp_path):
    """guidance.mode unset: the model's own mode (manifest sampling.guidance) before the preset's
    joint; the report shows the effective mode; an explicit guidance.mode still wins."""
    import shutil

    from texfusion_rt.models import load_model
    from texfusion_rt.pipeline import texture_mesh

    folder = tmp_path / "mtext"
    shutil.copytree(MODEL, folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["sampling"] = {"guidance": "text"}
    (folder / "manifest.json").write_text(json.dumps(manifest))
    mtext = load_model(folder)
    mesh = prepared("suzanne.ply")
    a = texture_mesh(mesh, "a toy", model, config=_fast_config_from(FAST), seed=4)
    b = texture_mesh(mesh, "a toy", mtext, config=_fast_config_from(FAST), seed=4)
    c = texture_mesh(mesh, "a toy", mtext, config=_fast_config_from(FAST + ["guidance.mode=joint"]), seed=4)
    d = texture_mesh(mesh, "a toy", model, config=_fast_config_from(FAST + ["guidance.mode=text"]), seed=4)
    assert a.report["config"]["guidance"]["mode"] == "joint" and b.report["config"]["guidance"]["mode"] == "text"
    assert c.report["config"]["guidance"]["mode"] == "joint"
    assert a.texture.tobytes() == c.texture.tobytes() and b.texture.tobytes() == d.texture.tobytes()
    assert a.texture.tobytes() != b.texture.tobytes()


def test_depth_normalization_comes_from_the_model(model, prepared, tmp_path, monkeypatch):
    """A folder whose manifest says depth.normalize = "object" gets depth maps on that fixed map
    in every SIMS view (no surface of suzanne comes within 0.8 of the camera target's distance, so
    none reaches 0.5), where the per-view default maps each view's nearest surface to 1."""
    import shutil

    from texfusion_rt.models import load_model
    from texfusion_rt.models.model import Model
    from texfusion_rt.pipeline import texture_mesh

    folder = tmp_path / "mobject"
    shutil.copytree(MODEL, folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["depth"]["normalize"] = "object"
    (folder / "manifest.json").write_text(json.dumps(manifest))
    seen: dict[str, list] = {}
    make = Model.make_denoiser

    def recording(self, *args, **kwargs):
        den = make(self, *args, **kwargs)

        def call(x, t, depth, prompts, *a, **k):
            seen.setdefault(self.depth_options.normalize, []).append(depth.reshape(len(depth), -1).max(axis=1))
            return den(x, t, depth, prompts, *a, **k)
        return call

    monkeypatch.setattr(Model, "make_denoiser", recording)
    mesh = prepared("suzanne.ply")
    texture_mesh(mesh, "a toy", load_model(folder), config=_fast_config_from(FAST), seed=4)
    texture_mesh(mesh, "a toy", model, config=_fast_config_from(FAST), seed=4)
    per_view, absolute = np.concatenate(seen["view"]), np.concatenate(seen["object"])
    assert len(per_view) == len(absolute) > 0
    assert per_view.min() > 0.9 and absolute.max() < 0.5  # (a nearest pixel at an edge is averaged)


def _fast_config_from(items):
    from texfusion_rt.config import load_config

    return load_config(None, list(items))


def test_independent_sampler_end_to_end_with_the_consistency_measures(model, prepared):
    """rounds.sampler = independent through the whole pipeline: one UNet call per step, the
    same outputs' shapes, and the consistency instruments read what the asset exposes."""
    from texfusion_rt.consistency import cross_view_disagreement, single_colour_fraction, two_tone_split
    from texfusion_rt.pipeline import texture_mesh
    from texfusion_rt.raycast import RayCaster

    mesh = prepared("suzanne.ply")
    asset = texture_mesh(mesh, "a red toy", model, config=_fast_config(["rounds.sampler=independent"]), seed=5)
    rep = asset.report
    assert rep["config"]["rounds"]["sampler"] == "independent"
    assert rep["unet_calls"] == 2 + 1 and rep["views"] == 9 and len(asset.cameras) == 9
    assert asset.views.shape == (9, 256, 256, 3) and np.all(np.isfinite(asset.texture))
    again = texture_mesh(mesh, "a red toy", model, config=_fast_config(["rounds.sampler=independent"]), seed=5)
    assert again.texture.tobytes() == asset.texture.tobytes()
    dis = cross_view_disagreement(asset.views, asset.cameras, RayCaster.from_mesh(asset.mesh), n_points=4000)
    assert dis.points > 500 and np.isfinite(dis.mean) and dis.mean >= 0
    one = single_colour_fraction(asset.texture, asset.seen)
    assert 0 < one.fraction <= 1 and one.texels == int(asset.seen.sum())
    split = two_tone_split(asset.texel_xyz, asset.texture, "red", "blue", mask=asset.seen)
    assert split.n_upper > 0 and split.n_lower > 0


def test_lead_view_head_asks_one_view_per_lead_step(model, prepared):
    """rounds.lead_steps = 1 at 2 round-1 steps: the first step denoises the lead (front) view
    alone, the second all 18 jittered views, round 2 its 9; the views joining at step 2 start
    from the lead view's carried background (tests/test_sims.py checks the values)."""
    from texfusion_rt.pipeline import texture_mesh

    mesh = prepared("suzanne.ply")
    asset = texture_mesh(mesh, "a red toy", model, config=_fast_config(["rounds.lead_steps=1"]), seed=5)
    assert asset.report["unet_calls"] == 1 + 18 + 9
    plain = texture_mesh(mesh, "a red toy", model, config=_fast_config(), seed=5)
    assert plain.report["unet_calls"] == 18 + 18 + 9


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "texfusion_rt.cli.main", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=600)


def test_cli_texture_writes_outputs(tmp_path):
    mesh = shared_mesh_path("rabbit.obj")
    sets = [x for s in FAST for x in ("--set", s)]
    r = _cli("texture", str(mesh), "-p", "a stone rabbit", "-m", str(MODEL), "-o", str(tmp_path / "rabbit"),
             "--seed", "3", *sets)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "rabbit.glb").exists() and (tmp_path / "rabbit.json").exists()
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize(
    "case",
    ["bad_mesh", "missing_model", "bad_model", "bad_option", "bad_set", "unwritable", "empty_prompt"],
)
def test_cli_bad_inputs_exit_2_and_leave_nothing(tmp_path, case):
    mesh = str(shared_mesh_path("rabbit.obj"))
    model = str(MODEL)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    out = str(out_dir / "x")
    extra: list[str] = []
    prompt = "a rabbit"
    if case == "bad_mesh":
        bad = tmp_path / "broken.ply"
        bad.write_text("not a mesh")
        mesh = str(bad)
    elif case == "missing_model":
        model = str(tmp_path / "nowhere")
    elif case == "bad_model":
        bad = tmp_path / "model"
        bad.mkdir()
        (bad / "manifest.json").write_text("{not json")
        model = str(bad)
    elif case == "bad_option":
        extra = ["--texture-size", "5"]
    elif case == "bad_set":
        extra = ["--set", "rounds.steps=lots"]
    elif case == "unwritable":
        out = str(tmp_path / "no" / "such" / "dir" / "x")
    elif case == "empty_prompt":
        prompt = "  "
    r = _cli("texture", mesh, "-p", prompt, "-m", model, "-o", out, *extra)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("texfusion-rt: error")]
    assert len(lines) == 1 and "Traceback" not in r.stderr
    assert list(out_dir.iterdir()) == []


def test_interrupted_save_leaves_no_outputs(tmp_path, model, prepared, monkeypatch):
    import texfusion_rt
    import texfusion_rt.preview as preview

    cfg = _fast_config()
    asset = texfusion_rt.texture_mesh(prepared("fuze.obj"), "a cup", model=model, config=cfg, seed=0)

    def interrupt(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(preview, "render_turntable", interrupt)
    with pytest.raises(KeyboardInterrupt):
        asset.save(tmp_path / "cup", cfg)
    assert list(tmp_path.iterdir()) == []  # GLB and OBJ were written first, then removed
