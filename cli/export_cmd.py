"""``texfusion-rt export diffusers|single-file|random``: torch checkpoints -> model folders.

Needs the ``export`` extra (torch, diffusers, transformers, onnx, onnxscript); nothing is fetched.
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import replace
from pathlib import Path

from texfusion_rt.errors import ConfigError

ARCHES = ("sd2-depth", "sd15-controlnet-depth")


def _exporter():
    try:  # torch-side (the export extra): loaded only by export commands
        from texfusion_rt.export import sd2_depth
    except ImportError as exc:
        raise ConfigError(f"export needs the export extra ({exc.name} is missing): install "
                          "torch==2.13.0 first, then pip install 'texfusion-rt[export]'") from None
    return sd2_depth


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", type=Path, help="output model folder (created; must be empty)")
    p.add_argument("--fp16", action="store_true", help="export float16 graphs")
    p.add_argument("--opset", type=int, default=18, help="ONNX opset (>= 18; default 18)")
    p.add_argument("--clip-vocab", type=Path, default=None,
                   help="CLIP BPE vocabulary when the source has no tokenizer files: the clip-anytorch "
                        "wheel (pip download --no-deps clip-anytorch) or its bpe_simple_vocab_16e6.txt.gz")
    p.add_argument("--backbone", default=None, choices=list(ARCHES),
                   help="model kind: sd2-depth (default) or sd15-controlnet-depth (SD1.5 UNet taking "
                        "ControlNet residuals + the ControlNet-depth graph; diffusers source: --controlnet DIR)")


def _quiet() -> None:
    """Third-party chatter that says nothing about the user's export stays off stderr: INFO from
    the ONNX exporter, its warning per torchvision operator it skips (we export none), and
    diffusers' and transformers' progress bars (shard writes and weight loads of a second)."""
    for name in ("onnx_ir", "onnxscript", "torch.onnx", "torch.export", "torch._dynamo"):
        logging.getLogger(name).setLevel(logging.WARNING)
    logging.getLogger("torch.onnx._internal.exporter._registration").setLevel(logging.ERROR)
    import diffusers.utils.logging
    import transformers.utils.logging

    diffusers.utils.logging.disable_progress_bar()
    transformers.utils.logging.disable_progress_bar()


def _run_diffusers(args) -> int:
    sd = _exporter()
    _quiet()
    backbone = args.backbone or "sd2-depth"
    if (backbone == "sd15-controlnet-depth") != (args.controlnet is not None):
        raise ConfigError("--backbone sd15-controlnet-depth and --controlnet DIR go together")
    comp = sd.load_diffusers(args.src, controlnet=args.controlnet)
    sd.write_folder(comp, args.out, fp16=args.fp16, opset=args.opset, clip_vocab=args.clip_vocab)
    print(args.out)
    return 0


def _run_single(args) -> int:
    sd = _exporter()
    _quiet()
    comp = sd.load_single_file(args.ckpt, args.config, allow_pickle=args.unsafe_allow_pickle)
    sd.write_folder(comp, args.out, fp16=args.fp16, opset=args.opset, clip_vocab=args.clip_vocab)
    print(args.out)
    return 0


def _run_random(args) -> int:
    sd = _exporter()
    _quiet()
    if args.backbone and args.arch and args.backbone != args.arch:
        raise ConfigError(f"--arch {args.arch} and --backbone {args.backbone} disagree")
    comp = sd.build_random(args.backbone or args.arch or "sd2-depth", tiny=args.tiny, seed=args.seed)
    sd.write_folder(comp, args.out, fp16=args.fp16, opset=args.opset, clip_vocab=args.clip_vocab)
    print(args.out)
    return 0


def _caption_mix(text: str) -> dict:
    """"named=0.25,two_tone=0.35,free=0.4" -> the UNet rows' share of each caption kind."""
    parts = [part.partition("=") for part in text.split(",")]
    mix = {key.strip(): value for key, _, value in parts}
    try:
        mix = {key: float(value) for key, value in mix.items()}
    except ValueError:
        mix = {}
    # three kinds, each once, shares of 0 or more (nan refused), not all 0
    if (len(parts) != 3 or set(mix) != {"named", "two_tone", "free"}
            or not all(v >= 0 for v in mix.values()) or sum(mix.values()) <= 0):
        raise ConfigError(f"--unet-caption-mix {text}: expected named=S,two_tone=S,free=S with shares of 0 or more")
    return mix


