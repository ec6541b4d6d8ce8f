"""The whole TexFusion run, stage by stage in the order of the paper's Figure 2 (DESIGN.md).

    mesh file -> prepare (1) -> UV atlas (2) -> cameras and texture sizes (3) -> geometry
    buffers (4, computed ahead inside SIMS) -> text (5) -> SIMS round 1 (6) -> SIMS round 2 (7)
    -> decode views (8) -> colour field (9) -> bake and write (10)

``texture_mesh`` returns a :class:`TexturedAsset` (mesh, texture array, decoded views, report)
whose ``save(path)`` writes every output atomically. The CLI's ``texfusion-rt texture`` is a thin
wrapper around it. Its stages are :func:`start_job` (1 and the model's settings) and
:func:`texture_steps` (the rest, a generator of the samplers' denoiser requests), which
:mod:`texfusion_rt.lockstep` also runs, for several meshes sharing each denoiser call.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import platform
import threading
import time
from contextlib import closing, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, TypeVar

import numpy as np

from . import __version__, outputs, preview
from .bake import bake_texture, rasterize_uv, seen_by_samples
from .colorfield import ColorField, fit_color_field
from .config import TextureConfig
from .errors import Cancelled, ConfigError, OutputError
from .guidance import guidance_for
from .mesh import PreparedMesh, is_trimesh, load_mesh
from .models import Model, load_model
from .raycast import RayCaster
from .rounds import rounds_requests
from .schedule import alphas_cumprod
from .sims import Requests, drive
from .texsize import round_layout

log = logging.getLogger(__name__)

ProgressFn = Callable[[dict], None]
_R = TypeVar("_R")


@dataclass(eq=False)
class TexturedAsset:
    """Result of :func:`texture_mesh`.

    mesh : the :class:`~texfusion_rt.mesh.PreparedMesh` (normalized frame, UV atlas).
    texture : (S, S, 3) float32 in [0, 1], row 0 at the top (v = 1).
    views : (N, 8h, 8w, 3) float32 in [0, 1], the decoded round-2 views.
    report : dict (config with the effective latent resolution, seed, model hash, coverage, UNet
        calls, timings, versions).
    seen : (S, S) bool, texels whose surface point some decoded view saw (the rest were filled
        by the bake); False outside the UV atlas. None when not computed.
    texel_xyz : (S, S, 3) float32, surface point of each texel center in the normalized frame
        (+y up, centred on the bounding box); zeros outside the UV atlas. None when not computed.
    cameras : the N cameras of ``views``.
    Of these, only mesh, texture, views and report are written by :meth:`save`.
    """

    mesh: object
    texture: np.ndarray
    views: np.ndarray
    report: dict = field(default_factory=dict)
    seen: np.ndarray | None = None
    texel_xyz: np.ndarray | None = None
    cameras: list = field(default_factory=list)

    def save(self, path: str | os.PathLike, config: TextureConfig | None = None) -> list[Path]:
        """Write ``OUT.glb``, ``OUT.obj`` (+ ``.mtl`` and texture), ``OUT.views.png``,
        ``OUT.preview.png`` and ``OUT.json`` for ``path`` = ``OUT`` (a ``.glb``/``.obj`` suffix is
        dropped), meshes in the frame ``config.output.frame`` names (default: the input's own).
        Missing folders above ``OUT`` are created (and removed again if the save fails).

        An ``OUT`` whose files would replace one of the input's (``mesh.source_files``: the mesh
        file, its MTL, its images, its glTF buffers) raises :class:`OutputError` before anything
        is written.

        One transaction (:func:`~texfusion_rt.outputs.transaction`): every file is written under a
        temporary name and fsynced, then all are renamed into place with ``OUT.json`` last; the JSON
        records the sha256 of each other file. Until those renames a previous result at ``OUT`` is
        untouched, and an error or interrupt before them (disk full included) leaves it so, with no
        temporary file behind. The advisory lock ``OUT.lock`` is held meanwhile
        (:func:`~texfusion_rt.outputs.output_lock`): a second writer of ``OUT`` waits its turn.
        Returns the written paths, ``OUT.json`` last."""
        cfg = config or TextureConfig()
        stem = outputs.output_stem(path)
        outputs.refuse_inputs(output_files(stem, cfg), getattr(self.mesh, "source_files", ()))
        t0 = time.perf_counter()
        with outputs.made_folder(stem.parent) as folder:
            if not os.access(folder, os.W_OK):
                raise OutputError(f"cannot write {stem}: folder {folder} is not writable")
            with outputs.output_lock(stem), outputs.transaction() as txn:
                self._write_all(stem, cfg, txn, t0)
        return [dest for _, dest in txn.staged]

    def _write_all(self, stem: Path, cfg: TextureConfig, txn, t0: float) -> None:
        """Write every output of :meth:`save` inside the transaction ``txn``, the JSON last."""
        m = self.mesh
        names = output_files(stem, cfg)
        bits = {"png": 8, "png16": 16, "exr": 32}[cfg.output.texture_format]
        T = np.asarray(m.to_normalized, np.float64)
        if cfg.output.frame == "input":
            vertices = m.input_frame_vertices()  # normals follow: the writers compute them from these
            faces = m.faces if np.linalg.det(T[:3, :3]) > 0 else m.faces[:, ::-1]
        else:
            vertices, faces = m.vertices, m.faces
        if "glb" in names:
            outputs.write_glb(names["glb"], vertices, faces, m.uv, self.texture)
        if "obj" in names:
            outputs.write_obj(names["obj"], vertices, faces, m.uv, self.texture,
                              texture_name=names["texture"].name, bits=bits)
        else:
            outputs.write_texture(names["texture"], self.texture, bits=bits)
        if "views" in names and len(self.views):
            outputs.write_views_grid(names["views"], list(self.views))
        if "preview" in names:
            part = preview.TexturedPart(m.vertices, m.faces, m.uv, self.texture)
            grid = preview.render_turntable([part], n_views=8, size=cfg.output.preview_size)
            outputs.write_texture(names["preview"], grid, bits=8)
        # the frame of the written meshes, and the input -> normalized map (x_norm = T @ (x_in, 1))
        self.report["frame"] = {"written": cfg.output.frame, "to_normalized": T.tolist()}
        # total = texture_mesh's time + this write (a second save replaces the first one's write)
        timings = self.report.setdefault("timings_s", {})
        before = timings.pop("total", 0.0) - timings.get("write", 0.0)
        timings["write"] = round(time.perf_counter() - t0, 3)
        timings["total"] = round(before + timings["write"], 3)
        self.report["outputs"] = [dest.name for _, dest in txn.staged] + [names["json"].name]
        self.report["sha256"] = txn.sha256()
        outputs.write_json(names["json"], self.report)


def output_files(stem: str | os.PathLike, config: TextureConfig | None = None) -> dict[str, Path]:
    """The files :meth:`TexturedAsset.save` writes for ``OUT`` = ``stem`` under ``config``, by
    role: "glb", "obj", "mtl", "texture" (``OUT.png`` or ``.exr``), "views", "preview", "json",
    and "lock" (``OUT.lock``, there while writing). Roles the config turns off are absent."""
    cfg = config or TextureConfig()
    stem = Path(stem)

    def named(suffix: str) -> Path:
        return stem.with_name(stem.name + suffix)

    out: dict[str, Path] = {}
    if "glb" in cfg.output.formats:
        out["glb"] = named(".glb")
    if "obj" in cfg.output.formats:
        out["obj"], out["mtl"] = named(".obj"), named(".mtl")
    out["texture"] = named(".exr" if cfg.output.texture_format == "exr" else ".png")
    if cfg.output.views:
        out["views"] = named(".views.png")
    if cfg.output.preview:
        out["preview"] = named(".preview.png")
    out["json"] = named(".json")
    out["lock"] = named(".lock")
    return out


class _Timer:
    def __init__(self, progress: ProgressFn | None, cancel=None):
        self.times: dict[str, float] = {}
        self.progress = progress
        self.cancel = cancel

    def check_cancel(self) -> None:
        if self.cancel is not None and self.cancel.is_set():
            raise Cancelled("texture_mesh was cancelled")

    @contextmanager
    def stage(self, name: str):
        self.check_cancel()
        if self.progress:
            self.progress({"stage": name})
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.times[name] = round(time.perf_counter() - t0, 3)


def texture_mesh(
    mesh,
    prompt: str,
    model,
    config: TextureConfig | None = None,
    seed: int = 0,
    progress: ProgressFn | None = None,
    cancel: threading.Event | None = None,
) -> TexturedAsset:
    """Texture ``mesh`` from ``prompt`` with TexFusion.

    mesh : a path to a mesh file, a ``trimesh.Trimesh`` or ``trimesh.Scene`` (loaded as a file
    would be, scene transforms applied) or a :class:`~texfusion_rt.mesh.PreparedMesh`.
    model : a model folder path or a loaded :class:`~texfusion_rt.models.Model`.
    config : :class:`~texfusion_rt.config.TextureConfig` (paper defaults). seed : the one seed of
    the run; every random draw comes from ``np.random.default_rng(seed)`` in a fixed order (round
    1, round 2, colour field), so the same seed, inputs and provider give the same bytes.
    progress : called with dicts ``{"stage": ...}`` and per-view ``{"round", "step", "steps",
    "view", "views"}`` events.
    cancel : a :class:`threading.Event`; once set (from any thread), the run raises
    :class:`~texfusion_rt.errors.Cancelled` after the current camera-step (or before the next
    stage). Nothing is written either way: writing is :meth:`TexturedAsset.save`.

    The stages are :func:`start_job` (prepare mesh, load model) and :func:`texture_steps` (the
    rest, a generator of denoiser requests), answered here by the model's guided denoiser
    (:func:`~texfusion_rt.sims.drive`); :func:`texfusion_rt.lockstep.texture_mesh_group` runs
    the same stages for several meshes with shared denoiser calls.
    """
    job = start_job(mesh, prompt, model, config, seed, progress, cancel)
    return drive(texture_steps(job), job.make_denoiser())


@dataclass(frozen=True, eq=False)
class Job:
    """One texturing run after its first two stages (:func:`start_job`): what
    :func:`texture_steps` needs.

    mesh : the :class:`~texfusion_rt.mesh.PreparedMesh`; caster : its RayCaster (pixel
    surface points, bake), sims_caster : the same at the model's depth resolution (SIMS views).
    prompt, seed : as given. model : the loaded :class:`~texfusion_rt.models.Model`. config : the config with the
    effective latent resolution. guidance : the effective guidance mode. abar : (N,) float64
    ``alphas_cumprod`` of the model's scheduler. rng : the run's generator. timer : the run's
    stage timer (progress, cancel). t_start : ``time.perf_counter()`` when the run began.
    """

    mesh: PreparedMesh
    caster: RayCaster
    sims_caster: RayCaster
    prompt: str
    seed: int
    model: Model
    config: TextureConfig
    guidance: str
    abar: np.ndarray
    rng: np.random.Generator
    timer: "_Timer"
    t_start: float

    def denoiser_settings(self) -> dict:
        """Keyword arguments of ``Model.make_denoiser`` for this run's guidance."""
        g = self.config.guidance
        return {"guidance": self.guidance, "w_joint": g.w_joint, "w_text": g.w_text,
                "negative_prompt": g.negative_prompt, "controlnet_scale": g.controlnet_scale}

    def make_denoiser(self):
        """The model's guided denoiser (:class:`~texfusion_rt.models.model.Denoiser`) for this run."""
        return self.model.make_denoiser(**self.denoiser_settings())


