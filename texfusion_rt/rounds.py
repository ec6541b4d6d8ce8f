"""TexFusion's two rounds of SIMS (paper Section 4.2.3 and appendix "Additional geometry
processing"), numpy only (the ray caster it is handed does the Embree work).

Round 1: the preset's cameras at the round-1 FOV (whole object from any direction), a
low-resolution latent texture, the full schedule (50 steps inside (300, 1000)), tau = 0.5; for the
``object`` preset each of the 9 cameras is drawn twice with up to 10 degrees of jitter, anew at
every step (18 views per step). Round 2: the round-1 result upsampled (nearest) to the round-2
texture size, encoded stochastically to t = 500, then SIMS from there with the preset's fixed,
narrower-FOV cameras and tau = 0; its per-view x0 predictions are the output for decoding.

Which round-1 result round 2 starts from: the **aggregated x0 predictions** of round 1's last
step (``SimsResult.x0_texture``, the paper's z_{0,lr}), not the texture aggregated at t = 300.
Reasons: (1) the paper encodes "the denoised latent texture map z_{0,lr}" stochastically, i.e.
with q(z_500 | z_0), which presumes a clean texture; (2) nearest upsampling replicates each
round-1 texel into a block of round-2 texels. Upsampling the x0 texture puts blocks only into the
signal and then adds fresh i.i.d. noise at the new resolution, whereas upsampling the t = 300
texture would also replicate its noise (sqrt(1 - alpha_300) = 0.64 of it) into blocks: spatially
correlated noise the denoiser never saw in training, the failure mode the paper warns about for
several pixels per texel. Texels that no view of round 1's last step saw have no x0 prediction and
start from 0 (the latent prior mean), so they are pure noise at t = 500.

Randomness, in order from the one generator: round-1 camera jitter for all steps (each step
``2 * copies * 9`` uniforms, see :func:`~texfusion_rt.cameras.jitter_cameras`), z_T (H1, W1, C)
float32, round 1's SIMS draws (see :func:`~texfusion_rt.sims.sims`), the round-2 encoding noise
(H2, W2, C) float32, round 2's SIMS draws.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Literal

import numpy as np

from .cameras import Preset, jitter_cameras, preset_cameras
from .errors import ConfigError
from .schedule import DEFAULT_STEPS, DEFAULT_T_MAX, DEFAULT_T_MIN, Schedule, ddim_schedule, forward_diffuse
from .sims import Denoiser, Renoise, SimsEvent, SimsResult, sims

Guidance = Literal["joint", "text", "joint+text"]


@dataclass(frozen=True)
class RoundsConfig:
    """Settings of the two rounds; defaults follow the paper's appendix.

    steps, t_min, t_max : round 1's DDIM levels (50 inside (300, 1000)).
    round2_t : the level round 2 starts from (500). round2_steps : its steps down to t_min; None
        keeps round 1's spacing (14 for the defaults).
    eta : DDIM noise scale (1); tau1, tau2 : temperatures of the rounds (0.5, 0).
    jitter : round-1 jitter and duplication; None means the preset's default (object: yes,
        2 copies x 9 = 18 views per step; human: the 24 fixed cameras in both rounds).
    jitter_copies, jitter_deg : 2 draws per camera, up to 10 degrees on azimuth and elevation.
    renoise : "shared" (Algorithm 1, eps_i once per step) or "fresh".
    resolution : latent view size h = w (64 for SD2).
    """

    preset: Preset = "object"
    steps: int = DEFAULT_STEPS
    t_min: int = DEFAULT_T_MIN
    t_max: int = DEFAULT_T_MAX
    round2_t: int = 500
    round2_steps: int | None = None
    eta: float = 1.0
    tau1: float = 0.5
    tau2: float = 0.0
    jitter: bool | None = None
    jitter_copies: int = 2
    jitter_deg: float = 10.0
    renoise: Renoise = "shared"
    resolution: int = 64


def guidance_for(preset: Preset) -> dict:
    """Denoiser settings of the paper per preset: ``object`` uses the joint (text and depth)
    guidance with w_joint = 5; ``human`` adds the text-only term, ``joint+text`` with w_text = 3.
    Pass the result to ``Model.make_denoiser(**guidance_for(preset))``."""
    if preset == "human":
        return {"guidance": "joint+text", "w_joint": 5.0, "w_text": 3.0}
    return {"guidance": "joint", "w_joint": 5.0}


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

    @property
    def x0_views(self) -> np.ndarray:
        return self.round2.x0_views

    @property
    def views(self):
        return self.round2.views


def texfusion_rounds(
    denoiser: Denoiser,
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
) -> TwoRounds:
    """Run both rounds of SIMS on a prepared mesh (paper 4.2.3; module doc for the choices).

    denoiser : guided denoiser for the preset (see :func:`guidance_for`).
    mesh : :class:`~texfusion_rt.mesh.PreparedMesh`. prompt : the text prompt.
    abar_train : (N,) float64 ``alphas_cumprod`` of the model's scheduler settings.
    rng : the run's generator (draw order in the module doc).
    raycaster : a :class:`~texfusion_rt.raycast.RayCaster` of ``mesh`` (built when None).
    layout : a :class:`~texfusion_rt.texsize.RoundLayout` (computed from the mesh when None).
    channels : latent channels C (4 for SD2). callback : per (round, step, view) progress.
    """
    if raycaster is None:
        from .raycast import RayCaster

        raycaster = RayCaster.from_mesh(mesh)
    if layout is None:
        from .texsize import round_layout

        layout = round_layout(mesh, cfg.preset, resolution=cfg.resolution)
    s1, s2 = round_schedules(abar_train, cfg)
    jitter = cfg.jitter if cfg.jitter is not None else cfg.preset == "object"
    res = cfg.resolution

    # Round 1: jittered cameras, drawn for all steps up front so their buffers can be computed ahead.
    tex1 = tuple(layout.tex_shape1)
    base1 = preset_cameras(cfg.preset, layout.fov1_deg)
    if jitter:
        plan1 = [jitter_cameras(base1, rng, cfg.jitter_copies, cfg.jitter_deg) for _ in range(s1.steps)]
    else:
        plan1 = [base1] * s1.steps
    z_T = rng.standard_normal(tex1 + (channels,), dtype=np.float32)  # z_T ~ N(0, I)
    r1 = sims(
        denoiser, z_T, plan1, lambda cam: raycaster.buffers(cam, tex1, res), s1, rng, prompt,
        eta=cfg.eta, tau=cfg.tau1, renoise=cfg.renoise, callback=callback, round_label=1, prefetch=prefetch,
    )

    # Round 2: carry the aggregated x0 texture, upsample (nearest), encode to t = round2_t.
    tex2 = tuple(layout.tex_shape2)
    z0_lr = np.where(r1.x0_seen[..., None], r1.x0_texture, np.float32(0.0))
    z0_hr = upsample_nearest(z0_lr, tex2)
    noise = rng.standard_normal(tex2 + (channels,), dtype=np.float32)
    z_start = forward_diffuse(z0_hr, float(s2.abar[-1]), noise)
    base2 = preset_cameras(cfg.preset, layout.fov2_deg)
    r2 = sims(
        denoiser, z_start, [base2] * s2.steps, lambda cam: raycaster.buffers(cam, tex2, res), s2, rng, prompt,
        eta=cfg.eta, tau=cfg.tau2, renoise=cfg.renoise, callback=callback, round_label=2, prefetch=prefetch,
    )
    return TwoRounds(round1=r1, round2=r2, layout=layout, schedules=(s1, s2), round2_start=z_start)
