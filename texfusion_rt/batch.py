"""Many TexFusion jobs from one jobs file: ``texfusion-rt batch JOBS -o OUTDIR``.

A jobs file lists one job per row (:func:`read_jobs`): a TSV, CSV (header row) or JSONL file with
the columns ``mesh`` and ``prompt`` and the optional ``id``, ``seed``, ``preset``,
``negative_prompt`` and ``set`` (per-job settings, ``rounds.steps=10;bake.texture_size=256`` in
TSV/CSV, a list of such strings or a ``{"rounds.steps": 10}`` object in JSONL). Mesh paths are
relative to the jobs file's folder. Every bad row is reported at once (:class:`JobsError`, one
``FILE:LINE: problem`` per line) before any work starts.

:func:`run_batch` runs them. Each job writes what ``texfusion-rt texture`` writes, into
``OUTDIR/<id>/<id>.*`` (``<id>.glb``, ``<id>.obj``, ..., ``<id>.json`` last), through the same
transactional :meth:`~texfusion_rt.pipeline.TexturedAsset.save`: a job's files are all new or all
as they were. The driver (the calling process) does every save and owns ``OUTDIR/batch.jsonl``,
one JSON line per job attempt (:class:`JobRecord`), appended run after run; workers only compute.

Resume: a job is skipped when ``OUTDIR/<id>/<id>.json`` records the same mesh bytes (the sha256
of the mesh file and of every file it names, which a batch adds to the report as
``mesh.sha256`` / ``mesh.files_sha256``), prompt, seed, effective config (the run report's
``config`` less its ``runtime`` section; an explicit ``runtime.provider`` must match the one the
report ran on) and model manifest sha256, and every file the report lists still has the sha256 it
records. ``force`` redoes every job.

Where jobs run:

- ``workers=1``: in the driver's own process, the model loaded once.
- ``workers=N`` (N >= 2): N worker processes (multiprocessing, ``spawn``), each loading the model
  once with ``runtime.threads`` (default: the machine's cores split between them); a job goes to
  the next worker that is free. A worker that dies (killed, out of memory, a crash) is replaced,
  and its job retried once.
- ``batch=K`` (K >= 2): jobs whose effective configs share a
  :func:`~texfusion_rt.lockstep.group_key` go in groups of up to K to
  :func:`~texfusion_rt.lockstep.texture_mesh_group` (one UNet call carrying a view of each).
- ``ray``: Ray actors (``pip install 'texfusion-rt[ray]'``), ``True`` for a local cluster (or the
  one ``ray.init`` already joined), an address to join one. One actor per GPU when
  ``runtime.provider`` is ``cuda``, else ``workers`` actors sharing the cluster's CPUs; each
  holds its model (the model folder must exist on every node; the bundled one does). The mesh's
  bytes (and those of the files it names) travel to the actor, so no shared file system is
  needed; the outputs come back to the driver, which saves them. A dead actor is replaced and
  its job retried once.

A job that fails (bad mesh, out of memory, a worker that died twice) is recorded and the batch
goes on. Interrupted (SIGINT/SIGTERM, :class:`KeyboardInterrupt`), the driver stops its workers
and re-raises: finished jobs stay, the job being saved is either whole or absent, and a rerun does
the rest.

Test hook: with ``TEXFUSION_BATCH_CRASH_JOB=<id>`` in the driver's environment, the worker
process or Ray actor that runs job ``<id>``'s first attempt exits (``os._exit(70)``) at the job's
first progress event, as a crashed worker would. Where jobs run in the driver (``workers=1``) it
does nothing.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import logging
import multiprocessing
import multiprocessing.connection
import os
import re
import signal
import tempfile
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

from . import lockstep
from .config import TextureConfig, apply_settings, load_config
from .errors import ConfigError, OutputError, TexFusionError
from .interrupts import STOP_SIGNALS
from .mesh import SUPPORTED_EXTENSIONS, input_files
from .models import Model, default_model, load_model, read_manifest
from .outputs import jsonable, output_lock, refuse_inputs, sha256_file
from .pipeline import TexturedAsset, effective_config, output_files, texture_mesh

log = logging.getLogger(__name__)

COLUMNS = ("mesh", "prompt", "id", "seed", "preset", "negative_prompt", "set")
REQUIRED_COLUMNS = ("mesh", "prompt")
JOB_FILE_TYPES = {".tsv": "\t", ".tab": "\t", ".csv": ",", ".jsonl": None, ".ndjson": None}
LOG_NAME = "batch.jsonl"
LOCK_STEM = "batch"  # OUTDIR/batch.lock while a batch writes OUTDIR
RESERVED_IDS = {LOG_NAME, f"{LOCK_STEM}.lock"}
_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}")
_PRESETS = ("object", "human")
CRASH_HOOK_ENV = "TEXFUSION_BATCH_CRASH_JOB"
CRASH_EXIT = 70
MAX_ATTEMPTS = 2  # a job whose worker died is retried once


class JobsError(ConfigError):
    """A jobs file with bad rows. ``problems``: one ``FILE:LINE: what is wrong`` per bad row (or
    column); ``str()`` joins them with newlines."""

    def __init__(self, problems: list[str]):
        super().__init__("\n".join(problems))
        self.problems = list(problems)


@dataclass(frozen=True)
class Job:
    """One row of a jobs file.

    id : the job's name, also its output folder and file stem (``OUTDIR/<id>/<id>.glb``).
    mesh : absolute path of the mesh file. seed : the run's seed.
    settings : the job's own settings, applied over the batch's config in order: ``"key=value"``
        strings (TOML values) or ``(key, value)`` pairs of typed values.
    where : ``FILE:LINE`` of the row, for messages.
    """

    id: str
    mesh: Path
    prompt: str
    seed: int = 0
    settings: tuple = ()
    where: str = ""


@dataclass
class JobRecord:
    """One job attempt, as a line of ``batch.jsonl``.

    status : "ok", "failed" or "skipped" (its outputs were already there). attempt : 1, or 2 for
    the retry of a job whose worker died (0 for a skipped job). error : one line, or None.
    retry : True on a failed attempt that is tried again. outputs : paths of the written files,
    relative to OUTDIR, the report last. timings_s : ``texture`` (the run), ``save``, ``wall``
    (from hand-out to saved). worker : where it ran ("driver", "process 2", "ray actor 1").
    """

    id: str
    status: str
    attempt: int = 1
    error: str | None = None
    retry: bool = False
    mesh: str = ""
    prompt: str = ""
    seed: int = 0
    outputs: list[str] = field(default_factory=list)
    timings_s: dict = field(default_factory=dict)
    worker: str = ""

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


# ----------------------------------------------------------------------------------- jobs file


def _slug(text: str, limit: int = 48) -> str:
    s = re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")
    return s[:limit].rstrip("-") or "job"


def _split_settings(value: Any, where: str, problems: list[str]) -> tuple:
    """The ``set`` cell: ``"k=v;k=v"`` text, a list of ``"k=v"`` strings, or a dict of typed values
    (nested tables allowed: ``{"rounds": {"steps": 10}}``)."""
    if value is None or value == "":
        return ()
    if isinstance(value, str):
        return tuple(s.strip() for s in value.split(";") if s.strip())
    if isinstance(value, list) and all(isinstance(s, str) for s in value):
        return tuple(s.strip() for s in value if s.strip())
    if isinstance(value, dict):
        out = []

        def flat(prefix: str, d: dict) -> None:
            for k, v in d.items():
                key = f"{prefix}.{k}" if prefix else str(k)
                if isinstance(v, dict):
                    flat(key, v)
                else:
                    out.append((key, v))
        flat("", value)
        return tuple(out)
    problems.append(f"{where}: set must be \"section.key=value;...\", a list of such strings or an object; "
                    f"got {type(value).__name__}")
    return ()


def job_config(job: Job, base: TextureConfig | None = None) -> TextureConfig:
    """The config job ``job`` runs with: ``base`` (the batch's config), then the job's settings in
    order. Raises :class:`ConfigError` naming the bad setting; ``runtime`` settings belong to the
    whole batch (one model load per worker) and are refused here."""
    cfg = base or TextureConfig()
    for item in job.settings:
        key = item.split("=", 1)[0] if isinstance(item, str) else item[0]
        if key.strip().split(".")[0] == "runtime":
            raise ConfigError(f"{key.strip()}: runtime settings apply to the whole batch (batch --set); "
                              "not per job")
    return apply_settings(cfg, job.settings)


def _rows(path: Path, text: str, problems: list[str]) -> list[tuple[int, dict]]:
    """(line number, {column: value}) of every row; header and syntax problems go to ``problems``."""
    name = path.name
    delim = JOB_FILE_TYPES[path.suffix.lower()]
    rows: list[tuple[int, dict]] = []
    if delim is None:
        for n, line in enumerate(text.splitlines(), 1):
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as exc:
                problems.append(f"{name}:{n}: not valid JSON: {exc.msg} (column {exc.colno})")
                continue
            if not isinstance(obj, dict):
                problems.append(f"{name}:{n}: expected a JSON object with \"mesh\" and \"prompt\", got "
                                f"{type(obj).__name__}")
                continue
            rows.append((n, {str(k).strip().lower(): v for k, v in obj.items()}))
        unknown = sorted({k for _, r in rows for k in r} - set(COLUMNS))
        if unknown:
            log.warning("%s: ignoring unknown keys %s (known: %s)", name, ", ".join(unknown), ", ".join(COLUMNS))
        return rows
    reader = csv.reader(io.StringIO(text, newline=""), delimiter=delim)
    header = None
    try:
        for cells in reader:
            n = reader.line_num
            if not any(c.strip() for c in cells) or cells[0].lstrip().startswith("#"):
                continue
            if header is None:
                header = [c.strip().lower() for c in cells]
                missing = [c for c in REQUIRED_COLUMNS if c not in header]
                dup = sorted({c for c in header if header.count(c) > 1 and c})
                for c in missing:
                    problems.append(f"{name}:{n}: missing column {c!r} (header has: {', '.join(header)})")
                for c in dup:
                    problems.append(f"{name}:{n}: column {c!r} appears twice")
                if missing or dup:
                    return []
                unknown = [c for c in header if c not in COLUMNS]
                if unknown:
                    log.warning("%s: ignoring unknown columns %s (known: %s)", name, ", ".join(unknown),
                                ", ".join(COLUMNS))
                continue
            if len(cells) > len(header):
                problems.append(f"{name}:{n}: {len(cells)} fields, but the header names {len(header)}")
                continue
            rows.append((n, {h: c for h, c in zip(header, cells)}))
    except csv.Error as exc:
        problems.append(f"{name}:{reader.line_num}: {exc}")
    if header is None:
        problems.append(f"{name}: no header row (expected columns {', '.join(COLUMNS)})")
    return rows


def read_jobs(path: str | os.PathLike, config: TextureConfig | None = None) -> list[Job]:
    """Parse and check a jobs file (TSV, CSV or JSONL by extension; module doc).

    Every row is checked before any is returned: the mesh file exists, is readable and has a
    supported extension; the prompt is not empty; the seed is a non-negative integer; the preset
    is object or human; each setting applies over ``config`` (default: the defaults); ids are
    unique and usable as file names. Rows without an id get one from the mesh stem and the prompt
    (``bunny-a-red-bunny``, then ``-2``, ``-3`` for repeats). Raises :class:`JobsError` listing
    every problem, ``FILE:LINE: ...``; :class:`ConfigError` when the file cannot be read."""
    path = Path(path)
    name = path.name
    if path.suffix.lower() not in JOB_FILE_TYPES:
        raise ConfigError(f"{name}: unknown jobs file type {path.suffix or '(no extension)'!r}; "
                          "expected .tsv, .csv or .jsonl")
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except FileNotFoundError:
        raise ConfigError(f"{name}: jobs file not found ({path})") from None
    except IsADirectoryError:
        raise ConfigError(f"{name}: is a folder, expected a jobs file") from None
    except OSError as exc:
        raise ConfigError(f"{name}: cannot read jobs file: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{name}: not UTF-8 text (byte {exc.start})") from None
    problems: list[str] = []
    rows = _rows(path, text, problems)
    folder = path.resolve().parent
    base = config or TextureConfig()
    parsed: list[tuple[int, str | None, Job]] = []
    first: dict[str, str] = {}  # explicit id -> where it is first used
    for n, row in rows:
        where = f"{name}:{n}"

        def cell(key: str, where=where) -> Any:
            """A text cell, stripped; None (and a problem noted) when it is not text."""
            v = row.get(key)
            if v is None or isinstance(v, str):
                return v.strip() if v else v
            problems.append(f"{where}: {key} must be text, got {json.dumps(v)}")
            return None

        mesh_text, prompt = cell("mesh"), cell("prompt")
        mesh = None
        if not mesh_text:
            if mesh_text is not None or row.get("mesh") is None:
                problems.append(f"{where}: mesh is empty")
        else:
            mesh = Path(os.path.expanduser(mesh_text))
            mesh = mesh if mesh.is_absolute() else folder / mesh
            if not mesh.exists():
                problems.append(f"{where}: mesh {mesh_text!r} not found ({mesh})")
            elif mesh.is_dir():
                problems.append(f"{where}: mesh {mesh_text!r} is a folder, expected a mesh file")
            elif mesh.suffix.lower() not in SUPPORTED_EXTENSIONS:
                problems.append(f"{where}: mesh {mesh_text!r}: unknown mesh format {mesh.suffix or '(none)'!r}; "
                                f"supported: {', '.join(SUPPORTED_EXTENSIONS)}")
            elif not os.access(mesh, os.R_OK):
                problems.append(f"{where}: mesh {mesh_text!r} is not readable ({mesh})")
        if not prompt and (prompt is not None or row.get("prompt") is None):
            problems.append(f"{where}: prompt is empty")
        seed = row.get("seed")
        if seed is None or seed == "":
            seed = 0
        elif isinstance(seed, str) and re.fullmatch(r"\s*\d+\s*", seed):
            seed = int(seed)
        elif isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            problems.append(f"{where}: seed {seed!r} must be a non-negative integer")
        settings: list = []
        preset = cell("preset")
        if preset:
            if preset not in _PRESETS:
                problems.append(f"{where}: preset {preset!r} must be one of {', '.join(_PRESETS)}")
            else:
                settings.append(("rounds.preset", preset))
        neg = cell("negative_prompt")
        if neg:
            settings.append(("guidance.negative_prompt", neg))
        settings += _split_settings(row.get("set"), where, problems)
        job_id = cell("id") or None
        if job_id is not None and (not _ID.fullmatch(job_id) or job_id in RESERVED_IDS):
            problems.append(f"{where}: id {job_id!r} must be 1-100 letters, digits, '.', '_' or '-', starting "
                            f"with a letter or digit{', and not ' + job_id if job_id in RESERVED_IDS else ''}")
            job_id = None
        elif job_id is not None and job_id in first:
            problems.append(f"{where}: id {job_id!r} is already used at {first[job_id]}")
        elif job_id is not None:
            first[job_id] = where
        job = Job(id=job_id or "", mesh=mesh or Path(), prompt=prompt or "",
                  seed=seed if isinstance(seed, int) else 0, settings=tuple(settings), where=where)
        try:
            job_config(job, base)
        except ConfigError as exc:
            problems.append(f"{where}: {exc}")
        parsed.append((n, job_id, job))
    if problems:
        raise JobsError(problems)
    if not parsed:
        raise JobsError([f"{name}: no jobs (expected a header row and one row per job)"])
    taken = set(first)  # ids from mesh stem and prompt go around the explicit ones
    jobs = []
    for n, job_id, job in parsed:
        if job_id is None:
            stem = f"{_slug(job.mesh.stem, 24)}-{_slug(job.prompt)}"
            job_id, k = stem, 2
            while job_id in taken:
                job_id, k = f"{stem}-{k}", k + 1
            taken.add(job_id)
            job = dataclasses.replace(job, id=job_id)
        jobs.append(job)
    return jobs


# ----------------------------------------------------------------------------------- resume


def mesh_digests(mesh: Path) -> tuple[str, dict[str, str]]:
    """(sha256 of the mesh file, {name relative to its folder: sha256} of every file it names)."""
    files = input_files(mesh)
    others = {os.path.relpath(f, mesh.parent): sha256_file(f) for f in files[1:]}
    return sha256_file(mesh), others


@dataclass
class _Plan:
    """A job with everything the driver needs to run, skip and save it."""

    job: Job
    config: TextureConfig
    key: dict  # the resume key: what the job's report must record
    stem: Path  # OUTDIR/<id>/<id>
    group: tuple
    attempt: int = 1
    crash: bool = False
    t_handed: float = 0.0


def _resume_key(job: Job, effective: TextureConfig, manifest_sha: str) -> dict:
    sha, others = mesh_digests(job.mesh)
    cfg = jsonable(effective.to_dict())  # as the saved report reads back
    cfg.pop("runtime", None)
    return {"mesh_sha256": sha, "mesh_files_sha256": others, "prompt": job.prompt, "seed": job.seed,
            "config": cfg, "manifest_sha256": manifest_sha}


def _finished(stem: Path, key: dict, provider: str | None) -> bool:
    """Whether the report at ``stem.json`` records ``key`` and its files are the ones it lists."""
    report_path = stem.with_name(stem.name + ".json")
    try:
        report = json.loads(report_path.read_text(encoding="utf-8"))
        mesh, model = report["mesh"], report["model"]
        cfg = dict(report["config"])
        cfg.pop("runtime", None)
        recorded = {"mesh_sha256": mesh.get("sha256"), "mesh_files_sha256": mesh.get("files_sha256"),
                    "prompt": report["prompt"], "seed": report["seed"], "config": cfg,
                    "manifest_sha256": model["manifest_sha256"]}
        if recorded != key or (provider is not None and model.get("provider") != provider):
            return False
        for name, digest in report["sha256"].items():
            if sha256_file(stem.parent / name) != digest:
                return False
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False
    return True


# ----------------------------------------------------------------------------------- running jobs


def _error_line(exc: BaseException) -> str:
    if isinstance(exc, TexFusionError):
        text = str(exc)
    else:
        text = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return lines[0] if lines else type(exc).__name__


def _portable(asset: TexturedAsset) -> TexturedAsset:
    """What :meth:`TexturedAsset.save` needs, without the per-texel buffers (smaller to send)."""
    return dataclasses.replace(asset, seen=None, texel_xyz=None, cameras=[])


@contextlib.contextmanager
def _mesh_files(mesh) -> Iterable[str]:
    """A mesh path for a payload's mesh: the path itself, or, for ``{"name", "files"}`` bytes
    (Ray: no shared file system), the files written into a private temporary folder with the
    layout they had beside each other."""
    if isinstance(mesh, str):
        yield mesh
        return
    with tempfile.TemporaryDirectory(prefix="texfusion-batch-") as tmp:
        rels = [Path(r) for r in mesh["files"]]
        depth = max([sum(1 for p in r.parts if p == "..") for r in rels] + [0])
        base = Path(tmp, *[f"d{i}" for i in range(depth)])
        for rel, data in mesh["files"].items():
            dest = Path(os.path.normpath(base / rel))
            dest.parent.mkdir(parents=True, exist_ok=True)
            dest.write_bytes(data)
        yield str(base / mesh["name"])


def _run_task(model: Model, task: list[dict], grouped: bool) -> list[tuple]:
    """Run one task (a list of job payloads; more than one only when ``grouped``) with ``model``.

    Returns one outcome per job: ``("ok", asset, seconds)`` or ``("failed", error line,
    traceback text or None)``. A payload is ``{"id", "mesh" (path or bytes), "prompt", "config",
    "seed", "crash"}``."""
    crash = any(p.get("crash") for p in task)

    def progress(ev) -> None:
        if crash:  # the test hook: a worker dying mid-job
            os._exit(CRASH_EXIT)

    t0 = time.perf_counter()
    with contextlib.ExitStack() as stack:
        meshes = []
        for p in task:
            try:
                meshes.append(stack.enter_context(_mesh_files(p["mesh"])))
            except OSError as exc:
                meshes.append(exc)
        if grouped:
            ready = [i for i, m in enumerate(meshes) if not isinstance(m, Exception)]
            jobs = [lockstep.GroupJob(mesh=meshes[i], prompt=task[i]["prompt"], config=task[i]["config"],
                                      seed=task[i]["seed"]) for i in ready]
            try:
                got = lockstep.texture_mesh_group(jobs, model, progress=progress) if jobs else []
            except Exception as exc:  # the whole group failed: each of its jobs did
                got = [exc] * len(jobs)
            results: list = list(meshes)
            for i, r in zip(ready, got):
                results[i] = r
        else:
            results = []
            for p, m in zip(task, meshes):
                if isinstance(m, Exception):
                    results.append(m)
                    continue
                try:
                    results.append(texture_mesh(m, p["prompt"], model, config=p["config"], seed=p["seed"],
                                                progress=progress))
                except Exception as exc:
                    results.append(exc)
    seconds = round(time.perf_counter() - t0, 3)
    out = []
    for r in results:
        if isinstance(r, TexturedAsset):
            out.append(("ok", _portable(r), seconds))
        else:
            tb = None if isinstance(r, TexFusionError) else "".join(traceback.format_exception(r))
            out.append(("failed", _error_line(r), tb))
    return out


class _Runner:
    """What a worker process or a Ray actor holds: a loaded model, and the tasks it runs."""

    def __init__(self, folder: str, provider: str | None, threads: int | None, grouped: bool):
        self.model = load_model(folder, provider=provider, threads=threads, verify_checksums=False)
        self.grouped = grouped

    def run(self, task: list[dict]) -> list[tuple]:
        return _run_task(self.model, task, self.grouped)

    def ready(self) -> bool:
        return True


def _worker_main(conn, folder: str, provider: str | None, threads: int | None, grouped: bool,
                 log_level: int) -> None:
    """A worker process: load the model, then run tasks from ``conn`` until it closes. Signals
    are the driver's business (Ctrl-C reaches the whole process group): ignored here. Log lines
    go to stderr as the driver's do, at its level."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
    logging.basicConfig(level=log_level, format="texfusion-rt: %(message)s")
    logging.captureWarnings(True)
    logging.getLogger("py.warnings").setLevel(logging.DEBUG if log_level <= logging.DEBUG else logging.ERROR)
    try:
        runner = _Runner(folder, provider, threads, grouped)
    except Exception as exc:
        conn.send(("fatal", _error_line(exc)))
        return
    conn.send(("ready",))
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        result = runner.run(task)
        try:
            conn.send(("done", result))
        except OSError:  # the driver is gone (interrupted mid-job): nobody to report to, quit quietly
            return


class _Local:
    """Jobs run in the driver's process."""

    def __init__(self, model: Model, grouped: bool):
        self.model, self.grouped = model, grouped
        self.slots = [0]
        self._done: list = []

    def submit(self, slot: int, task: list[dict]) -> None:
        self._done.append((slot, ("done", _run_task(self.model, task, self.grouped))))

    def wait(self) -> list:
        out, self._done = self._done, []
        return out

    def replace(self, slot: int) -> None:  # pragma: no cover - the driver cannot die and go on
        raise AssertionError("the driver's own process does not die")

    def label(self, slot: int) -> str:
        return "driver"

    def close(self) -> None:
        pass


class _Pool:
    """Slots that each hold one worker (a process, an actor) with its own loaded model; workers
    are numbered in the order they start, so a replaced one has a new number. Subclasses start,
    await and stop one worker."""

    kind = "worker"

    def _open(self, n: int) -> None:
        self.count = 0
        self.serial: dict[int, int] = {}
        self.slots = list(range(n))
        for slot in self.slots:  # all start loading at once
            self._launch(slot)
        for slot in self.slots:
            self._await_ready(slot)

    def _launch(self, slot: int) -> None:
        self._start(slot)
        self.count += 1
        self.serial[slot] = self.count

    def replace(self, slot: int) -> None:
        """A fresh worker in ``slot`` (whose worker died)."""
        self._stop(slot)
        self._launch(slot)
        self._await_ready(slot)

    def label(self, slot: int) -> str:
        return f"{self.kind} {self.serial[slot]}"

    def _start(self, slot: int) -> None:
        raise NotImplementedError

    def _await_ready(self, slot: int) -> None:
        raise NotImplementedError

    def _stop(self, slot: int) -> None:
        raise NotImplementedError


class _Processes(_Pool):
    """N worker processes (``spawn``), each with its own pipe; a dead one is detected by its
    sentinel (or the pipe closing) and replaced on demand."""

    kind = "process"

    def __init__(self, n: int, folder: str, provider: str | None, threads: int | None, grouped: bool):
        self.ctx = multiprocessing.get_context("spawn")
        self.args = (folder, provider, threads, grouped, logging.getLogger().getEffectiveLevel())
        self.procs: dict[int, Any] = {}
        self.conns: dict[int, Any] = {}
        self.busy: set[int] = set()
        self._open(n)

    def _start(self, slot: int) -> None:
        parent, child = self.ctx.Pipe()
        proc = self.ctx.Process(target=_worker_main, args=(child, *self.args), daemon=True,
                                name=f"texfusion-batch-{slot}")
        # the child starts with the signals blocked (it ignores them once running): a Ctrl-C
        # during its start-up is the driver's alone
        old = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
        try:
            proc.start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)
        child.close()
        self.procs[slot], self.conns[slot] = proc, parent

    def _await_ready(self, slot: int) -> None:
        try:
            msg = self.conns[slot].recv()
        except EOFError:
            raise OutputError(f"batch worker {slot + 1} exited while loading the model "
                              f"(exit code {self.procs[slot].exitcode})") from None
        if msg[0] == "fatal":
            raise TexFusionError(msg[1])

    def submit(self, slot: int, task: list[dict]) -> None:
        self.conns[slot].send(task)
        self.busy.add(slot)

    def wait(self) -> list:
        watch = {}
        for slot in self.busy:
            watch[self.conns[slot]] = slot
            watch[self.procs[slot].sentinel] = slot
        ready = multiprocessing.connection.wait(list(watch))
        out = []
        for slot in dict.fromkeys(watch[r] for r in ready):
            conn, proc = self.conns[slot], self.procs[slot]
            msg = None
            if conn.poll():
                try:
                    msg = conn.recv()
                except (EOFError, OSError):
                    msg = None
            if msg is None:
                proc.join(5)
                code = proc.exitcode
                why = f"signal {-code}" if code is not None and code < 0 else f"exit code {code}"
                msg = ("died", f"worker process died ({why})")
            self.busy.discard(slot)
            out.append((slot, msg))
        return out

    def _stop(self, slot: int) -> None:
        proc, conn = self.procs.pop(slot, None), self.conns.pop(slot, None)
        if conn is not None:
            conn.close()
        if proc is not None:
            if proc.is_alive():
                proc.kill()
            proc.join(5)

    def close(self) -> None:
        for slot in list(self.procs):
            self._stop(slot)


