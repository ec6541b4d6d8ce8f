"""Shared test fixtures: where the shared real meshes live, and prepared meshes cached per session."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_MESHES = REPO.parent / "shared" / "meshes"
MESH_FILES = ["bunny.ply", "Duck.glb", "BoxTextured.glb", "fandisk.obj", "suzanne.ply", "rabbit.obj", "fuze.obj"]


def shared_mesh_path(name: str) -> Path:
    path = SHARED_MESHES / name
    if not path.exists():
        pytest.skip(f"shared mesh {path} is not present (expected ../shared/meshes beside the checkout)")
    return path


@pytest.fixture(scope="session")
def meshes_dir() -> Path:
    if not SHARED_MESHES.is_dir():
        pytest.skip(f"{SHARED_MESHES} is not present")
    return SHARED_MESHES


_PREPARED: dict = {}


@pytest.fixture(scope="session")
def prepared():
    """``prepared(name)`` -> PreparedMesh of a shared mesh, loaded once per session."""
    from texfusion_rt.mesh import load_mesh

    def get(name: str):
        if name not in _PREPARED:
            _PREPARED[name] = load_mesh(shared_mesh_path(name))
        return _PREPARED[name]

    return get
