"""The Sequential Interlaced Multiview Sampler (SIMS), numpy only.

Paper: TexFusion (Cao et al., ICCV 2023), Section 4.1 (Eq. 3), Section 4.2.2 (Eq. 4, aggregation)
and Algorithm 1 of the appendix. :func:`sims_requests` is Algorithm 1, top to bottom, as a
generator that hands out its denoiser calls (:class:`DenoiseRequest`) instead of making them;
:func:`sims` answers them with one denoiser (:func:`drive`), a lockstep driver
(:mod:`texfusion_rt.lockstep`) with one call for several meshes. R and R^-1 are
:func:`~texfusion_rt.projection.render` and :func:`~texfusion_rt.projection.inverse_render_mean`
(whose gather, ``hit_pixels``, comes before the per-pixel DDIM step so that it touches the hit
pixels only, and whose reduction, ``texel_mean``, after it);
the two-round driver of Section 4.2.3 is :mod:`texfusion_rt.rounds`.

Layouts: a latent texture is (H, W, C) float32 at the API and a flat (H*W, C) float32 array
inside (row-major texel index ``row * W + col``, see :mod:`texfusion_rt.gbuffer`); latent images
for the denoiser are (V, C, h, w) float32 channel-first, depth (V, 1, h, w) float32.

Speed rule (DESIGN.md): geometry buffers depend on cameras only, so a worker thread computes them
(and every texture-independent per-view array: unique texels, pixel grouping, quality ``Q_n``,
and the view's random draws, :func:`draw_view_noise`) ahead of the sampler. A camera-step on the
critical path touches only the texels its view sees; per step, the texture is copied once
(z_{i-1,0} = z_i).
"""

from __future__ import annotations

import queue
import threading
import time
from contextlib import closing
from dataclasses import dataclass, field
from typing import Callable, Generator, Generic, Literal, Protocol, Sequence, TypeVar, runtime_checkable

import numpy as np

from .cameras import Camera
from .config import Renoise
from .gbuffer import ViewBuffers
from .interrupts import signals_held
from .projection import (FootprintPlan, ViewPlan, footprint_plan, footprint_values, hit_pixels, plan_view, render,
                         texel_mean)
from .schedule import (DDIMCoefficients, Schedule, ddim_coefficients, ddim_step, renoise_coefficients,
                       x0_prediction)

Background = Literal["carry", "lead", "unit", "sigma", "latent"]
BufferSource = Callable[[Camera], ViewBuffers]
FootprintSource = Callable[[Camera, ViewBuffers], ViewBuffers]
_Job = TypeVar("_Job")
_Result = TypeVar("_Result")


@runtime_checkable
class Denoiser(Protocol):
    """Anything that predicts epsilon for a batch of latent views.

    ``eps = denoiser(x, t, depth, prompts)`` with x (V, C, h, w) float32 at training timestep
    ``t`` (int), depth (V, 1, h, w) float32 in [-1, 1], prompts a sequence of V strings; returns
    (V, C, h, w) float32. The model's guided UNet, :class:`texfusion_rt.oracle.OracleDenoiser`
    and :class:`texfusion_rt.oracle.NullDenoiser` are implementations.

    Optional: a method ``observe_view(buf: ViewBuffers)``; when present, the driver
    (:func:`answer`) calls it with the view's buffers right before each call, one view per call
    (oracles need to know which texel a pixel shows; a real UNet does not).
    """

    def __call__(self, x: np.ndarray, t: int, depth: np.ndarray, prompts: Sequence[str]) -> np.ndarray: ...


@dataclass(frozen=True, eq=False)
class DenoiseRequest:
    """One denoiser call a sampler asks for (the samplers are generators of these: they yield a
    request, receive its eps through ``send`` and return their result; :func:`drive` answers them
    with one denoiser, :func:`texfusion_rt.lockstep.texture_mesh_group` with one call for many
    meshes' requests).

    x : (V, C, h, w) float32 noisy latents at training timestep ``t`` (int); V = 1 for a SIMS
        camera-step, V = N for a step of the independent or synchronized samplers.
    depth : (V, 1, h, w) float32 in [-1, 1], or (V, 1, s h, s w) at image resolution (ControlNet).
    prompts : V strings. views : the V views' :class:`ViewBuffers`, for a denoiser's
        ``observe_view``. The answer is eps (V, C, h, w) float32.
    """

    x: np.ndarray
    t: int
    depth: np.ndarray
    prompts: tuple[str, ...]
    views: tuple[ViewBuffers, ...]


Requests = Generator[DenoiseRequest, np.ndarray, _Result]


def answer(denoiser: Denoiser, request: DenoiseRequest) -> np.ndarray:
    """eps (V, C, h, w) float32 for ``request``: one call with all V views; a denoiser with
    ``observe_view`` (an oracle, which takes V = 1) is instead called once per view, right after
    observing that view's buffers."""
    x = request.x
    observe = getattr(denoiser, "observe_view", None)
    if observe is None:
        return np.asarray(denoiser(x, request.t, request.depth, list(request.prompts)), np.float32).reshape(x.shape)
    eps = np.empty(x.shape, np.float32)
    for n, buf in enumerate(request.views):
        observe(buf)
        eps[n] = np.asarray(denoiser(x[n:n + 1], request.t, request.depth[n:n + 1], [request.prompts[n]]),
                            np.float32)[0]
    return eps


