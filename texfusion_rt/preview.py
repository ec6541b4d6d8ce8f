"""Turntable preview of a textured mesh: ray casting (the ray backend of :mod:`texfusion_rt.raycast`,
Embree where embreex is installed) with bilinear texture lookup.

``OUT.preview.png`` of a run and ``texfusion-rt preview``. The mesh (all its parts together) is
centered and scaled into the unit cube, as the pipeline normalizes meshes; ``n_views`` cameras
circle it at one elevation (azimuth 0 looks at the front, +x; see :mod:`texfusion_rt.cameras`)
with a common field of view fitted to the object. A pixel shows the bilinearly filtered texture
(or the part's flat colour) at its hit point under a headlight, ``shade = ambient + (1 - ambient)
* |n . d|`` (n: the interpolated, seam-welded vertex normal), over a plain background; ``ssaa`` x ``ssaa`` rays per pixel are box-filtered.

Conventions (see :mod:`texfusion_rt.gbuffer`): UV ``u`` right, ``v`` up, origin at the bottom-left
of the texture image; textures ``(H, W, C)``, row 0 at the top, texel centers at
``u = (col + 0.5) / W``, ``v = 1 - (row + 0.5) / H``.

trimesh is imported when loading a file.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from .cameras import Camera, fit_fov, orbit_camera
from .errors import MeshError
from .geometry import smooth_normals
from .mesh import file_references, trimesh_load
from .outputs import tile_images, to_float
from .raycast import ray_backend

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class TexturedPart:
    """One drawable part of a mesh.

    vertices : (n, 3) float64, world positions.
    faces : (m, 3) int64.
    uv : (n, 2) float64 or None (module convention).
    texture : (H, W, 3) float32 in [0, 1] or None; multiplied by ``color``.
    color : (3,) float32 in [0, 1], the base colour factor (or the flat colour without texture).
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    color: np.ndarray = field(default_factory=lambda: np.ones(3, np.float32))


