"""Run configuration: frozen, typed dataclasses with the paper's defaults, loadable from TOML and
overridable with ``key=value`` strings (``--set rounds.steps=20``) or typed ``(key, value)`` pairs
(the command-line flags). Standard library only: every other module may import it, and a section
checks its own values when it is built (``__post_init__``), so a bad value fails at load with a
one-line :class:`~texfusion_rt.errors.ConfigError` naming its key.

Sections: ``mesh`` (:class:`MeshConfig`), ``rounds`` (:class:`RoundsConfig`: preset, steps, eta,
tau, jitter), ``guidance`` (:class:`GuidanceConfig`), ``colorfield`` (:class:`ColorFieldConfig`),
``bake`` (:class:`BakeConfig`), ``output`` (:class:`OutputConfig`), ``runtime``
(:class:`RuntimeConfig`). A TOML file holds the same tables::

    [rounds]
    steps = 30
    [bake]
    texture_size = 2048
"""

from __future__ import annotations

import dataclasses
import math
import sys
import types
import typing
from dataclasses import dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any, Literal

from .errors import ConfigError

if typing.TYPE_CHECKING:  # annotations only: numpy loads when ColorFieldConfig.resolutions runs
    import numpy as np

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib  # type: ignore[no-redef]


# ------------------------------------------------------------------------- choices and defaults

Preset = Literal["object", "human"]
"""Camera preset (:mod:`texfusion_rt.cameras`): the 9 object cameras or the 24 human ones."""
Renoise = Literal["shared", "fresh"]
"""Re-noising of visited texels (:func:`~texfusion_rt.sims.sims`): eps_i once per step or fresh."""
Sampler = Literal["sims", "independent"]
"""What runs the two rounds (:func:`~texfusion_rt.rounds.run_rounds`)."""
GuidanceMode = Literal["joint", "text", "joint+text"]
"""Classifier-free guidance mode (:mod:`texfusion_rt.guidance`, which also takes ControlNet's
names for two of them)."""

# Paper appendix: 50 uniformly spaced DDIM steps with t truncated to (300, 1000).
DEFAULT_STEPS = 50
DEFAULT_T_MIN = 300
DEFAULT_T_MAX = 1000
# Latent view side when neither the config nor a model says otherwise (SD2's 64 x 64 latents);
# the pipeline fills ``RoundsConfig.resolution`` from the model's ``sample_size``.
DEFAULT_RESOLUTION = 64


@dataclass(frozen=True)
class MeshConfig:
    """up, front : input axes that become +y and +x. uv : keep the file's UVs when valid ("auto"),
    insist on them ("keep") or always build a new atlas ("xatlas"). max_faces : refuse larger meshes
    (None: the atlas limit)."""

    up: Literal["+x", "-x", "+y", "-y", "+z", "-z"] = "+y"
    front: Literal["+x", "-x", "+y", "-y", "+z", "-z"] = "+x"
    uv: Literal["auto", "keep", "xatlas"] = "auto"
    max_faces: int | None = None


