"""Stage 1 of DESIGN.md: load any supported mesh file into one normalized triangle mesh.

``load_mesh`` reads OBJ (with MTL), PLY, STL, OFF, GLB/glTF through trimesh, flattens a scene
with its node transforms, validates the geometry, removes degenerate and duplicate faces (with a
warning that counts them), rotates it so that +y is up and +x is front, centers its bounding box at
the origin and scales it into a cube of side 1 (paper, 4.2.3), then gives it a UV atlas
(:mod:`texfusion_rt.uv`).

The returned :class:`PreparedMesh` has one UV per vertex (vertices are split along UV seams), the
layout every output format (glTF, OBJ) and the ray caster want.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from .errors import MeshError

log = logging.getLogger(__name__)

SUPPORTED_EXTENSIONS = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")
UVMode = Literal["auto", "keep", "xatlas"]
AXES = ("+x", "-x", "+y", "-y", "+z", "-z")


@dataclass(frozen=True, eq=False)
class PreparedMesh:
    """A validated, normalized triangle mesh with a UV atlas.

    vertices : (n, 3) float64, normalized frame (+y up, +x front, inside [-0.5, 0.5]^3).
    faces : (m, 3) int64 vertex indices, counter-clockwise as in the input.
    uv : (n, 2) float64 per-vertex UVs in [0, 1] (u right, v up; see gbuffer.py).
    uv_source : "kept" (the file's UVs were valid) or "xatlas" (built here).
    atlas_utilization : fraction of the unit UV square covered by charts.
    to_normalized : (4, 4) float64 transform from the input file's (flattened) frame:
        ``vertices = input_vertices @ to_normalized[:3, :3].T + to_normalized[:3, 3]``.
    source : absolute path of the file it came from.
    removed_faces : dict counting faces dropped by validation ("degenerate", "duplicate").
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    uv_source: str
    atlas_utilization: float
    to_normalized: np.ndarray
    source: str
    removed_faces: dict = field(default_factory=dict)

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    def face_areas(self) -> np.ndarray:
        """(m,) float64 surface area of each face."""
        return triangle_areas(self.vertices[self.faces])

    def uv_areas(self) -> np.ndarray:
        """(m,) float64 UV-space area of each face (unit square = 1)."""
        return triangle_areas(self.uv[self.faces])

    def input_frame_vertices(self) -> np.ndarray:
        """(n, 3) float64 vertices mapped back into the input file's (flattened) frame: the
        inverse of :attr:`to_normalized` (axes, centre and scale as in the file)."""
        T = np.asarray(self.to_normalized, np.float64)
        return np.linalg.solve(T[:3, :3], (self.vertices - T[:3, 3]).T).T

    def to_trimesh(self):
        """The mesh as a ``trimesh.Trimesh`` with TextureVisuals carrying the UVs."""
        import trimesh

        return trimesh.Trimesh(
            self.vertices, self.faces, visual=trimesh.visual.TextureVisuals(uv=self.uv), process=False
        )


@dataclass(frozen=True, eq=False)
class RawMesh:
    """A flattened, cleaned mesh in the input frame, before normalization.

    vertices (n, 3) float64, faces (m, 3) int64, uv (n, 2) float64 or None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None
    source: str
    removed_faces: dict


def triangle_areas(tri: np.ndarray) -> np.ndarray:
    """Areas of triangles. tri : (m, 3, 2) or (m, 3, 3). Returns (m,) float64."""
    tri = np.asarray(tri, np.float64)
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    if tri.shape[-1] == 2:
        return 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    return 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)


def _read_trimesh(path: Path):
    import trimesh

    name = path.name
    if not path.exists():
        raise MeshError(f"{name}: no such file ({path})")
    if path.is_dir():
        raise MeshError(f"{name}: is a directory, expected a mesh file")
    ext = path.suffix.lower()
    if ext not in SUPPORTED_EXTENSIONS:
        raise MeshError(f"{name}: unknown mesh format {ext or '(no extension)'!r}; supported: {', '.join(SUPPORTED_EXTENSIONS)}")
    if path.stat().st_size == 0:
        raise MeshError(f"{name}: file is empty")
    try:
        return trimesh.load(str(path), process=False, maintain_order=True)
    except MeshError:
        raise
    except Exception as exc:  # trimesh raises many kinds on malformed files
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise MeshError(f"{name}: cannot read as {ext[1:].upper()}: {msg}") from None


def _geometry_parts(loaded, name: str):
    """Yield (vertices (n,3), faces (m,3), uv (n,2) or None) of every triangle geometry, transformed."""
    import trimesh

    if isinstance(loaded, trimesh.Scene):
        items = []
        for node in loaded.graph.nodes_geometry:
            transform, geom_name = loaded.graph[node]
            geom = loaded.geometry[geom_name]
            items.append((np.asarray(transform, np.float64), geom))
    else:
        items = [(np.eye(4), loaded)]
    parts = []
    for transform, geom in items:
        if not isinstance(geom, trimesh.Trimesh):
            continue  # point clouds, paths: nothing to texture
        v = np.asarray(geom.vertices, np.float64)
        f = np.asarray(geom.faces, np.int64)
        if f.size == 0:
            continue
        v = v @ transform[:3, :3].T + transform[:3, 3]
        if np.linalg.det(transform[:3, :3]) < 0:  # mirroring transform: keep outward orientation
            f = f[:, ::-1]
        uv = None
        vis = geom.visual
        if getattr(vis, "kind", None) == "texture" and getattr(vis, "uv", None) is not None:
            cand = np.asarray(vis.uv, np.float64)
            if cand.shape == (len(v), 2):
                uv = cand
        parts.append((v, f, uv))
    if not parts:
        raise MeshError(f"{name}: has no faces; a mesh to texture needs at least one triangle")
    return parts


def _tile_uvs(parts):
    """Concatenate parts; keep UVs only if every part has them, packing part k into its own tile
    of a ceil(sqrt(K)) grid so that charts of different parts never overlap."""
    K = len(parts)
    all_uv = all(p[2] is not None for p in parts)
    grid = int(np.ceil(np.sqrt(K)))
    vs, fs, uvs, offset = [], [], [], 0
    for k, (v, f, uv) in enumerate(parts):
        vs.append(v)
        fs.append(f + offset)
        offset += len(v)
        if all_uv:
            if K == 1:
                uvs.append(uv)
            else:
                cell = np.array([k % grid, k // grid], np.float64)
                uvs.append((uv + cell) / grid if _uv_in_unit_square(uv) else np.full_like(uv, np.nan))
    return np.concatenate(vs), np.concatenate(fs), (np.concatenate(uvs) if all_uv else None)


def _uv_in_unit_square(uv: np.ndarray, tol: float = 1e-6) -> bool:
    return bool(np.all(np.isfinite(uv)) and uv.min() >= -tol and uv.max() <= 1.0 + tol)


def read_mesh(path: str | os.PathLike) -> RawMesh:
    """Read, flatten and clean a mesh file (no normalization, no atlas).

    Raises MeshError for an unreadable or unknown file, no faces, NaN/inf coordinates, zero extent,
    or all faces degenerate. Degenerate (zero-area or repeated-index) and duplicate faces are
    removed with one warning that counts them; unreferenced vertices are dropped.
    """
    path = Path(path)
    name = path.name
    loaded = _read_trimesh(path)
    v, f, uv = _tile_uvs(_geometry_parts(loaded, name))
    if f.shape[1] != 3:
        raise MeshError(f"{name}: faces have {f.shape[1]} corners after loading; expected triangles")
    if f.min() < 0 or f.max() >= len(v):
        raise MeshError(f"{name}: face indices out of range (0..{len(v) - 1})")
    used = np.zeros(len(v), bool)
    used[f.ravel()] = True
    if not np.all(np.isfinite(v[used])):
        bad = int(np.count_nonzero(~np.isfinite(v[used]).all(axis=1)))
        raise MeshError(f"{name}: {bad} vertices have NaN or infinite coordinates")
    extent = np.ptp(v[used], axis=0)
    if not np.any(extent > 0):
        raise MeshError(f"{name}: all vertices coincide (zero extent); nothing to texture")

    areas = triangle_areas(v[f])
    scale = float(np.max(extent))
    degenerate = (areas <= (1e-12 * scale * scale)) | (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    if np.all(degenerate):
        raise MeshError(f"{name}: all {len(f)} faces are degenerate (zero area)")
    keep = ~degenerate
    # duplicates: the same three vertex positions in any order (vertices split along UV seams still
    # count as the same triangle)
    pos_key = np.round(v / scale, 9)
    _, vid = np.unique(pos_key, axis=0, return_inverse=True)
    tri_key = np.sort(vid.reshape(-1)[f], axis=1)
    dup = np.zeros(len(f), bool)
    idx = np.flatnonzero(keep)
    _, first = np.unique(tri_key[idx], axis=0, return_index=True)
    dup[idx] = True
    dup[idx[first]] = False
    keep &= ~dup
    removed = {"degenerate": int(degenerate.sum()), "duplicate": int(dup.sum())}
    if removed["degenerate"] or removed["duplicate"]:
        log.warning(
            "%s: removed %d degenerate and %d duplicate faces", name, removed["degenerate"], removed["duplicate"]
        )
    f = f[keep]
    used = np.zeros(len(v), bool)
    used[f.ravel()] = True
    remap = np.cumsum(used) - 1
    v = v[used]
    f = remap[f]
    if uv is not None:
        uv = uv[used]
    return RawMesh(vertices=v, faces=f, uv=uv, source=str(path.absolute()), removed_faces=removed)


def axis_rotation(up: str = "+y", front: str = "+x") -> np.ndarray:
    """Rotation (3, 3) float64 that maps the input's ``up`` axis to +y and ``front`` axis to +x.

    up, front : one of "+x", "-x", "+y", "-y", "+z", "-z", not parallel.
    """
    def vec(a: str) -> np.ndarray:
        if a not in AXES:
            raise ValueError(f"axis {a!r} must be one of {', '.join(AXES)}")
        out = np.zeros(3)
        out["xyz".index(a[1])] = 1.0 if a[0] == "+" else -1.0
        return out

    u, fr = vec(up), vec(front)
    if abs(u @ fr) > 0.5:
        raise ValueError(f"up {up} and front {front} must be different axes")
    side = np.cross(fr, u)  # for (front=+x, up=+y) this is +z
    src = np.stack([fr, u, side])  # rows: input directions that become x, y, z
    return src  # R @ v maps input vector v to normalized coordinates


def normalize_transform(vertices: np.ndarray, up: str = "+y", front: str = "+x") -> np.ndarray:
    """(4, 4) transform: rotate (axes), center the bounding box at the origin, scale the largest
    side of the bounding box to 1 (the paper's unit cube)."""
    R = axis_rotation(up, front)
    rotated = vertices @ R.T
    lo, hi = rotated.min(axis=0), rotated.max(axis=0)
    center = 0.5 * (lo + hi)
    s = 1.0 / float(np.max(hi - lo))
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = -s * center
    return T


def load_mesh(
    path: str | os.PathLike,
    up: str = "+y",
    front: str = "+x",
    uv: UVMode = "auto",
    max_faces: int | None = None,
) -> PreparedMesh:
    """Load, validate, normalize and give UVs to a mesh file.

    up, front : which axes of the input are up and front (default: the file already is +y up,
    +x front). uv : "auto" keeps valid UVs from the file and builds an atlas otherwise; "keep"
    fails if the file's UVs are missing or invalid; "xatlas" always builds a new atlas.
    max_faces : refuse meshes above this face count (default :data:`texfusion_rt.uv.MAX_ATLAS_FACES`).
    """
    from . import uv as uvmod

    raw = read_mesh(path)
    name = Path(path).name
    try:
        T = normalize_transform(raw.vertices, up, front)
    except ValueError as exc:
        raise MeshError(f"{name}: {exc}") from None
    v = raw.vertices @ T[:3, :3].T + T[:3, 3]
    v, f, uvs, source, util = uvmod.ensure_uvs(v, raw.faces, raw.uv, mode=uv, name=name, max_faces=max_faces)
    return PreparedMesh(
        vertices=v,
        faces=f,
        uv=uvs,
        uv_source=source,
        atlas_utilization=util,
        to_normalized=T,
        source=raw.source,
        removed_faces=raw.removed_faces,
    )
