"""Rasterize a UV atlas at texel centers: the texel -> surface point map (paper 4.2.2), numpy only.

"After optimization, we compute the spatial coordinate of the centers of each pixel in a
high-resolution texture map": :func:`rasterize_uv` finds, for every texel whose center lies inside
a UV triangle, the face, its barycentric weights and the 3D surface point (a :class:`UVRaster`).
The bake (:mod:`texfusion_rt.bake`) queries the colour field there; the atlas checks
(:func:`texfusion_rt.uv.uv_overlap_fraction`) count the covered texels.

Conventions (see :mod:`texfusion_rt.gbuffer`): ``u`` right, ``v`` up, origin at the bottom-left
of the image; a texture is ``(H, W, C)`` with row 0 at the top; texel ``(row, col)`` has its
center at ``u = (col + 0.5) / W``, ``v = 1 - (row + 0.5) / H``; flat texel index
``row * W + col``. Here "texel space" is ``x = u W`` (to the right), ``y = (1 - v) H``
(downwards), so texel ``(row, col)`` has its center at ``(x, y) = (col + 0.5, row + 0.5)``.

Which triangle owns a texel center that two triangles both contain (a shared edge, or an atlas
whose charts overlap): the one whose smallest barycentric weight is largest ("most inside"),
ties to the higher face index. This makes the result independent of chunking.
UVs outside [0, 1] are not wrapped: texels are looked up only inside the image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ConfigError, MeshError

MAX_TEXTURE_SIZE = 16384
# Candidate texel centers (triangle bounding-box cells) tested per chunk; bounds the transient
# memory of the rasterizer to about 60 bytes per candidate.
DEFAULT_CHUNK = 1 << 21
# A texel center this far outside a triangle (in barycentric weight) still counts as inside, so
# centers exactly on a shared edge are never lost to rounding; the "most inside" rule then picks one.
_EDGE_EPS = 1e-7


@dataclass(frozen=True, eq=False)
class UVRaster:
    """The UV atlas rasterized at texel centers.

    Attributes
    ----------
    tex_shape : (int, int)
        ``(H, W)`` of the texture.
    face : (H, W) int32
        Face whose UV triangle contains the texel center, -1 where none does (background).
    texel : (k,) int64
        Flat indices ``row * W + col`` of the covered texels, ascending.
    texel_face : (k,) int32
        ``face.ravel()[texel]``.
    bary : (k, 3) float32
        Barycentric weights of the texel center in its face's UV triangle (each >= 0, sum 1),
        in the order of the face's corners.
    xyz : (k, 3) float32
        The surface point of the texel center: ``bary @ vertices[faces[texel_face]]``.
    """

    tex_shape: tuple[int, int]
    face: np.ndarray
    texel: np.ndarray
    texel_face: np.ndarray
    bary: np.ndarray
    xyz: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool: texel center covered by the atlas."""
        return self.face >= 0

    @property
    def n_covered(self) -> int:
        return int(self.texel.size)

    @property
    def atlas_fraction(self) -> float:
        """Fraction of the image's texels covered by the atlas."""
        H, W = self.tex_shape
        return self.n_covered / float(H * W)


def _check_tex_shape(tex_shape) -> tuple[int, int]:
    try:
        H, W = (int(s) for s in tex_shape)
    except (TypeError, ValueError):
        raise ConfigError(f"texture size {tex_shape!r} is not a pair of integers (H, W)") from None
    if not (1 <= H <= MAX_TEXTURE_SIZE and 1 <= W <= MAX_TEXTURE_SIZE):
        raise ConfigError(f"texture size {H}x{W} is out of range; each side must be 1..{MAX_TEXTURE_SIZE}")
    return H, W