def ray_module():
    """``import ray``, or :class:`ConfigError` saying how to install it."""
    try:
        import ray  # heavy and optional: only a --ray batch loads it
    except ImportError:
        raise ConfigError("--ray needs Ray, which is not installed: pip install 'texfusion-rt[ray]'") from None
    return ray


class _RayActors(_Pool):
    """Ray actors, each a :class:`_Runner`; the mesh bytes go to them, assets come back."""

    kind = "ray actor"

    def __init__(self, address, n_cpu_actors: int, folder: str, provider: str | None,
                 threads: int | None, grouped: bool):
        ray = self.ray = ray_module()
        self.started = False
        if not ray.is_initialized():
            if address in (None, True, ""):
                ray.init(num_cpus=os.cpu_count() or 1, include_dashboard=False, log_to_driver=False,
                         logging_level=logging.WARNING)
            else:
                ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
            self.started = True
        res = ray.cluster_resources()
        if provider == "cuda":
            n = int(res.get("GPU", 0))
            if n < 1:
                raise ConfigError("runtime.provider = cuda, but the Ray cluster has no GPU")
            opts = {"num_gpus": 1, "num_cpus": 1}
        else:
            n = max(1, n_cpu_actors)
            opts = {"num_cpus": max(1, int(res.get("CPU", 1)) // n)}
        threads = threads or (None if provider == "cuda" else opts["num_cpus"])
        self.actor_class = ray.remote(**opts)(_Runner)
        self.args = (folder, provider, threads, grouped)
        self.actors: dict[int, Any] = {}
        self.pending: dict[Any, int] = {}
        self._open(n)

    def _start(self, slot: int) -> None:
        self.actors[slot] = self.actor_class.remote(*self.args)

    def _await_ready(self, slot: int) -> None:
        try:
            self.ray.get(self.actors[slot].ready.remote())
        except self.ray.exceptions.RayActorError as exc:
            raise TexFusionError(f"a Ray actor could not load the model: {_error_line(exc)}") from None

    def submit(self, slot: int, task: list[dict]) -> None:
        self.pending[self.actors[slot].run.remote(task)] = slot

    def wait(self) -> list:
        ready, _ = self.ray.wait(list(self.pending), num_returns=1)
        out = []
        for ref in ready:
            slot = self.pending.pop(ref)
            try:
                out.append((slot, ("done", self.ray.get(ref))))
            except self.ray.exceptions.RayActorError as exc:
                out.append((slot, ("died", f"Ray actor died ({_error_line(exc)[:160]})")))
        return out

    def _stop(self, slot: int) -> None:
        actor = self.actors.pop(slot, None)
        if actor is not None:
            with contextlib.suppress(Exception):  # dead already, most often
                self.ray.kill(actor)

    def close(self) -> None:
        for slot in list(self.actors):
            self._stop(slot)
        if self.started:
            self.ray.shutdown()


def _payload(plan: _Plan, remote: bool) -> dict:
    job = plan.job
    if remote:
        files = {os.path.relpath(f, job.mesh.parent): Path(f).read_bytes() for f in input_files(job.mesh)}
        mesh: Any = {"name": job.mesh.name, "files": files}
    else:
        mesh = str(job.mesh)
    return {"id": job.id, "mesh": mesh, "prompt": job.prompt, "config": plan.config, "seed": job.seed,
            "crash": plan.crash}


class _Log:
    """``OUTDIR/batch.jsonl``, appended one fsynced line at a time."""

    def __init__(self, path: Path):
        self.path = path
        try:
            self.fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666)
        except OSError as exc:
            raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from None

    def write(self, record: JobRecord, run: str) -> None:
        line = json.dumps({"run": run, **record.to_json()}, ensure_ascii=False) + "\n"
        os.write(self.fd, line.encode("utf-8"))
        os.fsync(self.fd)

    def close(self) -> None:
        os.close(self.fd)


def _model_folder(model) -> Path:
    if isinstance(model, Model):
        return Path(model.folder)
    if model is None:
        folder, _ = default_model()
        if folder is None:
            raise ConfigError("no model: pass a model folder (this install has no bundled model)")
        return folder
    return Path(model)


def run_batch(
    jobs,
    out_dir: str | os.PathLike,
    model=None,
    workers: int = 1,
    batch: int = 1,
    ray=None,
    force: bool = False,
    config: TextureConfig | str | os.PathLike | None = None,
    overrides: Iterable = (),
    progress: Callable[[dict], None] | None = None,
) -> list[JobRecord]:
    """Run every job of ``jobs`` (a jobs file path, or :class:`Job` s from :func:`read_jobs`) into
    ``out_dir``; the module doc says where the files go, when a job is skipped and where it runs.

    model : a model folder, a loaded :class:`~texfusion_rt.models.Model` (used as is with
    ``workers=1``), or None for the default model. workers : processes (or Ray actors) running
    jobs. batch : jobs per lockstep group (1: each job alone). ray : None, True (a local
    cluster) or a cluster address. force : redo every job. config : the batch's base config (a
    :class:`TextureConfig` or a TOML path), overrides : ``--set`` items over it; each job's own
    settings apply on top. progress : called with ``{"event": "start", "total", "skipped"}``,
    then ``{"event": "job", "record": JobRecord, "done", "failed", "skipped", "total",
    "running"}`` after every attempt.

    Returns the last record of each job, in the jobs' order. Raises :class:`JobsError` for bad
    jobs, :class:`OutputError` when ``out_dir`` cannot be written (or another batch writes it),
    :class:`KeyboardInterrupt` as it came."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"--workers {workers!r}: expected a positive integer")
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ConfigError(f"--batch {batch!r}: expected a positive integer")
    if isinstance(config, TextureConfig):
        base = apply_settings(config, overrides)
    else:
        base = load_config(config, list(overrides))
    jobs_file = None
    if isinstance(jobs, (str, os.PathLike)):
        jobs_file = Path(jobs)
        jobs = read_jobs(jobs_file, base)
    jobs = list(jobs)
    if ray is not None and ray is not False:
        ray_module()  # before any work: say how to install it
    folder = _model_folder(model)
    manifest = model.manifest if isinstance(model, Model) else read_manifest(folder)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise OutputError(f"cannot write into {out}: it is a file, not a folder")

    # every job's config, resume key and outputs, before anything is written
    problems, plans = [], []
    model_files = [str(f) for f in sorted(folder.iterdir()) if f.is_file()]
    for job in jobs:
        try:
            cfg = job_config(job, base)
        except ConfigError as exc:
            problems.append(f"{job.where or job.id}: {exc}")
            continue
        effective = effective_config(cfg, manifest)
        stem = out / job.id / job.id
        try:
            refuse_inputs(output_files(stem, cfg), [*input_files(job.mesh), *model_files,
                                                    *([str(jobs_file)] if jobs_file else [])])
            key = _resume_key(job, effective, manifest.sha256)
        except OutputError as exc:
            problems.append(f"{job.where or job.id}: {exc}")
            continue
        except OSError as exc:
            problems.append(f"{job.where or job.id}: cannot read mesh {job.mesh}: {exc.strerror or exc}")
            continue
        plans.append(_Plan(job=job, config=cfg, key=key, stem=stem, group=lockstep.group_key(effective)))
    if problems:
        raise JobsError(problems)
    if jobs_file is not None and (out / LOG_NAME).exists() and jobs_file.exists() \
            and os.path.samefile(jobs_file, out / LOG_NAME):
        raise OutputError(f"cannot write {out / LOG_NAME}: it is the jobs file, which is only ever read")

    out.mkdir(parents=True, exist_ok=True)
    if not os.access(out, os.W_OK | os.X_OK):
        raise OutputError(f"cannot write into {out}: the folder is not writable")
    run = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    final: dict[str, JobRecord] = {}
    counts = {"done": 0, "failed": 0, "skipped": 0}
    crash_id = os.environ.get(CRASH_HOOK_ENV)
    with output_lock(out / LOCK_STEM, wait=False):
        journal = _Log(out / LOG_NAME)
        try:
            todo = deque()
            skipped = []
            for plan in plans:
                if not force and _finished(plan.stem, plan.key, base.runtime.provider):
                    rec = JobRecord(id=plan.job.id, status="skipped", attempt=0, mesh=str(plan.job.mesh),
                                    prompt=plan.job.prompt, seed=plan.job.seed,
                                    outputs=_written(plan.stem, out))
                    skipped.append(rec)
                else:
                    todo.append(plan)
            if progress:
                progress({"event": "start", "total": len(plans), "skipped": len(skipped)})
            for rec in skipped:
                journal.write(rec, run)
                final[rec.id] = rec
                counts["skipped"] += 1
                if progress:
                    progress({"event": "job", "record": rec, **counts, "total": len(plans), "running": 0})
            if todo:
                _drive(todo, out, folder, model, base, workers, batch, ray, crash_id, journal, run, final,
                       counts, len(plans), progress)
        finally:
            journal.close()
    return [final[p.job.id] for p in plans if p.job.id in final]


def _written(stem: Path, out: Path) -> list[str]:
    try:
        report = json.loads(stem.with_name(stem.name + ".json").read_text(encoding="utf-8"))
        return [str((stem.parent / n).relative_to(out)) for n in report.get("outputs", [])]
    except (OSError, ValueError, AttributeError):
        return []


def _drive(todo: deque, out: Path, folder: Path, model, base: TextureConfig, workers: int, batch: int,
           ray, crash_id: str | None, journal: _Log, run: str, final: dict, counts: dict, total: int,
           progress) -> None:
    """Hand out the pending jobs to the backend's slots, save what comes back, retry the jobs of
    a slot that died (once), until none is left."""
    rt = base.runtime
    grouped = batch > 1
    isolated = workers > 1 or (ray is not None and ray is not False)
    if ray is not None and ray is not False:
        backend: Any = _RayActors(ray, workers, str(folder), rt.provider, rt.threads, grouped)
    elif workers > 1:
        threads = rt.threads or max(1, (os.cpu_count() or 1) // workers)
        backend = _Processes(min(workers, len(todo)), str(folder), rt.provider, threads, grouped)
    else:
        mdl = model if isinstance(model, Model) else load_model(folder, provider=rt.provider,
                                                                 threads=rt.threads, verify_checksums=False)
        backend = _Local(mdl, grouped)
    if crash_id and isolated:
        for plan in todo:
            plan.crash = plan.job.id == crash_id
    free = list(backend.slots)
    running: dict[int, list[_Plan]] = {}
    remote = isinstance(backend, _RayActors)
    try:
        while todo or running:
            while todo and free:
                first = todo.popleft()
                group = [first]
                if grouped:
                    for plan in list(todo):
                        if len(group) >= batch:
                            break
                        if plan.group == first.group:
                            group.append(plan)
                            todo.remove(plan)
                now = time.perf_counter()
                payloads = []
                for plan in list(group):
                    plan.t_handed = now
                    try:
                        payloads.append(_payload(plan, remote))
                    except OSError as exc:  # the mesh went away since the batch started
                        group.remove(plan)
                        rec = JobRecord(id=plan.job.id, status="failed", attempt=plan.attempt,
                                        error=f"cannot read {plan.job.mesh}: {exc.strerror or exc}",
                                        mesh=str(plan.job.mesh), prompt=plan.job.prompt, seed=plan.job.seed)
                        _record(rec, journal, run, final, counts, total, running, progress, final_=True)
                if not group:
                    continue
                slot = free.pop(0)
                running[slot] = group
                backend.submit(slot, payloads)
            for slot, msg in backend.wait():
                group = running.pop(slot)
                label = backend.label(slot)
                if msg[0] == "died":
                    backend.replace(slot)
                    for plan in reversed(group):
                        retry = plan.attempt < MAX_ATTEMPTS
                        rec = JobRecord(id=plan.job.id, status="failed", attempt=plan.attempt, error=msg[1],
                                        retry=retry, mesh=str(plan.job.mesh), prompt=plan.job.prompt,
                                        seed=plan.job.seed, worker=label,
                                        timings_s={"wall": round(time.perf_counter() - plan.t_handed, 3)})
                        _record(rec, journal, run, final, counts, total, running, progress, final_=not retry)
                        if retry:
                            plan.attempt += 1
                            plan.crash = False
                            todo.appendleft(plan)
                else:
                    for plan, outcome in zip(group, msg[1]):
                        rec = _finish(plan, outcome, out, remote, label)
                        _record(rec, journal, run, final, counts, total, running, progress, final_=True)
                free.append(slot)
    finally:
        backend.close()


def _finish(plan: _Plan, outcome: tuple, out: Path, remote: bool, label: str) -> JobRecord:
    """Save a job's asset (or note its failure) and make its record."""
    job = plan.job
    rec = JobRecord(id=job.id, status="failed", attempt=plan.attempt, mesh=str(job.mesh), prompt=job.prompt,
                    seed=job.seed, worker=label)
    if outcome[0] != "ok":
        rec.error = outcome[1]
        if outcome[2]:
            log.debug("job %s failed:\n%s", job.id, outcome[2])
    else:
        asset: TexturedAsset = outcome[1]
        if remote:  # the actor read a copy: name the driver's file, and protect it from the save
            asset.mesh = dataclasses.replace(asset.mesh, source=os.path.abspath(job.mesh),
                                             source_files=input_files(job.mesh))
            asset.report["mesh"]["source"] = os.path.abspath(job.mesh)
        asset.report["mesh"]["sha256"] = plan.key["mesh_sha256"]
        asset.report["mesh"]["files_sha256"] = plan.key["mesh_files_sha256"]
        texture_s = asset.report.get("timings_s", {}).get("total", outcome[2])
        t0 = time.perf_counter()
        try:
            written = asset.save(plan.stem, plan.config)
        except TexFusionError as exc:
            rec.error = _error_line(exc)
        else:
            rec.status = "ok"
            rec.outputs = [str(p.relative_to(out)) for p in written]
        rec.timings_s = {"texture": texture_s, "save": round(time.perf_counter() - t0, 3)}
    rec.timings_s["wall"] = round(time.perf_counter() - plan.t_handed, 3)
    return rec


def _record(rec: JobRecord, journal: _Log, run: str, final: dict, counts: dict, total: int, running: dict,
            progress, final_: bool) -> None:
    journal.write(rec, run)
    if final_:
        final[rec.id] = rec
        counts["done" if rec.status == "ok" else "failed"] += 1
    if rec.status == "failed" and progress is None:
        log.warning("job %s%s: %s", rec.id, " (retrying)" if rec.retry else " failed", rec.error)
    if progress:
        progress({"event": "job", "record": rec, **counts, "total": total,
                  "running": sum(len(g) for g in running.values())})