def drive(requests: Requests[_Result], denoiser: Denoiser) -> _Result:
    """Run a request generator (:func:`sims_requests`, the rounds' generators, a pipeline's) to
    its end, answering every request with ``denoiser`` (:func:`answer`), and return what the
    generator returns. The generator is closed on the way out, so an error of the denoiser's
    leaves no worker thread behind."""
    with closing(requests):
        try:
            request = next(requests)
            while True:
                request = requests.send(answer(denoiser, request))
        except StopIteration as done:
            return done.value


# ---------------------------------------------------------------- random draws


def run_seed(rng: np.random.Generator) -> int:
    """The one integer :func:`sims` draws from the run's generator: ``rng.integers(0, 2**63)``.
    Every noise array of the run then comes from :func:`child_rng` of this seed."""
    return int(rng.integers(0, 2**63))


def child_rng(seed: int, step: int, slot: int) -> np.random.Generator:
    """The generator of one (step, slot) of a SIMS run: ``default_rng([seed, step, slot])``;
    slot 0 is the step's eps_i, slot 1 + n view n's draws."""
    return np.random.default_rng([int(seed), int(step), int(slot)])


@dataclass(frozen=True, eq=False)
class ViewNoise:
    """The random draws of one camera-step (:func:`draw_view_noise`).

    step_eps : (H*W, C) float32 eps_i of the step, on the step's first view with
        ``renoise="shared"``, else None.
    fresh : (m, C) float32 noise for the view's texels (``renoise="fresh"``; rows of the texels
        it re-noises are used), else None.
    background : (b, C) float32 N(0, 1) for the background pixels, or None when b = 0.
    ddim : (C, k) float32 varepsilon_{i,n} of the k hit pixels in ``plan.pix_sorted`` order
        when tau * sigma_i > 0, else None (background pixels take no DDIM noise: SIMS never reads
        them from x_{i-1,n}).
    """

    step_eps: np.ndarray | None
    fresh: np.ndarray | None
    background: np.ndarray | None
    ddim: np.ndarray | None


def draw_view_noise(
    seed: int, step: int, view: int, plan: ViewPlan, *, texels: int, channels: int, renoise: Renoise, ddim: bool
) -> ViewNoise:
    """The random-draw contract of SIMS: every noise array of view ``view`` (n, 0-based) of step
    ``step`` (0 is the first, noisiest step) of the run with seed :func:`run_seed`.

    Slot 0 of a step (:func:`child_rng` ``(seed, step, 0)``), drawn with the step's first view
    when ``renoise == "shared"``: eps_i as (texels, channels) float32, texels = H*W. Slot 1 + n,
    view n, in this order: with ``renoise == "fresh"``, (m, C) float32 for the m texels the view
    sees (ascending, ``plan.texels``; the rows of the texels it re-noises are used); when b > 0
    pixels miss, the background (b, C) float32 in ascending pixel order (``plan.background``);
    when ``ddim`` (tau * sigma_i > 0), varepsilon_{i,n} as (k, C) float32 for the k hit pixels in
    ``plan.pix_sorted`` order (grouped by texel, texels ascending), returned as (C, k). The draws
    depend on (seed, step, view) and the plan only, so they can be made on any thread, ahead of
    need.
    """
    C = channels
    step_eps = None
    if view == 0 and renoise == "shared":
        step_eps = child_rng(seed, step, 0).standard_normal((texels, C), dtype=np.float32)
    g = child_rng(seed, step, 1 + view)
    fresh = g.standard_normal((plan.texels.size, C), dtype=np.float32) if renoise == "fresh" else None
    nb = plan.background.size
    bg = g.standard_normal((nb, C), dtype=np.float32) if nb else None
    hits = g.standard_normal((plan.pix_sorted.size, C), dtype=np.float32).T if ddim else None
    return ViewNoise(step_eps=step_eps, fresh=fresh, background=bg, ddim=hits)


# ---------------------------------------------------------------- work ahead of the sampler


class Prefetcher(Generic[_Job]):
    """Runs ``work(pos)`` for pos = 0, 1, ... in order on one worker thread, ``ahead`` positions
    ahead of the consumer (0: inline, on the caller's thread). ``wait_s`` accumulates the time
    :meth:`get` spent blocked. An exception of ``work`` is raised by the :meth:`get` of its
    position.

    Interrupt-safe: the consumer's side takes no lock written in Python. Positions go to the
    worker and results come back through :class:`queue.SimpleQueue` (C; its blocking ``get`` is
    interrupted cleanly by a signal's handler). A ``concurrent.futures`` pool would not do: its
    ``submit`` and ``Future.result`` enter ``threading.Condition``/``Semaphore`` blocks whose
    ``__enter__`` is Python code, so a SIGTERM handler that raises right after the inner lock is
    taken leaves the lock held forever; the worker then blocks on it, and ``close`` (or the
    interpreter's exit, which joins pool threads) waits for the worker forever. The thread is
    started with the signals held (``Thread.start`` waits on a Python-level Condition too), is a
    daemon, and ``close`` stops it after the work item it is on."""

    def __init__(self, work: Callable[[int], _Job], n: int, ahead: int = 24):
        self._work = work
        self._n = int(n)
        self._ahead = max(int(ahead), 0)
        self._next = 0  # positions handed to the worker: 0 .. _next - 1
        self._todo: queue.SimpleQueue = queue.SimpleQueue()
        self._done: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = False
        self._thread: threading.Thread | None = None
        self.wait_s = 0.0

    def _run(self) -> None:
        while True:
            pos = self._todo.get()
            if pos is None or self._stop:
                return
            try:
                out = (pos, self._work(pos), None)
            except BaseException as exc:  # noqa: BLE001 -- raised again by the consumer's get
                out = (pos, None, exc)
            self._done.put(out)

    def _submit_until(self, end: int) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="sims-ahead", daemon=True)
            with signals_held():  # Thread.start is not interrupt-safe (see texfusion_rt.interrupts)
                self._thread.start()
        while self._next < min(end, self._n):
            self._todo.put(self._next)
            self._next += 1

    def get(self, pos: int) -> _Job:
        t0 = time.perf_counter()
        if self._ahead == 0:
            out = self._work(pos)
        else:
            if self._stop:  # the worker is gone: waiting for it would be forever
                raise RuntimeError("prefetch: get after close")
            self._submit_until(pos + 1 + self._ahead)
            got, out, exc = self._done.get()
            if got != pos:
                raise RuntimeError(f"prefetch: position {pos} asked for, {got} computed "
                                   "(positions must be asked in order)")
            if exc is not None:
                raise exc
        self.wait_s += time.perf_counter() - t0
        return out

    def close(self) -> None:
        """Stop the worker after the item it is on and wait for it; idempotent."""
        if self._stop:
            return
        self._stop = True
        if self._thread is not None:
            self._todo.put(None)
            if self._thread.is_alive():  # False too when an interrupt cut its start short: the None stops it
                self._thread.join()


