"""The written GLB and OBJ are in the input's own coordinates (the inverse of
PreparedMesh.to_normalized, normals included) unless output.frame = normalized, and OUT.json
records the transform: a Z-up STL, a nested glTF scene, and a long asymmetric mesh."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from trimesh.exchange.gltf import load_glb

from conftest import FAST, MODEL, SHARED_MESHES


@pytest.fixture(scope="module")
def model():
    from texfusion_rt.models import load_model

    return load_model(MODEL)


def _config(extra=()):
    from texfusion_rt.config import load_config

    return load_config(None, [*FAST, "bake.texture_size=64", "output.views=false", "output.preview=false",
                              *extra])


def _rot(axis, deg):
    return trimesh.transformations.rotation_matrix(np.radians(deg), axis)


def _l_shape() -> trimesh.Trimesh:
    """No symmetry: a long bar with a short arm at one end and a bump on one side."""
    bar = trimesh.creation.box(extents=(3.0, 0.4, 0.6))
    arm = trimesh.creation.box(extents=(0.4, 1.2, 0.6), transform=trimesh.transformations.translation_matrix((1.3, 0.8, 0)))
    bump = trimesh.creation.box(extents=(0.5, 0.3, 0.4), transform=trimesh.transformations.translation_matrix((-0.8, 0, 0.5)))
    return trimesh.util.concatenate([bar, arm, bump])


def _zup_stl(folder: Path) -> tuple[Path, np.ndarray, list[str]]:
    mesh = _l_shape()
    mesh.apply_transform(_rot((1, 0, 0), 90))  # its "up" (+y of the bar) now points along +z
    mesh.apply_translation((12.0, -4.0, 30.0))  # far from the origin, in millimetres say
    mesh.apply_scale(25.0)
    path = folder / "part.stl"
    mesh.export(path)
    return path, np.asarray(mesh.vertices), ["mesh.up='+z'", "mesh.front='+x'"]


def _nested_scene(folder: Path) -> tuple[Path, np.ndarray, list[str]]:
    scene = trimesh.Scene()
    outer = trimesh.transformations.concatenate_matrices(
        trimesh.transformations.translation_matrix((5.0, 2.0, -3.0)), _rot((0, 1, 0), 30),
        trimesh.transformations.scale_matrix(2.0))
    scene.graph.update(frame_from="world", frame_to="outer", matrix=outer)
    scene.graph.update(frame_from="outer", frame_to="inner", matrix=_rot((1, 0, 0), -20))
    scene.add_geometry(_l_shape(), node_name="body", geom_name="body", parent_node_name="inner",
                       transform=trimesh.transformations.translation_matrix((0.0, 0.5, 0.0)))
    scene.add_geometry(trimesh.creation.icosphere(subdivisions=1, radius=0.3), node_name="knob", geom_name="knob",
                       parent_node_name="outer", transform=trimesh.transformations.translation_matrix((-1.5, 1.0, 0.0)))
    path = folder / "nested.glb"
    path.write_bytes(trimesh.exchange.gltf.export_glb(scene))
    with open(path, "rb") as fh:
        reloaded = trimesh.load(fh, file_type="glb", process=False)
    parents = [e for e in reloaded.graph.to_edgelist() if e[0] != reloaded.graph.base_frame]
    assert parents, "the exported scene should keep its nested nodes"
    return path, np.asarray(reloaded.to_mesh().vertices), []


def _long_mesh(folder: Path) -> tuple[Path, np.ndarray, list[str]]:
    truck = SHARED_MESHES / "CesiumMilkTruck.glb"
    if truck.exists():
        loaded = trimesh.load(truck, process=False)
        return truck, np.asarray(loaded.to_mesh().vertices), []
    mesh = _l_shape()
    mesh.apply_scale((2.0, 1.0, 0.7))
    mesh.apply_transform(_rot((0, 0, 1), 15))
    mesh.apply_translation((-7.0, 0.2, 3.0))
    path = folder / "long.obj"
    mesh.export(path)
    return path, np.asarray(mesh.vertices), []


def _glb_arrays(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    with open(path, "rb") as fh:
        kw = load_glb(fh)
    (geom,) = kw["geometry"].values()
    return np.asarray(geom["vertices"], np.float64), np.asarray(geom["faces"]), np.asarray(geom["vertex_normals"])


def _same_point_set(a: np.ndarray, b: np.ndarray, tol: float) -> None:
    da, _ = cKDTree(b).query(a)
    db, _ = cKDTree(a).query(b)
    assert da.max() <= tol and db.max() <= tol, (da.max(), db.max(), tol)


@pytest.mark.parametrize("build", [_zup_stl, _nested_scene, _long_mesh], ids=["z-up-stl", "nested-gltf", "long"])
def test_meshes_are_written_in_the_input_frame(tmp_path, model, build):
    from texfusion_rt.geometry import smooth_normals
    from texfusion_rt.pipeline import texture_mesh

    path, input_vertices, extra = build(tmp_path)
    cfg = _config(extra)
    asset = texture_mesh(path, "a painted part", model, config=cfg, seed=2)
    asset.save(tmp_path / "out", cfg)
    tol = 1e-5 * np.ptp(input_vertices, axis=0).max()

    v, f, n = _glb_arrays(tmp_path / "out.glb")
    _same_point_set(v, input_vertices, tol)
    assert np.allclose(v.min(0), input_vertices.min(0), atol=tol) and np.allclose(v.max(0), input_vertices.max(0), atol=tol)
    obj = trimesh.load(tmp_path / "out.obj", process=False, force="mesh")
    assert np.allclose(np.asarray(obj.vertices), v, atol=tol)

    # normals: the normalized frame's normals taken back (n_in ~ A^T n_norm for x_norm = A x_in + b)
    A = np.asarray(asset.mesh.to_normalized)[:3, :3]
    back = smooth_normals(asset.mesh.vertices, asset.mesh.faces) @ A
    back /= np.linalg.norm(back, axis=1, keepdims=True)
    assert np.abs(n - back).max() < 1e-3
    # ... and the winding keeps each face's side: written face normals are the normalized ones taken back
    def face_normals(pts, faces):
        return np.cross(pts[faces[:, 1]] - pts[faces[:, 0]], pts[faces[:, 2]] - pts[faces[:, 0]])

    fn = face_normals(v, f)
    fn_back = face_normals(asset.mesh.vertices, asset.mesh.faces) @ A
    assert np.all(np.einsum("ij,ij->i", fn, fn_back) > 0)
    rows = (tmp_path / "out.obj").read_text().splitlines()
    obj_n = np.array([[float(x) for x in r.split()[1:]] for r in rows if r.startswith("vn ")])
    assert obj_n.shape == n.shape and np.abs(obj_n - n).max() < 1e-3

    rep = json.loads((tmp_path / "out.json").read_text())
    assert rep["frame"]["written"] == "input"
    T = np.asarray(rep["frame"]["to_normalized"])
    assert np.allclose(v @ T[:3, :3].T + T[:3, 3], asset.mesh.vertices, atol=1e-6)


def test_frame_normalized_writes_the_unit_cube_frame(tmp_path, model):
    from texfusion_rt.pipeline import texture_mesh

    path, input_vertices, extra = _zup_stl(tmp_path)
    cfg = _config([*extra, "output.frame='normalized'"])
    asset = texture_mesh(path, "a painted part", model, config=cfg, seed=2)
    asset.save(tmp_path / "out", cfg)
    v, _, _ = _glb_arrays(tmp_path / "out.glb")
    assert np.allclose(v, asset.mesh.vertices, atol=1e-6) and np.ptp(v, axis=0).max() == pytest.approx(1.0, abs=1e-6)
    rep = json.loads((tmp_path / "out.json").read_text())
    assert rep["frame"]["written"] == "normalized" and rep["config"]["output"]["frame"] == "normalized"
    T = np.asarray(rep["frame"]["to_normalized"])
    _same_point_set(input_vertices @ T[:3, :3].T + T[:3, 3], v, 1e-6)


def test_frame_setting_is_checked(tmp_path):
    from texfusion_rt.config import load_config
    from texfusion_rt.errors import ConfigError

    assert load_config().output.frame == "input"
    with pytest.raises(ConfigError, match="output.frame"):
        load_config(None, ["output.frame='world'"])
