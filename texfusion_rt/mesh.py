"""Stage 1 of DESIGN.md: load any supported mesh file into one normalized triangle mesh.

``load_mesh`` reads OBJ (with MTL), PLY, STL, OFF, GLB/glTF through trimesh (or takes a
``trimesh.Trimesh`` / ``trimesh.Scene`` already loaded), flattens a scene with its node transforms, validates the geometry, removes degenerate and duplicate faces (with a
warning that counts them), rotates it so that +y is up and +x is front, centers its bounding box at
the origin and scales it into a cube of side 1 (paper, 4.2.3), then gives it a UV atlas
(:mod:`texfusion_rt.uv`).

The returned :class:`PreparedMesh` has one UV per vertex (vertices are split along UV seams), the
layout every output format (glTF, OBJ) and the ray caster want.

:func:`file_references` lists the files a mesh file names (an OBJ's MTL and its images, a glTF's
buffers and images, a PLY's texture), :func:`input_files` the existing ones with the mesh file
itself: the files no output may replace.
"""

from __future__ import annotations

import io
import json
import logging
import os
import re
import struct
import sys
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from . import uv as uvmod
from .errors import MeshError
from .geometry import triangle_areas

log = logging.getLogger(__name__)

SUPPORTED_EXTENSIONS = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")
UVMode = Literal["auto", "keep", "xatlas"]
AXES = ("+x", "-x", "+y", "-y", "+z", "-z")
#: Largest coordinate magnitude accepted in a mesh file. No object is 10^15 units across (10^15 m
#: is a tenth of a light-year); beyond it a value is a sentinel or corruption (FLT_MAX, 1e38), and
#: one such vertex would squash every other into a point when the mesh is scaled to the unit cube.
MAX_COORDINATE = 1e15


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
    source : absolute path of the file it came from (for a mesh passed in memory: the file trimesh
        loaded it from, else a description such as ``"<trimesh.Trimesh>"``).
    removed_faces : dict counting faces dropped by validation ("degenerate", "duplicate").
    source_files : absolute paths of the input's files as loaded (:func:`input_files`): the mesh
        file and the files it names; :meth:`~texfusion_rt.pipeline.TexturedAsset.save` refuses to
        replace any of them.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    uv_source: str
    atlas_utilization: float
    to_normalized: np.ndarray
    source: str
    removed_faces: dict = field(default_factory=dict)
    source_files: tuple[str, ...] = ()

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
        import trimesh  # heavy: loaded where a mesh is read or built, never by ``import texfusion_rt``

        return trimesh.Trimesh(
            self.vertices, self.faces, visual=trimesh.visual.TextureVisuals(uv=self.uv), process=False
        )