class _PlanCache:
    """Plans of a flat camera sequence (with its :class:`FootprintPlan` when ``fine`` is given),
    each distinct camera computed once and dropped after its last use (the 9 fixed cameras of
    round 2 are ray cast once per run). Used by one thread."""

    def __init__(self, source: BufferSource, cameras: Sequence[Camera], fine: FootprintSource | None = None):
        self._source = source
        self._fine = fine
        self._last = {c: pos for pos, c in enumerate(cameras)}
        self._memo: dict[Camera, tuple[ViewPlan, FootprintPlan | None]] = {}
        self._cams = cameras

    def __call__(self, pos: int) -> tuple[ViewPlan, FootprintPlan | None]:
        cam = self._cams[pos]
        plan = self._memo.get(cam)
        if plan is None:
            base = plan_view(self._source(cam))
            plan = (base, None if self._fine is None else footprint_plan(base, self._fine(cam, base.buf)))
        if self._last[cam] > pos:
            self._memo[cam] = plan
        else:
            self._memo.pop(cam, None)
        return plan


# ---------------------------------------------------------------- events, stats, results


@dataclass(frozen=True, eq=False)
class SimsEvent:
    """What the progress callback receives after each camera-step (references, not copies).

    round : run label given to :func:`sims` (1 or 2 in the two-round driver).
    step : 0-based step counter (0 .. steps-1); level : the paper's i (T .. 1), going from
    t = ``t`` to t = ``t_prev``; view, views : n (0-based) and N of this step.
    camera, plan : the view's camera and :class:`ViewPlan` (texels (m,), count, quality).
    z_in : (m, C) float32 composed values z_{i,n} at ``plan.texels`` (what the view rendered).
    renoised : (m,) bool, texels re-noised from level i-1 (visited earlier in this step).
    write_texels : (m',) int64 flat indices of the texels the view writes to: ``plan.texels``
        (the paper's nearest-texel R^-1), or its footprint's texels (``footprint`` of
        :func:`sims_requests`). write_pixels : (m',) int64 pixels whose mean each of them takes
        (``plan.count``; 1 under a footprint write).
    written : (m',) bool over ``write_texels``, those this view wrote (update area U of Eq. 4).
    x_in : (C, h, w) float32 rendered input including background noise; eps : (C, h, w) float32.
    """

    round: int
    step: int
    steps: int
    level: int
    t: int
    t_prev: int
    view: int
    views: int
    camera: Camera
    plan: ViewPlan
    z_in: np.ndarray
    renoised: np.ndarray
    write_texels: np.ndarray
    write_pixels: np.ndarray
    written: np.ndarray
    x_in: np.ndarray
    eps: np.ndarray


@dataclass
class SimsStats:
    """Timings of one run (seconds) and counts. ``denoise_s`` is the time the run waited for its
    requests' answers (the denoiser's time when :func:`drive` answers them alone);
    ``critical_s = total_s - denoise_s - wait_s`` is the sampler's own work; divide by
    ``camera_steps`` for the per-camera-step overhead."""

    camera_steps: int = 0
    denoiser_calls: int = 0
    total_s: float = 0.0
    denoise_s: float = 0.0
    wait_s: float = 0.0
    camera_step_s: list = field(default_factory=list)  # per camera-step critical time, no denoise/wait

    @property
    def critical_s(self) -> float:
        return self.total_s - self.denoise_s - self.wait_s


class _RequestClock:
    """The stopwatch of a request generator: ``yield from clock.ask(request)`` hands the request
    out and returns its eps; ``calls`` counts the requests answered and ``seconds`` the time spent
    suspended waiting for them (the denoiser's time under :func:`drive`; under a lockstep driver
    also the other jobs' work between their calls).

    ``with clock.camera_step(stats):`` around one camera-step appends its critical time (wall time
    less the waiting) to ``stats.camera_step_s`` and counts it in ``stats.camera_steps``."""

    def __init__(self) -> None:
        self.calls = 0
        self.seconds = 0.0

    def ask(self, request: "DenoiseRequest") -> Generator["DenoiseRequest", np.ndarray, np.ndarray]:
        t0 = time.perf_counter()
        eps = yield request
        self.seconds += time.perf_counter() - t0
        self.calls += 1
        return np.asarray(eps, np.float32)

    def camera_step(self, stats: SimsStats) -> "_CameraStepClock":
        return _CameraStepClock(self, stats)


