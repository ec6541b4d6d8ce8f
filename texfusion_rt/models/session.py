"""One onnxruntime session per graph, checked against the manifest's descriptor.

Input names and element types are read from the session (never assumed); :meth:`Graph.run` casts
each numpy input to the session's type. Provider choice: ``None`` -> the CUDA execution provider
when onnxruntime offers it, else CPU; ``"cuda"`` / ``"cpu"`` force one. On CUDA, inputs are copied
once into device buffers and outputs are bound on the device (IO binding), so a UNet step copies
host->device and device->host once each; on CPU a plain ``run``.

Threads: a session asked for none (``threads=None``, ``runtime.threads`` unset) takes
``OMP_NUM_THREADS`` where that holds a positive integer, the per-process cap that job schedulers,
render-farm slots and test runners set and that numpy's BLAS and torch already follow, and which
onnxruntime's own thread pool does not read; without it, onnxruntime's default (a thread per
physical core, spinning while it waits). Measured on 2 cores with two processes texturing at once
(``bench/bench_threads.py``: the toy model, bunny, 20 steps): with ``OMP_NUM_THREADS=1`` each
run takes 0.63-0.83 x the time it takes at onnxruntime's default (12.0 -> 7.6 s, 10.6 -> 8.8 s
on a busier machine), with the same texture bytes; one process alone takes the same time either
way (``OMP_NUM_THREADS=2``: 1.01 x).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ..errors import ConfigError, ModelError
from .graphs import GraphSpec

log = logging.getLogger(__name__)

# onnxruntime's type strings -> numpy dtypes / manifest dtype names
_ORT_TYPES = {
    "tensor(float)": ("float32", np.float32),
    "tensor(float16)": ("float16", np.float16),
    "tensor(double)": ("float64", np.float64),
    "tensor(int64)": ("int64", np.int64),
    "tensor(int32)": ("int32", np.int32),
}
PROVIDERS = {"cpu": "CPUExecutionProvider", "cuda": "CUDAExecutionProvider"}
THREADS_ENV = "OMP_NUM_THREADS"


def default_threads() -> int | None:
    """Intra-op threads of a session asked for none: ``OMP_NUM_THREADS`` where its first (or
    only) entry is a positive integer (OpenMP also takes a list, "4,2", per nesting level), else
    None: onnxruntime's default."""
    first = os.environ.get(THREADS_ENV, "").split(",")[0].strip()
    return int(first) if first.isdigit() and int(first) > 0 else None


def _ort():
    try:
        import onnxruntime as ort
    except ImportError as exc:  # a core dependency, but say what to do if it is missing
        raise ModelError("onnxruntime is not installed: pip install onnxruntime "
                         "(or onnxruntime-gpu for CUDA)") from exc
    return ort


def available_providers() -> list[str]:
    """onnxruntime's available execution providers, e.g. ``['CPUExecutionProvider']``."""
    return list(_ort().get_available_providers())


def resolve_provider(provider: str | None) -> str:
    """``None`` -> ``"cuda"`` when the CUDA EP is available else ``"cpu"``; ``"cpu"``/``"cuda"``
    are checked against what onnxruntime offers. Returns ``"cpu"`` or ``"cuda"``."""
    avail = available_providers()
    if provider is None:
        return "cuda" if PROVIDERS["cuda"] in avail else "cpu"
    key = provider.lower()
    if key not in PROVIDERS:
        raise ConfigError(f"--provider {provider!r}: choose one of {', '.join(PROVIDERS)}")
    if PROVIDERS[key] not in avail:
        raise ConfigError(f"--provider {provider}: onnxruntime here offers only {', '.join(avail)} "
                          "(CUDA needs the onnxruntime-gpu package and a GPU)")
    return key


def _dims_match(actual: list, expected: tuple) -> bool:
    """A session dim matches a manifest dim when both are the same int, or the manifest names a
    dynamic axis and the session's dim is symbolic (str or None)."""
    if len(actual) != len(expected):
        return False
    for a, e in zip(actual, expected):
        if isinstance(e, int):
            if a != e:
                return False
        elif isinstance(a, int):
            return False
    return True


