"""Run configuration: frozen, typed dataclasses with the paper's defaults, loadable from TOML and
overridable with ``key=value`` strings (``--set rounds.steps=20``). Numpy-free, stdlib only.

Sections: ``mesh`` (:class:`MeshConfig`), ``rounds`` (:class:`~texfusion_rt.rounds.RoundsConfig`:
preset, steps, eta, tau, jitter), ``guidance`` (:class:`GuidanceConfig`), ``colorfield``
(:class:`~texfusion_rt.colorfield.ColorFieldConfig`), ``bake`` (:class:`BakeConfig`), ``output``
(:class:`OutputConfig`), ``runtime`` (:class:`RuntimeConfig`). A TOML file holds the same tables::

    [rounds]
    steps = 30
    [bake]
    texture_size = 2048
"""

from __future__ import annotations

import dataclasses
import sys
import types
import typing
from dataclasses import dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any, Literal

from .colorfield import ColorFieldConfig
from .errors import ConfigError
from .rounds import RoundsConfig

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib  # type: ignore[no-redef]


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
class GuidanceConfig:
    """Classifier-free guidance (paper appendix). mode None: the model's own mode where its
    manifest names one (``sampling.guidance``), else the preset's choice (object: joint, w_joint 5;
    human: joint+text, w_text 3). controlnet_scale : ControlNet backbone only,
    diffusers' ``controlnet_conditioning_scale``: every ControlNet residual is multiplied by it
    (in guess mode, ``joint``, also by ``logspace(-1, 0, n)`` as in diffusers)."""

    mode: Literal["joint", "text", "joint+text"] | None = None
    w_joint: float = 5.0
    w_text: float = 3.0
    negative_prompt: str = ""
    controlnet_scale: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.controlnet_scale < float("inf"):
            raise ConfigError(f"guidance.controlnet_scale = {self.controlnet_scale}; expected a finite "
                              "number >= 0 (1 = the ControlNet as trained)")


@dataclass(frozen=True)
class BakeConfig:
    """texture_size : output texture side (texels). pad_texels : island padding. round2_fov_scale :
    narrows round 2's cameras below the tight fit (1 = tight)."""

    texture_size: int = 1024
    pad_texels: int = 16
    round2_fov_scale: float = 1.0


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


@dataclass(frozen=True)
class RuntimeConfig:
    """provider : "cpu", "cuda" or None (CUDA when available). threads : intra-op threads (None: onnxruntime's default)."""

    provider: Literal["cpu", "cuda"] | None = None
    threads: int | None = None

    def __post_init__(self) -> None:
        if self.threads is not None and self.threads < 1:
            raise ConfigError(f"runtime.threads = {self.threads}; expected a positive integer (or none: "
                              "onnxruntime's default)")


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
