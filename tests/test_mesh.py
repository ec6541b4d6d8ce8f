"""Mesh preparation: every shared mesh loads into the unit cube with valid UVs; bad input errors."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import trimesh

from conftest import MESH_FILES
from texfusion_rt.errors import MeshError
from texfusion_rt.geometry import triangle_areas
from texfusion_rt.mesh import axis_rotation, load_mesh, read_mesh
from texfusion_rt.uv import uv_problems


@pytest.mark.parametrize("name", MESH_FILES)
def test_shared_mesh_loads_normalized_with_valid_uvs(prepared, name):
    m = prepared(name)
    assert m.n_faces > 0 and m.faces.shape[1] == 3
    lo, hi = m.vertices.min(0), m.vertices.max(0)
    assert np.all(lo >= -0.5 - 1e-9) and np.all(hi <= 0.5 + 1e-9)
    assert np.isclose(np.max(hi - lo), 1.0)  # largest side exactly 1
    assert np.allclose(0.5 * (lo + hi), 0.0, atol=1e-9)  # bounding box centered
    assert m.uv.shape == (m.n_vertices, 2)
    assert uv_problems(m.vertices, m.faces, m.uv) is None
    assert 0.0 < m.atlas_utilization <= 1.0
    assert np.all(triangle_areas(m.vertices[m.faces]) > 0)


def test_uv_policy_on_shared_meshes(prepared):
    assert prepared("suzanne.ply").uv_source == "kept"  # valid, non-overlapping UVs in the file
    assert prepared("bunny.ply").uv_source == "xatlas"  # no UVs
    assert prepared("Duck.glb").uv_source == "xatlas"  # mirrored (overlapping) charts
    assert prepared("BoxTextured.glb").uv_source == "xatlas"  # tiled UVs beyond [0, 1]


def test_bunny_duplicates_counted_and_warned(caplog, meshes_dir):
    with caplog.at_level(logging.WARNING):
        raw = read_mesh(meshes_dir / "bunny.ply")
    assert raw.removed_faces["duplicate"] > 0
    assert any("duplicate" in r.getMessage() for r in caplog.records)


def test_scene_transforms_are_applied(meshes_dir):
    scene = trimesh.load(meshes_dir / "BoxTextured.glb", process=False)
    expected = scene.to_geometry().vertices
    raw = read_mesh(meshes_dir / "BoxTextured.glb")
    # same point set as trimesh's own flattening with node transforms
    a = np.unique(np.round(raw.vertices, 6), axis=0)
    b = np.unique(np.round(np.asarray(expected), 6), axis=0)
    assert np.allclose(a, b)


def test_multi_geometry_scene_keeps_uvs_in_separate_tiles(tmp_path):
    parts = []
    for k in range(2):
        box = trimesh.creation.box()
        box.apply_translation([3.0 * k, 0, 0])
        # one quad-covering UV layout per box inside [0, 1]
        uv = np.random.default_rng(k).random((len(box.vertices), 2))
        box.visual = trimesh.visual.TextureVisuals(uv=uv)
        parts.append(box)
    scene = trimesh.Scene(parts)
    path = tmp_path / "two.glb"
    scene.export(path)
    raw = read_mesh(path)
    assert raw.uv is not None and len(raw.faces) == 24
    # the two parts occupy different tiles of a 2x2 grid
    left = raw.vertices[:, 0] < raw.vertices[:, 0].mean()
    tile = np.floor(np.clip(raw.uv, 0, 1 - 1e-9) * 2).astype(int) @ [1, 2]
    assert len(set(tile[left])) == 1 and len(set(tile[~left])) == 1
    assert set(tile[left]) != set(tile[~left])


def test_axis_options():
    R = axis_rotation(up="+z", front="-y")
    assert np.allclose(R @ [0, 0, 1], [0, 1, 0])
    assert np.allclose(R @ [0, -1, 0], [1, 0, 0])
    assert np.isclose(np.linalg.det(R), 1.0)
    with pytest.raises(ValueError):
        axis_rotation(up="+x", front="-x")


def test_load_with_axes(tmp_path):
    m = trimesh.creation.box(extents=[1.0, 2.0, 4.0])  # longest along z
    path = tmp_path / "box.obj"
    m.export(path)
    prepared = load_mesh(path, up="+z", front="+x")
    ext = np.ptp(prepared.vertices, axis=0)
    assert np.allclose(ext, [0.25, 1.0, 0.5])  # input z (4) is now y


def test_quads_are_triangulated(tmp_path):
    path = tmp_path / "quad.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n")
    m = load_mesh(path)
    assert m.n_faces == 2


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


BAD_CASES = {
    "missing": (None, "no such file"),
    "unknown.xyz": ("1 2 3\n", "unknown mesh format"),
    "empty.obj": ("", "file is empty"),
    "garbage.ply": ("this is not a ply file\n", "cannot read"),
    "nofaces.obj": ("v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no faces"),
    "nan.obj": ("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n", "NaN"),
    "flat.obj": ("v 1 1 1\nv 1 1 1\nv 1 1 1\nf 1 2 3\n", "zero extent"),
    "degenerate.obj": ("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n", "degenerate"),
}


@pytest.mark.parametrize("name", sorted(BAD_CASES))
def test_bad_input_errors(tmp_path, name):
    text, message = BAD_CASES[name]
    path = tmp_path / name if text is None else _write(tmp_path, name, text)
    with pytest.raises(MeshError) as exc:
        load_mesh(path)
    msg = str(exc.value)
    assert message in msg
    assert path.name in msg  # names the file
    assert "\n" not in msg  # one line


def test_face_limit_is_a_clear_error(meshes_dir):
    with pytest.raises(MeshError, match="decimate"):
        load_mesh(meshes_dir / "bunny.ply", max_faces=1000)


def test_keep_mode_refuses_invalid_uvs(meshes_dir):
    with pytest.raises(MeshError, match="cannot keep UVs"):
        load_mesh(meshes_dir / "bunny.ply", uv="keep")


def test_triangle_soup_is_welded_before_the_atlas(tmp_path, meshes_dir):
    soup = trimesh.load(meshes_dir / "rabbit.obj", process=False)
    path = tmp_path / "rabbit.stl"
    soup.export(path)  # STL stores three vertices per face
    welded = load_mesh(path)
    reference = load_mesh(meshes_dir / "rabbit.obj")
    # the same connected surface goes to xatlas: about as many atlas vertices (seams split some)
    # as the indexed OBJ's atlas, far from one chart per triangle (3 vertices per face)
    assert welded.n_vertices <= 1.1 * reference.n_vertices
    assert welded.n_vertices < 0.5 * 3 * welded.n_faces
