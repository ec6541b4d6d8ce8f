"""``texfusion-rt batch JOBS -o OUTDIR``: many jobs, resumable, failures isolated."""

from __future__ import annotations

import argparse
import sys
import time

from texfusion_rt.batch import JobsError, run_batch
from texfusion_rt.cli.texture_cmd import Setting, model_folder, positive_int

EXIT_SOME_FAILED = 3

DESCRIPTION = """\
Texture every job of JOBS (TSV, CSV or JSONL; columns mesh and prompt, optional id, seed, preset,
negative_prompt and set) into OUTDIR/<id>/<id>.glb, .obj/.mtl/.png, .views.png, .preview.png and
.json, each job's files written all at once, the report last. Mesh paths are relative to JOBS.
A job whose report records the same mesh bytes, prompt, seed, effective config and model is
skipped (--force redoes it). Every attempt is a line of OUTDIR/batch.jsonl. Settings: defaults,
--config, --set, then each job's preset, negative_prompt and set."""
EPILOG = """\
exit status: 0 every job done (or skipped), 3 some jobs failed (the others are done),
2 a bad JOBS file or option (every bad row listed, nothing run), 130 SIGINT, 143 SIGTERM
(finished jobs stay; a rerun does the rest).

example JOBS (TSV):
  mesh\tprompt\tseed\tset
  bunny.ply\ta red bunny\t0\trounds.steps=20
  chair.glb\ta leather armchair\t1\t"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("batch", help="texture many meshes from a jobs file (resumable)",
                       description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("jobs", metavar="JOBS", help="jobs file: .tsv, .csv or .jsonl")
    p.add_argument("-o", "--output", required=True, metavar="OUTDIR", help="output folder (created if missing)")
    p.add_argument("-m", "--model", help="model folder (default: $TEXFUSION_MODEL, else the bundled model)")
    p.add_argument("--workers", type=positive_int, default=1, metavar="N",
                   help="worker processes, each loading the model once and splitting the cores (default 1: "
                        "jobs run in this process); with --ray, actors on a CPU cluster")
    p.add_argument("--batch", type=positive_int, default=1, metavar="K",
                   help="run up to K jobs with the same steps and guidance in lockstep (one UNet call "
                        "carries a view of each; default 1)")
    p.add_argument("--ray", nargs="?", const=True, default=None, metavar="ADDRESS",
                   help="run on Ray actors: a local cluster, or join ADDRESS (pip install 'texfusion-rt[ray]')")
    p.add_argument("--force", action="store_true", help="redo every job, finished or not")
    p.add_argument("--config", help="TOML settings file for every job (sections as for texture)")
    p.add_argument("--set", action=Setting, metavar="KEY=VALUE",
                   help="override one setting for every job, e.g. --set rounds.steps=20 (repeatable)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress and no summary table (a failed job still gets its line)")
    p.set_defaults(func=run)


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    if seconds < 60:
        return f"{seconds}s"
    if seconds < 3600:
        return f"{seconds // 60}m{seconds % 60:02d}s"
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"


class BatchProgress:
    """One bar over the jobs on a terminal (done / failed / skipped, ETA), a log line per job
    otherwise, nothing when quiet."""

    def __init__(self, quiet: bool, stream=None):
        self.quiet = quiet
        self.stream = sys.stderr if stream is None else stream
        self.tty = self.stream.isatty()
        self.t0 = time.perf_counter()
        self.total = 0
        self.skipped0 = 0

    def __call__(self, ev: dict) -> None:
        if self.quiet:  # failures are warnings: shown all the same
            rec = ev.get("record")
            if rec is not None and rec.status == "failed":
                self._line(f"{rec.id}: {'retrying: ' if rec.retry else 'failed: '}{rec.error}")
            return
        if ev["event"] == "start":
            self.total, self.skipped0 = ev["total"], ev["skipped"]
            self.t0 = time.perf_counter()
            if not self.tty:
                self._line(f"{ev['total']} jobs, {ev['skipped']} already done")
            else:
                self._bar(0, 0, 0, 0)
            return
        rec = ev["record"]
        if self.tty:
            self._bar(ev["done"], ev["failed"], ev["skipped"], ev["running"])
            if rec.status == "failed":
                self._line(f"{rec.id}: {'retrying: ' if rec.retry else 'failed: '}{rec.error}")
                self._bar(ev["done"], ev["failed"], ev["skipped"], ev["running"])
        elif rec.status != "skipped":
            n = ev["done"] + ev["failed"] + ev["skipped"]
            what = "ok" if rec.status == "ok" else ("retrying: " if rec.retry else "failed: ") + str(rec.error)
            self._line(f"[{n}/{self.total}] {rec.id} {what} ({rec.timings_s.get('wall', 0):.1f} s){self._eta(ev)}")

    def _eta(self, ev: dict) -> str:
        worked = ev["done"] + ev["failed"]
        left = self.total - worked - ev["skipped"]
        if not worked or not left:
            return ""
        return f", ETA {_duration((time.perf_counter() - self.t0) / worked * left)}"

    def _bar(self, done: int, failed: int, skipped: int, running: int) -> None:
        width = 24
        n = done + failed + skipped
        fill = int(width * n / self.total) if self.total else width
        text = (f"batch [{'#' * fill}{'-' * (width - fill)}] {n}/{self.total}  ok {done}  failed {failed}  "
                f"skipped {skipped}  running {running}"
                f"{self._eta({'done': done, 'failed': failed, 'skipped': skipped})}")
        self.stream.write("\r\x1b[2K" + text)
        self.stream.flush()

    def _line(self, text: str) -> None:
        self.stream.write(("\r\x1b[2K" if self.tty else "") + "texfusion-rt: " + text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty and not self.quiet:
            self.stream.write("\r\x1b[2K")
            self.stream.flush()


def summary(records, out_dir) -> str:
    """The table printed at the end: one row per job (status, attempts, seconds, error)."""
    idw = max([len(r.id) for r in records] + [2])
    rows = [f"{'id':<{idw}}  {'status':<7}  {'attempt':>7}  {'seconds':>8}  error"]
    for r in records:
        secs = r.timings_s.get("wall")
        rows.append(f"{r.id:<{idw}}  {r.status:<7}  {r.attempt:>7}  "
                    f"{'' if secs is None else f'{secs:.1f}':>8}  {r.error or ''}".rstrip())
    n = {s: sum(r.status == s for r in records) for s in ("ok", "failed", "skipped")}
    rows.append(f"{len(records)} jobs: {n['ok']} done, {n['failed']} failed, {n['skipped']} skipped; "
                f"outputs in {out_dir}, log {out_dir}/batch.jsonl")
    return "\n".join(rows)


def run(args: argparse.Namespace) -> int:
    model = model_folder(args.model)
    progress = BatchProgress(args.quiet)
    try:
        records = run_batch(args.jobs, args.output, model=model, workers=args.workers, batch=args.batch,
                            ray=args.ray, force=args.force, config=args.config,
                            overrides=getattr(args, "settings", None) or [], progress=progress)
    except JobsError as exc:
        for line in exc.problems:
            sys.stderr.write(f"texfusion-rt: error: {line}\n")
        return 2
    finally:
        progress.close()
    if not args.quiet:
        print(summary(records, args.output))
    return EXIT_SOME_FAILED if any(r.status == "failed" for r in records) else 0
