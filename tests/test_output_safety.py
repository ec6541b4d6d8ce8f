"""What a failed, interrupted or concurrent write leaves: the previous result untouched until a new
one is complete, no temporary file, OUT.json renamed last with every other file's sha256, SIGINT /
SIGTERM / SIGHUP handled as Ctrl-C, and an advisory lock beside OUT."""

from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import FAST, MODEL, shared_mesh_path

SMALL = [*FAST, "bake.texture_size=64", "output.views=false"]


def _config(extra=()):
    from texfusion_rt.config import load_config

    return load_config(None, SMALL + list(extra))


@pytest.fixture(scope="module")
def assets(model_folder_loaded):
    """Two results of the same mesh that differ in every file (seeds 0 and 1)."""
    from texfusion_rt.mesh import load_mesh
    from texfusion_rt.pipeline import texture_mesh

    mesh = load_mesh(shared_mesh_path("suzanne.ply"))
    cfg = _config()
    return [texture_mesh(mesh, "a cup", model_folder_loaded, config=cfg, seed=s) for s in (0, 1)]


@pytest.fixture(scope="module")
def model_folder_loaded():
    from texfusion_rt.models import load_model

    return load_model(MODEL)


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _previous_result(folder: Path, asset) -> dict[str, bytes]:
    asset.save(folder / "cup", _config())
    snap = _snapshot(folder)
    assert "cup.json" in snap and "cup.glb" in snap and "cup.lock" not in snap
    return snap


# ----------------------------------------------------------------------------- transaction


def test_transaction_renames_nothing_until_the_block_ends_and_nothing_on_error(tmp_path):
    from texfusion_rt import outputs

    (tmp_path / "a.json").write_text("old a")
    (tmp_path / "b.json").write_text("old b")
    with outputs.transaction() as txn:
        outputs.write_bytes(tmp_path / "a.json", b"new a")
        outputs.write_json(tmp_path / "b.json", {"new": "b"})
        # both are complete under their temporary names; the destinations are still the old ones
        assert (tmp_path / "a.json").read_text() == "old a" and (tmp_path / "b.json").read_text() == "old b"
        assert [d.name for _, d in txn.staged] == ["a.json", "b.json"] and all(t.exists() for t, _ in txn.staged)
        digest = txn.sha256()
    assert (tmp_path / "a.json").read_bytes() == b"new a" and json.loads((tmp_path / "b.json").read_text()) == {"new": "b"}
    assert digest["a.json"] == outputs.sha256_file(tmp_path / "a.json")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.json"]

    with pytest.raises(RuntimeError):
        with outputs.transaction():
            outputs.write_bytes(tmp_path / "a.json", b"newer a")
            raise RuntimeError("fails after one file")
    assert (tmp_path / "a.json").read_bytes() == b"new a"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.json"]


def test_a_signal_during_the_renames_takes_effect_after_all_of_them(tmp_path, monkeypatch):
    from texfusion_rt import outputs

    class Stop(Exception):
        pass

    def handler(signum, frame):
        raise Stop

    old = signal.signal(signal.SIGHUP, handler)
    real_replace = os.replace
    renamed = []

    def replace_and_signal(a, b):
        if not renamed:
            os.kill(os.getpid(), signal.SIGHUP)  # arrives between the first and the second rename
        renamed.append(Path(b).name)
        return real_replace(a, b)

    monkeypatch.setattr(outputs.os, "replace", replace_and_signal)
    try:
        with pytest.raises(Stop):
            with outputs.transaction():
                for name in ("a.png", "b.obj", "c.json"):
                    outputs.write_bytes(tmp_path / name, name.encode())
    finally:
        signal.signal(signal.SIGHUP, old)
    assert renamed == ["a.png", "b.obj", "c.json"]
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == {n: n.encode() for n in renamed}


def test_save_renames_json_last_and_it_records_every_other_files_sha256(tmp_path, assets, monkeypatch):
    from texfusion_rt import outputs

    renamed: list[str] = []
    real_replace = os.replace
    monkeypatch.setattr(outputs.os, "replace", lambda a, b: (renamed.append(Path(b).name), real_replace(a, b))[1])
    written = assets[0].save(tmp_path / "cup", _config())
    assert renamed[-1] == "cup.json" and [p.name for p in written] == renamed
    rep = json.loads((tmp_path / "cup.json").read_text())
    files = sorted(p.name for p in tmp_path.iterdir())
    assert sorted(rep["sha256"]) == [f for f in files if f != "cup.json"]
    for name, digest in rep["sha256"].items():
        assert outputs.sha256_file(tmp_path / name) == digest, name


# ----------------------------------------------------------------------------- disk full


