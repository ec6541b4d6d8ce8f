"""TexFusion's two rounds of SIMS (paper Section 4.2.3 and appendix "Additional geometry
processing"), numpy only (the ray caster it is handed does the Embree work).

Round 1: the preset's cameras at the round-1 FOV (whole object from any direction), a
low-resolution latent texture, the full schedule (50 steps inside (300, 1000)), tau = 0.5 in the
paper (1 by default here, below); for the ``object`` preset each of the 9 cameras is drawn twice
with up to 10 degrees of jitter, anew at every step (18 views per step). Round 2: the round-1
result upsampled (nearest) to the round-2 texture size, encoded stochastically to t = 500, then
SIMS from there with the preset's fixed, narrower-FOV cameras and tau = 0; its per-view x0
predictions are the output for decoding.

Which round-1 result round 2 starts from: the **aggregated x0 predictions** of round 1's last
step (``SimsResult.x0_texture``, the paper's z_{0,lr}), not the texture aggregated at t = 300.
Reasons: (1) the paper encodes "the denoised latent texture map z_{0,lr}" stochastically, i.e.
with q(z_500 | z_0), which presumes a clean texture; (2) nearest upsampling replicates each
round-1 texel into a block of round-2 texels. Upsampling the x0 texture puts blocks only into the
signal and then adds fresh i.i.d. noise at the new resolution, whereas upsampling the t = 300
texture would also replicate its noise (sqrt(1 - alpha_300) = 0.64 of it) into blocks: spatially
correlated noise the denoiser never saw in training, the failure mode the paper warns about for
several pixels per texel. Texels that no view of round 1's last step saw have no x0 prediction and
start from 0 (the latent prior mean), so they are pure noise at t = 500. That is
``round2_from = "last"``; the default, ``"views"``, takes the same last step's x0 predictions as
the views show them, projected densely onto round 2's texture (:func:`project_views`), because a
round-1 view's pixel centers show a fifth to an eighth of the texels it covers: after Algorithm 1's
nearest-texel write "last" leaves 0.51-0.62 of the texels round 2 reads at 0, after the default
footprint write (below) 0.09, "views" 0.014-0.03 either way (toy model, 20 steps, bunny and
suzanne; the run report's ``round2_start_from_zero``).

Randomness, in order from the one generator: round-1 camera jitter for all steps (each step
``2 * copies * 9`` uniforms, see :func:`~texfusion_rt.cameras.jitter_cameras`), z_T (H1, W1, C)
float32, round 1's SIMS draws (see :func:`~texfusion_rt.sims.sims`), the round-2 encoding noise
(H2, W2, C) float32, round 2's SIMS draws.

Sampler defaults beyond the paper, each measured with the toy model on "an object", the prompt
whose colour nothing but the sampler keeps the same from every side (``bench/bench_toy.py``, 20
steps, bunny | suzanne; Delta E: the cross-view disagreement of the decoded views,
:mod:`~texfusion_rt.consistency`; ``--ablation`` prints one row per setting, 4 seeds, the others
at their defaults; the defaults give 7.5 | 6.4, the independent sampler 27.2 | 27.7; the other
rows were measured before :func:`project_views` cast its sub-pixel rays inside hit pixels only,
when the defaults gave 7.6 | 6.5):

* ``footprint1 = footprint2 = 3``: a view writes every texel its hit pixels cover (3 x 3 rays per
  pixel, each texel from the pixel that covers most of it,
  :func:`~texfusion_rt.projection.footprint_plan`), not only the texels its pixel centers show.
  The texture-size rule puts several texels under a pixel: a view's pixel centers show 13-21 % of
  the texels its pixels cover (bunny and suzanne, both rounds, 16 and 64 latent pixels). Under
  Algorithm 1's R^-1 the texels between a view's centers keep what other views, or earlier
  steps, wrote there, and the next step's re-jittered views read a salt-and-pepper mixture of
  many views' outputs; with the footprint write a view's area holds that view's output. Delta E
  with the nearest-texel write in both rounds 8.8 | 7.7 (every seed green or yellow), in round 2
  only 8.9 | 7.3; 5 x 5 rays 7.3 | 6.9. One pixel per texel, not the mean of the pixels that
  cover it: a texel on the border of two pixels would take the mean of two independent DDIM
  samples, with half the noise variance, and pass the deficit on to every view that reads it
  (under the Gaussian oracle with a constant mean, the standardized std at t = 300 was 0.94 on
  bunny with the mean, 1.00 with one pixel: ``tests/test_sims_oracle.py``).
* ``background = "lead"``: every view shows, where it misses the mesh, the image the step's first
  view (the lead, the front camera) carries from step to step. On the toy model the colour of a
  colour-free prompt is read from the background: pinned to fresh noise (even the exact noised
  trajectory of a white picture) one full-frame view of "a red object" comes out pink and named
  colours fall to 2/8; with each view carrying a background of its own ("carry") each view is
  pulled its own way (Delta E 7.5 | 8.6); the N(0, 1) background gives 7.9 | 6.4 with every seed
  green. With the lead's background every view follows one trajectory's decision.
* ``tau1 = 1`` (the paper: 0.5): a temperature below 1 shrinks the DDIM noise, and single front
  views of "an object" on bunny (20 steps, 1000 -> 300, eta 1) come out yellow on 11 of 16
  seeds at tau 0.5 against 6 colour classes at tau 1; in the rounds tau1 0.5 gives Delta E
  7.9 | 7.4 with green or yellow on every seed. Round 2 keeps the paper's tau2 = 0 (tau2 = 1:
  7.7 | 6.4, suzanne green on every seed).
* ``round2_from = "views"`` (above; "last": 8.1 | 6.5, "latest" 7.5 | 6.4; with the footprint write
  "last" leaves 0.09 of round 2's read texels at 0, 0.62 with the nearest-texel write, "views"
  0.015 either way: suzanne, ``tests/test_round2_start.py``) and ``advance_unvisited = True``:
  texels no view of a step visited take a DDIM step on their latest x0 instead of staying a level
  behind (8.0 | 6.7 without; under the point-mass oracle the standardized std at t = 300 of the
  texels the last step's views missed is 1.03 | 1.05 with it, 1.46 | 1.55 without,
  ``tests/test_sims_oracle.py``).

Together, over seeds 0-7: one colour per texture (single-colour fraction 0.97 | 0.98, >= 0.91 |
0.96 on every seed, chroma >= 41 | 42), Delta E 7.9 | 6.4 against 32.6 | 32.2 for the independent
sampler (0.24 | 0.20; seeds 0-3: 0.27 | 0.23), three colour classes on each mesh (bunny cyan x5,
green x2, yellow; suzanne green x6, yellow, cyan), named colours 8/8 on both meshes; the paper's
settings (own backgrounds, tau1 0.5, round 2 from the last x0, texels left behind, nearest-texel
write) give 9.6 | 8.1 with every seed yellow. What is left: the seeds keep fewer colours than
single views do (16 single front views take 5-6 classes, plain DDIM): every view's x0 prediction
pulls the shared texture towards the model's mean colours at high noise. Settings that lower
Delta E further collapse the seeds onto one colour (one prompt for all views 5.5 | 5.1,
synchronized x0 for the first 10 steps 6.7 | 6.4, ``renoise = "fresh"`` 6.6 | 6.7: green or
green and cyan on every seed; eta 0: 9.7 | 7.1, all green); jitter off mixes colours within a
texture on suzanne (fraction down to 0.87, Delta E 8.8); the paper's joint guidance goes pale
(chroma 38, cyan on every seed, 9.9 | 10.3); running the lead view alone for round 1's first
steps (``rounds.lead_steps = K``, off by default) does not help (6 or 14 steps: 8.5-9.3 |
7.1; up to round 1's last step with jitter off: 11.5 | 7.9, three classes on 4 seeds of each mesh).

``rounds.sampler = "independent"`` replaces both rounds by :func:`independent_rounds`: every view
denoised on its own with the same schedules, the baseline the paper argues against, kept to
measure what SIMS buys (:mod:`texfusion_rt.consistency`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from .cameras import Camera, jitter_cameras, preset_cameras
from .config import RoundsConfig
from .errors import ConfigError
from .gbuffer import ViewBuffers
from .projection import inverse_render_mean, plan_view
from .raycast import RayCaster
from .schedule import Schedule, ddim_coefficients, ddim_schedule, ddim_step, forward_diffuse
from .sims import (DenoiseRequest, Denoiser, Requests, SimsEvent, SimsResult, drive, sims_requests,
                   synchronized_steps_requests, view_prompt)
from .texsize import round_layout


def round_schedules(abar_train: np.ndarray, cfg: RoundsConfig) -> tuple[Schedule, Schedule]:
    """Round 1's levels (``cfg.steps`` inside (t_min, t_max)) and round 2's (round2_t down to
    t_min, by default at round 1's spacing)."""
    s1 = ddim_schedule(abar_train, cfg.steps, cfg.t_min, cfg.t_max)
    if not cfg.t_min < cfg.round2_t <= int(s1.timesteps[-1]):
        raise ConfigError(f"rounds: round2_t={cfg.round2_t} must lie in ({cfg.t_min}, {int(s1.timesteps[-1])}]")
    n2 = cfg.round2_steps
    if n2 is None:
        span1 = float(s1.timesteps[-1] - s1.timesteps[0])
        n2 = max(1, int(round(cfg.steps * (cfg.round2_t - cfg.t_min) / span1)))
    return s1, ddim_schedule(abar_train, n2, cfg.t_min, cfg.round2_t)


def upsample_nearest(texture: np.ndarray, tex_shape: tuple[int, int]) -> np.ndarray:
    """Nearest-texel upsampling: texture (H1, W1, C) -> (H2, W2, C); texel (r, c) of the result
    takes the round-1 texel containing its center, ``floor((r + 0.5) H1 / H2)`` (same for columns)."""
    H1, W1 = texture.shape[:2]
    H2, W2 = tex_shape
    rows = np.minimum(((np.arange(H2) + 0.5) * H1 / H2).astype(np.int64), H1 - 1)
    cols = np.minimum(((np.arange(W2) + 0.5) * W1 / W2).astype(np.int64), W1 - 1)
    return texture[rows[:, None], cols[None, :]]


def project_views(x0_views: np.ndarray, cameras: Sequence[Camera], raycaster, tex_shape: tuple[int, int],
                  resolution: int, supersample: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Dense inverse render of latent views into a texture: every texel some view sees gets a value.

    x0_views : (N, C, h, w) with h = w = ``resolution``; cameras : their N cameras. Each view is
    upsampled ``supersample`` times (nearest: a latent pixel covers its footprint) and inverse
    rendered through the camera's buffers at ``resolution * supersample``, so a texel smaller
    than a latent pixel still takes the value of the pixel that covers it (an odd factor keeps
    each pixel's own center ray, so every texel the view reads is among them); where views overlap,
    the one with the best view quality wins (Eq. 4's rule). Sub-pixel rays are cast inside the
    view's hit pixels only (:func:`footprint_source`): a ray past the silhouette of a pixel whose
    centre missed the mesh would carry that pixel's background x0 onto the surface (5-8 % of the
    texels on bunny and suzanne, measured). Returns (H, W, C) float32, 0 where no view sees the
    texel, and the (H, W) bool mask of the texels some view sees.
    """
    H, W = tex_shape
    C = x0_views.shape[1]
    out = np.zeros((H * W, C), np.float32)
    best = np.full(H * W, -np.inf, np.float32)
    s = int(supersample)
    fine = footprint_source(raycaster, tex_shape, resolution, s)
    for x0, cam in zip(x0_views, cameras):
        own = raycaster.buffers(cam, tex_shape, resolution, depth=None)
        plan = plan_view(own if fine is None else fine(cam, own))
        up = np.repeat(np.repeat(np.asarray(x0, np.float32), s, axis=1), s, axis=2).reshape(C, -1)
        mean = inverse_render_mean(plan, up)
        win = plan.quality > best[plan.texels]
        out[plan.texels[win]] = mean[win]
        best[plan.texels[win]] = plan.quality[win]
    return out.reshape(H, W, C), np.isfinite(best).reshape(H, W)


@dataclass(frozen=True, eq=False)
class TwoRounds:
    """Output of :func:`texfusion_rounds`.

    round1, round2 : the two :class:`~texfusion_rt.sims.SimsResult`.
    x0_views : (N2, C, h, w) float32, round 2's per-view x0 predictions: the output to decode;
    views : their ViewBuffers (pixel xyz for the color field). layout : the texture sizes and FOVs.
    schedules : (round 1, round 2) schedules.
    round2_start : (H2, W2, C) float32, the encoded texture round 2 started from (level t = 500).
    """

    round1: SimsResult
    round2: SimsResult
    layout: object
    schedules: tuple[Schedule, Schedule]
    round2_start: np.ndarray
    round2_from_zero: float = 0.0

    @property
    def x0_views(self) -> np.ndarray:
        return self.round2.x0_views

    @property
    def views(self):
        return self.round2.views


def footprint_source(raycaster, tex_shape: tuple[int, int], resolution: int, s: int):
    """(camera, its buffers) -> buffers at ``s`` times ``resolution``, no depth, rays cast inside
    the hit pixels only (a footprint write-back's, :func:`~texfusion_rt.projection.footprint_plan`),
    or None for s = 1 (nearest texel)."""
    if s == 1:
        return None

    def fine(cam: Camera, buf: ViewBuffers) -> ViewBuffers:
        within = np.repeat(np.repeat(buf.hit, s, axis=0), s, axis=1)
        return raycaster.buffers(cam, tex_shape, resolution * s, depth=None, within=within)

    return fine


def texfusion_rounds(denoiser: Denoiser, mesh, prompt: str, abar_train: np.ndarray, rng: np.random.Generator,
                     cfg: RoundsConfig = RoundsConfig(), **options) -> TwoRounds:
    """Both rounds of SIMS answered by ``denoiser`` (:func:`~texfusion_rt.sims.drive` over
    :func:`texfusion_rounds_requests`, which documents the arguments)."""
    return drive(texfusion_rounds_requests(mesh, prompt, abar_train, rng, cfg, **options), denoiser)


def texfusion_rounds_requests(
    mesh,
    prompt: str,
    abar_train: np.ndarray,
    rng: np.random.Generator,
    cfg: RoundsConfig = RoundsConfig(),
    *,
    raycaster=None,
    layout=None,
    channels: int = 4,
    callback: Callable[[SimsEvent], None] | None = None,
    prefetch: int = 24,
    background_latent: np.ndarray | None = None,
) -> Requests[TwoRounds]:
    """Run both rounds of SIMS on a prepared mesh (paper 4.2.3; module doc for the choices) as a
    generator of denoiser requests (:class:`~texfusion_rt.sims.DenoiseRequest`: V = 1 per SIMS
    camera-step, V = N, the preset's cameras, per synchronized step of the ``sync_steps`` head),
    answered through ``send`` with eps from the guided denoiser of the preset (see
    :func:`~texfusion_rt.guidance.guidance_for`); returns :class:`TwoRounds`.
    This is ``rounds.sampler = "sims"``; :func:`rounds_requests` dispatches on the sampler.

    mesh : :class:`~texfusion_rt.mesh.PreparedMesh`. prompt : the text prompt.
    abar_train : (N,) float64 ``alphas_cumprod`` of the model's scheduler settings.
    rng : the run's generator (draw order in the module doc).
    raycaster : a :class:`~texfusion_rt.raycast.RayCaster` of ``mesh`` (built when None).
    layout : a :class:`~texfusion_rt.texsize.RoundLayout` (computed from the mesh when None).
    channels : latent channels C (4 for SD2). callback : per (round, step, view) progress.
    """
    if raycaster is None:
        raycaster = RayCaster.from_mesh(mesh)
    if layout is None:
        layout = round_layout(mesh, cfg.preset, resolution=cfg.latent_resolution)
    s1, s2 = round_schedules(abar_train, cfg)
    jitter = cfg.jitter if cfg.jitter is not None else cfg.preset == "object"
    res = cfg.latent_resolution

    # Round 1: jittered cameras, drawn for all steps up front so their buffers can be computed ahead.
    tex1 = tuple(layout.tex_shape1)
    base1 = preset_cameras(cfg.preset, layout.fov1_deg)
    if jitter:
        plan1 = [jitter_cameras(base1, rng, cfg.jitter_copies, cfg.jitter_deg) for _ in range(s1.steps)]
    else:
        plan1 = [base1] * s1.steps
    z_T = rng.standard_normal(tex1 + (channels,), dtype=np.float32)  # z_T ~ N(0, I)
    buffers1 = lambda cam: raycaster.buffers(cam, tex1, res)  # noqa: E731
    fine1 = footprint_source(raycaster, tex1, res, cfg.footprint1)
    if cfg.background == "white":
        if background_latent is None:
            raise ConfigError("rounds.background = 'white' needs the model's white latent (background_latent)")
        bg = {"background": "latent", "background_latent": background_latent}
    else:
        bg = {"background": cfg.background}
    k = min(int(cfg.sync_steps), s1.steps - 1)
    sync = None
    if k > 0:
        head = Schedule(timesteps=s1.timesteps[s1.steps - k:], abar=s1.abar[s1.steps - k:])
        cams = [base1] * k if cfg.sync_fixed else plan1[:k]
        z_T, x0_sync, any_sync, _ = yield from synchronized_steps_requests(
            z_T, cams, buffers1, head, rng, prompt, eta=cfg.eta, tau=cfg.tau1,
            view_prompts=cfg.view_prompts, background_latent=bg.get("background_latent"))
        sync = (x0_sync, any_sync)
        s1 = Schedule(timesteps=s1.timesteps[: s1.steps - k + 1], abar=s1.abar[: s1.steps - k + 1])
        plan1 = plan1[k:]
    lead = min(int(cfg.lead_steps), len(plan1) - 1)
    plan1 = [cams[:1] for cams in plan1[:lead]] + list(plan1[lead:])
    r1 = yield from sims_requests(
        z_T, plan1, buffers1, s1, rng, prompt,
        eta=cfg.eta, tau=cfg.tau1, renoise=cfg.renoise, callback=callback, round_label=1, prefetch=prefetch,
        advance_unvisited=cfg.advance_unvisited, view_prompts=cfg.view_prompts, **bg,
        keep_latest=cfg.round2_from == "latest", footprint=fine1,
    )

    # Round 2: carry the aggregated x0 texture, upsample (nearest), encode to t = round2_t.
    tex2 = tuple(layout.tex_shape2)
    if cfg.round2_from == "views":
        z0_hr, seen2 = project_views(r1.x0_views, r1.cameras, raycaster, tex2, res)
        from_zero = ~seen2
    else:
        if cfg.round2_from == "latest":
            seen1, x01 = r1.x0_any, r1.x0_latest
            if sync is not None:
                x01 = np.where(seen1[..., None], x01, sync[0])
                seen1 = seen1 | sync[1]
        else:
            seen1, x01 = r1.x0_seen, r1.x0_texture
        z0_lr = np.where(seen1[..., None], x01, np.float32(0.0))
        z0_hr = upsample_nearest(z0_lr, tex2)
        from_zero = upsample_nearest(~seen1[..., None], tex2)[..., 0]
    noise = rng.standard_normal(tex2 + (channels,), dtype=np.float32)
    z_start = forward_diffuse(z0_hr, float(s2.abar[-1]), noise)
    base2 = preset_cameras(cfg.preset, layout.fov2_deg)
    if cfg.background in ("carry", "lead") and r1.background_x0 is not None:
        bg = {"background": cfg.background, "background_latent": r1.background_x0}  # round 1's background
    r2 = yield from sims_requests(
        z_start, [base2] * s2.steps, lambda cam: raycaster.buffers(cam, tex2, res), s2, rng, prompt,
        eta=cfg.eta, tau=cfg.tau2, renoise=cfg.renoise, callback=callback, round_label=2, prefetch=prefetch,
        advance_unvisited=cfg.advance_unvisited, view_prompts=cfg.view_prompts, **bg,
        footprint=footprint_source(raycaster, tex2, res, cfg.footprint2),
    )
    used = r2.x0_seen
    round2_from_zero = float(from_zero[used].mean()) if used.any() else 0.0
    return TwoRounds(round1=r1, round2=r2, layout=layout, schedules=(s1, s2), round2_start=z_start,
                     round2_from_zero=round2_from_zero)


@dataclass(frozen=True, eq=False)
class IndependentEvent:
    """What the progress callback of :func:`independent_rounds` receives after each step, i.e.
    after one denoiser call that carried every view.

    round : 1 or 2; step : 0-based (0 .. steps-1); level : the paper's i (T .. 1), going from
    t = ``t`` to t = ``t_prev``; view : ``views - 1`` (the call covered all views); views : N.
    """

    round: int
    step: int
    steps: int
    level: int
    t: int
    t_prev: int
    view: int
    views: int


@dataclass(frozen=True, eq=False)
class IndependentViews:
    """Output of :func:`independent_rounds`; the pipeline reads ``x0_views`` and ``views`` from it
    as it does from :class:`TwoRounds`.

    x0_views : (N, C, h, w) float32, every view's x0 prediction of round 2's last step (the
        output to decode), background pixels included.
    views : the N :class:`~texfusion_rt.gbuffer.ViewBuffers` (round-2 texture size);
    cameras : their cameras. layout : the texture sizes and FOVs. schedules : (round 1, round 2).
    x0_round1 : (N, C, h, w) float32, round 1's last-step x0 predictions.
    round2_start : (N, C, h, w) float32, those encoded to t = round2_t (where round 2 starts).
    steps : denoiser steps run (round 1 + round 2), each one call with all N views.
    """

    x0_views: np.ndarray
    views: list[ViewBuffers]
    cameras: list[Camera]
    layout: object
    schedules: tuple[Schedule, Schedule]
    x0_round1: np.ndarray
    round2_start: np.ndarray
    steps: int


def _ddim_views(
    x: np.ndarray,
    schedule: Schedule,
    depth: np.ndarray,
    prompts: Sequence[str],
    bufs: Sequence[ViewBuffers],
    rng: np.random.Generator,
    eta: float,
    tau: float,
    callback: Callable[[IndependentEvent], None] | None,
    round_label: int,
) -> Requests[np.ndarray]:
    """Plain DDIM (with eta and temperature tau) on every view at once, from level T to level 0,
    one request with all V views per step; returns the last step's x0 predictions (V, C, h, w)
    float32. Draws (V, C, h, w) float32 from ``rng`` at each step where tau * sigma_i > 0.

    Notation (code -> paper): ``x`` -> x_i of every view, ``coef`` -> the DDIM scalars of step
    i -> i-1 (alpha_i, alpha_{i-1}, sigma_i, tau), ``x0`` -> hat x_0.
    """
    x0 = np.zeros_like(x)
    for step in range(schedule.steps):
        i = schedule.steps - step
        t, t_prev = int(schedule.timesteps[i]), int(schedule.timesteps[i - 1])
        coef = ddim_coefficients(float(schedule.abar[i]), float(schedule.abar[i - 1]), eta=eta, tau=tau)
        eps = yield DenoiseRequest(x, t, depth, tuple(prompts), tuple(bufs))
        eps = np.asarray(eps, np.float32).reshape(x.shape)
        noise = rng.standard_normal(x.shape, dtype=np.float32) if coef.prev_noise > 0 else None
        x, x0 = ddim_step(x, eps, coef, noise)
        if callback is not None:
            callback(IndependentEvent(round=round_label, step=step, steps=schedule.steps, level=i, t=t,
                                      t_prev=t_prev, view=len(bufs) - 1, views=len(bufs)))
    return x0


def independent_rounds(denoiser: Denoiser, mesh, prompt: str, abar_train: np.ndarray, rng: np.random.Generator,
                       cfg: RoundsConfig = RoundsConfig(), **options) -> IndependentViews:
    """Independent per-view sampling answered by ``denoiser`` (:func:`~texfusion_rt.sims.drive`
    over :func:`independent_rounds_requests`, which documents the arguments)."""
    return drive(independent_rounds_requests(mesh, prompt, abar_train, rng, cfg, **options), denoiser)


def independent_rounds_requests(
    mesh,
    prompt: str,
    abar_train: np.ndarray,
    rng: np.random.Generator,
    cfg: RoundsConfig = RoundsConfig(),
    *,
    raycaster=None,
    layout=None,
    channels: int = 4,
    callback: Callable[[IndependentEvent], None] | None = None,
    background_latent: np.ndarray | None = None,
) -> Requests[IndependentViews]:
    """Independent per-view sampling: each camera runs its own DDIM trajectory on its own latent
    image, with no shared latent texture, no interlacing and no aggregation. A generator of
    denoiser requests as :func:`texfusion_rounds_requests`, one with all N views per step.

    This is the baseline the paper argues against (TexFusion, Cao et al., ICCV 2023, opening of
    Section 4: "image diffusion models in each view have no information about the generated
    results in other views, thus there is no coherency"; the colour field then distils views that
    disagree into a patchwork), kept for measurement only (``rounds.sampler = "independent"``; see
    :mod:`texfusion_rt.consistency`). Everything else is SIMS's two rounds, so a comparison
    isolates the sampler: round 2's cameras (``preset_cameras(preset, layout.fov2_deg)``, the 9
    fixed views of ``object``), their depth (``raycaster.buffers(cam, tex2, res).depth``) and view
    prompts, the same guided denoiser, round 1's levels with tau1, then round 1's last x0
    predictions encoded to t = round2_t with q(z_t | z_0) and round 2's levels with tau2, the
    same eta (:func:`round_schedules`). One request per step carries all N views: steps1 +
    steps2 requests of N views each (:func:`~texfusion_rt.sims.answer` calls a denoiser with
    ``observe_view``, i.e. an oracle, per view instead).

    Arguments as :func:`texfusion_rounds_requests` (``prefetch`` aside). Returns
    :class:`IndependentViews`.

    Randomness, in order from ``rng``: x_T (N, C, h, w) float32 ~ N(0, I) (each view's own noise
    over the whole latent image); at each round-1 step with tau1 * sigma_i > 0 the DDIM noise
    (N, C, h, w) float32; the encoding noise (N, C, h, w) float32; at each round-2 step with
    tau2 * sigma_i > 0 its DDIM noise (N, C, h, w) float32. Same seed, same bytes.

    Notation (code -> paper): ``x_T`` -> x_T of every view, ``x0_lr`` -> round 1's hat x_0,
    ``x_start`` -> x_{t=round2_t} = sqrt(alpha) hat x_0 + sqrt(1 - alpha) e.
    """
    if raycaster is None:
        raycaster = RayCaster.from_mesh(mesh)
    if layout is None:
        layout = round_layout(mesh, cfg.preset, resolution=cfg.latent_resolution)
    s1, s2 = round_schedules(abar_train, cfg)
    res = cfg.latent_resolution
    tex2 = tuple(layout.tex_shape2)
    cams = preset_cameras(cfg.preset, layout.fov2_deg)
    bufs = [raycaster.buffers(cam, tex2, res) for cam in cams]
    depth = np.stack([np.asarray(b.depth if b.depth_image is None else b.depth_image, np.float32)[None]
                      for b in bufs])  # (N, 1, h, w), image resolution for a ControlNet
    prompts = [view_prompt(prompt, cam) for cam in cams]
    N = len(cams)

    x_T = rng.standard_normal((N, channels, res, res), dtype=np.float32)  # x_T ~ N(0, I), per view
    x0_lr = yield from _ddim_views(x_T, s1, depth, prompts, bufs, rng, cfg.eta, cfg.tau1, callback, 1)
    noise = rng.standard_normal(x0_lr.shape, dtype=np.float32)
    x_start = forward_diffuse(x0_lr, float(s2.abar[-1]), noise)  # q(x_{round2_t} | x0)
    x0 = yield from _ddim_views(x_start, s2, depth, prompts, bufs, rng, cfg.eta, cfg.tau2, callback, 2)
    return IndependentViews(
        x0_views=np.ascontiguousarray(x0, np.float32), views=bufs, cameras=list(cams), layout=layout,
        schedules=(s1, s2), x0_round1=x0_lr, round2_start=x_start, steps=s1.steps + s2.steps,
    )


SAMPLERS = {"sims": texfusion_rounds_requests, "independent": independent_rounds_requests}


def rounds_requests(
    mesh, prompt: str, abar_train: np.ndarray, rng: np.random.Generator, cfg: RoundsConfig = RoundsConfig(),
    **options,
) -> Requests[TwoRounds | IndependentViews]:
    """The request generator of the sampler ``cfg.sampler`` names: :func:`texfusion_rounds_requests`
    ("sims") or :func:`independent_rounds_requests` ("independent"); ``options`` go to it
    (raycaster, layout, channels, callback). Both results have ``x0_views`` (N, C, h, w) and
    ``views``. An unknown sampler raises :class:`ConfigError` here, before anything runs."""
    fn = SAMPLERS.get(cfg.sampler)
    if fn is None:
        raise ConfigError(f"rounds.sampler = {cfg.sampler!r}; expected one of {', '.join(map(repr, SAMPLERS))}")
    return fn(mesh, prompt, abar_train, rng, cfg, **options)


def run_rounds(
    denoiser: Denoiser,
    mesh,
    prompt: str,
    abar_train: np.ndarray,
    rng: np.random.Generator,
    cfg: RoundsConfig = RoundsConfig(),
    **options,
) -> TwoRounds | IndependentViews:
    """:func:`rounds_requests` answered by ``denoiser`` (:func:`~texfusion_rt.sims.drive`)."""
    return drive(rounds_requests(mesh, prompt, abar_train, rng, cfg, **options), denoiser)
