"""``manifest.json`` of a model folder: schema, parsing and validation (no onnxruntime).

The format is documented in ``models/README.md``. :func:`read_manifest` refuses, each with a
:class:`~texfusion_rt.errors.ModelError` whose message names the file: a missing or unparsable
manifest, an unknown ``format_version``, a missing key, a file name that leaves the folder, a
missing file, a sha256 mismatch, and an optional key of the wrong kind. Graph signatures are
checked later against the ONNX sessions (:mod:`texfusion_rt.models.session`).

Scheduler keys the runtime reads (``num_train_timesteps``, ``beta_start``, ``beta_end``,
``beta_schedule``, ``trained_betas``, ``prediction_type``) take diffusers' defaults when absent
(:data:`texfusion_rt.schedule.SCHEDULER_DEFAULTS`), as diffusers itself reads such a folder.

Optional top-level keys: ``sample_size`` (int, the UNet's latent side h = w it was trained at, a
positive multiple of 8: 64 for SD2, 16 for a toy model; folders written before the key existed
get :data:`DEFAULT_SAMPLE_SIZE`); ``sampling`` (object, the settings the model was made to be
sampled with, used where the user's configuration leaves them open): ``sampling.guidance``, one
of :data:`GUIDANCE_MODES`, replaces the preset's guidance mode (the paper's ``joint`` for objects)
unless ``guidance.mode`` is set; other keys of ``sampling`` (a ``reason``, say) are kept as text.
``depth.normalize`` (one of :data:`texfusion_rt.depth.NORMALIZATIONS`): how the model reads depth,
``"view"`` (SD2-depth's per-view normalization) when absent, ``"object"`` for a model trained on
depth over the camera's fixed range (``export toy --depth-normalize object``).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_args

from ..config import GuidanceMode
from ..depth import NORMALIZATIONS
from ..errors import ModelError
from ..schedule import PREDICTION_TYPES, SCHEDULER_DEFAULTS
from .graphs import CONTROLNET_ROLES, GRAPH_ROLES, GraphSpec, TensorSpec

FORMAT_NAME = "texfusion-rt-model"
FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
# latent side of a folder whose manifest has no "sample_size" (SD2's 64 x 64 latents)
DEFAULT_SAMPLE_SIZE = 64
# what ``sampling.guidance`` may name (the guidance modes without ControlNet's aliases)
GUIDANCE_MODES = get_args(GuidanceMode)

# backbone kind -> graph roles it must name, and where its depth goes
BACKBONE_GRAPHS = {"sd2-depth": GRAPH_ROLES, "sd15-controlnet-depth": CONTROLNET_ROLES}
DEPTH_POSITION = {"sd2-depth": "last", "sd15-controlnet-depth": "controlnet"}

_REQUIRED = {
    "format": str,
    "format_version": int,
    "backbone": str,
    "precision": str,
    "latent_channels": int,
    "vae_scale_factor": int,
    "scaling_factor": (int, float),
    "prediction_type": str,
    "scheduler": dict,
    "text": dict,
    "depth": dict,
    "graphs": dict,
    "files": dict,
    "exporter": dict,
}
_REQUIRED_TEXT = {"tokenizer": str, "max_length": int, "hidden_size": int, "bos_id": int,
                  "eos_id": int, "pad_id": int}
_REQUIRED_DEPTH = {"channels": int, "position": str, "range": list, "unconditional_value": (int, float)}
# scheduler keys the runtime reads; a missing one takes diffusers' default (SCHEDULER_DEFAULTS)
_SCHEDULER_TYPES = {"num_train_timesteps": int, "beta_start": (int, float), "beta_end": (int, float),
                    "beta_schedule": str, "prediction_type": str}


@dataclass(frozen=True)
class Manifest:
    """Parsed, validated ``manifest.json``.

    ``graphs`` maps a role (``text_encoder``, ``unet``, ``vae_encoder``, ``vae_decoder``) to its
    :class:`GraphSpec`; ``files`` maps each file name (relative to the folder) to its sha256 hex
    digest; ``raw`` is the whole JSON object; ``sha256`` is the digest of the manifest file itself.
    """

    folder: Path
    format_version: int
    backbone: str
    precision: str
    latent_channels: int
    vae_scale_factor: int
    scaling_factor: float
    prediction_type: str
    scheduler: dict
    text: dict
    depth: dict
    graphs: dict[str, GraphSpec]
    files: dict[str, str]
    exporter: dict
    sha256: str
    raw: dict = field(repr=False)
    sample_size: int = DEFAULT_SAMPLE_SIZE
    guidance: str | None = None
    depth_normalize: str = "view"

    def __getitem__(self, key: str) -> Any:  # dict-like access to the raw JSON
        return self.raw[key]

    def get(self, key: str, default: Any = None) -> Any:
        return self.raw.get(key, default)

    def path_of(self, name: str) -> Path:
        """Absolute path of a file named in the manifest (already checked to stay inside)."""
        return self.folder / name


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while True:
            block = fh.read(chunk)
            if not block:
                break
            h.update(block)
    return h.hexdigest()


def _check_keys(obj: dict, required: dict, where: str, mpath: Path) -> None:
    for key, typ in required.items():
        if key not in obj:
            raise ModelError(f"{mpath}: missing key '{where}{key}'")
        val = obj[key]
        if isinstance(val, bool) or not isinstance(val, typ):
            names = typ.__name__ if isinstance(typ, type) else "/".join(t.__name__ for t in typ)
            raise ModelError(f"{mpath}: '{where}{key}' should be {names}, got {type(val).__name__}")


def _sample_size(raw: dict, mpath: Path) -> int:
    """The optional ``sample_size``: a positive multiple of 8, DEFAULT_SAMPLE_SIZE when absent."""
    if "sample_size" not in raw:
        return DEFAULT_SAMPLE_SIZE
    val = raw["sample_size"]
    if isinstance(val, bool) or not isinstance(val, int) or val < 8 or val % 8:
        raise ModelError(f"{mpath}: 'sample_size' is {val!r}; expected a positive multiple of 8 "
                         "(the UNet's latent side, e.g. 64 for SD2)")
    return val


def _sampling_guidance(raw: dict, mpath: Path) -> str | None:
    """The optional ``sampling.guidance`` (None when absent)."""
    if "sampling" not in raw:
        return None
    sampling = raw["sampling"]
    if not isinstance(sampling, dict):
        raise ModelError(f"{mpath}: 'sampling' should be an object, got {type(sampling).__name__}")
    mode = sampling.get("guidance")
    if mode is not None and mode not in GUIDANCE_MODES:
        raise ModelError(f"{mpath}: 'sampling.guidance' is {mode!r}; expected one of {', '.join(GUIDANCE_MODES)}")
    return mode


def _depth_normalize(depth: dict, mpath: Path) -> str:
    """The optional ``depth.normalize`` ("view" when absent)."""
    value = depth.get("normalize", "view")
    if value not in NORMALIZATIONS:
        raise ModelError(f"{mpath}: 'depth.normalize' is {value!r}; expected one of {', '.join(NORMALIZATIONS)}")
    return value


def _scheduler(sched: dict, prediction: str, mpath: Path) -> dict:
    """The manifest's scheduler settings with diffusers' default for every key the runtime reads
    and the folder leaves out (``prediction_type``: the manifest's top-level one), type-checked;
    a ``scheduler.prediction_type`` that contradicts the top-level one is refused."""
    out = {**SCHEDULER_DEFAULTS, "prediction_type": prediction, **sched}
    _check_keys(out, _SCHEDULER_TYPES, "scheduler.", mpath)
    if out["prediction_type"] != prediction:
        raise ModelError(f"{mpath}: scheduler.prediction_type {out['prediction_type']!r} contradicts "
                         f"prediction_type {prediction!r}")
    return out


def _inside(folder: Path, name: str, mpath: Path) -> Path:
    """Resolve ``name`` relative to ``folder``; refuse absolute paths and paths leaving it."""
    if not isinstance(name, str) or not name:
        raise ModelError(f"{mpath}: file name {name!r} is not a non-empty string")
    p = Path(name)
    if p.is_absolute() or "\\" in name:
        raise ModelError(f"{mpath}: file {name!r} is not a path relative to the model folder")
    resolved = (folder / p).resolve()
    if resolved != folder and folder not in resolved.parents:
        raise ModelError(f"{mpath}: file {name!r} points outside the model folder {folder}")
    return resolved


def _tensor_specs(items: Any, where: str, mpath: Path) -> tuple[TensorSpec, ...]:
    if not isinstance(items, list) or not items:
        raise ModelError(f"{mpath}: {where} should be a non-empty list of tensors")
    out = []
    for i, it in enumerate(items):
        if not isinstance(it, dict) or not {"name", "dtype", "shape"} <= set(it):
            raise ModelError(f"{mpath}: {where}[{i}] needs 'name', 'dtype' and 'shape'")
        shape = it["shape"]
        if not isinstance(shape, list) or not all(isinstance(d, (int, str)) and not isinstance(d, bool)
                                                  for d in shape):
            raise ModelError(f"{mpath}: {where}[{i}] shape {shape!r} should list ints and axis names")
        out.append(TensorSpec(str(it["name"]), str(it["dtype"]), tuple(shape)))
    return tuple(out)


def read_manifest(folder: str | Path, verify_checksums: bool = True) -> Manifest:
    """Read and validate ``folder/manifest.json``.

    With ``verify_checksums`` every file listed under ``files`` is hashed and compared (a 3.4 GB
    fp32 UNet takes a few seconds). Raises :class:`ModelError` naming the offending file.
    """
    folder = Path(folder).resolve()
    mpath = folder / MANIFEST_NAME
    if not folder.is_dir():
        raise ModelError(f"{folder}: model folder does not exist or is not a directory")
    if not mpath.is_file():
        raise ModelError(f"{mpath}: not found; a model folder needs a manifest.json")
    data_bytes = mpath.read_bytes()
    try:
        raw = json.loads(data_bytes.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelError(f"{mpath}: not valid JSON ({exc})") from None
    if not isinstance(raw, dict):
        raise ModelError(f"{mpath}: top level should be a JSON object")
    if raw.get("format") != FORMAT_NAME:
        raise ModelError(f"{mpath}: 'format' is {raw.get('format')!r}, expected {FORMAT_NAME!r}")
    version = raw.get("format_version")
    if version != FORMAT_VERSION:
        raise ModelError(f"{mpath}: format_version {version!r} is not supported "
                         f"(this runtime reads version {FORMAT_VERSION})")
    _check_keys(raw, _REQUIRED, "", mpath)
    _check_keys(raw["text"], _REQUIRED_TEXT, "text.", mpath)
    _check_keys(raw["depth"], _REQUIRED_DEPTH, "depth.", mpath)
    backbone = raw["backbone"]
    if backbone not in BACKBONE_GRAPHS:
        raise ModelError(f"{mpath}: backbone {backbone!r} is not supported "
                         f"(known: {', '.join(sorted(BACKBONE_GRAPHS))})")
    prediction = raw["prediction_type"]
    if prediction not in PREDICTION_TYPES:
        raise ModelError(f"{mpath}: prediction_type {prediction!r} is not supported "
                         f"(known: {', '.join(PREDICTION_TYPES)})")
    scheduler = _scheduler(raw["scheduler"], prediction, mpath)
    if raw["depth"]["position"] != DEPTH_POSITION[backbone]:
        raise ModelError(f"{mpath}: depth.position {raw['depth']['position']!r}; a {backbone} model "
                         f"takes {DEPTH_POSITION[backbone]!r}")
    sample_size = _sample_size(raw, mpath)
    guidance = _sampling_guidance(raw, mpath)
    depth_normalize = _depth_normalize(raw["depth"], mpath)

    files: dict[str, str] = {}
    for name, digest in raw["files"].items():
        _inside(folder, name, mpath)
        if not isinstance(digest, str) or len(digest) != 64:
            raise ModelError(f"{mpath}: files[{name!r}] should be a 64-digit sha256 hex digest")
        files[name] = digest.lower()

    graphs: dict[str, GraphSpec] = {}
    for role in BACKBONE_GRAPHS[backbone]:
        g = raw["graphs"].get(role)
        if not isinstance(g, dict):
            raise ModelError(f"{mpath}: missing key 'graphs.{role}'")
        if "file" not in g:
            raise ModelError(f"{mpath}: missing key 'graphs.{role}.file'")
        _inside(folder, g["file"], mpath)
        if g["file"] not in files:
            raise ModelError(f"{mpath}: graphs.{role}.file {g['file']!r} has no sha256 under 'files'")
        graphs[role] = GraphSpec(role, g["file"],
                                 _tensor_specs(g.get("inputs"), f"graphs.{role}.inputs", mpath),
                                 _tensor_specs(g.get("outputs"), f"graphs.{role}.outputs", mpath))
    tok = raw["text"]["tokenizer"]
    _inside(folder, tok, mpath)
    if tok not in files:
        raise ModelError(f"{mpath}: text.tokenizer {tok!r} has no sha256 under 'files'")

    for name, digest in files.items():
        path = _inside(folder, name, mpath)
        if not path.is_file():
            raise ModelError(f"{path}: listed in {MANIFEST_NAME} but missing")
        if verify_checksums:
            actual = sha256_file(path)
            if actual != digest:
                raise ModelError(f"{path}: sha256 mismatch (manifest {digest[:12]}..., "
                                 f"file {actual[:12]}...); the file was changed or corrupted")

    return Manifest(
        folder=folder,
        format_version=version,
        backbone=backbone,
        precision=raw["precision"],
        latent_channels=raw["latent_channels"],
        vae_scale_factor=raw["vae_scale_factor"],
        scaling_factor=float(raw["scaling_factor"]),
        prediction_type=prediction,
        scheduler=scheduler,
        text=dict(raw["text"]),
        depth=dict(raw["depth"]),
        graphs=graphs,
        files=files,
        exporter=dict(raw["exporter"]),
        sha256=hashlib.sha256(data_bytes).hexdigest(),
        raw=raw,
        sample_size=sample_size,
        guidance=guidance,
        depth_normalize=depth_normalize,
    )
