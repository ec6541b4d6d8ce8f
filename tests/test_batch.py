"""``texfusion-rt batch``: jobs files, resume, isolated failures, worker processes, lockstep groups,
Ray actors (with one killed mid-job), signals, and the exit statuses."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from conftest import FAST, MODEL, shared_mesh_path
from texfusion_rt.batch import CRASH_HOOK_ENV, JobsError, read_jobs, run_batch
from texfusion_rt.cli.main import main

SMALL = [*FAST, "bake.texture_size=64"]
SETS = [x for s in SMALL for x in ("--set", s)]


def _outputs(out: Path) -> dict[str, bytes]:
    """Every written file but the reports (their timings differ run to run) and the log."""
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file() and p.suffix != ".json" and p.name != "batch.jsonl"}


def _log(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "batch.jsonl").read_text().splitlines()]


def _no_partial_set(out: Path) -> None:
    """Every job folder holds a whole result (its report and every file the report lists, with
    the recorded sha256) or does not exist; no temporary or lock file anywhere."""
    from texfusion_rt.outputs import sha256_file

    for p in out.rglob("*"):
        assert ".tmp" not in p.name and not p.name.endswith(".lock"), p
    for folder in (p for p in out.iterdir() if p.is_dir()):
        report = json.loads((folder / f"{folder.name}.json").read_text())
        assert sorted(report["outputs"]) == sorted(p.name for p in folder.iterdir())
        for name, digest in report["sha256"].items():
            assert sha256_file(folder / name) == digest


def _broken_mesh(folder: Path) -> Path:
    path = folder / "broken.ply"
    path.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1 2\n")
    return path


@pytest.fixture(scope="module")
def four_jobs(tmp_path_factory) -> Path:
    """suzanne (PLY), Duck (GLB), fuze (OBJ + MTL + JPEG) and a broken PLY beside the jobs file."""
    folder = tmp_path_factory.mktemp("jobs")
    _broken_mesh(folder)
    rows = [("suzanne", shared_mesh_path("suzanne.ply"), "a red monkey", 0),
            ("duck", shared_mesh_path("Duck.glb"), "a yellow duck", 1),
            ("broken", "broken.ply", "a broken thing", 0),
            ("fuze", shared_mesh_path("fuze.obj"), "a green bottle", 2)]
    path = folder / "jobs.tsv"
    path.write_text("id\tmesh\tprompt\tseed\n" + "".join(f"{i}\t{m}\t{p}\t{s}\n" for i, m, p, s in rows))
    return path


@pytest.fixture(scope="module")
def baseline(four_jobs, tmp_path_factory) -> Path:
    """The four jobs run by ``--workers 1`` (in the driver): the bytes the other ways must give."""
    out = tmp_path_factory.mktemp("baseline") / "out"
    rc = main(["batch", str(four_jobs), "-o", str(out), "-m", str(MODEL), "-q", *SETS])
    assert rc == 3
    return out


# ----------------------------------------------------------------------------- jobs files


def test_tsv_csv_and_jsonl_give_the_same_jobs_with_paths_relative_to_the_file(tmp_path):
    (tmp_path / "m").mkdir()
    box = tmp_path / "m" / "box.glb"
    box.write_bytes(shared_mesh_path("BoxTextured.glb").read_bytes())
    (tmp_path / "jobs.tsv").write_text(
        "mesh\tprompt\tseed\tpreset\tnegative_prompt\tset\n"
        "m/box.glb\ta red box\t3\thuman\tblurry\trounds.steps=10;bake.texture_size=256\n"
        "m/box.glb\ta red box\t\t\t\t\n")
    (tmp_path / "jobs.csv").write_text(
        "mesh,prompt,seed,preset,negative_prompt,set\n"
        'm/box.glb,"a red box",3,human,blurry,"rounds.steps=10;bake.texture_size=256"\n'
        "m/box.glb,a red box,,,,\n")
    (tmp_path / "jobs.jsonl").write_text(
        json.dumps({"mesh": "m/box.glb", "prompt": "a red box", "seed": 3, "preset": "human",
                    "negative_prompt": "blurry", "set": {"rounds": {"steps": 10}, "bake.texture_size": 256}})
        + "\n\n" + json.dumps({"mesh": "m/box.glb", "prompt": "a red box"}) + "\n")
    from texfusion_rt.batch import job_config

    seen = []
    for name in ("jobs.tsv", "jobs.csv", "jobs.jsonl"):
        jobs = read_jobs(tmp_path / name)
        assert [j.id for j in jobs] == ["box-a-red-box", "box-a-red-box-2"]
        assert all(j.mesh == box.resolve() for j in jobs)
        assert [j.seed for j in jobs] == [3, 0]
        cfg = job_config(jobs[0])
        assert (cfg.rounds.steps, cfg.bake.texture_size, cfg.rounds.preset, cfg.guidance.negative_prompt) == \
            (10, 256, "human", "blurry")
        seen.append([(j.id, j.prompt, j.seed, job_config(j)) for j in jobs])
    assert seen[0] == seen[1] == seen[2]


def test_every_bad_row_is_reported_at_once_and_nothing_runs(tmp_path, capsys):
    (tmp_path / "ok.ply").write_bytes(shared_mesh_path("suzanne.ply").read_bytes())
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / "jobs.tsv").write_text(
        "id\tmesh\tprompt\tseed\tset\n"
        "a\tok.ply\tfine\t0\t\n"          # 2: fine
        "b\tmissing.ply\tx\t0\t\n"        # 3: mesh not found
        "c\tok.ply\t\t0\t\n"              # 4: empty prompt
        "d\tok.ply\tx\t-1\t\n"            # 5: bad seed
        "e\tok.ply\tx\t0\trounds.stepz=3\n"   # 6: unknown setting
        "a\tok.ply\tx\t0\t\n"             # 7: duplicate id
        "f\tnotes.txt\tx\t0\t\n"          # 8: not a mesh format
        "g\tok.ply\tx\t0\truntime.threads=2\n"  # 9: runtime settings are the batch's
        "h/i\tok.ply\tx\t0\t\n")          # 10: id that is not a file name
    out = tmp_path / "out"
    rc = main(["batch", str(tmp_path / "jobs.tsv"), "-o", str(out), "-m", str(MODEL)])
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert rc == 2 and "Traceback" not in err
    assert [ln.split(": ")[2].split(":")[1] for ln in lines] == [str(n) for n in range(3, 11)], err
    assert all(ln.startswith("texfusion-rt: error: jobs.tsv:") for ln in lines)
    for what in ("not found", "prompt is empty", "seed", "rounds.stepz", "already used at jobs.tsv:2",
                 "unknown mesh format", "runtime settings apply to the whole batch", "id 'h/i'"):
        assert what in err, what
    assert not out.exists()


@pytest.mark.parametrize("text, what", [
    ("prompt\nx\n", "jobs.csv:1: missing column 'mesh'"),
    ("mesh,prompt\n", "jobs.csv: no jobs"),
    ("mesh,prompt\na.ply,x,extra\n", "jobs.csv:2: 3 fields, but the header names 2"),
])
def test_a_bad_header_or_shape_is_named(tmp_path, text, what):
    (tmp_path / "jobs.csv").write_text(text)
    with pytest.raises(JobsError) as exc:
        read_jobs(tmp_path / "jobs.csv")
    assert what in str(exc.value)


def test_jsonl_rows_that_are_not_objects_or_not_json_are_named(tmp_path):
    (tmp_path / "jobs.jsonl").write_text('{"mesh": "a.ply", "prompt": 3}\n[1]\n{nope\n')
    with pytest.raises(JobsError) as exc:
        read_jobs(tmp_path / "jobs.jsonl")
    text = str(exc.value)
    assert "jobs.jsonl:1: mesh 'a.ply' not found" in text and "jobs.jsonl:1: prompt must be text" in text
    assert "jobs.jsonl:2: expected a JSON object" in text and "jobs.jsonl:3: not valid JSON" in text


def test_ray_without_ray_installed_says_how_to_install_it(four_jobs, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    out = tmp_path / "out"
    rc = main(["batch", str(four_jobs), "-o", str(out), "-m", str(MODEL), "--ray", *SETS])
    err = capsys.readouterr().err
    assert rc == 2 and "pip install 'texfusion-rt[ray]'" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and not out.exists()


# ----------------------------------------------------------------------------- running


def test_a_failed_job_is_recorded_and_the_others_finish_with_exit_3(baseline):
    assert sorted(p.name for p in baseline.iterdir()) == ["batch.jsonl", "duck", "fuze", "suzanne"]
    _no_partial_set(baseline)
    log = {r["id"]: r for r in _log(baseline)}
    assert log["broken"]["status"] == "failed" and "broken.ply" in log["broken"]["error"]
    assert all(log[i]["status"] == "ok" and log[i]["attempt"] == 1 for i in ("suzanne", "duck", "fuze"))
    assert log["fuze"]["outputs"][-1] == "fuze/fuze.json"
    report = json.loads((baseline / "fuze" / "fuze.json").read_text())
    from texfusion_rt.outputs import sha256_file

    assert report["mesh"]["sha256"] == sha256_file(shared_mesh_path("fuze.obj"))
    assert set(report["mesh"]["files_sha256"]) == {"fuze.obj.mtl", "fuze uv.jpg"}


def test_rerunning_a_finished_batch_skips_every_done_job_and_rewrites_nothing(baseline, four_jobs):
    before = {p: p.stat().st_mtime_ns for p in baseline.rglob("*") if p.suffix != ".jsonl"}
    n = len(_log(baseline))
    t0 = time.perf_counter()
    records = run_batch(four_jobs, baseline, model=MODEL, overrides=SMALL)
    assert time.perf_counter() - t0 < 30
    # the broken mesh is tried again (and fails again); the others are skipped
    assert {r.id: r.status for r in records} == {"suzanne": "skipped", "duck": "skipped", "broken": "failed",
                                                  "fuze": "skipped"}
    assert {p: p.stat().st_mtime_ns for p in baseline.rglob("*") if p.suffix != ".jsonl"} == before
    assert len(_log(baseline)) == n + 4


def test_lockstep_groups_of_two_give_the_same_bytes_as_single_jobs(baseline, four_jobs, tmp_path):
    out = tmp_path / "out"
    records = run_batch(four_jobs, out, model=MODEL, batch=2, overrides=SMALL)
    assert [r.status for r in records] == ["ok", "ok", "failed", "ok"]
    assert _outputs(out) == _outputs(baseline)


def test_two_worker_processes_give_the_same_bytes_as_one_and_a_dead_one_is_replaced_and_its_job_retried(
        baseline, four_jobs, tmp_path, monkeypatch):
    monkeypatch.setenv(CRASH_HOOK_ENV, "duck")  # the worker running duck's first attempt exits mid-job
    out = tmp_path / "out"
    records = run_batch(four_jobs, out, model=MODEL, workers=2, overrides=SMALL)
    assert [(r.id, r.status, r.attempt) for r in records] == [
        ("suzanne", "ok", 1), ("duck", "ok", 2), ("broken", "failed", 1), ("fuze", "ok", 1)]
    duck = [r for r in _log(out) if r["id"] == "duck"]
    assert [(r["status"], r["attempt"], r["retry"]) for r in duck] == [("failed", 1, True), ("ok", 2, False)]
    assert "worker process died (exit code 70)" in duck[0]["error"]
    assert {r.worker for r in records} <= {"process 1", "process 2", "process 3"}
    assert _outputs(out) == _outputs(baseline)
    _no_partial_set(out)


def test_ray_actor_killed_mid_job_is_replaced_and_the_batch_matches_a_local_run(
        baseline, four_jobs, tmp_path, monkeypatch):
    """A local Ray cluster on 2 CPUs, 2 actors; the actor running duck's first attempt exits
    mid-job; its job is retried on a new actor. Mesh bytes travel to the actors."""
    if os.environ.get("CI"):  # CI installs the ray extra: there this test must run
        import ray
    else:
        ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'texfusion-rt[ray]')")
    monkeypatch.setenv(CRASH_HOOK_ENV, "duck")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        out = tmp_path / "out"
        records = run_batch(four_jobs, out, model=MODEL, workers=2, ray=True, overrides=SMALL)
    finally:
        ray.shutdown()
    assert [(r.id, r.status, r.attempt) for r in records] == [
        ("suzanne", "ok", 1), ("duck", "ok", 2), ("broken", "failed", 1), ("fuze", "ok", 1)]
    duck = [r for r in _log(out) if r["id"] == "duck"]
    assert [(r["status"], r["attempt"]) for r in duck] == [("failed", 1), ("ok", 2)]
    assert "Ray actor died" in duck[0]["error"]
    assert all(r.worker.startswith("ray actor") for r in records)
    assert _outputs(out) == _outputs(baseline)
    _no_partial_set(out)
    # the actor read a copy; the report names the driver's file, as the local run's report does
    report = json.loads((out / "fuze" / "fuze.json").read_text())
    local = json.loads((baseline / "fuze" / "fuze.json").read_text())
    assert report["mesh"]["source"] == local["mesh"]["source"] == os.path.abspath(shared_mesh_path("fuze.obj"))


# ----------------------------------------------------------------------------- resume keys


def _cube(path: Path) -> Path:
    v = [(x, y, z) for x in (0, 1) for y in (0, 1) for z in (0, 1)]
    f = [(1, 3, 4), (1, 4, 2), (5, 6, 8), (5, 8, 7), (1, 2, 6), (1, 6, 5), (3, 7, 8), (3, 8, 4), (1, 5, 7),
         (1, 7, 3), (2, 4, 8), (2, 8, 6)]
    path.write_text("".join(f"v {a} {b} {c}\n" for a, b, c in v) + "".join(f"f {a} {b} {c}\n" for a, b, c in f))
    return path


def test_resume_redoes_exactly_the_jobs_whose_prompt_seed_settings_or_mesh_bytes_changed(tmp_path):
    for name in "abcde":
        _cube(tmp_path / f"{name}.obj")
    jobs = tmp_path / "jobs.jsonl"

    def write(rows):
        jobs.write_text("".join(json.dumps(r) + "\n" for r in rows))

    rows = [{"id": n, "mesh": f"{n}.obj", "prompt": "a red cube"} for n in "abcde"]
    write(rows)
    out = tmp_path / "out"
    fast = [*SMALL, "output.views=false", "output.preview=false", "bake.texture_size=32"]
    assert [r.status for r in run_batch(jobs, out, model=MODEL, overrides=fast)] == ["ok"] * 5
    rows[0]["prompt"] = "a blue cube"
    rows[1]["seed"] = 7
    rows[2]["set"] = ["colorfield.iterations=4"]
    with open(tmp_path / "d.obj", "a") as fh:
        fh.write("# the same cube, other bytes\n")
    write(rows)
    records = run_batch(jobs, out, model=MODEL, overrides=fast)
    assert {r.id: r.status for r in records} == {"a": "ok", "b": "ok", "c": "ok", "d": "ok", "e": "skipped"}
    assert json.loads((out / "b" / "b.json").read_text())["seed"] == 7
    # a damaged output is redone; force redoes a finished job
    (out / "e" / "e.png").write_bytes(b"not a png")
    records = run_batch(jobs, out, model=MODEL, overrides=fast)
    assert {r.id: r.status for r in records} == {"a": "skipped", "b": "skipped", "c": "skipped", "d": "skipped",
                                                  "e": "ok"}
    assert [r.status for r in run_batch(read_jobs(jobs)[:1], out, model=MODEL, overrides=fast)] == ["skipped"]
    assert [r.status for r in run_batch(read_jobs(jobs)[:1], out, model=MODEL, overrides=fast,
                                        force=True)] == ["ok"]
    _no_partial_set(out)


# ----------------------------------------------------------------------------- signals

SIGNAL_IN_SAVE = textwrap.dedent("""
    import os, signal, sys
    import texfusion_rt.preview as preview
    from texfusion_rt.cli.main import main

    real = preview.render_turntable
    calls = []

    def render(*a, **k):  # the signal arrives while the second job's files are half written
        calls.append(1)
        if len(calls) == 2:
            os.kill(os.getpid(), signal.SIGTERM)
        return real(*a, **k)

    preview.render_turntable = render
    sys.exit(main(sys.argv[1:]))