@dataclass(frozen=True)
class RoundsConfig:
    """Settings of the two rounds; defaults follow the paper's appendix.

    steps, t_min, t_max : round 1's DDIM levels (50 inside (300, 1000)).
    round2_t : the level round 2 starts from (500). round2_steps : its steps down to t_min; None
        keeps round 1's spacing (14 for the defaults).
    eta : DDIM noise scale (1); tau1, tau2 : temperatures of the rounds (1, 0; the paper's tau1
        is 0.5, which narrows a colour-free prompt's colours: the rounds module doc).
    jitter : round-1 jitter and duplication; None means the preset's default (object: yes,
        2 copies x 9 = 18 views per step; human: the 24 fixed cameras in both rounds).
    jitter_copies, jitter_deg : 2 draws per camera, up to 10 degrees on azimuth and elevation.
    renoise : "shared" (Algorithm 1, eps_i once per step) or "fresh".
    resolution : latent view size h = w; None means the model's ``sample_size`` (64 for SD2),
        filled in by the pipeline (:meth:`with_default_resolution`); the rounds run at
        :data:`DEFAULT_RESOLUTION` when it is still None.
    sampler : "sims" (both rounds of SIMS, :func:`texfusion_rounds`) or "independent" (every view
        on its own, :func:`independent_rounds`: the ablation baseline).
    background : what the pixels that miss the mesh show the denoiser. "lead" (default): the
        step's first view (the lead, the front camera) carries its whole image from step to step
        with its own DDIM steps, and every view of the next step renders that image at its own
        background pixels, so all views follow one colour decision; round 2 starts it from round
        1's background x0. "carry": each view carries its own image, rendered by view n of the
        next step (the same base camera, re-jittered in round 1). "unit": fresh N(0, 1) every
        camera-step; "sigma": fresh N(0, 1 - alpha_i) (the paper's "Gaussian noise of standard
        deviation sigma_i"); "white": fresh samples of the level-i marginal of a white picture's
        latent. Beyond the paper, measured with the toy model on bunny (20 steps,
        bench/bench_toy.py): any fresh background, even the exact marginal of the white training
        background, drags the object's colour (one full-frame view: "a red object" comes out pink
        or purple where plain DDIM on the same view gives red; two rounds: named colours 2/8 with
        "unit", 8/8 with "carry" and "lead"); "carry" lets each view decide a colour of its own
        on a colour-free prompt, "lead" one for all (the :mod:`~texfusion_rt.rounds` module doc).
    round2_from : "last" (the paper's z_{0,lr}: the last step's aggregated x0), "latest"
        (each texel's most recent x0 prediction over round 1, so texels the last step's views
        missed do not start round 2 from 0) or "views" (default: the last step's x0 views projected
        densely onto round 2's texture, :func:`~texfusion_rt.rounds.project_views`: a view's
        pixel centers show a fifth to an eighth of the round-1 texels it covers, so after
        Algorithm 1's nearest-texel write (``footprint1 = 1``) "last" leaves half of the texels
        round 2 reads at 0; measured with the toy model at 20 steps, the share of round 2's read
        texels that start from 0 is then 0.49-0.62 with "last", 0.04-0.09 "latest", 0.01-0.03
        "views" on bunny and suzanne; after the default footprint write "last" 0.09, "views"
        0.015 on suzanne, ``tests/test_round2_start.py``; "views" 0.014-0.028 on "an object",
        8 seeds: the texels only sub-pixel rays past a silhouette show start from 0).
    advance_unvisited : carry texels no view of a step visited to the next level with a DDIM step
        on their latest x0 (default; Algorithm 1 leaves them a level behind).
    sync_steps : the first steps of round 1 as synchronized-x0 texture DDIM
        (:func:`~texfusion_rt.sims.synchronized_steps_requests`) over the 9 fixed cameras
        (``sync_fixed``) or the step's jittered ones, before the sequential SIMS steps.
    lead_steps : the first steps of round 1's SIMS run with the step's first camera alone (the
        front view, jittered as the others), the lead view; under ``background = "carry"`` a view
        that joins later starts its carried background from the lead view's. Beyond the paper, off
        by default; what it measured: the :mod:`~texfusion_rt.rounds` module doc.
    view_prompts : append ", <front|side|rear|top> view" to the prompt per view.
    footprint1, footprint2 : the rounds' write-back (3, 3): 1 is Algorithm 1's R^-1 (a view
        writes the texels its pixel centers show: 13-21 % of those its pixels cover on bunny and
        suzanne, in both rounds, at 16 and 64 latent pixels), an odd s > 1 writes every texel inside a hit pixel's footprint,
        found by casting s x s rays per pixel, each texel from the pixel that covers most of it
        (``footprint`` of :func:`~texfusion_rt.sims.sims_requests`; why and what it measured: the
        :mod:`~texfusion_rt.rounds` module doc).
    """

    preset: Preset = "object"
    steps: int = DEFAULT_STEPS
    t_min: int = DEFAULT_T_MIN
    t_max: int = DEFAULT_T_MAX
    round2_t: int = 500
    round2_steps: int | None = None
    eta: float = 1.0
    tau1: float = 1.0
    tau2: float = 0.0
    jitter: bool | None = None
    jitter_copies: int = 2
    jitter_deg: float = 10.0
    renoise: Renoise = "shared"
    resolution: int | None = None
    sampler: Sampler = "sims"
    round2_from: Literal["last", "latest", "views"] = "views"
    advance_unvisited: bool = True
    sync_steps: int = 0
    sync_fixed: bool = True
    lead_steps: int = 0
    view_prompts: bool = True
    background: Literal["carry", "lead", "unit", "sigma", "white"] = "lead"
    footprint1: int = 3
    footprint2: int = 3

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ConfigError(f"rounds.steps = {self.steps}; expected at least 1")
        if not 0 <= self.t_min < self.t_max <= 1000:
            raise ConfigError(f"rounds.t_min, t_max = {self.t_min}, {self.t_max}; expected 0 <= t_min < t_max <= 1000")
        if not (self.eta >= 0 and 0 <= self.tau1 <= 1 and 0 <= self.tau2 <= 1):
            raise ConfigError("rounds.eta must be >= 0 and rounds.tau1, tau2 in [0, 1]")
        for name in ("footprint1", "footprint2"):
            s = getattr(self, name)
            if s < 1 or s % 2 == 0:
                raise ConfigError(f"rounds.{name} = {s}; expected an odd number, 1 (nearest texel) or more")
        if self.lead_steps < 0:
            raise ConfigError(f"rounds.lead_steps = {self.lead_steps}; expected 0 or more")
        if self.resolution is not None and (self.resolution < 8 or self.resolution % 8):
            raise ConfigError(f"rounds.resolution = {self.resolution}; expected a multiple of 8, at least 8 "
                              "(or none: the model's sample_size)")

    def with_default_resolution(self, sample_size: int) -> "RoundsConfig":
        """This config with ``resolution`` set to ``sample_size`` (the model's latent side) when
        it is None; an explicit resolution is kept."""
        return self if self.resolution is not None else replace(self, resolution=int(sample_size))

    @property
    def latent_resolution(self) -> int:
        """The effective latent view side: ``resolution``, or :data:`DEFAULT_RESOLUTION` when None."""
        return DEFAULT_RESOLUTION if self.resolution is None else int(self.resolution)