class _CameraStepClock:
    """Context manager of :meth:`_RequestClock.camera_step`."""

    def __init__(self, clock: _RequestClock, stats: SimsStats):
        self._clock = clock
        self._stats = stats

    def __enter__(self) -> None:
        self._t0 = time.perf_counter()
        self._waited0 = self._clock.seconds

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            waited = self._clock.seconds - self._waited0
            self._stats.camera_steps += 1
            self._stats.camera_step_s.append(time.perf_counter() - self._t0 - waited)


@dataclass(frozen=True, eq=False)
class SimsResult:
    """Output of :func:`sims`.

    texture : (H, W, C) float32, z_0: the texture aggregated at level 0 (t = timesteps[0], 300).
    x0_texture : (H, W, C) float32, the last step's x0 predictions aggregated by the same rule
        (Eq. 4: per-texel mean, best quality wins); 0 where no last-step view saw the texel.
    x0_seen : (H, W) bool, texels some view of the last step saw.
    x0_views : (N, C, h, w) float32, x0 prediction of every view of the last step (the output
        for decoding), background pixels included (mask them with ``views[n].hit``).
    x0_latest : (H, W, C) float32, per texel its most recent x0 prediction: that of the last step
        in which some view saw it (aggregated within the step by the same rule); 0 where no view
        of any step saw it. x0_any : (H, W) bool, texels some view of some step saw. Both only
        with ``keep_latest`` (or ``advance_unvisited``), else None.
    background_x0 : (C,) float32, the mean x0 prediction of the last step's background pixels (the
        background the views settled on), None when no pixel missed the mesh.
    views : the last step's N ViewBuffers; cameras : their cameras.
    stats : :class:`SimsStats`.
    """

    texture: np.ndarray
    x0_texture: np.ndarray
    x0_seen: np.ndarray
    x0_views: np.ndarray
    views: list[ViewBuffers]
    cameras: list[Camera]
    stats: SimsStats = field(default_factory=SimsStats)
    x0_latest: np.ndarray | None = None
    x0_any: np.ndarray | None = None
    background_x0: np.ndarray | None = None


# ---------------------------------------------------------------- helpers of the loop


class _Backgrounds:
    """What the pixels that miss the mesh show the denoiser (``background`` of :func:`sims`).

    "unit": N(0, 1); "sigma": N(0, 1 - alpha_i); "latent" (and the first step of "carry" and
    "lead" when ``latent`` is given): N(sqrt(alpha_i) c, 1 - alpha_i), c = ``latent`` (C,);
    "carry": the view's own background after a DDIM step (:meth:`carry_step`), rendered by view n
    of the next step; "lead": only view 0 (the lead view) carries its image, and every view of the
    next step renders the lead's carried image at its own background pixels. Scales and means are
    float32, one per step (noisiest first)."""

    def __init__(self, mode: Background, schedule: Schedule, channels: int, latent: np.ndarray | None):
        if mode not in ("carry", "lead", "unit", "sigma", "latent"):
            raise ValueError(f"sims: background must be 'carry', 'lead', 'unit', 'sigma' or 'latent', got {mode!r}")
        if mode == "latent" and latent is None:
            raise ValueError("sims: background='latent' needs background_latent")
        levels = range(schedule.steps, 0, -1)
        with_mean = latent is not None and mode in ("latent", "carry", "lead")
        self.mode = mode
        carries = mode in ("carry", "lead")
        self.scale = None if mode == "unit" or (carries and not with_mean) else [
            np.float32(np.sqrt(1.0 - float(schedule.abar[i]))) for i in levels]
        self.mean = None
        if with_mean:
            c = np.asarray(latent, np.float32).reshape(channels, 1)
            self.mean = [np.float32(np.sqrt(float(schedule.abar[i]))) * c for i in levels]
        self._carry: dict[int, np.ndarray] = {}  # view slot n -> its x_{i-1} (C, h*w) for the next step
        self._step = -1
        self._lead: np.ndarray | None = None  # slot 0's background at the level of the current step

    def values(self, step: int, n: int, plan: ViewPlan, draws: ViewNoise) -> np.ndarray | None:
        """(C, b) float32 background of view n at ``step``, or None when b = 0. Under "carry", a
        view slot without a background of its own yet (one that joins after the first step) starts
        from the background view 0 carried into this step; under "lead" every view renders that
        one (the lead's image at the level of the step, taken before the lead steps it)."""
        if step != self._step:
            self._step, self._lead = step, self._carry.get(0)
        if self.mode == "carry":
            carried = self._carry.get(n, self._lead)
        elif self.mode == "lead":
            carried = self._lead
        else:
            carried = None
        if carried is not None and carried.shape[1] == plan.buf.height * plan.buf.width:
            return carried[:, plan.background]
        if draws.background is None:
            return None
        bg = draws.background.T if self.scale is None else self.scale[step] * draws.background.T
        if self.mean is not None:
            bg = bg + self.mean[step]
        return bg

    def carries_view(self, n: int) -> bool:
        """Whether view slot n's image is stepped and kept (:meth:`carry_step`)."""
        return self.mode == "carry" or (self.mode == "lead" and n == 0)

    def carry_step(self, n: int, plan: ViewPlan, draws: ViewNoise, coef: DDIMCoefficients,
                   x0: np.ndarray, eps: np.ndarray) -> None:
        """"carry", "lead": view n's whole image takes its own DDIM step from its x0 prediction, (C, h*w);
        the view's background draw, unused for rendering after the first step, is the
        background's DDIM noise (hit pixels take none)."""
        x_next = coef.prev_x0 * x0 + coef.prev_eps * eps
        if coef.prev_noise > 0 and draws.background is not None:
            x_next[:, plan.background] += coef.prev_noise * draws.background.T
        self._carry[n] = x_next