@pytest.mark.parametrize("fault", ["write", "fsync"])
def test_disk_full_keeps_the_previous_result_and_leaves_no_temporary(tmp_path, assets, monkeypatch, fault):
    """ENOSPC part-way through the new set (after the GLB and the OBJ's files are written): an
    OutputError naming the cause, and the old set byte for byte."""
    from texfusion_rt import outputs
    from texfusion_rt.errors import OutputError

    before = _previous_result(tmp_path, assets[0])
    if fault == "write":
        real = outputs._oiio_write

        def full(tmp, dest, *a, **k):
            if dest.name.endswith(".preview.png"):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return real(tmp, dest, *a, **k)

        monkeypatch.setattr(outputs, "_oiio_write", full)
    else:  # delayed allocation: the write "succeeds", the fsync reports the full disk
        real_fsync = os.fsync
        calls = []

        def full_fsync(fd):
            calls.append(fd)
            if len(calls) == 4:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return real_fsync(fd)

        monkeypatch.setattr(outputs.os, "fsync", full_fsync)
    with pytest.raises(OutputError, match="No space left"):
        assets[1].save(tmp_path / "cup", _config())
    assert _snapshot(tmp_path) == before


def test_a_short_image_write_is_an_error_not_a_truncated_file(tmp_path, monkeypatch):
    """OpenImageIO's PNG writer reports a short write (disk full) only in its error message,
    with write_image still True: that must fail the write, not commit a truncated file."""
    import types

    from texfusion_rt import outputs
    from texfusion_rt.errors import OutputError

    class ShortWriter:
        def __init__(self):
            self.errors = []

        def open(self, path, spec):
            Path(path).write_bytes(b"\x89PNG truncated")
            return True

        def write_image(self, pixels):
            self.errors.append("Write error at position 65793, could only write 3839/8192 bytes")
            return True

        def geterror(self):
            return self.errors.pop() if self.errors else ""

        def close(self):
            return True

    fake = types.SimpleNamespace(UINT8=0, UINT16=1, HALF=2, FLOAT=3, ImageSpec=lambda *a: types.SimpleNamespace(
        attribute=lambda *a: None), ImageOutput=types.SimpleNamespace(create=lambda path: ShortWriter()),
        geterror=lambda: "")
    monkeypatch.setitem(sys.modules, "OpenImageIO", fake)
    (tmp_path / "t.png").write_bytes(b"old")
    with pytest.raises(OutputError, match="could only write"):
        outputs.write_texture(tmp_path / "t.png", np.zeros((4, 4, 3), np.float32))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.png"] and (tmp_path / "t.png").read_bytes() == b"old"


def _mount_tmpfs(where: Path, size: str) -> bool:
    where.mkdir()
    try:
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                           capture_output=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return r.returncode == 0