@dataclass(frozen=True, eq=False)
class RawMesh:
    """A flattened, cleaned mesh in the input frame, before normalization.

    vertices (n, 3) float64, faces (m, 3) int64, uv (n, 2) float64 or None. source, source_files:
    as :class:`PreparedMesh`.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None
    source: str
    removed_faces: dict
    source_files: tuple[str, ...] = ()


# --------------------------------------------------------------------------- files a mesh names

# MTL statements whose argument is an image file (options such as ``-bm 0.5`` may come first)
_MTL_MAPS = re.compile(rb"^[ \t]*(map_\w+|bump|disp|decal|refl|norm)[ \t]+(.+?)[ \t]*$", re.M | re.I)
_OBJ_MTLLIB = re.compile(rb"^[ \t]*mtllib[ \t]+(.+?)[ \t]*$", re.M)
_PLY_TEXTURE = re.compile(rb"^comment[ \t]+TextureFile[ \t]+(.+?)[ \t]*$", re.M)


def _text(data: bytes) -> str:
    """Bytes of a text file as str: UTF-8 when they are, else Latin-1 (which decodes any bytes)."""
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def _utf8(data: bytes) -> bytes:
    """Text bytes as UTF-8: unchanged when they are, else read as Latin-1 and re-encoded."""
    try:
        data.decode("utf-8")
        return data
    except UnicodeDecodeError:
        return data.decode("latin-1").encode("utf-8")


def _resolve(folder: Path, name: str) -> Path | None:
    """Where a file name written in a mesh file points, as trimesh's resolver looks for it: the
    name, without leading slashes, or its base name, in ``folder``; None when none exists."""
    for cand in (name.strip(), name.strip().lstrip("/"), os.path.split(name.strip())[-1]):
        if cand and (folder / cand).is_file():
            return Path(os.path.abspath(folder / cand))
    return None


def _names(arg: bytes) -> list[str]:
    """Candidate file names of a statement's argument: all of it (names with spaces, as trimesh
    reads it), then each word (several names, or options before the name)."""
    text = _text(arg).strip()
    return list(dict.fromkeys([text, *text.split()]))


def _gltf_uris(doc: dict) -> list[tuple[str, str]]:
    """("buffer" or "image", file name) of each external ``uri`` in a glTF document."""
    out = []
    for kind in ("buffers", "images"):
        for item in doc.get(kind) or []:
            uri = item.get("uri") if isinstance(item, dict) else None
            if isinstance(uri, str) and uri and not uri.startswith("data:"):
                out.append((kind[:-1], urllib.parse.unquote(uri)))
    return out


def _glb_json(data: bytes) -> dict:
    """The JSON chunk of a GLB (header: magic, version, length; then chunk length and type)."""
    if len(data) < 20 or data[:4] != b"glTF":
        return {}
    n, kind = struct.unpack_from("<I4s", data, 12)
    if kind != b"JSON":
        return {}
    return json.loads(data[20:20 + n].decode("utf-8"))


def file_references(path: str | os.PathLike) -> list[tuple[str, str, Path | None]]:
    """The files a mesh file names: ``(kind, name as written, resolved path or None)``.

    kind : "mtllib" (OBJ), "map" (an image an MTL names: ``map_Kd``, ``bump``, ...), "buffer" and
    "image" (glTF/GLB ``uri``s, data URIs left out), "texture" (PLY ``comment TextureFile``).
    Resolved as trimesh resolves them (relative to the naming file's folder); None when the file
    is not there. Of an unreadable or malformed file, what could be read before the problem.
    """
    path = Path(path)
    ext = path.suffix.lower()
    try:
        data = path.read_bytes()
    except OSError:
        return []
    folder = path.parent
    refs: list[tuple[str, str, Path | None]] = []
    try:
        if ext == ".obj":
            for m in _OBJ_MTLLIB.finditer(data):
                names = _names(m.group(1))
                found = [(n, _resolve(folder, n)) for n in names]
                hits = [(n, r) for n, r in found if r is not None]
                for name, mtl in hits or [(names[0], None)]:
                    refs.append(("mtllib", name, mtl))
                    if mtl is None:
                        continue
                    for mm in _MTL_MAPS.finditer(mtl.read_bytes()):
                        names2 = _names(mm.group(2))
                        imgs = [(n, _resolve(mtl.parent, n)) for n in names2]
                        refs += [("map", n, r) for n, r in imgs if r is not None] or [("map", names2[0], None)]
        elif ext in (".gltf", ".glb"):
            doc = json.loads(_text(data)) if ext == ".gltf" else _glb_json(data)
            refs += [(kind, uri, _resolve(folder, uri)) for kind, uri in _gltf_uris(doc)]
        elif ext == ".ply":
            header = data[: data.find(b"end_header")] if b"end_header" in data else b""
            for m in _PLY_TEXTURE.finditer(header):
                name = _text(m.group(1)).strip()
                refs.append(("texture", name, _resolve(folder, name)))
    except (OSError, ValueError, struct.error, AttributeError):
        return refs
    return list(dict.fromkeys(refs))


def input_files(path: str | os.PathLike) -> tuple[str, ...]:
    """Absolute paths of a mesh file and of every existing file it names (:func:`file_references`);
    empty when ``path`` is not a file."""
    path = Path(path)
    if not path.is_file():
        return ()
    found = [os.path.abspath(path)] + [str(r) for _, _, r in file_references(path) if r is not None]
    return tuple(dict.fromkeys(found))


# ------------------------------------------------------------------------------------ reading


class _TextResolver:
    """trimesh's file resolver, but MTL files that are not UTF-8 come back as UTF-8 (read as
    Latin-1), so reading them never needs an encoding guess."""

    def __init__(self, folder: Path):
        import trimesh  # heavy: loaded where a mesh is read, never by ``import texfusion_rt``

        self._inner = trimesh.resolvers.FilePathResolver(str(folder))

    def get(self, name: str) -> bytes:
        data = self._inner.get(name)
        return _utf8(data) if name.lower().endswith(".mtl") else data

    def __getitem__(self, name: str) -> bytes:
        return self.get(name)

    def __getattr__(self, attr):
        if attr == "_inner":  # not set yet: no recursion
            raise AttributeError(attr)
        return getattr(self._inner, attr)


def trimesh_load(path: str | os.PathLike, **kwargs):
    """``trimesh.load(path, process=False, **kwargs)``, except that an OBJ (and the MTL it names)
    that is not UTF-8 text (a Latin-1 comment) is decoded here, as Latin-1, so trimesh never has
    to guess an encoding (it would need charset-normalizer for that)."""
    import trimesh  # heavy: loaded where a mesh is read, never by ``import texfusion_rt``

    path = Path(path)
    if path.suffix.lower() == ".obj":
        return trimesh.load(io.BytesIO(_utf8(path.read_bytes())), file_type="obj",
                            resolver=_TextResolver(path.parent), process=False, **kwargs)
    return trimesh.load(str(path), process=False, **kwargs)


def _read_trimesh(path: Path):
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
        return trimesh_load(path, maintain_order=True)
    except MeshError:
        raise
    except Exception as exc:  # trimesh raises many kinds on malformed files
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise MeshError(f"{name}: cannot read as {ext[1:].upper()}: {msg}") from None


def _geometry_parts(loaded, name: str):
    """Yield (vertices (n,3), faces (m,3), uv (n,2) or None) of every triangle geometry, transformed."""
    import trimesh  # heavy: loaded where a mesh is read, never by ``import texfusion_rt``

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


def is_trimesh(mesh) -> bool:
    """Whether ``mesh`` is a loaded ``trimesh.Trimesh`` / ``trimesh.Scene`` (looked up only when
    trimesh is already imported: an object of trimesh's means it is)."""
    trimesh = sys.modules.get("trimesh")
    return trimesh is not None and isinstance(mesh, (trimesh.Trimesh, trimesh.Scene))


def _open(source) -> tuple[object, str, str, tuple[str, ...]]:
    """(loaded trimesh object, name for messages, source, source files) of a path or of a
    ``trimesh.Trimesh`` / ``trimesh.Scene``."""
    if is_trimesh(source):
        # the file trimesh loaded it from: ``.source.file_path`` (trimesh 4), or older metadata
        origin = (getattr(getattr(source, "source", None), "file_path", None)
                  or (getattr(source, "metadata", None) or {}).get("file_path"))
        files = input_files(origin) if isinstance(origin, str) else ()
        kind = f"<trimesh.{type(source).__name__}>"
        if files:
            return source, Path(origin).name, files[0], files
        return source, kind, kind, ()
    path = Path(source)
    return _read_trimesh(path), path.name, os.path.abspath(path), input_files(path)


def read_mesh(source) -> RawMesh:
    """Read, flatten and clean a mesh file, or a ``trimesh.Trimesh`` / ``trimesh.Scene`` already
    loaded (no normalization, no atlas).

    Raises MeshError for an unreadable or unknown file, no faces, NaN/inf coordinates or ones
    beyond :data:`MAX_COORDINATE`, zero extent, or all faces degenerate. Degenerate (zero-area or
    repeated-index) and duplicate faces are removed with one warning that counts them;
    unreferenced vertices are dropped.
    """
    loaded, name, source_str, files = _open(source)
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
    huge = used[:, None] & (np.abs(v) > MAX_COORDINATE)
    if huge.any():
        i, k = (int(a[0]) for a in np.nonzero(huge))
        more = int(huge.any(axis=1).sum()) - 1
        raise MeshError(f"{name}: vertex {i} has {'xyz'[k]} = {v[i, k]:.6g}, out of range (|coordinate| <= "
                        f"{MAX_COORDINATE:.0e}){f'; {more} more vertices too' if more else ''}")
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
    return RawMesh(vertices=v, faces=f, uv=uv, source=source_str, removed_faces=removed, source_files=files)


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
    path,
    up: str = "+y",
    front: str = "+x",
    uv: UVMode = "auto",
    max_faces: int | None = None,
) -> PreparedMesh:
    """Load, validate, normalize and give UVs to a mesh file (a path) or to a ``trimesh.Trimesh`` /
    ``trimesh.Scene`` already loaded (its scene transforms applied, as for a file).

    up, front : which axes of the input are up and front (default: the file already is +y up,
    +x front). uv : "auto" keeps valid UVs from the file and builds an atlas otherwise; "keep"
    fails if the file's UVs are missing or invalid; "xatlas" always builds a new atlas.
    max_faces : refuse meshes above this face count (default :data:`texfusion_rt.uv.MAX_ATLAS_FACES`).
    """
    raw = read_mesh(path)
    name = Path(raw.source).name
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
        source_files=raw.source_files,
    )