def _advance_unvisited(z: np.ndarray, z_lvl: np.ndarray, visited: np.ndarray, x0_any: np.ndarray,
                       x0_latest: np.ndarray, abar_i: float, abar_prev: float) -> None:
    """Carry the texels no view of step i visited from level i to level i-1 (in place in ``z``),
    by a deterministic DDIM step with their most recent x0 prediction: z_{i-1} = sqrt(alpha_{i-1})
    x0 + sqrt(1 - alpha_{i-1}) (z_i - sqrt(alpha_i) x0) / sqrt(1 - alpha_i). Algorithm 1 leaves
    them at level i while the texture moves on; texels no view has ever seen keep their value
    (pure noise, whose marginal is the same at both levels)."""
    m = ~visited & x0_any
    if not m.any():
        return
    x0 = x0_latest[m]
    eps = (z_lvl[m] - np.float32(np.sqrt(abar_i)) * x0) / np.float32(np.sqrt(1.0 - abar_i))
    z[m] = np.float32(np.sqrt(abar_prev)) * x0 + np.float32(np.sqrt(1.0 - abar_prev)) * eps


def _inverse_render(plan: ViewPlan, fp: FootprintPlan | None, hits: np.ndarray) -> np.ndarray:
    """R^-1 of hit-pixel values (C, k): (m, C) at ``plan.texels`` (the per-texel mean), or
    (m', C) at ``fp.texels`` (each covered texel its pixel's value)."""
    return texel_mean(plan, hits) if fp is None else footprint_values(fp, hits)


def view_prompt(prompt: str, camera: Camera) -> str:
    """View-dependent prompt of the paper's appendix: ``"<prompt>, <front|side|rear|top> view"``."""
    return f"{prompt}, {camera.label} view"


# ---------------------------------------------------------------- the sampler


def sims(denoiser: Denoiser, z_T: np.ndarray, cameras: Sequence[Sequence[Camera]], buffers: BufferSource,
         schedule: Schedule, rng: np.random.Generator, prompt: str = "", **options) -> SimsResult:
    """SIMS (TexFusion Algorithm 1) with every camera-step's denoiser call answered by
    ``denoiser`` (:func:`drive` over :func:`sims_requests`, which documents the arguments;
    ``options`` are its keyword arguments). Returns a :class:`SimsResult`."""
    return drive(sims_requests(z_T, cameras, buffers, schedule, rng, prompt, **options), denoiser)


