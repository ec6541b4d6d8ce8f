"""Several meshes' TexFusion runs as one group (PLACEHOLDER: runs the jobs one after another).

The real module runs K jobs' SIMS in lockstep, one UNet call carrying a view of each; this
stand-in keeps its interface (:class:`GroupJob`, :func:`group_key`, :func:`texture_mesh_group`)
so that ``texfusion-rt batch --batch K`` can be built and tested against it. It is replaced by
the lockstep module at merge.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Callable

from .config import TextureConfig
from .models import Model
from .pipeline import TexturedAsset, texture_mesh


@dataclass(frozen=True)
class GroupJob:
    """One job of a group: what :func:`~texfusion_rt.pipeline.texture_mesh` takes."""

    mesh: object  # a path, a trimesh.Trimesh / Scene or a PreparedMesh
    prompt: str
    config: TextureConfig
    seed: int = 0


def group_key(config: TextureConfig) -> tuple:
    """Jobs whose configs have equal keys may run in lockstep (the same steps and guidance)."""
    r, g = config.rounds, config.guidance
    return (r.preset, r.steps, r.t_min, r.t_max, r.round2_t, r.round2_steps, r.resolution, r.sampler,
            g.mode, g.w_joint, g.w_text)


def texture_mesh_group(jobs, model: Model, progress: Callable[[dict], None] | None = None,
                       cancel: threading.Event | None = None) -> list[TexturedAsset | Exception]:
    """Texture every job of ``jobs`` (a sequence of :class:`GroupJob`) with the loaded ``model``;
    one result per job, in order: its asset, or the exception its run raised (a failed job does
    not stop the others). ``progress`` events carry ``"job"``, the job's index."""
    out: list[TexturedAsset | Exception] = []
    for i, job in enumerate(jobs):
        def on_event(ev, i=i):
            if progress is not None:
                progress({**ev, "job": i})
        try:
            out.append(texture_mesh(job.mesh, job.prompt, model, config=job.config, seed=job.seed,
                                    progress=on_event, cancel=cancel))
        except Exception as exc:  # isolated per job, as the lockstep driver does
            out.append(exc)
    return out