def start_job(mesh, prompt: str, model, config: TextureConfig | None = None, seed: int = 0,
              progress: ProgressFn | None = None, cancel: threading.Event | None = None) -> Job:
    """Stages 1 (prepare mesh) and the model's settings ("load model": loads ``model`` when it is
    a folder path) of :func:`texture_mesh`, whose docstring says what the arguments may be.
    Raises :class:`~texfusion_rt.errors.ConfigError` (prompt, seed, mesh argument),
    :class:`~texfusion_rt.errors.MeshError` (the mesh file), Cancelled."""
    cfg = config or TextureConfig()  # every section checked its values when it was built
    if not isinstance(prompt, str) or not prompt.strip():
        raise ConfigError("the prompt is empty; say what the texture should look like")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed {seed!r} must be a non-negative integer")
    timer = _Timer(progress, cancel)
    t_start = time.perf_counter()
    rng = np.random.default_rng(int(seed))

    with timer.stage("prepare mesh"):
        if isinstance(mesh, PreparedMesh):
            prepared = mesh
        elif not isinstance(mesh, (str, os.PathLike)) and not is_trimesh(mesh):
            raise ConfigError(f"mesh is a {type(mesh).__name__}; expected a mesh file path, a trimesh.Trimesh "
                              "or trimesh.Scene, or a PreparedMesh (texfusion_rt.load_mesh)")
        else:
            mc = cfg.mesh
            prepared = load_mesh(mesh, up=mc.up, front=mc.front, uv=mc.uv, max_faces=mc.max_faces)
        caster = RayCaster.from_mesh(prepared)

    with timer.stage("load model"):
        mdl = model if isinstance(model, Model) else load_model(
            model, provider=cfg.runtime.provider, threads=cfg.runtime.threads)
        # rounds.resolution and guidance.mode None: the model's (or the preset's) values
        cfg = effective_config(cfg, mdl)
        mode = cfg.guidance.mode
        # SIMS's views carry depth at the resolution the model reads it (image resolution for a
        # ControlNet) and normalized as it reads it, cast by the worker thread that computes
        # buffers ahead
        sims_caster = caster.with_depth(mdl.depth_scale, mdl.depth_options)
        abar = alphas_cumprod(mdl.scheduler_config, source=f"{mdl.folder}/manifest.json")
    return Job(mesh=prepared, caster=caster, sims_caster=sims_caster, prompt=prompt, seed=int(seed), model=mdl,
               config=cfg, guidance=mode, abar=abar, rng=rng, timer=timer, t_start=t_start)