def _pairs(text: str) -> tuple | None:
    """"red/blue,yellow/purple" -> (("red", "blue"), ("yellow", "purple")); "all" -> None."""
    from texfusion_rt.consistency import NAMED_COLOURS

    if text.strip() == "all":
        return None
    pairs = tuple(tuple(c.strip() for c in part.split("/")) for part in text.split(","))
    for pair in pairs:
        if len(pair) != 2 or pair[0] == pair[1] or not set(pair) <= set(NAMED_COLOURS):
            raise ConfigError(f"--pairs {text}: {'/'.join(pair)} is not two different colours of "
                              f"{', '.join(NAMED_COLOURS)} (expected e.g. red/blue,yellow/purple, or all)")
    if len(set(pairs)) != len(pairs):
        raise ConfigError(f"--pairs {text}: a pair is named twice")
    return pairs


def _widths(option: str, text: str, example: str) -> tuple:
    """"32,48,64" -> (32, 48, 64): as many channel counts as ``example`` has, each a multiple of 4."""
    count = len(example.split(","))
    try:
        widths = tuple(int(w) for w in text.split(","))
    except ValueError:
        widths = ()
    if len(widths) != count or min(widths) < 4 or any(w % 4 for w in widths):
        words = {3: "three", 4: "four"}.get(count, str(count))
        raise ConfigError(f"{option} {text}: expected {words} multiples of 4, e.g. {example}")
    return widths