def sample_bilinear(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear texture lookup at UVs, clamped at the image border (no wrap).

    Notation: ``x = u W - 0.5``, ``y = (1 - v) H - 0.5`` are continuous texel coordinates whose
    integer values are texel centers; the result blends the four texels around ``(x, y)``.

    texture : (H, W, C) float. uv : (..., 2) float. Returns (..., C) float32; a UV exactly at a
    texel center returns that texel.
    """
    tex = np.asarray(texture, dtype=np.float32)
    H, W, C = tex.shape
    q = np.asarray(uv, dtype=np.float64)
    shape = q.shape[:-1]
    q = q.reshape(-1, 2)
    x = np.clip(q[:, 0] * W - 0.5, 0.0, W - 1.0)
    y = np.clip((1.0 - q[:, 1]) * H - 0.5, 0.0, H - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), W - 2) if W > 1 else np.zeros(x.size, np.int64)
    y0 = np.minimum(np.floor(y).astype(np.int64), H - 2) if H > 1 else np.zeros(y.size, np.int64)
    x1 = np.minimum(x0 + 1, W - 1)
    y1 = np.minimum(y0 + 1, H - 1)
    fx = (x - x0).astype(np.float32)[:, None]
    fy = (y - y0).astype(np.float32)[:, None]
    flat = tex.reshape(-1, C)
    top = flat[y0 * W + x0] * (1 - fx) + flat[y0 * W + x1] * fx
    bot = flat[y1 * W + x0] * (1 - fx) + flat[y1 * W + x1] * fx
    return (top * (1 - fy) + bot * fy).reshape(*shape, C)


def normalize_parts(parts: Sequence[TexturedPart]) -> list[TexturedPart]:
    """Center the parts' common bounding box at the origin and scale its largest side to 1."""
    allv = np.concatenate([p.vertices for p in parts])
    lo, hi = allv.min(0), allv.max(0)
    size = float(np.max(hi - lo))
    if not np.isfinite(size) or size <= 0:
        raise MeshError("the mesh has zero extent; nothing to preview")
    center = (lo + hi) / 2.0
    return [
        TexturedPart((p.vertices - center) / size, p.faces, p.uv, p.texture, p.color) for p in parts
    ]


def turntable_cameras(
    vertices: np.ndarray, n_views: int = 8, elevation_deg: float = 20.0, margin: float = 1.08
) -> list[Camera]:
    """``n_views`` cameras at azimuths ``360 k / n_views`` and one elevation, distance 1.5, one
    field of view that fits every vertex ((n, 3) normalized positions) in every view."""
    if n_views < 1:
        raise ValueError(f"n_views={n_views}; expected >= 1")
    cams = [orbit_camera(360.0 * k / n_views, elevation_deg, 60.0) for k in range(n_views)]
    fov = fit_fov(vertices, cams, margin=margin)
    return [orbit_camera(c.azimuth_deg, c.elevation_deg, fov) for c in cams]


def render_views(
    parts: Sequence[TexturedPart],
    cameras: Sequence[Camera],
    size: int = 256,
    *,
    ssaa: int = 2,
    background: float = 1.0,
    ambient: float = 0.45,
) -> list[np.ndarray]:
    """Ray-cast the parts from each camera.

    parts : meshes in the cameras' world frame. size : image side in pixels. Returns one
    (size, size, 3) float32 image in [0, 1] per camera, row 0 at the top.
    """
    verts = np.concatenate([p.vertices for p in parts])
    offs = np.cumsum([0] + [len(p.vertices) for p in parts])
    faces = np.concatenate([p.faces + o for p, o in zip(parts, offs[:-1])]).astype(np.int32)
    part_of_face = np.repeat(np.arange(len(parts)), [len(p.faces) for p in parts])
    face_start = np.cumsum([0] + [len(p.faces) for p in parts])
    vnormals = np.concatenate([smooth_normals(p.vertices, p.faces) for p in parts]).astype(np.float64)
    backend = ray_backend(verts, faces)

    s = int(ssaa)
    n = int(size) * s
    images = []
    for cam in cameras:
        eye, dirs = cam.pixel_rays(n, n)
        d = dirs.reshape(-1, 3)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        prim, _, bu_all, bv_all = backend.intersect(eye, d, refine=False)  # float32 hits are enough
        rgb = np.full((n * n, 3), background, np.float32)
        on = np.flatnonzero(prim >= 0)
        if on.size:
            fid = prim[on]
            bu = bu_all[on]
            bv = bv_all[on]
            b = np.stack([1.0 - bu - bv, bu, bv], axis=1)  # Embree: p = (1-u-v) p0 + u p1 + v p2
            nrm = np.einsum("kc,kcd->kd", b, vnormals[faces[fid]])  # smooth shading normal
            cos = np.abs(np.sum(nrm * d[on], axis=1)) / np.maximum(np.linalg.norm(nrm, axis=1), 1e-30)
            shade = (ambient + (1.0 - ambient) * cos).astype(np.float32)[:, None]
            col = np.empty((on.size, 3), np.float32)
            pid = part_of_face[fid]
            for k, part in enumerate(parts):
                sel = np.flatnonzero(pid == k)
                if sel.size == 0:
                    continue
                c = np.broadcast_to(np.asarray(part.color, np.float32)[:3], (sel.size, 3))
                if part.texture is not None and part.uv is not None:
                    lf = part.faces[fid[sel] - face_start[k]]
                    uvh = np.einsum("kc,kcd->kd", b[sel], part.uv[lf])
                    c = c * sample_bilinear(part.texture, uvh)[:, :3]
                col[sel] = c
            rgb[on] = col * shade
        img = rgb.reshape(size, s, size, s, 3).mean(axis=(1, 3))
        images.append(np.clip(img, 0.0, 1.0).astype(np.float32))
    return images


def render_turntable(
    parts: Sequence[TexturedPart],
    n_views: int = 8,
    size: int = 256,
    *,
    elevation_deg: float = 20.0,
    cols: int | None = None,
    ssaa: int = 2,
    background: float = 1.0,
) -> np.ndarray:
    """Turntable grid of a textured mesh (normalized first, :func:`normalize_parts`).

    Returns (rows * size + gaps, cols * size + gaps, 3) float32 in [0, 1]: views left to right
    by increasing azimuth, ``cols`` per row (default ``n_views // 2`` up to 4, so 8 views are 2 x 4).
    """
    if not parts:
        raise MeshError("the mesh has no triangles to preview")
    norm = normalize_parts(parts)
    cams = turntable_cameras(np.concatenate([p.vertices for p in norm]), n_views, elevation_deg)
    views = render_views(norm, cams, size, ssaa=ssaa, background=background)
    if cols is None:
        cols = min(4, max(1, n_views // 2)) if n_views > 3 else n_views
    return tile_images(views, cols=cols, gap=4, background=background)


def _image_to_float(img) -> np.ndarray | None:
    """PIL image or array -> (H, W, 3) float32 in [0, 1] (alpha dropped), None if absent."""
    if img is None:
        return None
    if hasattr(img, "convert"):
        img = img.convert("RGBA" if "A" in img.getbands() else "RGB")
    a = to_float(np.asarray(img))
    return np.repeat(a[:, :, :1], 3, axis=2) if a.shape[2] < 3 else a[:, :, :3].copy()


def _color01(c) -> np.ndarray:
    a = np.asarray(c, dtype=np.float64).reshape(-1)[:3]
    if a.size < 3:
        return np.ones(3, np.float32)
    if a.max() > 1.0:  # trimesh keeps colours as uint8 0..255
        a = a / 255.0
    return np.clip(a, 0.0, 1.0).astype(np.float32)


def part_from_trimesh(mesh) -> TexturedPart:
    """A :class:`TexturedPart` from one ``trimesh.Trimesh`` with any kind of visual.

    TextureVisuals: PBR base colour texture and factor, or a simple material's image and diffuse
    colour; ColorVisuals: the mean face colour (vertex/face colours are not interpolated).
    """
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    vis = getattr(mesh, "visual", None)
    uv, tex, color = None, None, np.full(3, 0.8, np.float32)
    if vis is not None and getattr(vis, "kind", None) == "texture":
        mat = getattr(vis, "material", None)
        if getattr(vis, "uv", None) is not None and len(vis.uv) == len(v):
            uv = np.asarray(vis.uv, dtype=np.float64)[:, :2]
        if mat is not None and hasattr(mat, "baseColorTexture"):
            tex = _image_to_float(mat.baseColorTexture)
            color = _color01(mat.baseColorFactor) if mat.baseColorFactor is not None else np.ones(3, np.float32)
        elif mat is not None:
            tex = _image_to_float(getattr(mat, "image", None))
            diffuse = getattr(mat, "diffuse", None)
            color = _color01(diffuse) if diffuse is not None else np.ones(3, np.float32)
        if uv is None:
            tex = None
    elif vis is not None and getattr(vis, "kind", None) in ("face", "vertex"):
        color = _color01(np.asarray(vis.face_colors, dtype=np.float64).mean(0))
    return TexturedPart(v, f, uv, tex, color)


def load_textured(path: str | Path) -> list[TexturedPart]:
    """Load any mesh file trimesh reads (a scene is flattened with its node transforms).

    A file it names that is not there (an OBJ's MTL or an image it names, a glTF image) is
    logged as a warning: the preview then shows those parts without their texture.
    Raises :class:`~texfusion_rt.errors.MeshError` naming the file when it is missing, unreadable
    or has no triangles.
    """
    p = Path(path)
    if not p.is_file():
        raise MeshError(f"{p}: no such file")
    for kind, name, found in file_references(p):
        if found is None:
            what = {"mtllib": "material library", "map": "texture image"}.get(kind, kind)
            log.warning("%s: %s %r not found; the preview shows the mesh without it", p.name, what, name)
    try:  # heavy: loaded where a mesh is read, never by ``import texfusion_rt``
        import trimesh
    except ImportError:
        raise MeshError(f"{p}: reading meshes needs trimesh (pip install trimesh)") from None
    try:
        loaded = trimesh_load(p)
    except Exception as exc:  # trimesh raises many kinds for a malformed file
        raise MeshError(f"{p}: cannot read it as a mesh ({type(exc).__name__}: {exc})".splitlines()[0]) from None
    if isinstance(loaded, trimesh.Scene):
        meshes = []
        for node in loaded.graph.nodes_geometry:
            transform, name = loaded.graph[node]
            geom = loaded.geometry[name]
            if isinstance(geom, trimesh.Trimesh):
                g = geom.copy()
                g.apply_transform(transform)
                meshes.append(g)
    elif isinstance(loaded, trimesh.Trimesh):
        meshes = [loaded]
    else:
        meshes = []
    parts = [part_from_trimesh(m) for m in meshes if len(m.faces) > 0]
    if not parts:
        raise MeshError(f"{p}: has no triangles; a preview needs at least one")
    if not all(np.all(np.isfinite(q.vertices)) for q in parts):
        raise MeshError(f"{p}: has NaN or infinite vertex coordinates")
    return parts
