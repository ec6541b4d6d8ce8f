"""Stage 2 of DESIGN.md: UV atlas (keep the file's UVs when valid, else xatlas).

Valid UVs: every used vertex inside [0, 1]^2, finite, and no face with (near) zero UV area while
it has surface area (such a face would make the screen-space UV Jacobian, the sampler's quality
measure, vanish). Overlapping charts are checked by :func:`uv_overlap_fraction` on a coarse grid.

xatlas is tuned for speed (see :data:`DEFAULT_ATLAS`). What dominates its run time on large
meshes is chart growing and parametrizing large charts: bounding a chart's area to 1/256 of the
surface makes a 65k-face mesh several times faster for a slightly lower utilization (re-measure
with ``bench/bench_geometry.py``), so meshes above ``large_mesh_faces`` get that bound; smaller
meshes keep xatlas's unbounded charts (fewer seams, already fast). Packing uses one growing
iteration, a coarse resolution, no brute force.
Meshes above :data:`MAX_ATLAS_FACES` faces are refused with a clear error: decimate them first
(``pip install 'texfusion-rt[repair]'`` gives open3d's quadric decimation,
:func:`decimate_with_open3d`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .errors import MeshError
from .geometry import triangle_areas, weld_vertices
from .uvraster import rasterize_uv

log = logging.getLogger(__name__)

#: Largest face count given to xatlas. Chart computation is roughly linear in faces (per-face cost:
#: ``bench/bench_geometry.py``), so this bounds the atlas step to well under a minute.
MAX_ATLAS_FACES = 500_000
#: Fraction of UV area that may be covered twice before existing UVs are rejected.
MAX_UV_OVERLAP = 0.01


@dataclass(frozen=True)
class AtlasOptions:
    """xatlas settings.

    max_iterations : chart growing iterations (xatlas default 1).
    resolution : packing resolution in texels; the atlas is then rescaled to [0, 1].
    padding : texels between charts at ``resolution`` (the bake pads islands itself).
    bilinear, brute_force : xatlas packing flags (off: faster, the bake dilates anyway).
    max_chart_area_fraction : bound on one chart's surface area, as a fraction of the mesh's area,
        for meshes with more than ``large_mesh_faces`` faces (None: never bounded).
    """

    max_iterations: int = 1
    resolution: int = 512
    padding: int = 2
    bilinear: bool = False
    brute_force: bool = False
    max_chart_area_fraction: float | None = 1.0 / 256.0
    large_mesh_faces: int = 10_000


DEFAULT_ATLAS = AtlasOptions()


def uv_problems(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray) -> str | None:
    """Why these UVs cannot be used as they are, or None if they are valid.

    vertices (n, 3), faces (m, 3), uv (n, 2).
    """
    used = np.unique(faces)
    u = uv[used]
    if not np.all(np.isfinite(u)):
        return "UVs contain NaN or infinite values"
    if u.min() < -1e-6 or u.max() > 1.0 + 1e-6:
        return f"UVs leave the unit square (range {u.min():.3g}..{u.max():.3g}; tiled/wrapped UVs)"
    uv_area = triangle_areas(uv[faces])
    area = triangle_areas(vertices[faces])
    # density relative to the mesh average; a face whose density is a million times lower than
    # average is degenerate in UV space
    density = uv_area / np.maximum(area, 1e-300)
    mean_density = uv_area.sum() / area.sum() if area.sum() > 0 else 0.0
    if mean_density <= 0:
        return "all UV triangles have zero area"
    degenerate = density < 1e-6 * mean_density
    frac = float(area[degenerate].sum() / area.sum())
    if frac > 1e-3:
        return f"{degenerate.sum()} faces ({frac:.1%} of the surface) have zero UV area"
    overlap = uv_overlap_fraction(uv[faces])
    if overlap > MAX_UV_OVERLAP:
        return f"UV charts overlap ({overlap:.1%} of the UV area is covered twice or more)"
    return None


def uv_overlap_fraction(uv_tri: np.ndarray, resolution: int = 512) -> float:
    """Estimated fraction of the charts' UV area that lies over another chart.

    uv_tri : (m, 3, 2). Compares the summed UV triangle areas with the union's area, measured as
    the texel centers of a ``resolution``^2 raster that some triangle covers.
    """
    m = uv_tri.shape[0]
    total = float(triangle_areas(uv_tri).sum())
    if total <= 0:
        return 0.0
    raster = rasterize_uv(
        np.zeros((3 * m, 3)), np.arange(3 * m).reshape(m, 3), uv_tri.reshape(-1, 2), (resolution, resolution)
    )
    union = raster.n_covered / float(resolution * resolution)
    return max(0.0, (total - union) / total)


def build_atlas(vertices: np.ndarray, faces: np.ndarray, options: AtlasOptions = DEFAULT_ATLAS):
    """Run xatlas. Returns vertices (n', 3), faces (m, 3), uv (n', 2), utilization (float).

    Vertices are split along chart seams; faces keep their order.
    """
    import xatlas  # a compiled extension, loaded only when an atlas is built

    atlas = xatlas.Atlas()
    atlas.add_mesh(np.ascontiguousarray(vertices, np.float32), np.ascontiguousarray(faces, np.uint32))
    co = xatlas.ChartOptions()
    co.max_iterations = options.max_iterations
    if options.max_chart_area_fraction is not None and len(faces) > options.large_mesh_faces:
        area = float(triangle_areas(np.asarray(vertices, np.float64)[faces]).sum())
        co.max_chart_area = area * options.max_chart_area_fraction
    po = xatlas.PackOptions()
    po.resolution = options.resolution
    po.padding = options.padding
    po.bilinear = options.bilinear
    po.bruteForce = options.brute_force
    atlas.generate(co, po)
    vmapping, indices, uvs = atlas[0]
    utilization = float(atlas.utilization)
    return (
        np.asarray(vertices, np.float64)[vmapping],
        np.asarray(indices, np.int64),
        np.asarray(uvs, np.float64),
        utilization,
    )


def ensure_uvs(
    vertices: np.ndarray,
    faces: np.ndarray,
    uv: np.ndarray | None,
    mode: str = "auto",
    name: str = "mesh",
    max_faces: int | None = None,
    options: AtlasOptions = DEFAULT_ATLAS,
):
    """Keep valid UVs or build an atlas. Returns (vertices, faces, uv, source, utilization)."""
    if mode not in ("auto", "keep", "xatlas"):
        raise MeshError(f"{name}: unknown UV mode {mode!r}; expected auto, keep or xatlas")
    if mode != "xatlas":
        problem = "the file has no UVs" if uv is None else uv_problems(vertices, faces, uv)
        if problem is None:
            util = float(min(1.0, triangle_areas(uv[faces]).sum()))
            return vertices, faces, uv, "kept", util
        if mode == "keep":
            raise MeshError(f"{name}: cannot keep UVs: {problem}")
        if uv is not None:
            log.warning("%s: %s; building a new atlas with xatlas", name, problem)
    limit = MAX_ATLAS_FACES if max_faces is None else max_faces
    if len(faces) > limit:
        raise MeshError(
            f"{name}: {len(faces)} faces is more than the {limit} an atlas is built for; decimate it first "
            "(for example with open3d: pip install 'texfusion-rt[repair]'), or raise the limit with "
            f"--set mesh.max_faces={len(faces)} (memory and time grow with it)"
        )
    v, f = weld_vertices(vertices, faces)
    v, f, u, util = build_atlas(v, f, options)
    return v, f, u, "xatlas", util


def decimate_with_open3d(vertices: np.ndarray, faces: np.ndarray, target_faces: int):
    """Quadric decimation through the optional open3d extra. Returns (vertices, faces)."""
    try:
        import open3d as o3d
    except ImportError:
        raise MeshError("decimation needs open3d: pip install 'texfusion-rt[repair]'") from None
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(faces))
    m = m.simplify_quadric_decimation(int(target_faces))
    return np.asarray(m.vertices, np.float64), np.asarray(m.triangles, np.int64)
