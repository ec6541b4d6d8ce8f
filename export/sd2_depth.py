"""Stable Diffusion 2 depth -> a texfusion-rt model folder (torch side).

Three sources, one writer:

* :func:`load_diffusers` — a local diffusers folder (``unet/ vae/ text_encoder/ tokenizer/
  scheduler/``), read with ``local_files_only`` (nothing is fetched);
* :func:`load_single_file` — the original single-file checkpoint (safetensors; a pickled
  ``.ckpt`` only with ``allow_pickle=True``) plus a local diffusers config folder;
* :func:`build_random` — random weights of the real or the tiny architecture (:mod:`.configs`),
  drawn from ``torch.Generator`` seeded with ``seed``.

:func:`write_folder` exports the four graphs, the tokenizer and ``manifest.json``.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import platform
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import torch

from texfusion_rt.errors import ModelError
from texfusion_rt.models.graphs import sd15_controlnet_graphs, sd2_depth_graphs
from texfusion_rt.models.manifest import FORMAT_NAME, FORMAT_VERSION, MANIFEST_NAME, sha256_file
from texfusion_rt.schedule import PREDICTION_TYPES, SCHEDULER_DEFAULTS

from . import configs
from .graphs import (MIN_OPSET, ControlNetGraph, TextEncoderGraph, UNetGraph, UNetResidualGraph,
                     VaeDecoderGraph, VaeEncoderGraph, export_graph)
from .tokenizer import write_tokenizer

log = logging.getLogger(__name__)

# The "no depth" value of the joint unconditional branch (paper appendix, classifier-free
# guidance): SD2-depth was never trained with depth dropped, so there is no learned null depth;
# we use 0, the middle of the [-1, 1] depth range (a flat mid-distance plane), the customary
# "dropped" value for concatenated conditioning. The runtime reads it from the manifest.
UNCONDITIONAL_DEPTH = 0.0


@dataclass
class Components:
    """The torch modules of one SD2-depth model and its facts."""

    text_encoder: torch.nn.Module
    unet: torch.nn.Module
    vae: torch.nn.Module
    scheduler: dict
    source: dict
    tokenizer_dir: Path | None = None  # diffusers tokenizer/ folder, when the source has one
    extra: dict = field(default_factory=dict)
    controlnet: torch.nn.Module | None = None  # set for the sd15-controlnet-depth backbone
    pad_token: str = "!"  # pad token when the tokenizer is built from the CLIP BPE list


def build_random(arch: str = "sd2-depth", tiny: bool = False, seed: int = 0) -> Components:
    """Random-weight SD2-depth of the real (``tiny=False``) or tiny configuration.

    Each module is initialised by its own default initialisers under ``torch.manual_seed(seed +
    k)`` inside ``fork_rng`` (global torch RNG state is restored afterwards).
    """
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel

    cfg = configs.architecture(arch, tiny)
    makers = [
        lambda: CLIPTextModel(CLIPTextConfig(**cfg["text_encoder"])),
        lambda: UNet2DConditionModel(**cfg["unet"]),
        lambda: AutoencoderKL(**cfg["vae"]),
    ]
    if "controlnet" in cfg:
        from diffusers import ControlNetModel

        def make_controlnet():
            # A ControlNet starts with zero convolutions (its outputs and the conditioning
            # embedding's last conv are zero): random weights would then have no depth effect at
            # all. Random exports re-draw them with torch's default conv init.
            cn = ControlNetModel(**cfg["controlnet"])
            for conv in [*cn.controlnet_down_blocks, cn.controlnet_mid_block,
                         cn.controlnet_cond_embedding.conv_out]:
                conv.reset_parameters()
            return cn

        makers.append(make_controlnet)
    mods = []
    for k, make in enumerate(makers):
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed + k)
            mods.append(make().eval())
    comp = Components(mods[0], mods[1], mods[2], dict(cfg["scheduler"]),
                      {"kind": "random", "arch": arch, "tiny": tiny, "seed": seed})
    if "controlnet" in cfg:
        comp.controlnet = mods[3]
        comp.pad_token = cfg["pad_token"]
    return comp


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ModelError(f"{path}: cannot read JSON ({exc})") from None


def _scheduler_settings(path: Path) -> dict:
    """``scheduler_config.json`` without diffusers' private keys (``_class_name``, ...), with
    diffusers' default for every key the runtime reads that the file leaves out (older folders
    have no ``prediction_type``: epsilon); an unknown ``prediction_type`` is refused."""
    sched = {k: v for k, v in _read_json(path).items() if not k.startswith("_")}
    return _with_scheduler_defaults(sched, str(path))


def _with_scheduler_defaults(sched: dict, where: str) -> dict:
    out = {**SCHEDULER_DEFAULTS, **sched}
    if out["prediction_type"] not in PREDICTION_TYPES:
        raise ModelError(f"{where}: prediction_type {out['prediction_type']!r} is not supported "
                         f"(known: {', '.join(PREDICTION_TYPES)})")
    return out


def load_diffusers(src: str | Path, controlnet: str | Path | None = None) -> Components:
    """Load a local diffusers-layout SD2-depth folder, or with ``controlnet`` (a local diffusers
    ControlNet folder) an SD1.5 folder for the ``sd15-controlnet-depth`` backbone. Reads
    ``unet/ vae/ text_encoder/ tokenizer/ scheduler/``; the rest of the hub layout
    (``model_index.json``, the DPT ``depth_estimator/`` and its ``feature_extractor/``) is
    ignored: the runtime casts depth from the mesh. Scheduler keys the runtime reads that the
    folder leaves out take diffusers' defaults. Raises ModelError naming what is missing."""
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from transformers import CLIPTextModel

    src = Path(src)
    for sub in ("unet", "vae", "text_encoder", "tokenizer", "scheduler"):
        if not (src / sub).is_dir():
            raise ModelError(f"{src}: not a diffusers stable-diffusion-2-depth folder (no {sub}/)")
    ucfg = _read_json(src / "unet" / "config.json")
    want = 5 if controlnet is None else 4
    if ucfg.get("in_channels") != want and controlnet is not None:
        raise ModelError(f"{src / 'unet' / 'config.json'}: in_channels is {ucfg.get('in_channels')}, "
                         "a ControlNet backbone UNet has 4")
    if ucfg.get("in_channels") != want:
        raise ModelError(f"{src / 'unet' / 'config.json'}: in_channels is {ucfg.get('in_channels')}, "
                         "a depth UNet has 5 (4 latent + depth)")
    sched = _scheduler_settings(src / "scheduler" / "scheduler_config.json")  # before the weights
    # low_cpu_mem_usage loads each weight once (not a random init first): accelerate does it,
    # and without accelerate diffusers falls back with a warning, so ask only where it is there
    kw = {"local_files_only": True, "low_cpu_mem_usage": importlib.util.find_spec("accelerate") is not None}
    unet = UNet2DConditionModel.from_pretrained(src, subfolder="unet", **kw).eval()
    vae = AutoencoderKL.from_pretrained(src, subfolder="vae", **kw).eval()
    te = CLIPTextModel.from_pretrained(src, subfolder="text_encoder", **kw).eval()
    comp = Components(te.float(), unet.float(), vae.float(), sched,
                      {"kind": "diffusers", "path": src.name}, tokenizer_dir=src / "tokenizer")
    if controlnet is not None:
        from diffusers import ControlNetModel

        controlnet = Path(controlnet)
        if not (controlnet / "config.json").is_file():
            raise ModelError(f"{controlnet}: not a diffusers ControlNet folder (no config.json)")
        comp.controlnet = ControlNetModel.from_pretrained(controlnet, **kw).eval().float()
        comp.source["controlnet"] = controlnet.name
    return comp