def sims_requests(
    z_T: np.ndarray,
    cameras: Sequence[Sequence[Camera]],
    buffers: BufferSource,
    schedule: Schedule,
    rng: np.random.Generator,
    prompt: str = "",
    *,
    eta: float = 1.0,
    tau: float = 0.5,
    renoise: Renoise = "shared",
    view_prompts: bool = True,
    callback: Callable[[SimsEvent], None] | None = None,
    round_label: int = 1,
    prefetch: int = 24,
    advance_unvisited: bool = False,
    background: Background = "unit",
    background_latent: np.ndarray | None = None,
    keep_latest: bool = False,
    footprint: FootprintSource | None = None,
) -> Requests[SimsResult]:
    """Sequential Interlaced Multiview Sampler: TexFusion Algorithm 1 (appendix), Eq. 3 and 4, as a
    generator of denoiser requests: each camera-step yields one :class:`DenoiseRequest` with
    V = 1 (the view's rendered x'_{i,n}, t_i, its depth, prompt and buffers) and receives that
    view's eps (1, C, h, w) float32 through ``send``; the generator returns the
    :class:`SimsResult`. :func:`sims` answers it with one denoiser; a lockstep driver answers
    several meshes' requests with one call. Closing the generator early stops the worker thread.

    Parameters
    ----------
    z_T : (H, W, C) float32, the latent texture at level T (t = ``schedule.timesteps[-1]``):
        N(0, I) for round 1, the stochastically encoded round-1 texture for round 2.
    cameras : one sequence of N cameras per step, noisiest step first (``len == schedule.steps``);
        round 1 passes fresh jittered cameras for every step, round 2 the same 9 each step.
    buffers : camera -> :class:`ViewBuffers` with ``tex_shape == (H, W)``; called on a worker
        thread ahead of need (``prefetch`` positions ahead; 0 computes inline).
    schedule : levels t_T .. t_0 and their alpha (see :mod:`texfusion_rt.schedule`).
    rng : the run's generator. sims draws exactly one integer from it (:func:`run_seed`); every
        noise array then comes from a child generator :func:`child_rng` ``(seed, step, slot)``,
        drawn by :func:`draw_view_noise` (which documents the order) on the worker thread ahead
        of need, so the bytes out do not depend on threading or ``prefetch``.
    prompt : text prompt; with ``view_prompts`` each view gets ``"<prompt>, <label> view"``.
    eta, tau : DDIM noise scale and temperature (appendix: eta 1; tau 0.5 round 1, 0 round 2).
    renoise : "shared" draws eps_i once per step as Algorithm 1 does (a texel re-noised twice in
        one step receives the same noise twice); "fresh" draws new texture-space noise for every
        re-noising, which keeps every marginal exact (re-noising marginals).
    callback : called with a :class:`SimsEvent` after every camera-step (progress, checks).
    round_label : copied into events.
    background : the noise of the pixels that miss the mesh: "unit" N(0, 1), or "sigma"
        N(0, 1 - alpha_i) (the paper's "Gaussian noise of standard deviation sigma_i", read as
        the noise of level i alone: the marginal of a background whose x0 is exactly 0).
        Under the oracle's Gaussian prior (unit-variance latents, background x0 ~ N(0, 1)),
        "unit" keeps the rendered image on the level-i marginal at every level (background std
        1, as the object pixels'), "sigma" falls to sqrt(1 - alpha_i), 0.66 at t = 314
        (``tests/test_sims_oracle.py`` checks both). A model whose training background is a flat
        colour sees N(sqrt(alpha_i) c, 1 - alpha_i) there, c its latent: neither has that mean;
        "latent" is exactly that marginal, with c = ``background_latent`` ((C,) float32, e.g. the
        VAE latent of a white picture, :meth:`~texfusion_rt.models.Model.background_latent`).
        "carry": each view's background takes its own DDIM step and view n of the next step
        renders it (its first step as "latent" when ``background_latent`` is given, else "unit").
        "lead": as "carry" for view 0 (the lead view), whose carried image every view of the next
        step renders at its own background pixels (a view's first step as under "carry").
    advance_unvisited : carry texels no view of a step visited to the next level
        (:func:`_advance_unvisited`). keep_latest : also return each texel's latest x0.
    footprint : None (Algorithm 1's R^-1: a view writes the texels its pixel centers show), or
        (camera, its ``buffers``) -> the camera's buffers at an odd s times their resolution (rays
        outside the hit pixels may be left uncast, ``RayCaster.buffers``' ``within``): a view writes
        every texel inside its hit pixels' footprints (:func:`~texfusion_rt.projection.footprint_plan`),
        each the x_{i-1,n} of the pixel that covers most of it, with Eq. 4's quality rule over
        those texels. Where a texture has several texels per pixel (the texture-size rule makes
        at least one), the nearest-texel write leaves most of the texels a view covers to other
        views, and the next step's re-jittered views read a mixture of views' outputs; the
        footprint write hands each view's area to one view's output. Computed on the worker
        thread with the plans.

    Returns a :class:`SimsResult`; its ``stats.denoise_s`` is the time spent waiting for answers.
    The notation (code -> paper) is the block above the loop. Contract violations (inconsistent
    arguments from the calling code) raise ValueError.
    """
    if renoise not in ("shared", "fresh"):
        raise ValueError(f"sims: renoise must be 'shared' or 'fresh', got {renoise!r}")
    if len(cameras) != schedule.steps:
        raise ValueError(f"sims: {len(cameras)} camera sets given for a {schedule.steps}-step schedule")
    if z_T.ndim != 3:
        raise ValueError(f"sims: z_T must be (H, W, C), got shape {z_T.shape}")
    H, W, C = z_T.shape
    HW = H * W
    if any(len(c) == 0 for c in cameras):
        raise ValueError("sims: every step needs at least one camera")
    stats = SimsStats()
    t_start = time.perf_counter()
    clock = _RequestClock()
    flat_cams = [cam for step_cams in cameras for cam in step_cams]
    flat_step = np.repeat(np.arange(len(cameras)), [len(c) for c in cameras])
    flat_view = np.concatenate([np.arange(len(c)) for c in cameras])
    coefs = [
        ddim_coefficients(float(schedule.abar[i]), float(schedule.abar[i - 1]), eta=eta, tau=tau)
        for i in range(schedule.steps, 0, -1)
    ]
    seed = run_seed(rng)
    plans = _PlanCache(buffers, flat_cams, footprint)
    backgrounds = _Backgrounds(background, schedule, C, background_latent)
    track = keep_latest or advance_unvisited  # per-texel latest x0 (costs an R^-1 per camera-step)

    def work(pos: int) -> tuple[ViewPlan, FootprintPlan | None, ViewNoise]:
        """Texture-independent part of camera-step ``pos`` (worker thread)."""
        step, view = int(flat_step[pos]), int(flat_view[pos])
        plan, fp = plans(pos)
        return plan, fp, draw_view_noise(seed, step, view, plan, texels=HW, channels=C, renoise=renoise,
                                         ddim=coefs[step].prev_noise > 0)

    fetch = Prefetcher(work, len(flat_cams), ahead=prefetch)
    pos = 0

    z = np.array(z_T, dtype=np.float32).reshape(HW, C)  # z_T ~ N(0, I) (or encoded round-1 texture)
    x0_tex = np.zeros((HW, C), np.float32)
    x0_seen = np.zeros(HW, bool)
    x0_latest = np.zeros((HW, C), np.float32)
    x0_any = np.zeros(HW, bool)
    x0_views: list[np.ndarray] = []
    last_bufs: list[ViewBuffers] = []
    bg_x0 = np.zeros(C, np.float64)
    bg_x0_n = 0

    # Notation (code -> paper, Algorithm 1):
    # - i -> i, the level (T .. 1); t, t_prev -> t_i, t_{i-1}; step = T - i counts steps from 0
    # - z_lvl -> z_i, the texture at the start of step i; z -> z_{i-1,n}, being aggregated
    # - visited -> M_i > 0; Q -> Q_i; plan.quality -> Q_{i,n}; plan.count -> M_{i,n} on the view
    # - (a, b) -> re-noising coefficients (sqrt(alpha_i/alpha_{i-1}), sqrt(1 - alpha_i/alpha_{i-1}))
    # - eps_i -> eps_i; draws.ddim -> varepsilon_{i,n}; coef -> the DDIM scalars of step i
    # - z_in -> z_{i,n} at the view's texels; x -> x'_{i,n} = R(z_{i,n}; C_n), (C, h*w)
    # - eps -> eps_theta^{t_i}(x_{i,n}); x_prev, x0_hit -> x_{i-1,n}, hat x_{0,n} at the hit pixels
    #   (C, k, grouped by texel); x0 -> hat x_{0,n} on the whole view (C, h*w), where needed
    # - z_new -> z'_{i-1,n} = R^-1(x_{i-1,n}; C_n) at the view's texels; upd -> update area U
    try:
        for step in range(schedule.steps):
            i = schedule.steps - step
            t, t_prev = int(schedule.timesteps[i]), int(schedule.timesteps[i - 1])
            a, b = renoise_coefficients(float(schedule.abar[i]), float(schedule.abar[i - 1]))
            coef = coefs[step]
            last = i == 1
            # Init M_i = 0, Q_i = -inf, z_{i-1,0} = z_i; eps_i arrives with the step's first view.
            z_lvl = z
            z = z_lvl.copy()
            visited = np.zeros(HW, bool)
            Q = np.full(HW, -np.inf, np.float32)
            eps_i = None

            for n, cam in enumerate(cameras[step]):
                plan, fp, draws = fetch.get(pos)
                pos += 1
                with clock.camera_step(stats):
                    buf, tx = plan.buf, plan.texels
                    h, w = buf.height, buf.width
                    if buf.tex_shape != (H, W):
                        raise ValueError(f"sims: buffers have tex_shape {buf.tex_shape}, texture is {(H, W)}")
                    if draws.step_eps is not None:
                        eps_i = draws.step_eps

                    # 1. Compose (Eq. 3, corrected ratio): z_{i,n} = M_i (a z_{i-1,n-1} + b eps_i)
                    #    + (1 - M_i) z_i, evaluated only at the texels this view sees.
                    seen_before = visited[tx]
                    z_in = np.take(z_lvl, tx, axis=0)
                    if seen_before.any():
                        tv = tx[seen_before]
                        eps_re = np.take(eps_i, tv, axis=0) if eps_i is not None else draws.fresh[seen_before]
                        z_in[seen_before] = a * np.take(z, tv, axis=0) + b * eps_re

                    # 2. Render x'_{i,n} = R(z_{i,n}; C_n) by nearest texel, background per ``background``.
                    x = render(plan, z_in, backgrounds.values(step, n, plan, draws))

                    # 3. Denoise with guidance, the view's prompt and depth: eps_theta^{t_i}(x_{i,n}),
                    #    asked of whoever drives this generator.
                    eps = yield from clock.ask(DenoiseRequest(
                        x.reshape(1, C, h, w), t, plan.depth, (view_prompt(prompt, cam) if view_prompts else prompt,),
                        (buf,)))
                    eps = eps.reshape(C, h * w)

                    # 4. DDIM step with eta and temperature tau ("Perform denoising") and x0 prediction,
                    #    on the hit pixels (R^-1's gather; the per-pixel step commutes with it).
                    x_prev, x0_hit = ddim_step(hit_pixels(plan, x), hit_pixels(plan, eps), coef, draws.ddim)

                    # 5. Inverse render: z'_{i-1,n} = R^-1(x_{i-1,n}; C_n), per texel the mean of the
                    #    pixels that show it, or under a footprint write the pixel that covers it.
                    wtx, quality = (tx, plan.quality) if fp is None else (fp.texels, fp.quality)
                    z_new = _inverse_render(plan, fp, x_prev)
                    x0_mean = _inverse_render(plan, fp, x0_hit) if track or last else None

                    # 6. Aggregate (Eq. 4): U = M_{i,n} > 0 and Q_{i,n} > Q_i; then M_i, Q_i.
                    q_old = Q[wtx]
                    upd = quality > q_old
                    z[wtx[upd]] = z_new[upd]
                    if track:
                        x0_latest[wtx[upd]] = x0_mean[upd]
                        x0_any[wtx] = True
                    visited[wtx] = True
                    Q[wtx] = np.maximum(q_old, quality)

                    # The whole image's x0 prediction: the outputs (last step) and the background's step.
                    carried = backgrounds.carries_view(n) and not last
                    x0 = x0_prediction(x, eps, coef) if last or carried else None
                    if carried:
                        backgrounds.carry_step(n, plan, draws, coef, x0, eps)
                    if last:  # x0 predictions are the outputs; aggregate them by the same rule.
                        x0_views.append(x0.reshape(C, h, w))
                        if plan.background.size:
                            bg_x0 += x0[:, plan.background].sum(axis=1)
                            bg_x0_n += plan.background.size
                        last_bufs.append(buf)
                        x0_tex[wtx[upd]] = x0_mean[upd]
                        x0_seen[wtx] = True
                if callback is not None:
                    callback(
                        SimsEvent(
                            round=round_label, step=step, steps=schedule.steps, level=i, t=t, t_prev=t_prev,
                            view=n, views=len(cameras[step]), camera=cam, plan=plan, z_in=z_in,
                            renoised=seen_before, write_texels=wtx,
                            write_pixels=plan.count[:, 0].astype(np.int64) if fp is None else np.ones(wtx.size, np.int64),
                            written=upd, x_in=x.reshape(C, h, w), eps=eps.reshape(C, h, w),
                        )
                    )
            # z_{i-1} = z_{i-1,N}
            if advance_unvisited:
                _advance_unvisited(z, z_lvl, visited, x0_any, x0_latest, float(schedule.abar[i]),
                                   float(schedule.abar[i - 1]))
    finally:
        stats.wait_s = fetch.wait_s
        fetch.close()
    stats.denoise_s = clock.seconds
    stats.denoiser_calls = clock.calls
    stats.total_s = time.perf_counter() - t_start
    return SimsResult(
        texture=z.reshape(H, W, C),
        x0_texture=x0_tex.reshape(H, W, C),
        x0_seen=x0_seen.reshape(H, W),
        x0_views=np.stack(x0_views) if x0_views else np.zeros((0, C, 0, 0), np.float32),
        views=last_bufs,
        cameras=list(cameras[-1]),
        stats=stats,
        x0_latest=x0_latest.reshape(H, W, C) if track else None,
        x0_any=x0_any.reshape(H, W) if track else None,
        background_x0=(bg_x0 / bg_x0_n).astype(np.float32) if bg_x0_n else None,
    )


