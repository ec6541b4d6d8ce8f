"""Bake a surface colour function into a UV texture (paper 4.2.2, last step; DESIGN.md stage 10).

"After optimization, we compute the spatial coordinate of the centers of each pixel in a
high-resolution texture map, and query f_phi to predict RGB values for the texture map."
This module does everything around that query, in numpy (scipy for the nearest-neighbour
searches, imported lazily):

1. :func:`rasterize_uv` -- rasterize the UV atlas at texel centers: for every texel whose center
   lies inside a UV triangle, the face, its barycentric weights and the 3D surface point, i.e. the
   paper's "spatial coordinate of the center of each pixel" that the colour field is queried at.
2. :func:`seen_by_samples` -- which of those surface points some camera saw (a decoded-view pixel
   landed near it); its mean is the report's texture coverage.
3. :func:`fill_unseen` -- hole fill: a texel no camera saw takes the colour of the *nearest seen
   surface point in 3D* (Euclidean, scipy cKDTree over the seen texels' surface points). 3D rather
   than texture space because a whole UV island can be unseen (the underside of an object is
   often its own chart), and then nothing in texture space is near; the price is that colour can
   jump across a thin gap in space (between two fingers), which is a better failure than black.
4. :func:`pad_islands` -- dilate every UV island by ``pad_texels`` (default 16, at least 8 is
   what bilinear filtering and the first mipmap levels need) with the colour of the nearest
   island texel in texture space (chessboard distance), so filtering at an island border never
   reads background.
5. :func:`bake_texture` -- 3 then the scatter into the image, then 4, then a flat fill of what is
   left (the mean colour), in that order.

In a run: ``r = rasterize_uv(...)``; ``colors = query_colors(field, r.xyz)``;
``seen = seen_by_samples(r.xyz, training_xyz)`` (report coverage = ``seen.mean()``);
``texture = bake_texture(r, colors, seen=seen)``.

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
from typing import Callable

import numpy as np

from .errors import ConfigError, MeshError

MAX_TEXTURE_SIZE = 16384
DEFAULT_PAD_TEXELS = 16
# Candidate texel centers (triangle bounding-box cells) tested per chunk; bounds the transient
# memory of the rasterizer to about 60 bytes per candidate.
DEFAULT_CHUNK = 1 << 21
# A texel center this far outside a triangle (in barycentric weight) still counts as inside, so
# centers exactly on a shared edge are never lost to rounding; the "most inside" rule then picks one.
_EDGE_EPS = 1e-7
#: Hole fill copies from a seen point at most (1 + this) times as far as the nearest one.
HOLE_FILL_EPS = 0.25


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


def seen_by_samples(
    xyz: np.ndarray,
    sample_xyz: np.ndarray,
    radius: float | None = None,
) -> np.ndarray:
    """Which texel surface points some camera saw.

    A texel counts as seen when a sample -- the surface point of a decoded-view pixel, the
    colour field's training point -- lies within ``radius`` of its surface point in 3D.

    Parameters
    ----------
    xyz : (k, 3) float
        Texel surface points (``UVRaster.xyz``).
    sample_xyz : (n, 3) float
        Surface points of the hit pixels of all views.
    radius : float, optional
        World-space distance. Default: twice the 99th percentile of the distance between a
        sample and its nearest other *distinct* sample (from at most 20 000 samples at a fixed
        stride, so deterministic): the sparsest regularly sampled surface -- seen by one view,
        obliquely -- still counts as seen, with room for a missed pixel. On the bunny with the 9
        object cameras at 512 x 512 this agrees with exact ray visibility on 98% of the texels
        (the median spacing instead would miss 8% of visible texels at grazing angles).
        Samples closer than ``1e-7`` of the samples' extent count as one point: two cameras
        mirrored across a plane hit the same points of it, and with every sample's nearest
        neighbour its own copy the spacing (and with it the radius and the coverage) would be 0.

    Returns
    -------
    (k,) bool
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(sample_xyz, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    if pts.shape[0] == 0 or q.shape[0] == 0:
        return np.zeros(q.shape[0], dtype=bool)
    tree = cKDTree(pts, balanced_tree=False, compact_nodes=False)
    if radius is None:
        radius = 2.0 * _sample_spacing(tree, pts)
    radius = float(radius)
    if not np.isfinite(radius) or radius < 0:
        raise ConfigError(f"seen radius {radius} must be a finite distance >= 0")
    d, _ = tree.query(q, k=1, distance_upper_bound=radius * (1.0 + 1e-9) + 1e-12, workers=-1)
    return np.isfinite(d)


def _sample_spacing(tree, pts: np.ndarray, n_probe: int = 20000, tol: float = 1e-7) -> float:
    """99th percentile of the distance from a sample to its nearest distinct sample.

    tree : cKDTree of pts, (n, 3) float64. Probes at most ``n_probe`` samples at a fixed stride.
    Samples within ``tol`` times the samples' extent of each other are the same point
    (coinciding samples of mirrored cameras). 0 when there are no two distinct samples.
    """
    from scipy.spatial import cKDTree

    n = pts.shape[0]
    extent = float(np.max(np.ptp(pts, axis=0))) if n else 0.0
    if n < 2 or extent <= 0:
        return 0.0
    same = tol * extent
    probe = pts[:: max(1, n // n_probe)]
    d, _ = tree.query(probe, k=min(8, n))
    nearest = np.where(d > same, d, np.inf).min(axis=1)  # a copy of the probe is no neighbour
    todo = ~np.isfinite(nearest)
    if todo.any():
        # more copies than neighbours asked for: search the distinct points (one per cell of
        # side ``same``; two copies on either side of a cell border are still within 2 cells)
        distinct = np.unique(np.floor((pts - pts.min(axis=0)) / same), axis=0) * same + pts.min(axis=0)
        if distinct.shape[0] > 1:
            d, _ = cKDTree(distinct).query(probe[todo], k=min(8, distinct.shape[0]))
            nearest[todo] = np.where(d > 2.0 * same, d, np.inf).min(axis=1)
    nearest = nearest[np.isfinite(nearest)]
    return float(np.quantile(nearest, 0.99)) if nearest.size else 0.0


def fill_unseen(colors: np.ndarray, xyz: np.ndarray, seen: np.ndarray, *, eps: float = HOLE_FILL_EPS) -> np.ndarray:
    """Hole fill: every unseen texel takes the colour of the nearest seen surface point in 3D.

    The search is approximate by a factor: the chosen seen point is at most ``1 + eps`` times as
    far as the nearest one (scipy's cKDTree ``eps``). Exact search (``eps=0``) is several times
    slower on large holes, whose texels are far from every seen point (the underside of a mesh).

    Parameters
    ----------
    colors : (k, C) float
        Colour of each covered texel (the colour field at ``xyz``).
    xyz : (k, 3) float
        Their surface points.
    seen : (k,) bool
        Seen by some camera (:func:`seen_by_samples`).
    eps : float
        Relative slack of the nearest-point search, >= 0.

    Returns
    -------
    (k, C) float32
        A new array; seen texels keep their colour. With no seen texel at all, the colours are
        returned unchanged (there is nothing to copy from).
    """
    from scipy.spatial import cKDTree

    out = np.array(colors, dtype=np.float32, copy=True)
    seen = np.asarray(seen, dtype=bool).reshape(-1)
    pts = np.asarray(xyz).reshape(-1, 3)
    if out.shape[0] != pts.shape[0] or seen.shape[0] != pts.shape[0]:
        raise ValueError(f"colors {out.shape}, xyz {pts.shape} and seen {seen.shape} disagree in length")
    if seen.all() or not seen.any():
        return out
    src = np.flatnonzero(seen)
    dst = np.flatnonzero(~seen)
    tree = cKDTree(pts[src].astype(np.float64), balanced_tree=False, compact_nodes=False)
    _, nearest = tree.query(pts[dst].astype(np.float64), k=1, eps=float(eps), workers=-1)
    del tree
    out[dst] = out[src[nearest]]
    return out


def pad_islands(
    texture: np.ndarray,
    mask: np.ndarray,
    pad_texels: int | None = DEFAULT_PAD_TEXELS,
) -> tuple[np.ndarray, np.ndarray]:
    """Dilate every UV island: background texels near an island take its nearest texel's colour.

    Distances are chessboard (Chebyshev) distances in texels, ``max(|d row|, |d col|)``: a
    background texel within ``pad_texels`` of an island copies the colour of a nearest island
    texel; between two islands the nearer one wins (a Voronoi split of the gap). So any square
    block of up to ``pad_texels + 1`` texels that touches an island -- a bilinear footprint
    (2 x 2), a mipmap texel of level ``log2(pad_texels)`` (16 x 16 for the default) -- reads
    only island colours.

    Parameters
    ----------
    texture : (H, W, C) float
        Valid where ``mask``; other values are ignored.
    mask : (H, W) bool
        Island texels (``UVRaster.mask``).
    pad_texels : int or None
        Dilation radius in texels, >= 0; ``None`` fills the whole background.

    Returns
    -------
    texture : (H, W, C) float32
        A new array, padded.
    filled : (H, W) bool
        ``mask`` or padded.
    """
    img = np.array(texture, dtype=np.float32, copy=True)
    return _pad_islands_inplace(img, mask, pad_texels)


def _pad_islands_inplace(img: np.ndarray, mask: np.ndarray, pad_texels: int | None) -> tuple[np.ndarray, np.ndarray]:
    from scipy import ndimage

    m = np.asarray(mask, dtype=bool)
    if img.ndim != 3 or m.shape != img.shape[:2]:
        raise ValueError(f"texture {img.shape} must be (H, W, C) and mask {m.shape} (H, W)")
    if pad_texels is not None and (int(pad_texels) != pad_texels or pad_texels < 0):
        raise ConfigError(f"island padding {pad_texels!r} must be a whole number of texels >= 0")
    if not m.any() or m.all() or pad_texels == 0:
        return img, m.copy()
    H, W = m.shape
    # Only the region within pad_texels of an island needs distances: crop to the islands'
    # bounding box grown by the pad (the whole image when it is None).
    rows, cols = np.nonzero(m.any(1))[0], np.nonzero(m.any(0))[0]
    g = H + W if pad_texels is None else int(pad_texels)
    r0, r1 = max(rows[0] - g, 0), min(rows[-1] + g + 1, H)
    c0, c1 = max(cols[0] - g, 0), min(cols[-1] + g + 1, W)
    sub = m[r0:r1, c0:c1]
    # Chessboard distance (exact with a 3 x 3 chamfer, and about 6 x faster than the Euclidean
    # transform at 4096^2), with the index of the nearest island texel.
    dist, (ir, ic) = ndimage.distance_transform_cdt(~sub, metric="chessboard", return_indices=True)
    grow = ~sub if pad_texels is None else (~sub) & (dist <= int(pad_texels))
    del dist
    view = img[r0:r1, c0:c1]
    view[grow] = view[ir[grow], ic[grow]]
    filled = m.copy()
    filled[r0:r1, c0:c1] |= grow
    return img, filled


def bake_texture(
    raster: UVRaster,
    colors: np.ndarray,
    *,
    seen: np.ndarray | None = None,
    pad_texels: int | None = DEFAULT_PAD_TEXELS,
    background: np.ndarray | float | None = None,
) -> np.ndarray:
    """Assemble the texture image from per-texel colours: hole fill, scatter, pad, fill.

    Parameters
    ----------
    raster : UVRaster
    colors : (k, C) float
        Colour of each covered texel, in ``raster.texel`` order (the colour field queried at
        ``raster.xyz``). Values are kept as given (no clipping).
    seen : (k,) bool, optional
        Texels some camera saw; the others are hole-filled from the nearest seen surface point
        (:func:`fill_unseen`). ``None``: all are trusted.
    pad_texels : int or None
        Island dilation (:func:`pad_islands`).
    background : (C,) float or float, optional
        Colour of texels beyond the padding. Default: the mean colour of the covered texels,
        so even deep mipmap levels stay near the object's colours.

    Returns
    -------
    (H, W, C) float32
        Row 0 at the top (module convention).
    """
    H, W = raster.tex_shape
    col = np.asarray(colors, dtype=np.float32)
    if col.ndim != 2 or col.shape[0] != raster.n_covered:
        raise ValueError(f"colors have shape {col.shape}; expected ({raster.n_covered}, C)")
    if seen is not None:
        col = fill_unseen(col, raster.xyz, seen)
    C = col.shape[1]
    if background is None:
        bg = col.mean(0) if col.shape[0] else np.zeros(C, np.float32)
    else:
        bg = np.broadcast_to(np.asarray(background, dtype=np.float32), (C,))
    img = np.empty((H * W, C), dtype=np.float32)
    img[:] = bg
    img[raster.texel] = col
    img, _ = _pad_islands_inplace(img.reshape(H, W, C), raster.mask, pad_texels)
    return img


def query_colors(
    field: Callable[[np.ndarray], np.ndarray],
    xyz: np.ndarray,
    *,
    chunk: int = 1 << 18,
) -> np.ndarray:
    """The paper's "query f_phi to predict RGB values" at texel surface points, in chunks.

    field : maps (n, 3) float32 surface points to (n, C) colours (the colour field's forward
    pass). xyz : (k, 3) float32 (``UVRaster.xyz``). chunk : points per call, bounding the field's
    activation memory (a 4096^2 texture has about 10 million covered texels). Returns (k, C)
    float32.
    """
    pts = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    out: np.ndarray | None = None
    for s in range(0, pts.shape[0], int(chunk)):
        c = np.asarray(field(pts[s : s + chunk]), dtype=np.float32)
        n = min(chunk, pts.shape[0] - s)
        if c.ndim != 2 or c.shape[0] != n:
            raise ValueError(f"colour field returned shape {c.shape} for {n} points; expected ({n}, C)")
        if out is None:
            out = np.empty((pts.shape[0], c.shape[1]), dtype=np.float32)
        out[s : s + n] = c
    if out is None:
        probe = np.asarray(field(np.zeros((1, 3), np.float32)), dtype=np.float32)
        out = np.empty((0, probe.shape[-1]), dtype=np.float32)
    return out
