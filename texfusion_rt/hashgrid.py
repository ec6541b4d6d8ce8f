"""Multiresolution hash encoding (instant-NGP, Mueller et al. 2022), numpy only, float32.

The encoding half of the colour field ``rgb = f_phi(hash(xyz))`` of :mod:`texfusion_rt.colorfield`:
corner rows and trilinear weights of a point at every level, the forward blend of the table
rows, and its backward as a sparse, per-row gradient.

Notation (code name -> instant-NGP symbol)
------------------------------------------
``xyz``      -> x, a point in the normalized mesh frame (inside [-0.5, 0.5]^3)
``res[l]``   -> N_l = floor(N_min * b^l), the cells across level ``l`` (``grid.resolutions()``)
``T``        -> T, rows per level table (``grid.table_size``)
``table``    -> theta, the L level tables stacked into one (L * T, F) array; level ``l`` is rows
                ``l*T .. (l+1)*T``
``feat``     -> y = concat_l trilinear_l(theta_l, xyz), the encoding, (L * F) values

Level ``l`` scales ``u = xyz + 0.5`` (clipped to [0, 1]^3) by ``N_l``; the 8 corners of the
containing cell index the table densely (``x + y (N_l+1) + z (N_l+1)^2``) when ``(N_l + 1)^3 <= T``,
else through the spatial hash ``(x * 1 XOR y * 2654435761 XOR z * 805459861) mod T`` of
instant-NGP (eq. 4 there); the cell's feature is the trilinear blend of the corners' vectors.

Layout: corner rows and weights are corner-major and point-contiguous, ``(8, L, n)``, so each
per-corner, per-level pass runs over a contiguous vector.
"""

from __future__ import annotations

from typing import Protocol, Sequence

import numpy as np

__all__ = ["GridLevels", "hash_corners", "init_table", "encode", "encode_backward", "gather_rows",
           "scatter_rows", "TABLE_INIT"]

_PRIMES = (np.uint32(1), np.uint32(2654435761), np.uint32(805459861))
TABLE_INIT = 1e-4  # table entries start uniform in [-1e-4, 1e-4] (instant-NGP)
_ENCODE_BLOCK = 32768  # points per block in hash_corners


class GridLevels(Protocol):
    """The grid a :func:`hash_corners` call encodes on (:class:`~texfusion_rt.colorfield.ColorFieldConfig` is one).

    levels : L. table_size : T, rows per level (a power of 2). resolutions() : the L ints N_l.
    """

    @property
    def levels(self) -> int: ...

    @property
    def table_size(self) -> int: ...

    def resolutions(self) -> Sequence[int]: ...


def init_table(rows: int, features: int, rng: np.random.Generator) -> np.ndarray:
    """A fresh stacked table: (rows, features) float32, uniform in [-TABLE_INIT, TABLE_INIT) (instant-NGP)."""
    # drawn in float32 (half the time of float64 for 4 M values)
    table = rng.random((rows, features), dtype=np.float32)
    table *= np.float32(2 * TABLE_INIT)
    table -= np.float32(TABLE_INIT)
    return table


# --------------------------------------------------------------------------------------------
# Corner rows and trilinear weights
# --------------------------------------------------------------------------------------------


def hash_corners(points: np.ndarray, grid: GridLevels) -> tuple[np.ndarray, np.ndarray]:
    """Table rows and trilinear weights of the 8 cell corners at every level (instant-NGP eq. 4).

    points : (n, 3) float, normalized mesh frame; coordinates outside [-0.5, 0.5] are clamped.
    grid : the levels to encode on (:class:`GridLevels`).
    Returns, corner-major and point-contiguous,

    - ``rows`` (8, L, n) int32: global row ``l * T + local`` into the stacked (L * T, F) table;
      corner ``c`` sits at offset ``(c & 1, (c >> 1) & 1, (c >> 2) & 1)`` in (x, y, z) from the
      cell's lowest vertex;
    - ``weights`` (8, L, n) float32: the trilinear weight ``prod_axis (f if bit else 1 - f)`` of
      each corner, ``f`` the point's position inside its cell; they sum to 1 over the corners.

    Level ``l`` scales ``xyz + 0.5`` by ``N_l``. A dense level indexes vertex ``(x, y, z)`` as
    ``x + y (N_l + 1) + z (N_l + 1)^2``; a hashed one as ``(x * 1 XOR y * 2654435761 XOR
    z * 805459861) mod T`` with uint32 products wrapping modulo 2^32, as in instant-NGP. Every
    point is encoded on its own: the result for a point does not depend on the others.
    """
    pts = np.asarray(points)
    n, L = pts.shape[0], grid.levels
    rows = np.empty((8, L, n), np.uint32)
    weights = np.empty((8, L, n), np.float32)
    # blocks of points keep every temporary in cache (one pass over all points at once runs
    # about 4x slower, mostly page faults on fresh temporaries)
    for s in range(0, n, _ENCODE_BLOCK):
        e = min(n, s + _ENCODE_BLOCK)
        _hash_block(pts[s:e], grid, rows[:, :, s:e], weights[:, :, s:e])
    return rows.view(np.int32), weights