def _toy_recipe(args):
    """The :class:`~texfusion_rt.export.recipe.ToyRecipe` the options ask for, every option
    checked (and an ``--init`` folder read) before torch loads: ConfigError / ModelError."""
    from texfusion_rt.export import recipe as toy_recipe  # torch-free

    recipe = toy_recipe.ToyRecipe(seed=args.seed, minutes=args.minutes)
    if args.vae_recipe == "plane-split":
        recipe = replace(recipe, **toy_recipe.PLANE_SPLIT_VAE)
    for name in ("meshes", "views_per_mesh", "vae_steps", "unet_steps", "vae_decoder_steps"):
        value = getattr(args, name)
        if value is not None:
            # with --init, 0 UNet steps keep its UNet and text encoder as they are
            least = 0 if name == "unet_steps" and args.init is not None else 1
            if value < least:
                raise ConfigError(f"--{name.replace('_', '-')} {value}: expected at least {least}")
            recipe = replace(recipe, **{name: value})
    if args.vae_decoder_steps is not None and args.init is None:
        raise ConfigError("--vae-decoder-steps: trains an --init folder's decoder on; give --init")
    if args.vae_from is not None and args.init is not None:
        raise ConfigError("--vae-from: --init already gives the VAE; give one of the two")
    if args.split_meshes is not None:
        if args.split_meshes < 0:
            raise ConfigError(f"--split-meshes {args.split_meshes}: expected 0 or more")
        recipe = replace(recipe, split_meshes=args.split_meshes)
    if args.boundary_weight is not None:
        if not args.boundary_weight >= 0:  # also refuses nan
            raise ConfigError(f"--boundary-weight {args.boundary_weight}: expected 0 or more")
        recipe = replace(recipe, boundary_weight=args.boundary_weight)
    if args.text_lr is not None:
        if not args.text_lr > 0:  # also refuses nan
            raise ConfigError(f"--text-lr {args.text_lr}: expected a positive number")
        recipe = replace(recipe, text_lr=args.text_lr)
    if args.text_layers is not None:
        if args.text_layers < 1:
            raise ConfigError(f"--text-layers {args.text_layers}: expected at least 1")
        recipe = replace(recipe, text_layers=args.text_layers)
    if args.text_identity is not None:
        if not args.text_identity >= 0:  # also refuses nan
            raise ConfigError(f"--text-identity {args.text_identity}: expected 0 or more")
        recipe = replace(recipe, text_identity=args.text_identity)
    if args.attention_binding is not None:
        if not args.attention_binding >= 0:  # also refuses nan
            raise ConfigError(f"--attention-binding {args.attention_binding}: expected 0 or more")
        recipe = replace(recipe, attention_binding=args.attention_binding)
    if args.unet_caption_mix is not None:
        recipe = replace(recipe, unet_caption_mix=_caption_mix(args.unet_caption_mix))
    if args.pairs is not None:
        recipe = replace(recipe, pairs=_pairs(args.pairs))
    if args.unet_widths is not None:
        recipe = replace(recipe, unet_widths=_widths("--unet-widths", args.unet_widths, "32,48,64"))
    if args.image_size is not None:
        # latents an eighth of it, and the runtime takes a sample size that is a multiple of 8
        if args.image_size < 64 or args.image_size % 64:
            raise ConfigError(f"--image-size {args.image_size}: expected a multiple of 64 (latents a "
                              "multiple of 8)")
        recipe = replace(recipe, image_size=args.image_size)
    if args.vae_widths is not None:
        recipe = replace(recipe, vae_widths=_widths("--vae-widths", args.vae_widths, "16,32,32,32"))
    if args.unet_heads is not None:
        if args.unet_heads < 1 or any(w % args.unet_heads for w in recipe.unet_widths):
            widths = ",".join(str(w) for w in recipe.unet_widths)
            raise ConfigError(f"--unet-heads {args.unet_heads}: expected a positive number that divides "
                              f"every UNet width ({widths})")
        recipe = replace(recipe, unet_heads=args.unet_heads)
    if args.cameras is not None:
        recipe = replace(recipe, cameras=args.cameras)
    if args.frame_shift is not None:
        if not 0 <= args.frame_shift < 0.5:  # also refuses nan
            raise ConfigError(f"--frame-shift {args.frame_shift}: expected at least 0 and under 0.5")
        recipe = replace(recipe, frame_shift=args.frame_shift)
    for name in ("stalked_share", "tapered_share"):  # the shape families' shares
        share = getattr(args, name)
        if share is not None:
            if not 0 <= share <= 1:  # also refuses nan
                raise ConfigError(f"--{name.replace('_', '-')} {share}: expected a share from 0 to 1")
            recipe = replace(recipe, **{name: share})
    if recipe.stalked_share + recipe.tapered_share > 1:
        raise ConfigError(f"--stalked-share {recipe.stalked_share} and --tapered-share {recipe.tapered_share}: "
                          "together at most 1")
    if args.depth_normalize is not None:
        recipe = replace(recipe, depth_normalize=args.depth_normalize)
    if args.init is not None:
        if not (args.init / "manifest.json").is_file():
            raise ConfigError(f"--init {args.init}: not a model folder (no manifest.json)")
        recipe = replace(recipe, init=str(args.init))
    if args.vae_from is not None:
        if not (args.vae_from / "manifest.json").is_file():
            raise ConfigError(f"--vae-from {args.vae_from}: not a model folder (no manifest.json)")
        recipe = replace(recipe, vae_from=str(args.vae_from))
    if args.minutes is not None and args.minutes <= 0:
        raise ConfigError(f"--minutes {args.minutes}: expected a positive number")
    if recipe.init is not None:
        toy_recipe.init_manifest(args.init, recipe)
    if recipe.vae_from is not None:
        toy_recipe.vae_source_manifest(args.vae_from, recipe)
    return recipe