def texture_steps(job: Job) -> Requests[TexturedAsset]:
    """Stages 6-10 of one run (SIMS rounds, decode, colour field, bake, report) as a generator of
    the rounds' denoiser requests (:func:`~texfusion_rt.rounds.rounds_requests`): send each
    request's eps (the guided denoiser's, :class:`~texfusion_rt.sims.DenoiseRequest`); returns
    the :class:`TexturedAsset`. The report's ``unet_calls`` counts the requests, i.e. the UNet
    calls that carried this run's views (one per request for the model's denoiser, alone or in
    a lockstep group). Closing the generator stops the SIMS worker thread."""
    cfg, mdl, prepared, caster, timer, rng = job.config, job.model, job.mesh, job.caster, job.timer, job.rng
    progress = timer.progress

    def on_event(ev) -> None:  # after every camera-step
        timer.check_cancel()
        if progress:
            progress({"round": ev.round, "step": ev.step + 1, "steps": ev.steps, "view": ev.view + 1,
                      "views": ev.views})

    with timer.stage("sims"):
        layout = round_layout(prepared, cfg.rounds.preset, cfg.rounds.resolution, cfg.bake.round2_fov_scale)
        bg_latent = mdl.background_latent(1.0) if cfg.rounds.background == "white" else None
        calls = _RequestCount()
        two = yield from calls.through(rounds_requests(
            prepared, job.prompt, job.abar, rng, cfg.rounds, raycaster=job.sims_caster, layout=layout,
            channels=mdl.latent_channels, callback=on_event, background_latent=bg_latent))

    with timer.stage("decode"):
        views = mdl.decode_views(np.asarray(two.x0_views, np.float32))  # (N, 8h, 8w, 3) in [0, 1]

    cameras = [buf.camera for buf in two.views]
    with timer.stage("colour field"):
        fitted = fit_views(caster, cameras, views, cfg, rng)

    with timer.stage("bake"):
        baked = bake_views(prepared, fitted, cfg)

    report = {
        "texfusion_rt": __version__,
        "mesh": {"source": prepared.source, "faces": prepared.n_faces, "vertices": prepared.n_vertices,
                 "uv": prepared.uv_source, "atlas_utilization": round(prepared.atlas_utilization, 4)},
        "prompt": job.prompt,
        "seed": job.seed,
        "model": {"folder": str(mdl.folder), "manifest_sha256": mdl.manifest_sha256,
                  "backbone": mdl.manifest.backbone, "provider": mdl.active_provider},
        "config": dataclasses.replace(cfg, runtime=dataclasses.replace(
            cfg.runtime, provider=mdl.active_provider)).to_dict(),
        "layout": dataclasses.asdict(layout),
        "unet_calls": calls.n,
        # share of the texels round 2's last views see that start round 2 from 0 (no round-1 x0)
        "round2_start_from_zero": (round(float(two.round2_from_zero), 4)
                                   if hasattr(two, "round2_from_zero") else None),
        "views": int(views.shape[0]),
        "texture_size": cfg.bake.texture_size,
        "texture_coverage": baked.coverage,
        "atlas_texels": baked.atlas_texels,
        "timings_s": dict(timer.times, total=round(time.perf_counter() - job.t_start, 3)),
        "versions": _versions(),
    }
    return TexturedAsset(mesh=prepared, texture=baked.texture, views=views, report=report,
                         seen=baked.seen, texel_xyz=baked.texel_xyz, cameras=cameras)


