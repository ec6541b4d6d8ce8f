"""Judging a model and a sampler on real meshes: the figures the toy-model tests and
``bench/bench_toy.py`` report (the instruments themselves are :mod:`texfusion_rt.consistency`).

* :func:`single_view_samples` — the model gate: plain DDIM on one view of a mesh, with the
  runtime's guided denoiser and the view's depth and prompt, decoded; is each sample one
  saturated colour, and which named colour is it? A model whose single views of a colour-free
  prompt are mud cannot judge a sampler's 3D consistency.
* :func:`texture_figures` — one ``texture_mesh`` run measured: the baked texture's single-colour
  fraction and median colour, the decoded views' cross-view disagreement, and (for a two-tone
  prompt) which colour lies above and below mid-height.
* :func:`two_tone_ceiling` — what a perfect denoiser would bake for a two-tone prompt: the run's
  final decoded views replaced by the exact split as each camera shows it, baked the pipeline's
  way, then the same through the model's VAE (encode, decode). A split the VAE loses is out of
  any UNet's reach.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .cameras import orbit_camera
from .config import load_config
from .consistency import (COLOURFUL_CHROMA, NAMED_COLOURS, Disagreement, SingleColour, TwoTone,
                          cross_view_disagreement, single_colour_fraction, two_tone_split, two_tone_views)
from .pipeline import bake_views, fit_views, texture_mesh
from .raycast import RayCaster
from .schedule import alphas_cumprod, ddim_coefficients, ddim_schedule, ddim_step
from .sims import view_prompt
from .texsize import round_fovs

# A single view is "one saturated colour" when this share of its object pixels lies within
# Delta E 25 of their median and the median has chroma >= 30 (the baked-texture criterion of
# consistency.single_colour_fraction applied to pixels).
CLEAN_VIEW_FRACTION = 0.8
# Settings of a measuring run: everything as the product runs it, except a smaller output texture
# and no preview (neither changes what the views show).
MEASURE_OVERRIDES = ("bake.texture_size=256", "output.preview=false")


@dataclass(frozen=True, eq=False)
class ViewSample:
    """One single-view sample: ``seed``, ``colour`` (:class:`~texfusion_rt.consistency.SingleColour`
    of its object pixels), ``clean`` (one saturated colour), ``image`` (H, W, 3) sRGB and ``hit``
    (H, W) bool."""

    seed: int
    colour: SingleColour
    clean: bool
    image: np.ndarray
    hit: np.ndarray


def front_camera(mesh, fov_deg: float | None = None):
    """The object preset's front camera (azimuth 0, elevation 30) at round 2's tight FOV."""
    fov = round_fovs(mesh.vertices, "object")[1] if fov_deg is None else fov_deg
    return orbit_camera(0.0, 30.0, fov)


def single_view_samples(model, mesh, prompt: str, seeds: Sequence[int], *, steps: int = 50, camera=None,
                        guidance: str | None = None, w_joint: float = 5.0, view_prompts: bool = True,
                        batch: int = 8) -> list[ViewSample]:
    """Plain DDIM (eta 0, ``steps`` uniform levels over the whole schedule 999 -> 0) of one view
    per seed, each from ``default_rng(seed)``'s N(0, I), with the runtime's guided denoiser
    (``model.make_denoiser(guidance, w_joint)``; guidance None: the model's own mode, else
    ``joint``, as ``texture_mesh`` chooses for the object preset), the camera's SD2 depth and the
    view prompt;
    the last x0 prediction is decoded. ``batch`` seeds share a denoiser call."""
    res = int(model.sample_size)
    cam = front_camera(mesh) if camera is None else camera
    caster = RayCaster.from_mesh(mesh, depth_options=model.depth_options)
    depth = np.asarray(caster.buffers(cam, (8, 8), res).depth, np.float32)[None, None]
    scale = model.vae_scale_factor
    _, hit = caster.surface_points(cam, res * scale)
    text = view_prompt(prompt, cam) if view_prompts else prompt
    abar = alphas_cumprod(model.scheduler_config)
    sched = ddim_schedule(abar, steps, 0, len(abar))
    mode = guidance or model.guidance or "joint"
    denoiser = model.make_denoiser(guidance=mode, w_joint=w_joint)
    out: list[ViewSample] = []
    seeds = [int(s) for s in seeds]
    for start in range(0, len(seeds), batch):
        group = seeds[start:start + batch]
        v = len(group)
        x = np.concatenate([np.random.default_rng(s).standard_normal((1, model.latent_channels, res, res),
                                                                     dtype=np.float32) for s in group])
        x0 = x
        for step in range(sched.steps):
            i = sched.steps - step
            coef = ddim_coefficients(float(sched.abar[i]), float(sched.abar[i - 1]), eta=0.0)
            eps = denoiser(x, int(sched.timesteps[i]), np.repeat(depth, v, axis=0), [text] * v)
            x, x0 = ddim_step(x, np.asarray(eps, np.float32), coef)
        images = model.decode_views(x0)
        for s, img in zip(group, images):
            col = single_colour_fraction(img, hit)
            clean = col.fraction >= CLEAN_VIEW_FRACTION and col.chroma >= COLOURFUL_CHROMA
            out.append(ViewSample(seed=s, colour=col, clean=clean, image=img, hit=hit))
    return out


@dataclass(frozen=True, eq=False)
class TextureFigures:
    """One measured texture run: ``colour`` (baked texture), ``disagreement`` (decoded views),
    ``two_tone`` (None unless the prompt names two colours "<a> and <b>"), ``asset``."""

    colour: SingleColour
    disagreement: Disagreement
    two_tone: TwoTone | None
    asset: object


def two_tone_colours(prompt: str) -> tuple[str, str] | None:
    """("red", "blue") for "a red and blue object", else None."""
    words = prompt.replace(",", " ").split()
    for k in range(1, len(words) - 1):
        if words[k] == "and" and words[k - 1] in NAMED_COLOURS and words[k + 1] in NAMED_COLOURS:
            return words[k - 1], words[k + 1]
    return None


def texture_figures(mesh, prompt: str, model, seed: int = 0, overrides: Sequence[str] = ()) -> TextureFigures:
    """Run ``texture_mesh`` with :data:`MEASURE_OVERRIDES` + ``overrides`` and measure it."""
    cfg = load_config(None, list(MEASURE_OVERRIDES) + list(overrides))
    asset = texture_mesh(mesh, prompt, model, config=cfg, seed=seed)
    colour = single_colour_fraction(asset.texture, asset.seen)
    dis = cross_view_disagreement(asset.views, asset.cameras, RayCaster.from_mesh(asset.mesh),
                                  rng=np.random.default_rng(0))
    pair = two_tone_colours(prompt)
    tt = two_tone_split(asset.texel_xyz, asset.texture, pair[0], pair[1], mask=asset.seen) if pair else None
    return TextureFigures(colour=colour, disagreement=dis, two_tone=tt, asset=asset)


@dataclass(frozen=True)
class TwoToneCeiling:
    """Output of :func:`two_tone_ceiling`: the split of the texture baked from the exact two-tone
    views (``views``: what the colour field and the bake keep) and from their VAE round trip
    (``vae``: what the model's latent space keeps as well)."""

    views: TwoTone
    vae: TwoTone


def two_tone_ceiling(asset, model, first: str, second: str, overrides: Sequence[str] = ()) -> TwoToneCeiling:
    """Bake the exact answer to "a <first> and <second> object" from ``asset``'s cameras.

    asset : a :class:`~texfusion_rt.pipeline.TexturedAsset` (its mesh, cameras and view size);
    model : the model whose VAE the round trip takes (posterior mean, then decode); overrides :
    the run's settings (:data:`MEASURE_OVERRIDES` first, as :func:`texture_figures`). The colour
    field of each bake draws from its own ``default_rng(0)``.
    """
    cfg = load_config(None, list(MEASURE_OVERRIDES) + list(overrides))
    caster = RayCaster.from_mesh(asset.mesh)
    exact = two_tone_views(caster, asset.cameras, asset.views.shape[1], first, second).astype(np.float32)
    latents = model.vae_encode(np.ascontiguousarray(exact.transpose(0, 3, 1, 2) * 2.0 - 1.0), None)
    round_trip = model.decode_views(latents)
    split = []
    for views in (exact, round_trip):
        baked = bake_views(asset.mesh, fit_views(caster, asset.cameras, views, cfg, np.random.default_rng(0)), cfg)
        split.append(two_tone_split(baked.texel_xyz, baked.texture, first, second, mask=baked.seen))
    return TwoToneCeiling(views=split[0], vae=split[1])