def load_single_file(ckpt: str | Path, config_dir: str | Path, allow_pickle: bool = False) -> Components:
    """Original single-file SD2-depth checkpoint + a local diffusers config folder (the
    ``unet/ vae/ text_encoder/ scheduler/`` configs, optionally ``tokenizer/``).

    Only ``.safetensors`` is read unless ``allow_pickle`` (``--unsafe-allow-pickle``): unpickling a
    ``.ckpt`` can run arbitrary code.
    """
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from diffusers.loaders.single_file_utils import (convert_ldm_unet_checkpoint,
                                                     convert_ldm_vae_checkpoint,
                                                     convert_open_clip_checkpoint)
    from transformers import CLIPTextConfig, CLIPTextModel

    ckpt, config_dir = Path(ckpt), Path(config_dir)
    if not ckpt.is_file():
        raise ModelError(f"{ckpt}: checkpoint not found")
    if ckpt.suffix == ".safetensors":
        from safetensors.torch import load_file

        state = load_file(str(ckpt))
    elif allow_pickle:
        state = torch.load(str(ckpt), map_location="cpu", weights_only=False)
        state = state.get("state_dict", state)
    else:
        raise ModelError(f"{ckpt}: only .safetensors is read; a pickled checkpoint can run code when "
                         "loaded — convert it, or pass --unsafe-allow-pickle if you trust it")
    for sub in ("unet", "vae", "text_encoder", "scheduler"):
        if not (config_dir / sub).is_dir():
            raise ModelError(f"{config_dir}: config folder needs {sub}/ (diffusers layout)")
    sched = _scheduler_settings(config_dir / "scheduler" / "scheduler_config.json")
    unet = UNet2DConditionModel.from_config(_read_json(config_dir / "unet" / "config.json"))
    unet.load_state_dict(convert_ldm_unet_checkpoint(state, unet.config))
    vae = AutoencoderKL.from_config(_read_json(config_dir / "vae" / "config.json"))
    vae.load_state_dict(convert_ldm_vae_checkpoint(state, vae.config))
    te = CLIPTextModel(CLIPTextConfig.from_pretrained(str(config_dir / "text_encoder"),
                                                      local_files_only=True))
    te_state = convert_open_clip_checkpoint(te, state)
    if not any(k.startswith("text_model.") for k in te.state_dict()):
        # transformers >= 5 keeps CLIPTextModel's weights without the "text_model." prefix
        te_state = {k.removeprefix("text_model."): v for k, v in te_state.items()}
    # OpenCLIP's 24th layer (SD2 uses 23) comes out as unexpected keys: ignored. Missing weights
    # are an error (only the position_ids buffer may be absent).
    missing = [k for k in te.load_state_dict(te_state, strict=False).missing_keys
               if not k.endswith("position_ids")]
    if missing:
        raise ModelError(f"{ckpt}: text encoder weights missing for {len(missing)} tensors "
                         f"(first: {missing[0]}); is this an SD2 checkpoint matching --config?")
    tok = config_dir / "tokenizer" if (config_dir / "tokenizer").is_dir() else None
    return Components(te.eval(), unet.eval(), vae.eval(), sched,
                      {"kind": "single-file", "path": ckpt.name}, tokenizer_dir=tok)


