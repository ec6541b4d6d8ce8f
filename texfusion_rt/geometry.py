"""Triangle-mesh geometry shared by the mesh, atlas, ray-casting and output modules, numpy only.

A leaf module: it imports numpy and nothing of ours, so :mod:`~texfusion_rt.mesh`,
:mod:`~texfusion_rt.uv`, :mod:`~texfusion_rt.raycast`, :mod:`~texfusion_rt.texsize` and
:mod:`~texfusion_rt.outputs` can all build on it without importing each other.

- :func:`triangle_areas` -- areas of 2D (UV) or 3D triangles.
- :func:`weld_vertices` -- merge vertices at identical positions.
- :func:`smooth_normals` -- area-weighted vertex normals, shared across UV seams.
- :func:`sample_surface` -- area-uniform random points on the surface.
"""

from __future__ import annotations

import numpy as np


def triangle_areas(tri: np.ndarray) -> np.ndarray:
    """Areas of triangles. tri : (m, 3, 2) or (m, 3, 3). Returns (m,) float64."""
    tri = np.asarray(tri, np.float64)
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    if tri.shape[-1] == 2:
        return 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    return 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)


def weld_vertices(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices at identical positions, so that xatlas sees connected surfaces: a triangle
    soup (STL) or a mesh split along discarded UV seams would otherwise become one chart per
    piece. vertices (n, 3), faces (m, 3) -> (n', 3), (m, 3)."""
    uniq, inverse = np.unique(np.asarray(vertices, np.float64), axis=0, return_inverse=True)
    return uniq, inverse.reshape(-1)[np.asarray(faces)]


def smooth_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals that ignore UV seams.

    Vertices at the same position (copies made for a UV seam) share one normal, so shading is
    smooth across seams. vertices (n, 3) float, faces (m, 3) int. Returns (n, 3) float32 unit
    vectors; a vertex with no non-degenerate face gets +y.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    _, weld = np.unique(v, axis=0, return_inverse=True)
    weld = weld.reshape(-1)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2 * area
    corner = weld[f].reshape(-1)  # welded vertex of each face corner
    k = int(weld.max()) + 1
    acc = np.stack([np.bincount(corner, weights=np.repeat(fn[:, a], 3), minlength=k) for a in range(3)], 1)
    n = acc[weld]
    length = np.linalg.norm(n, axis=1)
    bad = length < 1e-20
    n[bad] = (0.0, 1.0, 0.0)
    length[bad] = 1.0
    return (n / length[:, None]).astype(np.float32)


def sample_surface(vertices: np.ndarray, faces: np.ndarray, count: int, rng: np.random.Generator):
    """Area-uniform random surface points. Returns points (count, 3) float64 and face (count,) int64."""
    tri = np.asarray(vertices, np.float64)[faces]
    area = triangle_areas(tri)
    face = rng.choice(len(faces), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    b = np.stack([1 - s, s * (1 - r2), s * r2], axis=-1)
    return np.einsum("kj,kjc->kc", b, tri[face]), face