def _hash_block(pts: np.ndarray, grid: GridLevels, rows: np.ndarray, weights: np.ndarray) -> None:
    """:func:`hash_corners` of pts (b, 3) into rows (8, L, b) uint32 and weights (8, L, b) views."""
    T = grid.table_size
    u = np.clip(pts.astype(np.float32).T + np.float32(0.5), 0.0, 1.0)  # (3, b), rows contiguous
    u = np.ascontiguousarray(u)
    tmask = np.uint32(T - 1)
    for l, res in enumerate(grid.resolutions()):
        pos = u * np.float32(res)
        cell = np.minimum(np.floor(pos), np.float32(res - 1))
        f = pos - cell
        g = 1.0 - f
        c0 = cell.astype(np.uint32)  # (3, b)
        c1 = c0 + np.uint32(1)
        if (res + 1) ** 3 <= T:  # dense level: one row per grid vertex
            mult = (np.uint32(1), np.uint32(res + 1), np.uint32((res + 1) ** 2))
            op = np.add
        else:
            mult = _PRIMES
            op = np.bitwise_xor
        # per axis, the two corner coordinates times their multiplier, reduced mod T (T is a
        # power of 2, so masking each term before XOR equals masking the result; dense terms
        # never reach T); the row offset l * T lies above the mask bits and is added once
        base = np.uint32(l * T)
        ax = [(c[0] * mult[0]) & tmask for c in (c0, c1)]
        ay = [(c[1] * mult[1]) & tmask for c in (c0, c1)]
        az = [((c[2] * mult[2]) & tmask) + base for c in (c0, c1)]
        axy = [op(ax[k & 1], ay[k >> 1]) for k in range(4)]
        wxy = [(f if k & 1 else g)[0] * (f if k & 2 else g)[1] for k in range(4)]
        wz = (g[2], f[2])
        for k in range(8):
            op(axy[k & 3], az[k >> 2], out=rows[k, l])
            np.multiply(wxy[k & 3], wz[k >> 2], out=weights[k, l])


# --------------------------------------------------------------------------------------------
# Moving table rows
# --------------------------------------------------------------------------------------------


def _row_view(a: np.ndarray) -> np.ndarray | None:
    """(M, F) contiguous -> (M,) view with one item per row of 4, 8 or 16 bytes; None otherwise."""
    item = {4: np.int32, 8: np.int64, 16: np.complex128}.get(a.shape[1] * a.itemsize)
    if item is None or not a.flags.c_contiguous:
        return None
    return a.view(item).reshape(-1)


def gather_rows(table: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``table[rows]``: (M, F) float, rows (...) integer -> (..., F).

    Rows of 4, 8 or 16 bytes move as one int32 / int64 / complex128 item, which numpy gathers
    several times faster than ``table[rows]`` or ``take(axis=0)``.
    """
    flat = _row_view(table)
    if flat is None:
        return np.take(table, rows, axis=0)
    return np.take(flat, rows).view(table.dtype).reshape(*rows.shape, table.shape[1])


def scatter_rows(table: np.ndarray, rows: np.ndarray, values: np.ndarray) -> None:
    """``table[rows] = values`` for unique rows (u,), values (u, F), as :func:`gather_rows` moves them."""
    flat = _row_view(table)
    if flat is None:
        table[rows] = values
    else:
        flat[rows] = np.ascontiguousarray(values, table.dtype).view(flat.dtype).reshape(-1)


# --------------------------------------------------------------------------------------------
# Forward and backward of the encoding
# --------------------------------------------------------------------------------------------


def encode(table: np.ndarray, rows: np.ndarray, w: np.ndarray) -> np.ndarray:
    """y = concat_l sum_c w_c theta[row_c]: rows, w (8, L, n) -> (n, L * F), level-major features."""
    _, L, n = rows.shape
    F = table.shape[1]
    vals = gather_rows(table, rows)  # (8, L, n, F)
    if F == 2 and vals.dtype in (np.float32, np.float64):
        # the two features as one complex number: real * complex scales both in one pass,
        # about twice as fast as broadcasting over a trailing axis of 2 (and bit-identical)
        vals = vals.view(np.complex64 if vals.dtype == np.float32 else np.complex128)[..., 0]
        acc = w[0] * vals[0]
        for c in range(1, 8):
            acc += w[c] * vals[c]
        acc = acc.view(table.dtype).reshape(L, n, F)
    else:
        acc = w[0][..., None] * vals[0]
        for c in range(1, 8):
            acc += w[c][..., None] * vals[c]
    return acc.transpose(1, 0, 2).reshape(n, L * F)


def encode_backward(table: np.ndarray, rows: np.ndarray, w: np.ndarray,
                    d_feat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Backward of :func:`encode`: ``d theta[row_c] += w_c * dy_l``, as a sparse gradient.

    table : (L * T, F), only its shape and dtype are read. rows (8, L, k) int32, w (8, L, k) in
    the table's dtype, d_feat (k, L * F) dLoss/dy. Returns ``touched`` (u,) intp, ascending, the
    rows whose gradient is not exactly zero, and ``g_rows`` (u, F) in the table's dtype, their
    gradient; every other row's gradient is zero.
    """
    k = rows.shape[2]
    M, F = table.shape
    L = rows.shape[1]
    d_feat = d_feat.reshape(k, L, F).transpose(1, 0, 2)[None]  # (1, L, k, F)
    # scatter-added with bincount. The rows this batch reaches (a scan of L*T booleans) are
    # numbered 0..u-1 first, so bincount adds into a small, cache-resident output (1.7x faster
    # than into all L*T rows, same sums); it works in intp / float64, so both are converted
    # once here
    flat_rows = rows.reshape(-1).astype(np.intp)
    reached = np.zeros(M, np.bool_)
    reached[flat_rows] = True
    cand = np.flatnonzero(reached)
    local = np.empty(M, np.intp)
    local[cand] = np.arange(cand.size)
    inv = local[flat_rows]
    g_rows = np.stack([np.bincount(inv, weights=np.multiply(w, d_feat[..., f], dtype=np.float64).reshape(-1),
                                   minlength=cand.size) for f in range(F)], axis=1)
    keep = np.any(g_rows != 0, axis=1)
    return cand[keep], g_rows[keep].astype(table.dtype)