class Graph:
    """An onnxruntime session for one graph of a model folder.

    ``inputs`` / ``outputs``: names in session order; ``input_dtypes``: name -> numpy dtype.
    ``runs``: how many times :meth:`run` was called.
    """

    def __init__(self, path: Path, spec: GraphSpec, provider: str = "cpu", threads: int | None = None):
        ort = _ort()
        self.path = Path(path)
        self.spec = spec
        self.provider = provider
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3
        threads = threads or default_threads()
        self.threads = threads
        if threads:
            opts.intra_op_num_threads = int(threads)
            opts.inter_op_num_threads = 1
        providers = [PROVIDERS[provider]] + ([PROVIDERS["cpu"]] if provider != "cpu" else [])
        try:
            self.session = ort.InferenceSession(str(self.path), sess_options=opts, providers=providers)
        except Exception as exc:  # onnxruntime raises its own exception types; name the file
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ModelError(f"{self.path}: onnxruntime cannot load this graph ({msg})") from None
        self._check_signature()
        self.inputs = [i.name for i in self.session.get_inputs()]
        self.outputs = [o.name for o in self.session.get_outputs()]
        self.input_dtypes = {i.name: _ORT_TYPES[i.type][1] for i in self.session.get_inputs()}
        self.runs = 0

    @property
    def active_provider(self) -> str:
        """The provider the session really runs on, ``"cuda"`` or ``"cpu"``: onnxruntime falls
        back to CPU when the CUDA provider cannot start (missing CUDA or cuDNN libraries)."""
        first = self.session.get_providers()[0]
        return next((k for k, v in PROVIDERS.items() if v == first), first)

    def _check_signature(self) -> None:
        for kind, got, want in (("input", self.session.get_inputs(), self.spec.inputs),
                                ("output", self.session.get_outputs(), self.spec.outputs)):
            got_names = [g.name for g in got]
            want_names = [w.name for w in want]
            if sorted(got_names) != sorted(want_names):
                raise ModelError(f"{self.path}: graph {kind}s are {got_names}, manifest says {want_names}")
            by_name = {g.name: g for g in got}
            for w in want:
                g = by_name[w.name]
                dtype = _ORT_TYPES.get(g.type, (g.type, None))[0]
                if dtype != w.dtype:
                    raise ModelError(f"{self.path}: {kind} {w.name!r} is {dtype}, manifest says {w.dtype}")
                if not _dims_match(list(g.shape), w.shape):
                    raise ModelError(f"{self.path}: {kind} {w.name!r} has shape {list(g.shape)}, "
                                     f"manifest says {list(w.shape)}")

    def run(self, feeds: Mapping[str, np.ndarray]) -> list[np.ndarray]:
        """Run once. ``feeds``: input name -> array (cast to the session's dtype, made
        C-contiguous). Returns the outputs in session order as numpy arrays."""
        missing = set(self.inputs) - set(feeds)
        if missing:
            raise ModelError(f"{self.path}: missing inputs {sorted(missing)}")
        arrays = {n: np.ascontiguousarray(feeds[n], dtype=self.input_dtypes[n]) for n in self.inputs}
        self.runs += 1
        if self.active_provider == "cuda":  # not self.provider: onnxruntime may have fallen back to CPU
            return self._run_cuda(arrays)
        return self.session.run(self.outputs, arrays)

    def _run_cuda(self, arrays: dict[str, np.ndarray]) -> list[np.ndarray]:
        ort = _ort()
        binding = self.session.io_binding()
        for name, arr in arrays.items():
            binding.bind_ortvalue_input(name, ort.OrtValue.ortvalue_from_numpy(arr, "cuda", 0))
        for name in self.outputs:
            binding.bind_output(name, "cuda", 0)
        self.session.run_with_iobinding(binding)
        return binding.copy_outputs_to_cpu()
