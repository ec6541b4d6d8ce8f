"""Several meshes textured in lockstep: one UNet call carries a view of each (DESIGN.md, "Where
the time goes").

SIMS is sequential inside one mesh, so one mesh keeps a GPU busy only at batch 2 (classifier-free
guidance). Every stage of a run that calls the denoiser is a generator of
:class:`~texfusion_rt.sims.DenoiseRequest` (:func:`~texfusion_rt.pipeline.texture_steps`), so K
runs can be advanced together: each run hands out its next request, the requests at the same
timestep and of the same shapes are concatenated along V into one denoiser call (K views, batch
2K under ``joint`` guidance), and the eps is split back to the runs. Runs with the same
:func:`group_key` hand out requests that line up one to one (same t, same V, same shapes), so a
group of K costs as many UNet calls as one run.

What batching changes in the numbers: nothing measured. onnxruntime's kernels could round a
batch of K differently from K batches of one, but on CPU (onnxruntime 1.32) every run of a group
gives the bytes it gives alone, which ``tests/test_lockstep.py`` asserts; the random draws do not
change (each run has its own generator, drawn in the same order).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .config import TextureConfig
from .errors import Cancelled
from .models import Model, load_model
from .pipeline import ProgressFn, TexturedAsset, start_job, texture_steps
from .sims import DenoiseRequest, Denoiser, answer

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class GroupJob:
    """One run of a lockstep group: the arguments of :func:`~texfusion_rt.pipeline.texture_mesh`
    but the model. mesh : a mesh file path, a trimesh or a PreparedMesh."""

    mesh: object
    prompt: str
    config: TextureConfig
    seed: int = 0


def group_key(config: TextureConfig) -> tuple:
    """What must be equal for runs to share denoiser calls: the rounds section (preset, steps,
    round-2 steps, t range, resolution, sampler, jitter copies, synchronized head ...: it fixes
    the sequence of (t, V, shapes) a run requests) and the guidance section (mode, weights,
    negative prompt, ControlNet scale: it fixes the denoiser). Mesh, seed, prompt, colour field,
    bake and output settings may differ. Both sections are frozen dataclasses, so the key is
    hashable."""
    return ("rounds", config.rounds, "guidance", config.guidance)


def texture_mesh_group(
    jobs: Sequence[GroupJob],
    model: Model,
    progress: ProgressFn | None = None,
    cancel: threading.Event | None = None,
) -> list[TexturedAsset | Exception]:
    """Texture every job's mesh as :func:`~texfusion_rt.pipeline.texture_mesh` would, with the
    denoiser calls of all jobs shared: the K runs' requests at the same t and of the same shapes
    go into one call of one guided denoiser (the model's, for the group's guidance settings).

    jobs : K :class:`GroupJob` with equal :func:`group_key` (else ValueError). model : a loaded
    :class:`~texfusion_rt.models.Model` (or a folder path, loaded with the first job's runtime
    settings). progress : called with each job's events as ``texture_mesh`` sends them, with
    ``"job"`` (its index in ``jobs``) added. cancel : a :class:`threading.Event`; once set, the
    group stops after the current camera-step and raises
    :class:`~texfusion_rt.errors.Cancelled` (no job's result is returned).

    Returns one entry per job, in order: its :class:`~texfusion_rt.pipeline.TexturedAsset`, or
    the exception that ended it (a bad mesh, an error inside its stages, an error of a
    denoiser call made for it alone); the other jobs go on. A batched call that fails is retried
    one job at a time, so a failure is charged to the job that causes it.

    Each asset's report is that of ``texture_mesh`` plus ``"lockstep"``: ``group_size`` (K),
    ``shared_calls`` (how many of its ``unet_calls``, the calls that carried its views, also
    carried other jobs' views) and ``denoiser_s`` (wall time of those calls, shared with the
    other jobs in them). Its ``timings_s`` are wall times of the group: a stage of one job
    includes the other jobs' work done meanwhile.
    """
    jobs = list(jobs)
    keys = [group_key(job.config) for job in jobs]
    if any(k != keys[0] for k in keys[1:]):
        bad = next(i for i, k in enumerate(keys) if k != keys[0])
        raise ValueError(f"texture_mesh_group: job {bad} has another group_key than job 0 (rounds and guidance "
                         "sections must be equal to run in lockstep)")
    if not jobs:
        return []
    if not isinstance(model, Model):
        rt = jobs[0].config.runtime
        model = load_model(model, provider=rt.provider, threads=rt.threads)
    group = _Group(len(jobs))
    try:
        denoiser = None
        for k, job in enumerate(jobs):
            try:
                started = start_job(job.mesh, job.prompt, model, job.config, job.seed, _job_progress(progress, k),
                                    cancel)
            except Cancelled:
                raise
            except Exception as exc:  # noqa: BLE001 -- the job's failure is its result
                group.fail(k, exc)
                continue
            if denoiser is None:  # one for the group: equal keys, equal guidance settings
                denoiser = started.make_denoiser()
            group.start(k, texture_steps(started))
        while group.pending:
            for batch in _batches(group.pending):
                group.answer(denoiser, batch)
    finally:
        group.close()
    return group.results


def _job_progress(progress: ProgressFn | None, k: int) -> ProgressFn | None:
    if progress is None:
        return None
    return lambda event: progress({"job": k, **event})


def _batches(pending: dict[int, DenoiseRequest]) -> list[list[int]]:
    """The jobs whose pending requests can share one denoiser call: same t, same per-view x
    and depth shapes (in job order)."""
    out: dict[tuple, list[int]] = {}
    for k, req in pending.items():
        out.setdefault((int(req.t), req.x.shape[1:], req.depth.shape[1:]), []).append(k)
    return list(out.values())


def _merged(requests: Sequence[DenoiseRequest]) -> DenoiseRequest:
    """One request with the views of all ``requests`` (same t and shapes) concatenated along V."""
    if len(requests) == 1:
        return requests[0]
    return DenoiseRequest(
        x=np.concatenate([r.x for r in requests]), t=requests[0].t,
        depth=np.concatenate([r.depth for r in requests]),
        prompts=tuple(p for r in requests for p in r.prompts), views=tuple(v for r in requests for v in r.views))


class _Group:
    """The K generators of a group, their pending requests and results (used by one thread).

    ``pending`` : job -> its request waiting for eps; ``results`` : job -> asset or exception
    (None while running); per job, ``calls`` it was answered in, ``shared`` of them with other
    jobs, ``seconds`` of wall time in them."""

    def __init__(self, k: int):
        self.size = k
        self.results: list = [None] * k
        self.pending: dict[int, DenoiseRequest] = {}
        self._gens: dict = {}
        self._shared = [0] * k
        self._seconds = [0.0] * k

    def fail(self, k: int, exc: Exception) -> None:
        log.warning("lockstep job %d failed: %s", k, exc)
        self.results[k] = exc
        gen = self._gens.pop(k, None)
        self.pending.pop(k, None)
        if gen is not None:
            gen.close()

    def start(self, k: int, gen) -> None:
        self._gens[k] = gen
        self._advance(k, None)

    def answer(self, denoiser: Denoiser, batch: list[int]) -> None:
        """Answer the pending requests of ``batch`` with one denoiser call (one per job when the
        batched call raises) and advance each job to its next request."""
        requests = [self.pending[k] for k in batch]
        t0 = time.perf_counter()
        try:
            eps = answer(denoiser, _merged(requests))
        except Exception as exc:  # noqa: BLE001 -- retried per job below, which charges it
            if len(batch) == 1:
                self.fail(batch[0], exc)
                return
            log.warning("lockstep: a call batching %d jobs failed (%s); answering them one by one", len(batch), exc)
            for k in batch:
                self.answer(denoiser, [k])
            return
        seconds = time.perf_counter() - t0
        start = 0
        for k, req in zip(batch, requests):
            v = req.x.shape[0]
            self._seconds[k] += seconds
            self._shared[k] += len(batch) > 1
            self._advance(k, eps[start:start + v])
            start += v

    def _advance(self, k: int, eps: np.ndarray | None) -> None:
        gen = self._gens[k]
        try:
            self.pending[k] = next(gen) if eps is None else gen.send(eps)
        except StopIteration as done:
            asset = done.value
            asset.report["lockstep"] = {"group_size": self.size, "shared_calls": self._shared[k],
                                        "denoiser_s": round(self._seconds[k], 3)}
            self.results[k] = asset
            self.pending.pop(k, None)
            del self._gens[k]
        except Cancelled:
            raise
        except Exception as exc:  # noqa: BLE001 -- the job's failure is its result
            self.fail(k, exc)

    def close(self) -> None:
        """Close every generator still running (their SIMS worker threads stop)."""
        for gen in self._gens.values():
            gen.close()
        self._gens.clear()
        self.pending.clear()