def synchronized_steps_requests(
    z_T: np.ndarray,
    cameras: Sequence[Sequence[Camera]],
    buffers: BufferSource,
    schedule: Schedule,
    rng: np.random.Generator,
    prompt: str = "",
    *,
    eta: float = 1.0,
    tau: float = 0.5,
    view_prompts: bool = True,
    weight_power: float = 2.0,
    background_latent: np.ndarray | None = None,
) -> Requests[tuple[np.ndarray, np.ndarray, np.ndarray, int]]:
    """Texture-space DDIM with x0 predictions synchronized across views (after SyncMVD): at each
    step every view renders the texture at level i (background N(0, 1)), all views are denoised
    in one request (this is a generator of :class:`DenoiseRequest` with V = N, as
    :func:`sims_requests` is with V = 1), their x0 predictions are averaged per texel (pixel
    weight cos^p of the viewing angle) and the texture takes one DDIM step with that shared x0:
    z_{i-1} = sqrt(alpha_{i-1}) x0 + sqrt(1 - alpha_{i-1} - sigma_i^2) eps + tau sigma_i n, with
    eps = (z_i - sqrt(alpha_i) x0) / sqrt(1 - alpha_i) implied by the texel and its x0. Texels no
    view sees keep their value.

    Returns (z at level 0 of ``schedule`` (H, W, C), x0_latest (H, W, C), x0_any (H, W), calls).
    Draws from ``rng`` per step: the background (b, C) of each view in order, then, when
    tau * sigma_i > 0, the texture noise (H*W, C) float32.
    """
    H, W, C = z_T.shape
    HW = H * W
    z = np.array(z_T, np.float32).reshape(HW, C)
    x0_latest = np.zeros((HW, C), np.float32)
    x0_any = np.zeros(HW, bool)
    calls = 0
    for step in range(schedule.steps):
        i = schedule.steps - step
        t = int(schedule.timesteps[i])
        abar_i, abar_p = float(schedule.abar[i]), float(schedule.abar[i - 1])
        coef = ddim_coefficients(abar_i, abar_p, eta=eta, tau=tau)
        plans = [plan_view(buffers(cam)) for cam in cameras[step]]
        bufs = [plan.buf for plan in plans]
        h, w = bufs[0].height, bufs[0].width
        xs = np.empty((len(bufs), C, h * w), np.float32)
        for n, plan in enumerate(plans):
            bg = rng.standard_normal((plan.background.size, C), dtype=np.float32).T
            if background_latent is not None:
                bg = (np.float32(np.sqrt(1.0 - abar_i)) * bg
                      + np.float32(np.sqrt(abar_i)) * np.asarray(background_latent, np.float32)[:, None])
            xs[n] = render(plan, np.take(z, plan.texels, axis=0), bg)  # R(z_i; C_n)
        depth = np.stack([np.asarray(b.depth if b.depth_image is None else b.depth_image, np.float32)[None]
                          for b in bufs])
        prompts = [view_prompt(prompt, b.camera) if view_prompts else prompt for b in bufs]
        eps = yield DenoiseRequest(xs.reshape(len(bufs), C, h, w), t, depth, tuple(prompts), tuple(bufs))
        eps = np.asarray(eps, np.float32)
        calls += 1
        x0 = coef.x0_x * xs + coef.x0_eps * eps.reshape(len(bufs), C, h * w)
        num = np.zeros((HW, C), np.float64)
        den = np.zeros(HW, np.float64)
        for n, buf in enumerate(bufs):
            right, up, fwd = buf.camera.basis()
            nrm = buf.normal.reshape(-1, 3)[buf.pix]
            cos = np.abs(nrm @ fwd)  # about the viewing angle (exact at the image center)
            wgt = cos ** weight_power
            den += np.bincount(buf.pix_texel, weights=wgt, minlength=HW)
            for c in range(C):
                num[:, c] += np.bincount(buf.pix_texel, weights=wgt * x0[n, c, buf.pix], minlength=HW)
        seen = den > 0
        x0_tex = (num[seen] / den[seen, None]).astype(np.float32)
        e = (z[seen] - np.float32(np.sqrt(abar_i)) * x0_tex) / np.float32(np.sqrt(1.0 - abar_i))
        z_new = coef.prev_x0 * x0_tex + coef.prev_eps * e
        if coef.prev_noise > 0:
            z_new += coef.prev_noise * rng.standard_normal((HW, C), dtype=np.float32)[seen]
        z[seen] = z_new
        x0_latest[seen] = x0_tex
        x0_any |= seen
    return z.reshape(H, W, C), x0_latest.reshape(H, W, C), x0_any.reshape(H, W), calls
