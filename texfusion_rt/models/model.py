"""A loaded model folder: text encoder, depth-conditioned UNet with guidance, VAE.

See ``models/README.md`` for the folder format and :mod:`texfusion_rt.guidance` for the guidance
formulas. Shapes are channel-first: latents ``(B, 4, h, w)``, images ``(B, 3, H, W)`` with
``H = vae_scale_factor * h``.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .. import guidance as cfg
from ..depth import DepthOptions
from ..errors import ConfigError
from ..schedule import alphas_cumprod, epsilon_from_prediction
from .manifest import Manifest, read_manifest
from .session import Graph, resolve_provider
from .text import PromptTokenizer

log = logging.getLogger(__name__)

# The model used when none is named (``texfusion-rt texture`` without -m): the folder the
# environment variable MODEL_ENV names, else the repository's models/DEFAULT_MODEL_NAME, which
# pyproject.toml ships inside the package as texfusion_rt/default_model (keep the two in step).
DEFAULT_MODEL_NAME = "toy-sd2-depth"
MODEL_ENV = "TEXFUSION_MODEL"
_PACKAGE = Path(__file__).resolve().parents[1]


def default_model() -> tuple[Path | None, str]:
    """(folder, where it comes from) of the default model: ``$TEXFUSION_MODEL`` when set (the
    folder may not exist: loading it then fails), else the bundled folder (installed:
    ``texfusion_rt/default_model``; a source checkout: ``models/DEFAULT_MODEL_NAME``), else
    (None, "bundled")."""
    env = os.environ.get(MODEL_ENV, "").strip()
    if env:
        return Path(env).expanduser(), MODEL_ENV
    for folder in (_PACKAGE / "default_model", _PACKAGE.parent / "models" / DEFAULT_MODEL_NAME):
        if (folder / "manifest.json").is_file():
            return folder, "bundled"
    return None, "bundled"


class Model:
    """A texfusion-rt model folder under onnxruntime.

    Attributes: ``manifest`` (:class:`Manifest`), ``scheduler_config`` (diffusers-style dict:
    ``num_train_timesteps``, ``beta_start``, ``beta_end``, ``beta_schedule``, ``prediction_type``,
    ...; diffusers' defaults where the folder leaves a key out), ``prediction_type``
    (``"epsilon"``, ``"v_prediction"`` or ``"sample"``: what the UNet outputs; the denoiser always
    returns epsilon), ``latent_channels`` (4), ``vae_scale_factor`` (8), ``scaling_factor`` (e.g. 0.18215,
    from the manifest), ``sample_size`` (the UNet's latent side h = w it was trained at, from the
    manifest; 64 for folders without the key), ``guidance`` (the guidance mode the manifest's
    ``sampling.guidance`` asks for, None when it says nothing), ``depth_scale`` (image pixels per latent pixel of
    the depth map the denoiser reads), ``manifest_sha256``, ``provider`` (``"cpu"``/``"cuda"``), ``graphs``
    (role -> :class:`Graph`).
    """

    def __init__(self, manifest: Manifest, provider: str, threads: int | None = None):
        self.manifest = manifest
        self.folder = manifest.folder
        self.provider = provider
        self.threads = threads
        self.scheduler_config = dict(manifest.scheduler)
        self.prediction_type = manifest.prediction_type
        self.latent_channels = manifest.latent_channels
        self.vae_scale_factor = manifest.vae_scale_factor
        self.scaling_factor = manifest.scaling_factor
        self.sample_size = manifest.sample_size
        self.guidance = manifest.guidance
        self.manifest_sha256 = manifest.sha256
        self.text_length = int(manifest.text["max_length"])
        self.hidden_size = int(manifest.text["hidden_size"])
        self.unconditional_depth = float(manifest.depth["unconditional_value"])
        self.graphs = {role: Graph(manifest.path_of(spec.file), spec, provider, threads)
                       for role, spec in manifest.graphs.items()}
        self.tokenizer = PromptTokenizer(manifest.path_of(manifest.text["tokenizer"]), manifest.text)
        self._text_cache: dict[str, np.ndarray] = {}
        if self.active_provider != provider:
            log.warning("%s: asked for the %s provider, onnxruntime runs the UNet on %s",
                        self.folder.name, provider, self.active_provider)

    @property
    def depth_options(self) -> DepthOptions:
        """How the depth maps this model reads are made: the manifest's ``depth.normalize``
        (``"view"``, SD2-depth's per-view normalization, where the folder does not say;
        :mod:`texfusion_rt.depth`)."""
        return DepthOptions(normalize=self.manifest.depth_normalize)

    @property
    def depth_scale(self) -> int:
        """Image pixels per latent pixel of the depth map the denoiser reads: the VAE scale factor
        for the ControlNet backbone (its ``controlnet_cond`` is an image-resolution picture, so
        depth is best cast at that resolution: ``RayCaster(depth_scale=...)``), 1 for sd2-depth
        (a depth channel beside the latents)."""
        return self.vae_scale_factor if self.manifest.backbone == "sd15-controlnet-depth" else 1

    @property
    def active_provider(self) -> str:
        """``"cuda"`` or ``"cpu"``: what the UNet session actually runs on (``provider`` is what
        was asked for; onnxruntime falls back to CPU when CUDA cannot start)."""
        return self.graphs["unet"].active_provider

    def __repr__(self) -> str:
        return (f"Model({str(self.folder)!r}, backbone={self.manifest.backbone!r}, "
                f"precision={self.manifest.precision!r}, provider={self.provider!r})")

    # ---- text -------------------------------------------------------------------------------
    def encode_text(self, prompts: Sequence[str]) -> np.ndarray:
        """CLIP embeddings ``(B, 77, D)`` float32 of ``prompts`` (the text encoder's last hidden
        state). Cached per distinct prompt; prompts not seen before go through one batched call."""
        if isinstance(prompts, str):
            raise ConfigError("encode_text takes a sequence of prompts, not one string")
        new = list(dict.fromkeys(p for p in prompts if p not in self._text_cache))
        if new:
            ids = self.tokenizer.encode(new)
            (emb,) = self.graphs["text_encoder"].run({"input_ids": ids})
            for p, e in zip(new, emb.astype(np.float32)):
                self._text_cache[p] = e
        if not prompts:
            return np.zeros((0, self.text_length, self.hidden_size), np.float32)
        return np.stack([self._text_cache[p] for p in prompts])

    # ---- VAE --------------------------------------------------------------------------------
    def vae_decode(self, latents: np.ndarray, batch: int | None = None) -> np.ndarray:
        """Latents ``(B, 4, h, w)`` float32 (scaled, as the sampler holds them) -> images
        ``(B, 3, 8h, 8w)`` float32 clipped to [-1, 1]. Decodes ``batch`` latents per call (None:
        all in one call). Implements x = D(z / scaling_factor)."""
        latents = self._check_latents(latents, "vae_decode")
        step = len(latents) if not batch else int(batch)
        out = []
        for i in range(0, len(latents), max(step, 1)):
            z = latents[i:i + step] / np.float32(self.scaling_factor)
            (img,) = self.graphs["vae_decoder"].run({"latent": z})
            out.append(img.astype(np.float32))
        if not out:
            s = self.vae_scale_factor
            return np.zeros((0, 3, latents.shape[2] * s, latents.shape[3] * s), np.float32)
        return np.clip(np.concatenate(out), -1.0, 1.0)

    def decode_views(self, latents: np.ndarray) -> np.ndarray:
        """Latents ``(B, 4, h, w)`` (scaled) -> views ``(B, 8h, 8w, 3)`` float32 sRGB in [0, 1],
        channel-last: :meth:`vae_decode` as the colour field and the instruments read it."""
        images = self.vae_decode(np.ascontiguousarray(latents))
        return np.clip((np.transpose(images, (0, 2, 3, 1)) + 1.0) * 0.5, 0.0, 1.0).astype(np.float32)

    def vae_encode(self, images: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        """Images ``(B, 3, H, W)`` float32 in [-1, 1], H and W multiples of 8 -> latents
        ``(B, 4, H/8, W/8)`` float32 = scaling_factor * (mean + exp(logvar / 2) * n), n ~ N(0, I)
        drawn from ``rng`` (a sample of the VAE posterior, already scaled); ``rng`` None gives
        the posterior mean, scaled."""
        images = np.asarray(images, dtype=np.float32)
        s = self.vae_scale_factor
        if images.ndim != 4 or images.shape[1] != 3 or images.shape[2] % s or images.shape[3] % s:
            raise ConfigError(f"vae_encode: images have shape {images.shape}, expected (B, 3, H, W) "
                              f"with H and W multiples of {s}")
        mean, logvar = self.graphs["vae_encoder"].run({"image": images})
        mean, logvar = mean.astype(np.float32), logvar.astype(np.float32)
        if rng is None:
            return mean * np.float32(self.scaling_factor)
        noise = rng.standard_normal(mean.shape, dtype=np.float32)
        return (mean + np.exp(0.5 * logvar) * noise) * np.float32(self.scaling_factor)

    def background_latent(self, value: float = 1.0) -> np.ndarray:
        """(C,) float32: the scaled latent of a flat grey-level ``value`` picture (1 = white, the
        posterior mean at the latent side ``sample_size``, averaged over its pixels): the x0 of a
        studio background, for SIMS's ``background="latent"``."""
        s = self.vae_scale_factor * int(self.sample_size)
        img = np.full((1, 3, s, s), 2.0 * float(value) - 1.0, np.float32)
        mean, _ = self.graphs["vae_encoder"].run({"image": img})
        return (mean.astype(np.float32).mean(axis=(0, 2, 3)) * np.float32(self.scaling_factor)).astype(np.float32)

    def _check_latents(self, latents: np.ndarray, where: str) -> np.ndarray:
        latents = np.asarray(latents, dtype=np.float32)
        if latents.ndim != 4 or latents.shape[1] != self.latent_channels:
            raise ConfigError(f"{where}: latents have shape {latents.shape}, expected "
                              f"(B, {self.latent_channels}, h, w)")
        return latents

    # ---- UNet -------------------------------------------------------------------------------
    def make_denoiser(self, guidance: cfg.GuidanceMode = "joint", w_joint: float = 5.0,
                      w_text: float = 3.0, negative_prompt: str = "",
                      unconditional_depth: float | None = None,
                      controlnet_scale: float = 1.0) -> "Denoiser":
        """A guided epsilon predictor (see :mod:`texfusion_rt.guidance`).
        ``unconditional_depth`` overrides the manifest's "no depth" value; ``controlnet_scale``
        (ControlNet backbone only) is diffusers' ``controlnet_conditioning_scale``, times the
        manifest's ``depth.conditioning_scale``."""
        return Denoiser(self, guidance, w_joint, w_text, negative_prompt,
                        self.unconditional_depth if unconditional_depth is None else unconditional_depth,
                        controlnet_scale)


class Denoiser:
    """``eps = denoiser(x, t, depth, prompts)``: all guidance branches of all views in ONE UNet
    call.

    Batch layout of that call: branch-major, ``[branch 0: views 0..V-1, branch 1: views
    0..V-1, ...]``; each sample is ``concat(x_v, depth channel)`` along channels, depth LAST.
    With the ``sd15-controlnet-depth`` backbone the depth goes through one ControlNet call (the
    branches that see depth) and the UNet adds its residuals instead.
    A UNet that predicts v (or x0) has its guided output converted to epsilon with the schedule's
    alphas (:func:`~texfusion_rt.schedule.epsilon_from_prediction`), so samplers only see epsilon.
    ``unet_calls`` counts UNet session runs, ``controlnet_calls`` ControlNet runs.
    """

    def __init__(self, model: Model, mode: str, w_joint: float, w_text: float,
                 negative_prompt: str, unconditional_depth: float, controlnet_scale: float = 1.0):
        self.model = model
        self.mode = mode
        self.branches = cfg.branches(mode)
        self.coeffs = cfg.coefficients(mode, w_joint, w_text)
        self.w_joint, self.w_text = float(w_joint), float(w_text)
        self.negative_prompt = negative_prompt
        self.unconditional_depth = float(unconditional_depth)
        self.controlnet_scale = float(controlnet_scale)
        self.prediction_type = model.prediction_type
        # alpha_t by training timestep, for turning a v (or x0) prediction into epsilon
        self._abar = (None if self.prediction_type == "epsilon" else
                      alphas_cumprod(model.scheduler_config, source=f"{model.folder}/manifest.json"))
        self.unet_calls = 0
        self.controlnet_calls = 0

    def __call__(self, x: np.ndarray, t: int, depth: np.ndarray, prompts: Sequence[str]) -> np.ndarray:
        """Guided epsilon.

        ``x``: ``(V, 4, h, w)`` float32 noisy latents x_{i,n}; ``t``: the integer training
        timestep t_i; ``depth``: ``(V, 1, h, w)`` float32 in [-1, 1] (near high), or with the
        ControlNet backbone also ``(V, 1, s h, s w)`` at image resolution (s = vae_scale_factor);
        ``prompts``: V prompts (one per view, views of different meshes in a lockstep group;
        repeats are encoded once). Returns ``(V, 4, h, w)`` float32 epsilon; each view's eps
        depends on its own inputs only (``tests/test_lockstep.py`` checks V views in one call
        against V calls, every guidance mode, both backbones).
        """
        x = np.asarray(x, dtype=np.float32)
        depth = np.asarray(depth, dtype=np.float32)
        c = self.model.latent_channels
        if x.ndim != 4 or x.shape[1] != c:
            raise ConfigError(f"denoiser: x has shape {x.shape}, expected (V, {c}, h, w)")
        v, _, h, w = x.shape
        s = self.model.depth_scale
        if depth.shape != (v, 1, h, w) and depth.shape != (v, 1, s * h, s * w):
            allowed = f"{(v, 1, h, w)}" + (f" or {(v, 1, s * h, s * w)}" if s > 1 else "")
            raise ConfigError(f"denoiser: depth has shape {depth.shape}, expected {allowed}")
        if isinstance(prompts, str) or len(prompts) != v:
            raise ConfigError(f"denoiser: {v} views need {v} prompts, got "
                              f"{1 if isinstance(prompts, str) else len(prompts)}")
        cond = self.model.encode_text(list(prompts))                   # (V, 77, D)
        neg = self.model.encode_text([self.negative_prompt])          # (1, 77, D)
        k = len(self.branches)
        context = np.empty((k * v,) + cond.shape[1:], np.float32)
        for b, br in enumerate(self.branches):
            context[b * v:(b + 1) * v] = cond if br.text else neg
        timestep = np.full((k * v,), int(t), dtype=np.int64)
        if self.model.manifest.backbone == "sd15-controlnet-depth":
            feeds = self._controlnet_feeds(x, depth, context, timestep)
        else:
            no_depth = np.full_like(depth, self.unconditional_depth)
            sample = np.empty((k * v, c + 1, h, w), np.float32)
            for b, br in enumerate(self.branches):
                rows = slice(b * v, (b + 1) * v)
                sample[rows, :c] = x
                sample[rows, c:] = depth if br.depth else no_depth
            feeds = {"sample": sample, "timestep": timestep, "encoder_hidden_states": context}
        (out,) = self.model.graphs["unet"].run(feeds)
        self.unet_calls += 1
        guided = cfg.combine(out.astype(np.float32).reshape(k, v, c, h, w), self.coeffs)
        if self._abar is None:
            return guided
        return epsilon_from_prediction(guided, x, float(self._abar[int(t)]), self.prediction_type)

    def _controlnet_feeds(self, x: np.ndarray, depth: np.ndarray, context: np.ndarray,
                          timestep: np.ndarray) -> dict[str, np.ndarray]:
        """UNet feeds for the ControlNet backbone: one ControlNet call on the branches that see
        depth, zero residuals for the others.

        The cond image is depth [-1, 1] -> [0, 1], 3 equal channels, at image resolution: the
        depth as given when it is cast there (``Model.depth_scale``), else nearest-upsampled
        from latent resolution. Residual scales as diffusers' ``ControlNetModel``: every
        residual times ``controlnet_scale * depth.conditioning_scale``, and in guess mode (a
        branch without depth, i.e. ``joint``/``guess`` and ``joint+text``) residual k of the n
        (down residuals, then mid) additionally times ``logspace(-1, 0, n)[k]`` (0.1 at conv_in
        up to 1 at the mid block), as the original ControlNet's guess mode does.
        """
        v, c, h, w = x.shape
        k = len(self.branches)
        s = self.model.vae_scale_factor
        if depth.shape[2:] == (h, w) and s > 1:
            depth = np.repeat(np.repeat(depth, s, axis=2), s, axis=3)
        img = np.clip((depth + 1.0) * 0.5, 0.0, 1.0)
        img = np.ascontiguousarray(np.broadcast_to(img, (v, 3, h * s, w * s)), dtype=np.float32)
        with_depth = [b for b, br in enumerate(self.branches) if br.depth]
        n = len(with_depth)
        ctx_rows = np.concatenate([context[b * v:(b + 1) * v] for b in with_depth])
        cnet = self.model.graphs["controlnet"]
        res = cnet.run({"sample": np.tile(x, (n, 1, 1, 1)), "timestep": timestep[: n * v],
                        "encoder_hidden_states": ctx_rows, "controlnet_cond": np.tile(img, (n, 1, 1, 1))})
        self.controlnet_calls += 1
        scales = self.residual_scales(len(res))
        feeds = {"sample": np.tile(x, (k, 1, 1, 1)), "timestep": timestep, "encoder_hidden_states": context}
        for name, r, scale in zip(cnet.outputs, res, scales):
            full = np.zeros((k * v,) + r.shape[1:], np.float32)
            for j, b in enumerate(with_depth):
                full[b * v:(b + 1) * v] = r[j * v:(j + 1) * v] * scale
            feeds[name] = full
        return feeds

    @property
    def guess_mode(self) -> bool:
        """ControlNet's guess mode: some guidance branch runs without control (depth)."""
        return any(not br.depth for br in self.branches)

    def residual_scales(self, n: int) -> np.ndarray:
        """(n,) float32 factors of the n ControlNet residuals (down residuals in order, then
        mid): ``controlnet_scale * depth.conditioning_scale``, times ``logspace(-1, 0, n)`` in
        guess mode (see :meth:`_controlnet_feeds`)."""
        scale = self.controlnet_scale * float(self.model.manifest.depth.get("conditioning_scale", 1.0))
        ramp = np.logspace(-1.0, 0.0, n, dtype=np.float32) if self.guess_mode else np.ones(n, np.float32)
        return ramp * np.float32(scale)


def load_model(path: str | Path, provider: str | None = None, threads: int | None = None,
               verify_checksums: bool = True) -> Model:
    """Load a model folder: validate ``manifest.json`` (version, keys, paths, sha256 of every
    file), open one session per graph on ``provider`` (None: CUDA when available, else CPU)
    with ``threads`` intra-op threads (None: onnxruntime's default), and check each session's
    inputs/outputs against the manifest. Raises :class:`~texfusion_rt.errors.ModelError`."""
    manifest = read_manifest(path, verify_checksums=verify_checksums)
    return Model(manifest, resolve_provider(provider), threads)