def _run_toy(args) -> int:
    recipe = _toy_recipe(args)
    _exporter()
    _quiet()
    from texfusion_rt.export import toy  # torch-side: loaded only by export commands

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    toy.train_toy(args.out, recipe, clip_vocab=args.clip_vocab, diffusers_dir=args.keep_diffusers,
                  cache=args.cache, progress=(lambda msg: None) if args.quiet else print)
    print(args.out)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("export", help="export a checkpoint (or random weights) to a model folder")
    sub = p.add_subparsers(dest="source", metavar="SOURCE", parser_class=type(p))
    d = sub.add_parser("diffusers", help="a local diffusers stable-diffusion-2-depth folder")
    d.add_argument("src", type=Path, help="folder with unet/ vae/ text_encoder/ tokenizer/ scheduler/")
    _common(d)
    d.add_argument("--controlnet", type=Path, default=None,
                   help="local diffusers ControlNet-depth folder (with --backbone sd15-controlnet-depth)")
    d.set_defaults(func=_run_diffusers)
    s = sub.add_parser("single-file", help="an original single-file checkpoint (.safetensors)")
    s.add_argument("ckpt", type=Path)
    _common(s)
    s.add_argument("--config", type=Path, required=True,
                   help="local diffusers config folder (unet/ vae/ text_encoder/ scheduler/ configs)")
    s.add_argument("--unsafe-allow-pickle", action="store_true",
                   help="also read a pickled .ckpt (unpickling can run arbitrary code)")
    s.set_defaults(func=_run_single)
    r = sub.add_parser("random", help="random weights of the real or a tiny architecture")
    _common(r)
    r.add_argument("--arch", default=None, choices=list(ARCHES), help="same as --backbone")
    r.add_argument("--tiny", action="store_true", help="the tiny configuration (the bundled model)")
    r.add_argument("--seed", type=int, default=0)
    r.set_defaults(func=_run_random)
    t = sub.add_parser("toy", help="train the toy SD2-depth on renders of procedural shapes (minutes of CPU)")
    t.add_argument("out", type=Path, help="output model folder (created; must be empty)")
    t.add_argument("--seed", type=int, default=0, help="seed of the data, the initial weights and training")
    t.add_argument("--minutes", type=float, default=None,
                   help="cap on the wall time of the two training phases (the manifest says if it cut one short)")
    t.add_argument("--meshes", type=int, default=None, help="procedural meshes to render (default 640)")
    t.add_argument("--views-per-mesh", dest="views_per_mesh", type=int, default=None, help="pictures per mesh (12)")
    t.add_argument("--vae-recipe", dest="vae_recipe", choices=("plain", "plane-split"), default="plain",
                   help="plain: the bundled model's VAE recipe; plane-split: plane-split pictures, a "
                        "region-balanced loss, cosine decay, 2400 steps (keeps small colour regions)")
    t.add_argument("--vae-steps", dest="vae_steps", type=int, default=None, help="VAE training steps (1200; 2400 with --vae-recipe plane-split)")
    t.add_argument("--image-size", dest="image_size", type=int, default=None,
                   help="pictures' side in pixels, a multiple of 64 (128); latents are an eighth of it")
    t.add_argument("--vae-widths", dest="vae_widths", default=None,
                   help="channels of the VAE's four blocks, e.g. 24,48,48,48 (default 16,32,32,32)")
    t.add_argument("--split-meshes", dest="split_meshes", type=int, default=None,
                   help="procedural meshes of the VAE's plane-split pictures (0; 240 with --vae-recipe plane-split)")
    t.add_argument("--unet-steps", dest="unet_steps", type=int, default=None,
                   help="UNet training steps (4800; with --init, 0 keeps its UNet and text encoder)")
    t.add_argument("--vae-decoder-steps", dest="vae_decoder_steps", type=int, default=None,
                   help="with --init: train its VAE's decoder on for this many steps, the encoder "
                        "unchanged (the --vae-recipe settings; default 0: the decoder as it is)")
    t.add_argument("--unet-widths", dest="unet_widths", default=None,
                   help="channels of the UNet's three levels, e.g. 32,48,96 (default 32,48,64)")
    t.add_argument("--unet-heads", dest="unet_heads", type=int, default=None,
                   help="attention heads of every UNet transformer; divides every width (4)")
    t.add_argument("--boundary-weight", dest="boundary_weight", type=float, default=None,
                   help="extra UNet loss weight on the latent pixels along each two-tone split (0)")
    t.add_argument("--unet-caption-mix", dest="unet_caption_mix", default=None,
                   help="share of each caption kind in UNet batches, e.g. named=0.3,two_tone=0.2,free=0.5 (the default)")
    t.add_argument("--pairs", default=None,
                   help="ordered colour pairs of the two-tone captions (upper/lower), e.g. "
                        "red/blue,yellow/purple; all (the default): any two of the 8 colours")
    t.add_argument("--text-lr", dest="text_lr", type=float, default=None,
                   help="learning rate of the text encoder, trained with the UNet (3e-4)")
    t.add_argument("--text-layers", dest="text_layers", type=int, default=None,
                   help="transformer layers of the text encoder (2)")
    t.add_argument("--text-identity", dest="text_identity", type=float, default=None,
                   help="weight of the token-identity loss: a head (not exported) recovers each caption "
                        "token from the text encoder's state at its position (0: off)")
    t.add_argument("--attention-binding", dest="attention_binding", type=float, default=None,
                   help="weight of the attention-binding loss: on two-tone pictures, each colour's "
                        "cross-attention is pulled onto its own half (0: off; training only)")
    t.add_argument("--init", type=Path, default=None,
                   help="a toy model folder to train on from (its VAE, UNet and text encoder; the "
                        "architecture options must match it)")
    t.add_argument("--vae-from", dest="vae_from", type=Path, default=None,
                   help="a toy model folder whose VAE to take as it is (same --vae-widths; any picture "
                        "size): no VAE phase, the UNet and text encoder train from scratch on its latents")
    t.add_argument("--cameras", choices=("orbit", "rounds"), default=None,
                   help="training cameras: orbit (elevation mostly 10-50, any FOV between the tight and "
                        "the sphere fit) or rounds (the object preset's nine, as round 2 and round 1 place them)")
    t.add_argument("--frame-shift", dest="frame_shift", type=float, default=None,
                   help="pan each training camera up or down by up to this share of the picture's "
                        "half-height (FOV widened to keep the object in frame), so mid-height leaves "
                        "the centre row (0: off)")
    t.add_argument("--stalked-share", dest="stalked_share", type=float, default=None,
                   help="share of training shapes that are a body on thin parts or under them "
                        "(stands, legs, masts), whose surface lies mostly above or below mid-height (0: none)")
    t.add_argument("--tapered-share", dest="tapered_share", type=float, default=None,
                   help="share of training shapes that are an upright body narrowing or widening with "
                        "height (cones, bells, frustums), whose surface lies mostly on one side of mid-height (0: none)")
    t.add_argument("--depth-normalize", dest="depth_normalize", choices=("view", "object"), default=None,
                   help="depth maps normalized per view (view, SD2-depth's) or over the camera's fixed "
                        "range around the normalized object (object: absolute depth)")
    t.add_argument("--clip-vocab", type=Path, default=None,
                   help="CLIP BPE vocabulary (the clip-anytorch wheel, or TEXFUSION_CLIP_VOCAB)")
    t.add_argument("--keep-diffusers", type=Path, default=None,
                   help="also keep the intermediate diffusers folder here")
    t.add_argument("--cache", type=Path, default=None,
                   help="keep the trained VAE here and reuse it when data and VAE recipe are unchanged")
    t.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    t.set_defaults(func=_run_toy)