def _check_mesh(vertices, faces, uv, uv_faces) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    t = np.asarray(uv, dtype=np.float64)
    tf = f if uv_faces is None else np.asarray(uv_faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise MeshError(f"vertices have shape {v.shape}; expected (n, 3)")
    if t.ndim != 2 or t.shape[1] != 2:
        raise MeshError(f"uv has shape {t.shape}; expected (n_uv, 2)")
    for name, arr, n in (("faces", f, len(v)), ("uv_faces", tf, len(t))):
        if arr.ndim != 2 or arr.shape[1] != 3 or len(arr) == 0:
            raise MeshError(f"{name} have shape {arr.shape}; expected (m, 3) with m >= 1")
        if not np.issubdtype(arr.dtype, np.integer):
            raise MeshError(f"{name} have dtype {arr.dtype}; expected integers")
        if arr.min() < 0 or arr.max() >= n:
            raise MeshError(f"{name} index {int(arr.min())}..{int(arr.max())} out of range 0..{n - 1}")
    if len(tf) != len(f):
        raise MeshError(f"uv_faces has {len(tf)} rows but faces has {len(f)}; expected one UV triangle per face")
    if not np.all(np.isfinite(v)):
        raise MeshError("vertices contain NaN or infinite coordinates")
    return v, f.astype(np.int64), t, tf.astype(np.int64)


def rasterize_uv(
    vertices: np.ndarray,
    faces: np.ndarray,
    uv: np.ndarray,
    tex_shape: tuple[int, int],
    *,
    uv_faces: np.ndarray | None = None,
    chunk: int = DEFAULT_CHUNK,
) -> UVRaster:
    """Rasterize the UV atlas at texel centers (the texel -> surface point map of paper 4.2.2).

    Vectorized by chunks of triangles: each triangle's bounding box in texel space lists its
    candidate texel centers, a chunk tests about ``chunk`` candidates at once by their
    barycentric weights, and a big triangle is split into row bands so no chunk grows past it.

    Notation: ``(x, y)`` texel-space position ``(u W, (1 - v) H)``; ``b = (b0, b1, b2)``
    barycentric weights with ``(x, y) = b0 t0 + b1 t1 + b2 t2`` for the UV corners ``t_i``;
    the surface point is ``b0 p0 + b1 p1 + b2 p2`` for the face's 3D corners ``p_i``.

    Parameters
    ----------
    vertices : (n, 3) float
        3D positions.
    faces : (m, 3) int
        Triangles into ``vertices``.
    uv : (n_uv, 2) float
        Texture coordinates (module convention: v up, origin bottom-left).
    tex_shape : (H, W)
    uv_faces : (m, 3) int, optional
        Triangles into ``uv``; defaults to ``faces`` (per-vertex UVs, trimesh's layout).
    chunk : int
        Candidate texel centers per vectorized step (memory bound, not a result parameter).

    Returns
    -------
    UVRaster
        Degenerate UV triangles (zero area, non-finite UVs) cover nothing.
    """
    H, W = _check_tex_shape(tex_shape)
    v, f, t, tf = _check_mesh(vertices, faces, uv, uv_faces)
    chunk = max(int(chunk), W)

    # Texel-space corners of every UV triangle: (m, 3, 2) float64.
    tri = t[tf]
    tx = tri[..., 0] * W
    ty = (1.0 - tri[..., 1]) * H
    x0, y0 = tx[:, 0], ty[:, 0]
    e1x, e1y = tx[:, 1] - x0, ty[:, 1] - y0
    e2x, e2y = tx[:, 2] - x0, ty[:, 2] - y0
    det = e1x * e2y - e2x * e1y
    ok = np.isfinite(det) & (np.abs(det) > 1e-12)
    # Inverse of [[e1x, e2x], [e1y, e2y]] maps (x - x0, y - y0) to (b1, b2).
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(ok, det, 1.0)
    i00, i01, i10, i11 = e2y * inv, -e2x * inv, -e1y * inv, e1x * inv

    # Bounding boxes of texel centers: col + 0.5 in [min x, max x], row + 0.5 in [min y, max y].
    with np.errstate(invalid="ignore"):
        c_lo = np.ceil(np.nan_to_num(tx.min(1)) - 0.5).clip(0, W)
        c_hi = np.floor(np.nan_to_num(tx.max(1)) - 0.5).clip(-1, W - 1)
        r_lo = np.ceil(np.nan_to_num(ty.min(1)) - 0.5).clip(0, H)
        r_hi = np.floor(np.nan_to_num(ty.max(1)) - 0.5).clip(-1, H - 1)
    n_c = np.maximum(c_hi - c_lo + 1, 0).astype(np.int64)
    n_r = np.maximum(r_hi - r_lo + 1, 0).astype(np.int64)
    n_r[~ok] = 0
    keep = np.nonzero((n_c > 0) & (n_r > 0))[0]

    # Work items (face, first row, rows, first col, cols); a big bounding box becomes row bands.
    rows_per_item = np.maximum(chunk // np.maximum(n_c[keep], 1), 1)
    n_items = -(-n_r[keep] // rows_per_item)
    it_face = np.repeat(keep, n_items)
    band = np.arange(it_face.size) - np.repeat(np.cumsum(n_items) - n_items, n_items)
    it_rpi = np.repeat(rows_per_item, n_items)
    it_r0 = r_lo[it_face].astype(np.int64) + band * it_rpi
    it_nr = np.minimum(it_rpi, r_hi[it_face].astype(np.int64) + 1 - it_r0)
    it_c0 = c_lo[it_face].astype(np.int64)
    it_nc = n_c[it_face]
    it_cnt = it_nr * it_nc

    best = np.full(H * W, -np.inf, dtype=np.float32)  # "most inside" score of the owner so far
    owner = np.full(H * W, -1, dtype=np.int32)
    claim = np.zeros(H * W, dtype=np.int32)  # scratch: some candidate of each texel, per chunk
    bary12 = np.zeros((H * W, 2), dtype=np.float32)  # (b1, b2) of the owner
    ends = np.cumsum(it_cnt)
    start = 0
    while start < it_face.size:
        # Items [start, stop) hold at most `chunk` candidates (at least one item).
        base = ends[start] - it_cnt[start]
        stop = max(int(np.searchsorted(ends, base + chunk, side="right")), start + 1)
        texel, score, fi, b12 = _chunk_candidates(
            it_face[start:stop], it_r0[start:stop], it_nr[start:stop], it_c0[start:stop], it_nc[start:stop],
            W, x0, y0, i00, i01, i10, i11,
        )
        texel, score, fi, b12 = _best_per_texel(texel, score, fi, b12, claim)
        # Against the owners from earlier chunks: faces there are lower, so ties go to this chunk.
        win = score >= best[texel]
        best[texel[win]] = score[win]
        owner[texel[win]] = fi[win]
        bary12[texel[win]] = b12[win]
        start = stop
    del best, claim

    texel = np.flatnonzero(owner >= 0).astype(np.int64)
    texel_face = owner[texel]
    bary = np.empty((texel.size, 3), dtype=np.float32)
    bary[:, 1:] = bary12[texel]
    del bary12
    bary[:, 0] = 1.0 - bary[:, 1] - bary[:, 2]
    np.clip(bary, 0.0, None, out=bary)  # centers on an edge may be -_EDGE_EPS outside
    bary /= bary.sum(1, keepdims=True)
    # Surface point p0 + b1 (p1 - p0) + b2 (p2 - p0), per-face terms in float32 (the output's type).
    p0 = v[f[:, 0]]
    e1 = (v[f[:, 1]] - p0).astype(np.float32)
    e2 = (v[f[:, 2]] - p0).astype(np.float32)
    p0 = p0.astype(np.float32)
    xyz = np.empty((texel.size, 3), dtype=np.float32)
    for s in range(0, texel.size, chunk):
        ff, b = texel_face[s : s + chunk], bary[s : s + chunk]
        xyz[s : s + chunk] = p0[ff] + b[:, 1:2] * e1[ff] + b[:, 2:3] * e2[ff]
    return UVRaster(
        tex_shape=(H, W),
        face=owner.reshape(H, W),
        texel=texel,
        texel_face=texel_face,
        bary=bary,
        xyz=xyz,
    )


def _chunk_candidates(face, r0, nr, c0, nc, W, x0, y0, i00, i01, i10, i11):
    """Texel centers inside the triangles of some work items.

    Items: face (j,) int64, rows ``r0 .. r0 + nr - 1``, cols ``c0 .. c0 + nc - 1`` (int64 each).
    Returns texel (n,) int64 flat index, score (n,) float32 smallest barycentric weight, face (n,)
    int32 and (b1, b2) (n, 2) float32, for the candidates with score >= -_EDGE_EPS (in item, row, col order).
    """
    # Two-level expansion, no integer division: items -> rows -> cols.
    row_item = np.repeat(np.arange(face.size), nr)
    rr = r0[row_item] + (np.arange(row_item.size) - np.repeat(np.cumsum(nr) - nr, nr))
    fr = face[row_item]
    # b1, b2 are affine in the column along a row: b = (per-row offset) + (per-face slope) * col.
    py = rr + 0.5 - y0[fr]
    off1 = i00[fr] * (0.5 - x0[fr]) + i01[fr] * py
    off2 = i10[fr] * (0.5 - x0[fr]) + i11[fr] * py
    ncr = nc[row_item]
    cand_row = np.repeat(np.arange(row_item.size), ncr)
    cc = c0[row_item][cand_row] + (np.arange(cand_row.size) - np.repeat(np.cumsum(ncr) - ncr, ncr))
    fc = fr[cand_row]
    b1 = off1[cand_row] + i00[fc] * cc
    b2 = off2[cand_row] + i10[fc] * cc
    score = np.minimum(np.minimum(b1, b2), 1.0 - b1 - b2)
    inside = np.flatnonzero(score >= -_EDGE_EPS)
    texel = rr[cand_row[inside]] * W + cc[inside]
    b12 = np.stack([b1[inside], b2[inside]], axis=1).astype(np.float32)
    return texel, score[inside].astype(np.float32), fc[inside].astype(np.int32), b12


def _best_per_texel(texel, score, face, b12, claim):
    """Keep one candidate per texel: max score, ties to the higher face.

    claim : (H*W,) int32 scratch array (any content). Sorting is limited to the few texels that
    several candidates claim (shared edges, overlapping charts).
    """
    n = texel.size
    idx = np.arange(n, dtype=np.int32)
    claim[texel] = idx
    dup = claim[texel] != idx  # this candidate lost the write: its texel has several candidates
    if not dup.any():
        return texel, score, face, b12
    claim[texel] = 0
    claim[texel[dup]] = 1
    contested = claim[texel] == 1
    c = np.flatnonzero(contested)
    order = c[np.lexsort((face[c], score[c], texel[c]))]
    t_sorted = texel[order]
    last = np.ones(order.size, dtype=bool)
    last[:-1] = t_sorted[1:] != t_sorted[:-1]
    keep = np.concatenate([np.flatnonzero(~contested), order[last]])
    return texel[keep], score[keep], face[keep], b12[keep]