@dataclass(frozen=True)
class GuidanceConfig:
    """Classifier-free guidance (paper appendix). mode None: the model's own mode where its
    manifest names one (``sampling.guidance``), else the preset's choice
    (:data:`~texfusion_rt.guidance.PRESET_GUIDANCE`; object: joint, w_joint 5; human: joint+text,
    w_text 3). controlnet_scale : ControlNet backbone only,
    diffusers' ``controlnet_conditioning_scale``: every ControlNet residual is multiplied by it
    (in guess mode, ``joint``, also by ``logspace(-1, 0, n)`` as in diffusers)."""

    mode: GuidanceMode | None = None
    w_joint: float = 5.0
    w_text: float = 3.0
    negative_prompt: str = ""
    controlnet_scale: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.controlnet_scale < float("inf"):
            raise ConfigError(f"guidance.controlnet_scale = {self.controlnet_scale}; expected a finite "
                              "number >= 0 (1 = the ControlNet as trained)")


@dataclass(frozen=True)
class ColorFieldConfig:
    """Hash grid, MLP and optimizer settings of the colour field (:mod:`texfusion_rt.colorfield`
    explains the defaults).

    levels : L, number of resolution levels.
    features : F, feature entries per table row.
    log2_table : log2 of T, rows per level table.
    base_resolution, finest_resolution : N_min and N_max, cells across [-0.5, 0.5] at the
        coarsest and finest level; the growth factor b follows from them.
    hidden, layers : width and number of hidden ReLU layers of the MLP (0 layers: linear + sigmoid).
    iterations, lr : Adam steps and learning rate (the paper: about 100, 0.01).
    perceptual_weight : weight of the structure term; 0 trains on L2 only, on uniformly drawn pixels.
    structure : ``"gradient"`` (gradient difference loss) or ``"ssim"`` (1 - SSIM), see colorfield.
    batch : pixel slots per iteration (patches of ``patch x patch``; background slots are skipped).
    patch : patch side in pixels (shrunk to fit the smallest view).
    ssim_window : SSIM window side; with ``structure="ssim"``, ``patch`` must be a multiple of it.
    query_chunk : points per chunk in :meth:`~texfusion_rt.colorfield.ColorField.query`, bounding its memory.
    silhouette_margin : hit pixels within this many pixels of the background are left out of the
        fit (1; 0 fits every hit pixel, as the paper does): the decoder tints them with the
        background (colorfield module doc, "the silhouette margin").
    """

    levels: int = 8
    features: int = 2
    log2_table: int = 18
    base_resolution: int = 16
    finest_resolution: int = 512
    hidden: int = 64
    layers: int = 1
    iterations: int = 100
    lr: float = 0.01
    perceptual_weight: float = 1.0
    batch: int = 8192
    patch: int = 4
    ssim_window: int = 8
    structure: Literal["gradient", "ssim"] = "gradient"
    query_chunk: int = 65536
    silhouette_margin: int = 1

    def __post_init__(self) -> None:
        positive = ("levels", "features", "base_resolution", "finest_resolution", "hidden",
                    "batch", "patch", "ssim_window", "query_chunk")
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "structure":
                if value not in ("gradient", "ssim"):
                    raise ConfigError(f"colorfield.structure = {value!r}; expected 'gradient' or 'ssim'")
                continue
            if f.name in ("lr", "perceptual_weight"):
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                    raise ConfigError(f"colorfield.{f.name} = {value!r}; expected a finite number")
            elif isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"colorfield.{f.name} = {value!r}; expected an integer")
            if f.name in positive and value < 1:
                raise ConfigError(f"colorfield.{f.name} = {value!r}; expected at least 1")
        if not 4 <= self.log2_table <= 26:
            raise ConfigError(f"colorfield.log2_table = {self.log2_table}; expected 4..26")
        if self.levels * (1 << self.log2_table) >= 2**31:
            raise ConfigError(
                f"colorfield.levels * 2^log2_table = {self.levels << self.log2_table}; expected < 2^31 rows")
        if self.finest_resolution < self.base_resolution:
            raise ConfigError(
                f"colorfield.finest_resolution = {self.finest_resolution} is below base_resolution = "
                f"{self.base_resolution}")
        if self.silhouette_margin < 0:
            raise ConfigError(f"colorfield.silhouette_margin = {self.silhouette_margin}; expected 0 or more")
        if self.layers < 0 or self.iterations < 0:
            raise ConfigError(f"colorfield.layers = {self.layers}, iterations = {self.iterations}; "
                              "expected values >= 0")
        if not self.lr > 0:
            raise ConfigError(f"colorfield.lr = {self.lr}; expected > 0")
        if self.perceptual_weight < 0:
            raise ConfigError(f"colorfield.perceptual_weight = {self.perceptual_weight}; expected >= 0")
        if self.structure == "ssim" and self.patch % self.ssim_window:
            raise ConfigError(f"colorfield.patch = {self.patch} is not a multiple of ssim_window = "
                              f"{self.ssim_window}")

    @property
    def table_size(self) -> int:
        """T, rows per level."""
        return 1 << self.log2_table

    @property
    def growth_factor(self) -> float:
        """b of instant-NGP eq. 3: ``exp((ln N_max - ln N_min) / (L - 1))`` (1 for one level)."""
        if self.levels == 1:
            return 1.0
        return math.exp((math.log(self.finest_resolution) - math.log(self.base_resolution)) / (self.levels - 1))

    def resolutions(self) -> tuple[int, ...]:
        """N_l of every level, ``floor(N_min * b^l)`` (instant-NGP eq. 2), capped at N_max."""
        b = self.growth_factor
        return tuple(min(int(math.floor(self.base_resolution * b**l + 1e-6)), self.finest_resolution)
                     for l in range(self.levels))