@dataclass(frozen=True, eq=False)
class FittedViews:
    """The colour field fitted to decoded views (stage 8), with the surface point and hit mask of
    every view pixel it was fitted to."""

    field: ColorField
    xyz: list  # per view (H, W, 3) float32
    masks: list  # per view (H, W) bool


@dataclass(frozen=True, eq=False)
class BakedTexture:
    """A baked UV texture (stage 9): ``texture`` (S, S, 3) sRGB in [0, 1], ``seen`` (S, S) bool
    (texels some view saw), ``texel_xyz`` (S, S, 3) their surface points, ``coverage`` the seen
    share of the atlas's texels and ``atlas_texels`` how many texels the atlas covers."""

    texture: np.ndarray
    seen: np.ndarray
    texel_xyz: np.ndarray
    coverage: float
    atlas_texels: int


def fit_views(caster: RayCaster, cameras, views: np.ndarray, cfg: TextureConfig,
              rng: np.random.Generator) -> FittedViews:
    """Distil views (N, H, W, 3) sRGB in [0, 1], seen by ``cameras``, into a colour field: each
    pixel's colour at the surface point its center ray hits (paper 4.2.2). Draws from ``rng``."""
    xyz, masks = [], []
    for camera in cameras:
        pts, hit = caster.surface_points(camera, views.shape[1:3])
        xyz.append(pts)
        masks.append(hit)
    if not any(m.any() for m in masks):
        raise ConfigError("no camera sees the mesh; check --up/--front and the mesh scale")
    return FittedViews(fit_color_field(xyz, list(views), masks, cfg.colorfield, rng), xyz, masks)


