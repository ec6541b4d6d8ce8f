"""``texfusion-rt inspect``: report contents, and bad input as one line with exit status 2."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import shared_mesh_path
from texfusion_rt.cameras import object_cameras
from texfusion_rt.cli.inspect_cmd import visible_fraction
from texfusion_rt.geometry import sample_surface
from texfusion_rt.raycast import RayCaster
from texfusion_rt.texsize import round_layout


def _cli(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "texfusion_rt.cli.main", *args], capture_output=True, text=True, cwd=cwd, timeout=300
    )


def test_inspect_reports_everything():
    r = _cli("inspect", str(shared_mesh_path("suzanne.ply")), "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["faces"] > 0 and rep["vertices"] > 0
    assert rep["uv"] == "kept"
    assert 0 < rep["atlas_utilization"] <= 1
    s1, s2 = rep["latent_texture"]
    assert 8 <= s1 <= s2
    assert 0.5 < rep["surface_seen"] <= 1.0
    assert rep["cameras"] == 9


def test_inspect_text_and_human_preset():
    r = _cli("inspect", str(shared_mesh_path("rabbit.obj")), "--preset", "human")
    assert r.returncode == 0, r.stderr
    for word in ("faces", "uv", "xatlas", "latent texture", "surface seen", "24 views"):
        assert word in r.stdout


@pytest.mark.parametrize(
    "content,name,needle",
    [(None, "missing.obj", "no such file"), ("junk\n", "junk.ply", "cannot read"), ("x", "mesh.abc", "unknown mesh format")],
)
def test_inspect_bad_input_one_line_exit_2(tmp_path, content, name, needle):
    path = tmp_path / name
    if content is not None:
        path.write_text(content)
    r = _cli("inspect", str(path))
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0] and name in lines[0]
    assert "Traceback" not in r.stderr


def test_inspect_bad_option_exit_2():
    r = _cli("inspect", str(shared_mesh_path("rabbit.obj")), "--preset", "robot")
    assert r.returncode == 2 and "Traceback" not in r.stderr


def test_visible_fraction(prepared):
    m = prepared("bunny.ply")
    rc = RayCaster.from_mesh(m)
    pts, _ = sample_surface(m.vertices, m.faces, 4000, np.random.default_rng(0))
    layout = round_layout(m)
    one = visible_fraction(rc, object_cameras(layout.fov2_deg)[:1], pts)
    nine = visible_fraction(rc, object_cameras(layout.fov2_deg), pts)
    assert 0.2 < one < 0.6 < nine <= 1.0