@dataclass(frozen=True)
class BakeConfig:
    """texture_size : output texture side (texels). pad_texels : island padding. round2_fov_scale :
    narrows round 2's cameras below the tight fit (1 = tight)."""

    texture_size: int = 1024
    pad_texels: int = 16
    round2_fov_scale: float = 1.0

    def __post_init__(self) -> None:
        if not 16 <= self.texture_size <= 4096:
            raise ConfigError(f"bake.texture_size = {self.texture_size}; expected 16..4096")
        if self.pad_texels < 0:
            raise ConfigError(f"bake.pad_texels = {self.pad_texels}; expected >= 0")
        if not 0.2 <= self.round2_fov_scale <= 1.0:
            raise ConfigError(f"bake.round2_fov_scale = {self.round2_fov_scale}; expected 0.2..1")


@dataclass(frozen=True)
class OutputConfig:
    """formats : mesh files to write. texture_format : png (8-bit), png16 or exr.
    views, preview : write OUT.views.png and OUT.preview.png. frame : coordinates of the written
    GLB/OBJ: "input" (the input file's own, flattened frame: the inverse of
    ``PreparedMesh.to_normalized``) or "normalized" (+y up, +x front, unit cube); OUT.json records
    ``to_normalized`` either way."""

    formats: tuple[Literal["glb", "obj"], ...] = ("glb", "obj")
    frame: Literal["input", "normalized"] = "input"
    texture_format: Literal["png", "png16", "exr"] = "png"
    views: bool = True
    preview: bool = True
    preview_size: int = 256

    def __post_init__(self) -> None:
        if not self.formats:
            raise ConfigError("output.formats is empty; expected glb and/or obj")


@dataclass(frozen=True)
class RuntimeConfig:
    """provider : "cpu", "cuda" or None (CUDA when available). threads : intra-op threads (None:
    ``OMP_NUM_THREADS`` where set, else onnxruntime's default; :func:`texfusion_rt.models.default_threads`)."""

    provider: Literal["cpu", "cuda"] | None = None
    threads: int | None = None

    def __post_init__(self) -> None:
        if self.threads is not None and self.threads < 1:
            raise ConfigError(f"runtime.threads = {self.threads}; expected a positive integer (or none: "
                              "OMP_NUM_THREADS, else onnxruntime's default)")