""")


def _boxes(folder: Path, n: int) -> Path:
    box = shared_mesh_path("BoxTextured.glb")
    path = folder / "jobs.tsv"
    path.write_text("id\tmesh\tprompt\tseed\n" + "".join(f"box{s}\t{box}\ta red box\t{s}\n" for s in range(n)))
    return path


def test_sigterm_during_a_save_leaves_no_partial_set_and_a_rerun_finishes_the_rest(tmp_path):
    jobs = _boxes(tmp_path, 2)
    out = tmp_path / "out"
    args = ["batch", str(jobs), "-o", str(out), "-m", str(MODEL), *SETS]
    r = subprocess.run([sys.executable, "-c", SIGNAL_IN_SAVE, *args], capture_output=True, text=True, timeout=600)
    assert r.returncode == 143, r.stderr
    assert "Traceback" not in r.stderr and "stopped by SIGTERM" in r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["batch.jsonl", "box0"]
    _no_partial_set(out)
    assert [(x["id"], x["status"]) for x in _log(out)] == [("box0", "ok")]
    r = subprocess.run([sys.executable, "-m", "texfusion_rt.cli.main", *args], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    assert [(x["id"], x["status"]) for x in _log(out)][1:] == [("box0", "skipped"), ("box1", "ok")]
    _no_partial_set(out)


def test_ctrl_c_half_way_through_worker_processes_exits_130_and_a_rerun_finishes(tmp_path):
    jobs = _boxes(tmp_path, 3)
    out = tmp_path / "out"
    args = ["batch", str(jobs), "-o", str(out), "-m", str(MODEL), "--workers", "2", *SETS]
    # its own session: Ctrl-C reaches the whole process group, the workers too
    proc = subprocess.Popen([sys.executable, "-m", "texfusion_rt.cli.main", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        for line in proc.stderr:
            if "] box" in line and " ok " in line:  # the first job is done
                break
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted" in err
    _no_partial_set(out)
    done = [x["id"] for x in _log(out) if x["status"] == "ok"]
    assert 1 <= len(done) <= 3
    r = subprocess.run([sys.executable, "-m", "texfusion_rt.cli.main", *args], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["batch.jsonl", "box0", "box1", "box2"]
    _no_partial_set(out)


# ----------------------------------------------------------------------------- progress


class _Stream:
    def __init__(self, tty: bool):
        self.tty, self.text = tty, ""

    def isatty(self) -> bool:
        return self.tty

    def write(self, s: str) -> None:
        self.text += s

    def flush(self) -> None:
        pass


def _events():
    from texfusion_rt.batch import JobRecord

    yield {"event": "start", "total": 3, "skipped": 1}
    yield {"event": "job", "record": JobRecord(id="a", status="skipped", attempt=0), "done": 0, "failed": 0,
           "skipped": 1, "total": 3, "running": 0}
    yield {"event": "job", "record": JobRecord(id="b", status="ok", timings_s={"wall": 2.0}), "done": 1,
           "failed": 0, "skipped": 1, "total": 3, "running": 1}
    yield {"event": "job", "record": JobRecord(id="c", status="failed", error="c.ply: no faces",
                                                timings_s={"wall": 1.0}), "done": 1, "failed": 1, "skipped": 1,
           "total": 3, "running": 0}


@pytest.mark.parametrize("tty", [True, False])
def test_progress_is_a_bar_on_a_terminal_and_lines_otherwise_and_quiet_shows_only_failures(tty):
    from texfusion_rt.cli.batch_cmd import BatchProgress, summary

    stream = _Stream(tty)
    progress = BatchProgress(False, stream)
    for ev in _events():
        progress(ev)
    progress.close()
    if tty:
        assert "batch [" in stream.text and "ok 1  failed 1  skipped 1" in stream.text
    else:
        lines = stream.text.splitlines()
        assert lines[0] == "texfusion-rt: 3 jobs, 1 already done"
        assert lines[1].startswith("texfusion-rt: [2/3] b ok (2.0 s), ETA")
        assert lines[2] == "texfusion-rt: [3/3] c failed: c.ply: no faces (1.0 s)"
    assert "c: failed: c.ply: no faces" in stream.text or "c failed: c.ply" in stream.text
    quiet = _Stream(tty)
    progress = BatchProgress(True, quiet)
    for ev in _events():
        progress(ev)
    assert quiet.text.strip().splitlines()[-1].endswith("texfusion-rt: c: failed: c.ply: no faces")
    table = summary([ev["record"] for ev in _events() if "record" in ev], "out")
    assert table.splitlines()[-1] == "3 jobs: 1 done, 1 failed, 1 skipped; outputs in out, log out/batch.jsonl"