def test_a_really_full_disk_keeps_the_previous_result(tmp_path, assets):
    """The same on a small tmpfs filled up (needs root; CI runs as root)."""
    from texfusion_rt.errors import OutputError

    disk = tmp_path / "disk"
    if not _mount_tmpfs(disk, "4m"):
        pytest.skip("cannot mount a tmpfs here (not root, or no mount permission)")
    try:
        before = _previous_result(disk, assets[0])
        size = sum(len(b) for b in before.values())
        free = shutil.disk_usage(disk).free
        with open(disk / "filler", "wb") as fh:  # leave room for about half of a new set
            fh.write(b"\0" * max(free - size // 2, 0))
        before["filler"] = (disk / "filler").read_bytes()
        with pytest.raises(OutputError, match="No space left|cannot write"):
            assets[1].save(disk / "cup", _config())
        assert _snapshot(disk) == before
        (disk / "filler").unlink()
        assets[1].save(disk / "cup", _config())
        assert (disk / "cup.glb").read_bytes() != before["cup.glb"] and not list(disk.glob(".*"))
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True, timeout=30)


# ----------------------------------------------------------------------------- signals

DRIVER = textwrap.dedent("""
    import os, signal, sys
    import texfusion_rt.preview as preview
    from texfusion_rt.cli.main import main

    real = preview.render_turntable

    def render(*a, **k):  # the signal arrives while the new set is half written
        os.kill(os.getpid(), getattr(signal, sys.argv[1]))
        return real(*a, **k)

    preview.render_turntable = render
    sys.exit(main(sys.argv[2:]))
""")


@pytest.mark.parametrize("name, status", [("SIGINT", 130), ("SIGTERM", 143), ("SIGHUP", 129)])
def test_signal_during_the_write_keeps_the_previous_result(tmp_path, assets, name, status):
    before = _previous_result(tmp_path, assets[0])
    mesh = shared_mesh_path("suzanne.ply")
    sets = [x for s in SMALL for x in ("--set", s)]
    r = subprocess.run([sys.executable, "-c", DRIVER, name, "texture", str(mesh), "-p", "a cup", "-m", str(MODEL),
                        "-o", str(tmp_path / "cup"), "--seed", "1", "-q", *sets],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == status, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert "Traceback" not in r.stderr and len(lines) == 1 and lines[0].startswith("texfusion-rt: "), r.stderr
    assert _snapshot(tmp_path) == before  # no temporary file, no lock file, the old bytes


def test_sigterm_while_texturing_exits_143_and_writes_nothing(tmp_path):
    mesh = shared_mesh_path("suzanne.ply")
    sets = [x for s in [*SMALL, "rounds.steps=40"] for x in ("--set", s)]
    out = tmp_path / "out"
    out.mkdir()
    proc = subprocess.Popen([sys.executable, "-m", "texfusion_rt.cli.main", "texture", str(mesh), "-p", "a cup",
                             "-m", str(MODEL), "-o", str(out / "cup"), *sets],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for line in proc.stderr:
            if "round 1: step 1/" in line:
                break
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, err
    assert "SIGTERM" in err and "Traceback" not in err
    assert list(out.iterdir()) == []


# ----------------------------------------------------------------------------- lock


def _hold_lock(path: Path) -> int:
    fd = os.open(path, os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)
    return fd


def test_cli_refuses_an_output_that_another_process_is_writing(tmp_path, assets):
    before = _previous_result(tmp_path, assets[0])
    fd = _hold_lock(tmp_path / "cup.lock")
    try:
        sets = [x for s in SMALL for x in ("--set", s)]
        r = subprocess.run([sys.executable, "-m", "texfusion_rt.cli.main", "texture", str(shared_mesh_path("suzanne.ply")),
                            "-p", "a cup", "-m", str(MODEL), "-o", str(tmp_path / "cup"), "-q", *sets],
                           capture_output=True, text=True, timeout=600)
    finally:
        os.close(fd)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "another process" in lines[0] and "cup.lock" in lines[0], r.stderr
    after = _snapshot(tmp_path)
    assert after.pop("cup.lock") == b"" and after == before


def test_save_waits_for_the_process_that_holds_the_lock(tmp_path, assets):
    holder = subprocess.Popen(
        [sys.executable, "-c", "import fcntl, os, sys; fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT); "
                               "fcntl.flock(fd, fcntl.LOCK_EX); print('locked', flush=True); sys.stdin.read()",
         str(tmp_path / "cup.lock")],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        errors: list[BaseException] = []

        def save():
            try:
                assets[0].save(tmp_path / "cup", _config())
            except BaseException as exc:  # surfaced by the assertion below
                errors.append(exc)

        writer = threading.Thread(target=save)
        writer.start()
        writer.join(timeout=3.0)  # unlocked, this save takes well under a second
        assert writer.is_alive() and not (tmp_path / "cup.json").exists() and not list(tmp_path.glob("cup.*.png"))
        holder.stdin.close()
        holder.wait(timeout=60)
        writer.join(timeout=120)
        assert not writer.is_alive() and not errors, errors
    finally:
        if holder.poll() is None:
            holder.kill()
    assert (tmp_path / "cup.json").exists() and not (tmp_path / "cup.lock").exists()


def test_a_lock_file_left_by_a_killed_writer_is_taken_and_removed(tmp_path, assets):
    (tmp_path / "cup.lock").write_text("12345\n")  # its process is gone, and so is its flock
    assets[0].save(tmp_path / "cup", _config())
    assert (tmp_path / "cup.json").exists() and not (tmp_path / "cup.lock").exists()


def test_output_lock_without_wait_names_the_holder_and_is_reentrant(tmp_path):
    from texfusion_rt.errors import OutputError
    from texfusion_rt.outputs import output_lock

    with output_lock(tmp_path / "x") as path:
        assert path == tmp_path / "x.lock" and path.read_text().strip() == str(os.getpid())
        with output_lock(tmp_path / "x", wait=False):  # the same thread again: no deadlock
            pass
        assert path.exists()
        seen: list[str] = []

        def other():
            try:
                with output_lock(tmp_path / "x", wait=False):
                    seen.append("acquired")
            except OutputError as exc:
                seen.append(str(exc))

        t = threading.Thread(target=other)
        t.start()
        t.join(timeout=30)
        assert len(seen) == 1 and "another process" in seen[0] and f"pid {os.getpid()}" in seen[0]
    assert not (tmp_path / "x.lock").exists()


def test_no_temporary_or_lock_file_after_a_successful_save(tmp_path, assets):
    assets[0].save(tmp_path / "cup", _config())
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == sorted(["cup.glb", "cup.obj", "cup.mtl", "cup.png", "cup.preview.png", "cup.json"])
    assert np.isfinite(json.loads((tmp_path / "cup.json").read_text())["timings_s"]["total"])


def test_a_file_system_without_flock_writes_unlocked_with_a_warning(tmp_path, assets, monkeypatch, caplog):
    from texfusion_rt import outputs

    def no_flock(fd, op):
        raise OSError(errno.ENOLCK, os.strerror(errno.ENOLCK))

    monkeypatch.setattr(outputs.fcntl, "flock", no_flock)
    with caplog.at_level("WARNING"):
        assets[0].save(tmp_path / "cup", _config())
    assert (tmp_path / "cup.json").exists() and not (tmp_path / "cup.lock").exists()
    assert any("writing without the lock" in r.getMessage() for r in caplog.records)