@dataclass(frozen=True)
class TextureConfig:
    """Everything a ``texfusion-rt texture`` run needs besides mesh, prompt, model and seed."""

    mesh: MeshConfig = field(default_factory=MeshConfig)
    rounds: RoundsConfig = field(default_factory=RoundsConfig)
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    colorfield: ColorFieldConfig = field(default_factory=ColorFieldConfig)
    bake: BakeConfig = field(default_factory=BakeConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# ------------------------------------------------------------------------- building from data


def _type_name(tp) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value: Any, tp, where: str):
    """Check/convert ``value`` to the annotated type ``tp``; ConfigError names ``where``."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{where} = {value!r}; expected one of {', '.join(repr(a) for a in args)}")
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        if isinstance(value, str) and value.lower() in ("none", "null") and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{where} = {value!r} is not allowed")
    if origin is tuple:
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} = {value!r}; expected a list")
        inner = args[0] if args else Any
        return tuple(_coerce(v, inner, f"{where}[{i}]") for i, v in enumerate(value))
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "yes", "no", "1", "0"):
            return value.lower() in ("true", "yes", "1")
        raise ConfigError(f"{where} = {value!r}; expected true or false")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} = {value!r}; expected an integer")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} = {value!r}; expected a number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} = {value!r}; expected a string")
        return value
    if is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where} must be a table of settings, got {value!r}")
        return from_dict(tp, value, where)
    return value


def from_dict(cls, data: dict, where: str = ""):
    """Build dataclass ``cls`` from nested dicts, checking names and types."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        prefix = f"{where}." if where else ""
        raise ConfigError(f"unknown setting {prefix}{unknown[0]}; known: {', '.join(sorted(names))}")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}" if where else k) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where or cls.__name__}: {exc}") from None


def _merge(base, updates: dict, where: str = ""):
    """``base`` (a dataclass) with ``updates`` (nested dict) applied."""
    hints = typing.get_type_hints(type(base))
    names = {f.name for f in fields(base)}
    changes = {}
    for k, v in updates.items():
        path = f"{where}.{k}" if where else k
        if k not in names:
            raise ConfigError(f"unknown setting {path}; known: {', '.join(sorted(names))}")
        current = getattr(base, k)
        if is_dataclass(current) and isinstance(v, dict):
            changes[k] = _merge(current, v, path)
        else:
            changes[k] = _coerce(v, hints[k], path)
    try:
        return replace(base, **changes)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where or type(base).__name__}: {exc}") from None


Override = str | tuple[str, Any]


def load_config(path: str | Path | None = None, overrides: typing.Iterable[Override] = ()) -> TextureConfig:
    """Defaults, then the TOML file (if any), then the overrides in order (a later one for the
    same key wins). An override is a ``"section.key=value"`` string (``--set``, value in TOML
    syntax) or a ``("section.key", value)`` pair of an already typed value (a command-line flag)."""
    cfg = TextureConfig()
    if path is not None:
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ConfigError(f"{p.name}: config file not found ({p})") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{p.name}: cannot read config: {exc}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{p.name}: invalid TOML: {exc}") from None
        cfg = _merge(cfg, data)
    return apply_settings(cfg, overrides)


def apply_settings(cfg: TextureConfig, overrides: typing.Iterable[Override]) -> TextureConfig:
    """``cfg`` with the overrides applied in order (as :func:`load_config` takes them)."""
    for item in overrides:
        cfg = apply_override(cfg, item) if isinstance(item, str) else apply_setting(cfg, *item)
    return cfg


def parse_value(text: str) -> Any:
    """A ``--set`` value: TOML syntax (numbers, true/false, quoted strings, [lists]) or a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_setting(cfg: TextureConfig, key: str, value: Any) -> TextureConfig:
    """``cfg`` with the setting ``key`` (``"section.key"``) set to ``value``, checked against its
    annotated type like a TOML value."""
    parts = [p for p in key.strip().split(".") if p]
    if len(parts) < 2:
        raise ConfigError(f"setting {key!r}: expected section.key (e.g. rounds.steps)")
    nested: dict = {}
    cur = nested
    for p in parts[:-1]:
        cur[p] = {}
        cur = cur[p]
    cur[parts[-1]] = value
    return _merge(cfg, nested)


def apply_override(cfg: TextureConfig, item: str) -> TextureConfig:
    """Apply one ``section.key=value`` override."""
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected section.key=value")
    key, text = item.split("=", 1)
    if len([p for p in key.strip().split(".") if p]) < 2:
        raise ConfigError(f"--set {item!r}: expected section.key=value (e.g. rounds.steps=20)")
    return apply_setting(cfg, key, parse_value(text.strip()))
