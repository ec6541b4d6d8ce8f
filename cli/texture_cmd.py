"""``texfusion-rt texture MESH -p PROMPT -m MODEL -o OUT``: the main job."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from texfusion_rt.config import load_config
from texfusion_rt.errors import ConfigError, OutputError
from texfusion_rt.mesh import AXES, input_files
from texfusion_rt.models import MODEL_ENV, default_model
from texfusion_rt.outputs import output_lock, output_stem, refuse_inputs
from texfusion_rt.pipeline import output_files, texture_mesh


class Setting(argparse.Action):
    """A flag that sets one config key (``key``), or ``--set KEY=VALUE`` (``key`` None).

    Every such option appends to one list, ``args.settings``, in command-line order: flags as
    typed ``(key, value)`` pairs, ``--set`` as its text; :func:`build_config` applies them in that
    order, so of a flag and a ``--set`` for the same key the later one wins."""

    def __init__(self, option_strings, dest, key: str | None = None, **kwargs):
        super().__init__(option_strings, "settings", default=None, **kwargs)
        self.key = key

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        settings = list(getattr(namespace, "settings", None) or [])
        settings.append(values if self.key is None else (self.key, values))
        namespace.settings = settings


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("texture", help="texture a mesh from a text prompt (TexFusion)",
                       description="Texture MESH from PROMPT with TexFusion; writes OUT.glb, OUT.obj/.mtl/.png, "
                                   "OUT.views.png, OUT.preview.png and OUT.json. Settings: defaults, then "
                                   "--config, then the flags below and --set in command-line order (of a flag "
                                   "and a --set for the same key, the later one wins).")
    p.add_argument("mesh", help="mesh file (OBJ, PLY, STL, OFF, GLB, glTF)")
    p.add_argument("-p", "--prompt", required=True, help="what the texture should show")
    p.add_argument("-m", "--model", help="model folder (default: $TEXFUSION_MODEL, else the bundled model; "
                                          "texfusion-rt doctor says which)")
    p.add_argument("-o", "--output", required=True, help="output path stem OUT (OUT.glb, OUT.obj, ...)")
    p.add_argument("--seed", type=int, default=0, help="seed of every random draw (default 0)")
    p.add_argument("--preset", action=Setting, key="rounds.preset", choices=("object", "human"),
                   help="camera preset (default object)")
    p.add_argument("--negative-prompt", action=Setting, key="guidance.negative_prompt", metavar="TEXT",
                   help="prompt for the unconditional guidance branch")
    p.add_argument("--config", help="TOML file with settings (sections: mesh, rounds, guidance, colorfield, "
                                    "bake, output, runtime)")
    p.add_argument("--set", action=Setting, metavar="KEY=VALUE",
                   help="override one setting, e.g. --set rounds.steps=20 (repeatable)")
    p.add_argument("--texture-size", action=Setting, key="bake.texture_size", type=int, metavar="N",
                   help="output texture side in texels (default 1024)")
    p.add_argument("--steps", action=Setting, key="rounds.steps", type=int, metavar="N", help="round-1 DDIM steps (default 50)")
    p.add_argument("--provider", action=Setting, key="runtime.provider", choices=("cpu", "cuda"),
                   help="onnxruntime execution provider")
    p.add_argument("--threads", action=Setting, key="runtime.threads", type=positive_int, metavar="N",
                   help="onnxruntime intra-op threads (a positive integer)")
    p.add_argument("--up", action=Setting, key="mesh.up", choices=AXES, metavar="AXIS",
                   help="input axis that points up: +x -x +y -y +z -z (default +y)")
    p.add_argument("--front", action=Setting, key="mesh.front", choices=AXES, metavar="AXIS",
                   help="input axis that faces front (default +x)")
    p.add_argument("--uv", action=Setting, key="mesh.uv", choices=("auto", "keep", "xatlas"),
                   help="auto: keep the file's UVs when valid, else build an atlas (default); keep: "
                        "insist on them; xatlas: always build a new atlas")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def build_config(args: argparse.Namespace):
    """Defaults, ``--config``, then the flags and ``--set`` items in command-line order."""
    return load_config(args.config, getattr(args, "settings", None) or [])


class Progress:
    """A one-line progress bar on a terminal (stage, round, step, view, ETA); plain log lines
    otherwise (one per stage and per step); nothing when quiet."""

    def __init__(self, quiet: bool, stream=None):
        self.quiet = quiet
        self.stream = sys.stderr if stream is None else stream  # the stderr of now, not of import time
        self.tty = self.stream.isatty()
        self.stage = ""
        self.t0 = time.perf_counter()
        self.round_t0: dict[int, float] = {}
        self.last_step = None

    def __call__(self, ev: dict) -> None:
        if self.quiet:
            return
        if "stage" in ev:
            self.stage = ev["stage"]
            self._emit(f"[{time.perf_counter() - self.t0:6.1f}s] {self.stage}", final=True)
            return
        r, step, steps, view, views = ev["round"], ev["step"], ev["steps"], ev["view"], ev["views"]
        now = time.perf_counter()
        t0 = self.round_t0.setdefault(r, now)
        done = (step - 1) * views + view
        total = steps * views
        eta = (now - t0) / done * (total - done) if done else 0.0
        if self.tty:
            width = 24
            fill = int(width * done / total)
            bar = "#" * fill + "-" * (width - fill)
            self._emit(f"round {r} [{bar}] step {step}/{steps} view {view}/{views}  ETA {eta:5.0f}s")
        elif view == views and (step == steps or step % 10 == 0 or step == 1):
            self._emit(f"round {r}: step {step}/{steps} done, ETA {eta:.0f}s", final=True)

    def _emit(self, text: str, final: bool = False) -> None:
        if self.tty:
            self.stream.write("\r\x1b[2K" + text + ("\n" if final else ""))
        else:
            self.stream.write("texfusion-rt: " + text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty and not self.quiet:
            self.stream.write("\r\x1b[2K")
            self.stream.flush()


def model_folder(arg: str | None) -> Path:
    """The model folder of ``-m`` or, without it, the default one (``$TEXFUSION_MODEL``, else the
    bundled model)."""
    if arg is not None:
        folder, origin = Path(arg), ""
    else:
        folder, origin = default_model()
        if folder is None:
            raise ConfigError(f"no model: pass -m MODEL or set {MODEL_ENV} (this install has no bundled model)")
        origin = f", from {MODEL_ENV}" if origin == MODEL_ENV else ", the bundled model"
    if not folder.is_dir():
        raise ConfigError(f"{folder.name}: model folder not found ({folder}{origin})")
    return folder


def run(args: argparse.Namespace) -> int:
    cfg = build_config(args)
    out = Path(args.output)
    folder = out.parent if str(out.parent) else Path(".")
    if not folder.is_dir():
        raise OutputError(f"cannot write {out}: folder {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise OutputError(f"cannot write {out}: folder {folder} is not writable")
    model = model_folder(args.model)
    # before anything is written (the lock file included): no output may replace an input file,
    # the mesh's or the model's
    refuse_inputs(output_files(output_stem(out), cfg),
                  [*input_files(args.mesh), *(str(f) for f in sorted(model.iterdir()) if f.is_file())])
    progress = Progress(args.quiet)
    # held for the whole run: a second run on the same OUT stops now instead of after its work
    with output_lock(output_stem(out), wait=False):
        try:
            asset = texture_mesh(args.mesh, args.prompt, str(model), config=cfg, seed=args.seed,
                                 progress=progress)
            progress({"stage": "write"})
            written = asset.save(out, cfg)
        finally:
            progress.close()
    if not args.quiet:
        rep = asset.report
        print(f"textured {Path(args.mesh).name}: {rep['unet_calls']} UNet calls, "
              f"coverage {rep['texture_coverage']:.1%}, {rep['timings_s']['total']:.1f} s")
        for p in written:
            print(f"  {p}")
    return 0