def _versions() -> dict:
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for name in ("torch", "diffusers", "transformers", "onnx", "onnxscript", "tokenizers"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            pass
    return out


# the graphs of an sd2-depth model folder, by role (the manifest's ``graphs`` keys)
GRAPH_ROLES = ("text_encoder", "unet", "vae_encoder", "vae_decoder")


def graph_examples(te, unet, vae, cnet, dtype: torch.dtype, example_latent: int) -> dict:
    """role -> (graph module, example inputs) of each graph :func:`write_folder` exports (batch 2,
    ``example_latent`` latents); :func:`read_folder_weights` traces the same ones."""
    hidden = int(te.config.hidden_size)
    n_latent = int(vae.config.latent_channels)
    scale = 2 ** (len(vae.config.block_out_channels) - 1)
    # torch.export specialises size-1 dims: the example must leave the lowest UNet level >= 2
    # pixels (16 for SD2's four levels), else height/width would come out static.
    b, h = 2, max(example_latent, 2 ** len(unet.config.block_out_channels))
    g = torch.Generator().manual_seed(0)
    if cnet is None:
        unet_example = (UNetGraph(unet), (torch.randn(b, n_latent + 1, h, h, generator=g).to(dtype),
                                          torch.tensor([999, 500]),
                                          torch.randn(b, 77, hidden, generator=g).to(dtype)))
    else:
        head = (torch.randn(b, n_latent, h, h, generator=g).to(dtype), torch.tensor([999, 500]),
                torch.randn(b, 77, hidden, generator=g).to(dtype))
        cond = torch.rand(b, 3, h * scale, h * scale, generator=g).to(dtype)
        with torch.no_grad():
            residuals = ControlNetGraph(cnet)(*head, cond)
        unet_example = (UNetResidualGraph(unet), head + tuple(residuals))
    examples = {
        "text_encoder": (TextEncoderGraph(te), (torch.randint(0, 49408, (b, 77), generator=g),)),
        "unet": unet_example,
        "vae_encoder": (VaeEncoderGraph(vae), (torch.randn(b, 3, h * scale, h * scale, generator=g).to(dtype),)),
        "vae_decoder": (VaeDecoderGraph(vae), (torch.randn(b, n_latent, h, h, generator=g).to(dtype),)),
    }
    if cnet is not None:
        examples["controlnet"] = (ControlNetGraph(cnet), head + (cond,))
    return examples


def read_folder_weights(folder: str | Path, comp: Components, example_latent: int,
                        roles: tuple[str, ...] = GRAPH_ROLES) -> dict:
    """Load into ``comp``'s modules (built with the folder's architecture) the weights of the
    sd2-depth model folder ``folder`` that :func:`write_folder` wrote from such modules.

    The exporter names a Linear weight it transposes for a MatMul anonymously (``val_N``), so names
    alone cannot say which parameter an initializer holds. A probe copy of the modules, each
    parameter filled with distinct random values, is exported the same way; an initializer of the
    probe's graph equal to a parameter (or to its transpose) is that parameter, and the folder's
    graph feeds the same node input from the trained value. Every parameter must be found, the two
    graphs must have the same nodes, and the loaded modules must reproduce the folder's graphs on
    their examples (onnxruntime against torch). ``roles``: the graphs to read, and so the modules
    loaded (``("vae_encoder", "vae_decoder")`` loads the VAE alone and leaves the other modules as
    they are, without exporting their probes). Returns per graph its parameter count and largest
    output difference. Raises ModelError where any of that fails."""
    import copy
    import tempfile

    import numpy as np
    import onnx
    import onnxruntime as ort
    from onnx import numpy_helper

    folder = Path(folder)
    manifest = _read_json(folder / MANIFEST_NAME)
    if manifest.get("backbone") != "sd2-depth":
        raise ModelError(f"{folder}: backbone {manifest.get('backbone')!r}; weights are read back from sd2-depth folders only")
    unknown = sorted(set(roles) - set(GRAPH_ROLES))
    if unknown:
        raise ValueError(f"unknown graph roles {unknown}; expected some of {GRAPH_ROLES}")
    module_of = {"text_encoder": "text_encoder", "unet": "unet", "vae_encoder": "vae", "vae_decoder": "vae"}
    modules = {k: m for k, m in (("text_encoder", comp.text_encoder), ("unet", comp.unet), ("vae", comp.vae))
               if k in {module_of[r] for r in roles}}
    probe = {k: copy.deepcopy(m) for k, m in modules.items()}
    g = torch.Generator().manual_seed(1234)
    keys: dict = {}  # bytes of a probe parameter (or of its transpose) -> (module, parameter, transposed)
    with torch.no_grad():
        for k, m in probe.items():
            for name, p in m.named_parameters():
                p.copy_(torch.randn(p.shape, generator=g))
                keys[p.detach().numpy().tobytes()] = (k, name, False)
                if p.dim() == 2:
                    keys[p.detach().T.contiguous().numpy().tobytes()] = (k, name, True)
    specs = sd2_depth_graphs(int(comp.text_encoder.config.hidden_size),
                             latent_channels=int(comp.vae.config.latent_channels))
    # (a module not read keeps its own weights here: its graph is not exported)
    probe_examples = graph_examples(probe.get("text_encoder", comp.text_encoder), probe.get("unet", comp.unet),
                                    probe.get("vae", comp.vae), None, torch.float32, example_latent)
    found: dict = {}  # (module, parameter) -> array
    report = {}
    with tempfile.TemporaryDirectory(prefix="texfusion-weights-") as td:
        for role, (module, example) in probe_examples.items():
            if role not in roles:
                continue
            path = Path(td) / specs[role].file
            export_graph(module, example, specs[role], path)
            ours, theirs = onnx.load(str(path)).graph, onnx.load(str(folder / manifest["graphs"][role]["file"])).graph
            if [n.op_type for n in ours.node] != [n.op_type for n in theirs.node]:
                raise ModelError(f"{folder / manifest['graphs'][role]['file']}: its graph is not the one this "
                                 "architecture exports (different nodes)")
            trained = {t.name: t for t in theirs.initializer}
            where = {}
            for i, node in enumerate(ours.node):
                for j, name in enumerate(node.input):
                    where.setdefault(name, (i, j))
            n = 0
            for init in ours.initializer:
                hit = keys.get(numpy_helper.to_array(init).astype(np.float32, copy=False).tobytes())
                if hit is None or init.name not in where:
                    continue
                i, j = where[init.name]
                value = numpy_helper.to_array(trained[theirs.node[i].input[j]])
                found[hit[:2]] = value.T if hit[2] else value
                n += 1
            report[role] = {"parameters": n}
    missing = [f"{k}.{name}" for k, m in modules.items() for name, _ in m.named_parameters() if (k, name) not in found]
    if missing:
        raise ModelError(f"{folder}: {len(missing)} parameters not found in its graphs (first: {missing[0]})")
    with torch.no_grad():
        for k, m in modules.items():
            for name, p in m.named_parameters():
                p.copy_(torch.from_numpy(np.array(found[(k, name)], dtype=np.float32)).reshape(p.shape))
    for role, (module, example) in graph_examples(comp.text_encoder, comp.unet, comp.vae, None, torch.float32,
                                                  example_latent).items():
        if role not in roles:
            continue
        session = ort.InferenceSession(str(folder / manifest["graphs"][role]["file"]),
                                       providers=["CPUExecutionProvider"])
        feeds = {t.name: x.numpy() for t, x in zip(specs[role].inputs, example)}
        with torch.no_grad():
            want = module.eval()(*example)
        want = [w.numpy() for w in (want if isinstance(want, tuple) else (want,))]
        got = session.run(None, feeds)
        diff = max(float(np.abs(a - b).max() / (np.abs(b).max() + 1e-6)) for a, b in zip(got, want))
        if not diff < 1e-3:
            raise ModelError(f"{folder / manifest['graphs'][role]['file']}: the weights read back do not "
                             f"reproduce its outputs (relative difference {diff:.2g})")
        report[role]["relative_difference"] = diff
    return report


def write_folder(comp: Components, out: str | Path, *, fp16: bool = False, opset: int = MIN_OPSET,
                 clip_vocab: Path | None = None, example_latent: int = 8,
                 copied: dict[str, Path] | None = None) -> Path:
    """Export ``comp`` to the model folder ``out`` (created; must be empty or absent).

    Graph example inputs use batch 2 and ``example_latent`` x ``example_latent`` latents (batch,
    height and width are dynamic axes). ``copied``: role -> a graph file exported at this opset and
    precision from the weights ``comp`` holds for the role (a folder's graph that
    :func:`read_folder_weights` read them from), copied as it is instead of exported again
    (with its external data, if any). Returns the manifest path.
    """
    from texfusion_rt.errors import OutputError

    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise OutputError(f"{out}: output folder exists and is not empty")
    out.mkdir(parents=True, exist_ok=True)
    dtype = torch.float16 if fp16 else torch.float32
    te, unet, vae = ((m.to(dtype) if fp16 else m).eval() for m in (comp.text_encoder, comp.unet, comp.vae))
    cnet = comp.controlnet
    if cnet is not None:
        cnet = (cnet.to(dtype) if fp16 else cnet).eval()
    hidden = int(te.config.hidden_size)
    if int(unet.config.cross_attention_dim) != hidden:
        raise ModelError(f"UNet cross_attention_dim {unet.config.cross_attention_dim} != text "
                         f"encoder hidden_size {hidden}")
    n_latent = int(vae.config.latent_channels)
    scale = 2 ** (len(vae.config.block_out_channels) - 1)
    fdt = "float16" if fp16 else "float32"
    if cnet is None:
        backbone = "sd2-depth"
        specs = sd2_depth_graphs(hidden, latent_channels=n_latent, float_dtype=fdt)
    else:
        backbone = "sd15-controlnet-depth"
        specs = sd15_controlnet_graphs(hidden, list(unet.config.block_out_channels),
                                       int(unet.config.layers_per_block), latent_channels=n_latent,
                                       float_dtype=fdt)

    text = write_tokenizer(out, diffusers_tokenizer=comp.tokenizer_dir, clip_vocab=clip_vocab,
                           pad_token=comp.pad_token)
    text["hidden_size"] = hidden

    examples = graph_examples(te, unet, vae, cnet, dtype, example_latent)
    graphs = {}
    for role, (module, example) in examples.items():
        spec = specs[role]
        if role in (copied or {}):
            src = Path(copied[role])
            shutil.copyfile(src, out / spec.file)
            data = src.with_name(src.name + ".data")  # the graph names its external data by this name
            if data.is_file():
                shutil.copyfile(data, out / (spec.file + ".data"))
            log.info("copied %s from %s", spec.file, src)
        else:
            export_graph(module, example, spec, out / spec.file, opset=opset)
        graphs[role] = {"file": spec.file,
                        "inputs": [t.to_json() for t in spec.inputs],
                        "outputs": [t.to_json() for t in spec.outputs]}

    files = {p.name: sha256_file(p) for p in sorted(out.iterdir())
             if p.is_file() and p.name != MANIFEST_NAME}
    sched = _with_scheduler_defaults(dict(comp.scheduler), "scheduler settings")
    manifest = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "backbone": backbone,
        "precision": "fp16" if fp16 else "fp32",
        "latent_channels": n_latent,
        "vae_scale_factor": scale,
        "sample_size": int(unet.config.sample_size),
        "scaling_factor": float(vae.config.scaling_factor),
        "prediction_type": sched["prediction_type"],
        "scheduler": sched,
        "text": text,
        "depth": ({"channels": 1, "position": "last", "range": [-1.0, 1.0],
                   "near": "high", "background": -1.0,
                   "unconditional_value": UNCONDITIONAL_DEPTH} if cnet is None else
                  # ControlNet: depth as the controlnet_cond image, [-1, 1] -> [0, 1] in numpy;
                  # its "no depth" branch gets zero residuals (diffusers' guess mode), so the
                  # fill value below is only used if a caller asks for a depth-free cond image.
                  {"channels": 1, "position": "controlnet", "range": [-1.0, 1.0],
                   "near": "high", "background": -1.0, "unconditional_value": UNCONDITIONAL_DEPTH,
                   "conditioning_scale": 1.0}),
        "graphs": graphs,
        "files": files,
        "exporter": {"name": "texfusion-rt export", "opset": opset, "dynamo": True,
                     "source": comp.source, "libraries": _versions()},
    }
    mpath = out / MANIFEST_NAME
    mpath.write_text(json.dumps(manifest, indent=2, sort_keys=False) + "\n", encoding="utf-8")
    log.info("wrote %s", mpath)
    return mpath