def bake_views(prepared: PreparedMesh, fitted: FittedViews, cfg: TextureConfig) -> BakedTexture:
    """The colour field queried at every texel of the mesh's UV atlas, texels no view saw filled
    from their seen neighbours (:mod:`texfusion_rt.bake`)."""
    S = cfg.bake.texture_size
    raster = rasterize_uv(prepared.vertices, prepared.faces, prepared.uv, (S, S))
    colors = fitted.field.query(raster.xyz)
    samples = np.concatenate([p[m] for p, m in zip(fitted.xyz, fitted.masks)])
    seen = seen_by_samples(raster.xyz, samples)
    texture = bake_texture(raster, colors, seen=seen, pad_texels=cfg.bake.pad_texels)
    seen_img = np.zeros(S * S, bool)
    seen_img[raster.texel] = seen
    texel_xyz = np.zeros((S * S, 3), np.float32)
    texel_xyz[raster.texel] = raster.xyz
    return BakedTexture(texture=np.clip(texture, 0.0, 1.0).astype(np.float32), seen=seen_img.reshape(S, S),
                        texel_xyz=texel_xyz.reshape(S, S, 3),
                        coverage=round(float(seen.mean()) if seen.size else 0.0, 4),
                        atlas_texels=int(raster.n_covered))


class _RequestCount:
    """Counts the requests a generator hands out: ``yield from count.through(requests)`` passes
    them on (and their answers back) unchanged and returns what ``requests`` returns; ``n`` is
    the number handed out. Closing it closes ``requests``."""

    def __init__(self) -> None:
        self.n = 0

    def through(self, requests: Requests[_R]) -> Requests[_R]:
        with closing(requests):
            try:
                request = next(requests)
                while True:
                    self.n += 1
                    request = requests.send((yield request))
            except StopIteration as done:
                return done.value


def effective_config(cfg: TextureConfig, model) -> TextureConfig:
    """``cfg`` with the values a None stands for under ``model`` (a loaded
    :class:`~texfusion_rt.models.Model` or its :class:`~texfusion_rt.models.manifest.Manifest`:
    anything with ``sample_size`` and ``guidance``): ``rounds.resolution`` the latent side the
    model was trained at, ``guidance.mode`` the model's own mode (manifest
    ``sampling.guidance``), else the preset's. The run report records this config, with
    ``runtime.provider`` the execution provider the model's sessions ran on."""
    cfg = dataclasses.replace(cfg, rounds=cfg.rounds.with_default_resolution(model.sample_size))
    mode = cfg.guidance.mode or model.guidance or guidance_for(cfg.rounds.preset)["guidance"]
    return dataclasses.replace(cfg, guidance=dataclasses.replace(cfg.guidance, mode=mode))


def _versions() -> dict:
    out = {"python": platform.python_version(), "numpy": np.__version__}
    for name in ("onnxruntime", "trimesh", "embreex", "xatlas", "OpenImageIO", "tokenizers"):
        try:
            mod = __import__(name)
            out[name] = str(getattr(mod, "__version__", "unknown"))
        except ImportError:
            out[name] = None
    return out
