"""Stage 4 of DESIGN.md: geometry buffers by ray casting (Embree through embreex, or numpy).

One ray API with two backends, checked against each other in the tests: :class:`EmbreeBackend`
(fast, float32) and :class:`NumpyBackend` (Moller-Trumbore over every triangle, float64: the
reference, for tests and for machines without embreex). Both return, per ray, the hit face
(-1 on a miss), the ray parameter ``t`` and Embree's barycentric ``(u, v)`` of the hit, with the
hit point ``(1 - u - v) p0 + u p1 + v p2``.

:class:`RayCaster` turns hits into :class:`~texfusion_rt.gbuffer.ViewBuffers`:

- Jacobian (:func:`uv_jacobian`): analytic, from ray differentials on the hit triangle (no
  neighbour differences). For a pixel ray ``o + s d(p, q)`` hitting the plane
  ``n . x = n . p0``, the hit point moves as ``dX/dp = s (d_p - d (n . d_p) / (n . d))`` (same
  for q), and UV moves as ``M dX`` with the per-face linear map ``M = T (E^T E)^-1 E^T``
  (E: the face's edge vectors, T: its UV edges). In texels, ``J = W H |du/dp dv/dq - du/dq dv/dp|``.
- Depth for SD2-depth: :func:`texfusion_rt.depth.sd2_depth` (the convention lives there), fed
  with this caster's pixel-center hits and coarse (float32) hits for its supersamples. A ray
  caster with ``depth_scale`` s > 1 also casts the depth map at s times the view resolution
  (``ViewBuffers.depth_image``), by the same rule, for a ControlNet, which reads depth at image
  resolution (s = the VAE scale factor).

Backends: :func:`ray_backend` builds one by name. Where embreex is not installed (no wheel for
the platform: it is an optional dependency there), "embree" falls back to the numpy backend with
a one-line warning: the same results, far slower on large meshes.
"""

from __future__ import annotations

import copy
import logging
from functools import lru_cache
from typing import Protocol

import numpy as np

from .cameras import Camera
from .depth import DepthOptions, sd2_depth
from .gbuffer import ViewBuffers, uv_to_texel
from .geometry import sample_surface  # noqa: F401  re-export: callers import it from here

log = logging.getLogger(__name__)


class RayBackend(Protocol):
    def intersect(self, origins: np.ndarray, directions: np.ndarray, refine: bool = True
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """origins (r, 3) or (3,), directions (r, 3) float64 -> face (r,) int64 (-1 on a miss),
        t (r,), u (r,), v (r,) float64.

        refine : exact hits (float64 t, u, v); False allows a faster, less precise answer where
        float32 ``t`` is enough (depth supersamples, previews).
        """


class EmbreeBackend:
    """Embree scene of one triangle mesh (float32 inside Embree)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        try:  # imported here: embreex is optional where no wheel exists (see ray_backend)
            from embreex import rtcore_scene
            from embreex.mesh_construction import TriangleMesh
        except ImportError:
            raise ImportError("embreex is missing: pip install embreex (or use backend='numpy')") from None
        self._scene = rtcore_scene.EmbreeScene()
        # keep references: Embree shares these buffers
        self._v = np.ascontiguousarray(vertices, np.float32)
        self._f = np.ascontiguousarray(faces, np.int32)
        TriangleMesh(self._scene, self._v, self._f)
        tri = np.asarray(vertices, np.float64)[np.asarray(faces)]
        # per face: p0, e1, e2 in one table so a hit gathers them with one fancy index
        self._tri = np.ascontiguousarray(np.concatenate([tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]], 1))

    def intersect(self, origins, directions, refine: bool = True):
        """See :class:`RayBackend`. ``refine`` recomputes t, u, v of the hit face in float64."""
        d64 = np.asarray(directions, np.float64).reshape(-1, 3)
        o = np.empty(d64.shape, np.float32)
        o[:] = origins
        res = self._scene.run(o, d64.astype(np.float32), output=1)
        face = res["primID"].astype(np.int64)
        face[res["geomID"] < 0] = -1
        t = res["tfar"].astype(np.float64)
        u = res["u"].astype(np.float64)
        v = res["v"].astype(np.float64)
        if refine:
            # Embree picks the face in float32; Moller-Trumbore on that face in float64 keeps the
            # barycentrics exact on small triangles far from the ray origin.
            k = np.flatnonzero(face >= 0)
            if k.size:
                tri = np.take(self._tri, face[k], axis=0)
                p0, e1, e2 = tri[:, 0:3], tri[:, 3:6], tri[:, 6:9]
                dk = d64[k]
                org = np.asarray(origins, np.float64)
                ok = org if org.ndim == 1 else np.broadcast_to(org, d64.shape)[k]
                pvec = _cross(dk, e2)
                det = _dot(pvec, e1)
                good = np.abs(det) > 1e-300
                inv = 1.0 / np.where(good, det, 1.0)
                tvec = ok - p0
                qvec = _cross(tvec, e1)
                u[k] = np.where(good, _dot(tvec, pvec) * inv, u[k])
                v[k] = np.where(good, _dot(dk, qvec) * inv, v[k])
                t[k] = np.where(good, _dot(e2, qvec) * inv, t[k])
        return face, t, u, v


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (k, 3) arrays (np.cross has a large fixed overhead)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of (k, 3) arrays."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


class NumpyBackend:
    """Reference ray caster: Moller-Trumbore against every triangle, float64, chunked."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, chunk: int = 2_000_000):
        tri = np.asarray(vertices, np.float64)[np.asarray(faces)]
        self.p0 = tri[:, 0]
        self.e1 = tri[:, 1] - tri[:, 0]
        self.e2 = tri[:, 2] - tri[:, 0]
        self.chunk = chunk

    def intersect(self, origins, directions, refine: bool = True):
        """See :class:`RayBackend`; always exact (float64), so ``refine`` changes nothing."""
        d_all = np.asarray(directions, np.float64).reshape(-1, 3)
        o_all = np.broadcast_to(np.asarray(origins, np.float64), d_all.shape)
        r = d_all.shape[0]
        m = self.p0.shape[0]
        face = np.full(r, -1, np.int64)
        tbest = np.full(r, np.inf)
        ub = np.zeros(r)
        vb = np.zeros(r)
        step = max(1, self.chunk // max(m, 1))
        for s in range(0, r, step):
            o = o_all[s : s + step, None, :]
            d = d_all[s : s + step, None, :]
            pvec = np.cross(d, self.e2[None])
            det = np.einsum("rmk,mk->rm", pvec, self.e1)
            ok = np.abs(det) > 1e-14
            inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
            tvec = o - self.p0[None]
            u = np.einsum("rmk,rmk->rm", tvec, pvec) * inv
            qvec = np.cross(tvec, self.e1[None])
            v = np.einsum("rmk,rmk->rm", d, qvec) * inv
            t = np.einsum("mk,rmk->rm", self.e2, qvec) * inv
            hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9)
            t = np.where(hit, t, np.inf)
            j = np.argmin(t, axis=1)
            rows = np.arange(j.size)
            tj = t[rows, j]
            got = np.isfinite(tj)
            sl = slice(s, s + step)
            face[sl] = np.where(got, j, -1)
            tbest[sl] = tj
            ub[sl] = np.where(got, u[rows, j], 0.0)
            vb[sl] = np.where(got, v[rows, j], 0.0)
        return face, tbest, ub, vb


def ray_backend(vertices: np.ndarray, faces: np.ndarray, backend: str = "embree") -> RayBackend:
    """The ray backend ``backend`` ("embree" or "numpy") of a triangle mesh.

    vertices (n, 3) float, faces (m, 3) int. "embree" without embreex installed gives the numpy
    backend, with one warning per process.
    """
    if backend == "embree":
        try:
            return EmbreeBackend(vertices, faces)
        except ImportError:
            _warn_numpy_fallback()
            return NumpyBackend(vertices, faces)
    if backend == "numpy":
        return NumpyBackend(vertices, faces)
    raise ValueError(f"unknown ray backend {backend!r}; expected 'embree' or 'numpy'")


@lru_cache(maxsize=1)
def _warn_numpy_fallback() -> None:
    log.warning("embreex is not installed (pip install embreex where a wheel exists); "
                "casting rays with the numpy backend, which is much slower on large meshes")


class RayCaster:
    """Geometry buffers of a mesh, for any camera and texture size.

    vertices (n, 3), faces (m, 3), uv (n, 2): a :class:`~texfusion_rt.mesh.PreparedMesh`'s arrays;
    uv None for surface points only (the UV, texel and Jacobian buffers are then zero).
    backend : "embree" (default) or "numpy" (the reference).
    depth_scale : s >= 1; s > 1 makes :meth:`buffers` also cast the depth map at s times the
    view resolution (``ViewBuffers.depth_image``), e.g. the VAE scale factor for a ControlNet.
    depth_options : the :class:`~texfusion_rt.depth.DepthOptions` of the depth maps
    :meth:`buffers` and :meth:`depth_map` make unless told otherwise (a model's
    ``Model.depth_options``: how it reads depth).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray | None = None,
                 backend: str = "embree", depth_scale: int = 1, depth_options: DepthOptions = DepthOptions()):
        self.depth_scale = _depth_scale(depth_scale)
        self.depth_options = depth_options
        self.vertices = np.asarray(vertices, np.float64)
        self.faces = np.asarray(faces, np.int64)
        self.uv = np.zeros((len(self.vertices), 2)) if uv is None else np.asarray(uv, np.float64)
        self.backend: RayBackend = ray_backend(self.vertices, self.faces, backend)
        tri = self.vertices[self.faces]
        e1 = tri[:, 1] - tri[:, 0]
        e2 = tri[:, 2] - tri[:, 0]
        n = np.cross(e1, e2)
        self.normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        # UV map per face: duv = M dX, M = T (E^T E)^-1 E^T (2 x 3), E = [e1 e2], T = [t1 t2]
        E = np.stack([e1, e2], axis=-1)  # (m, 3, 2)
        uvt = self.uv[self.faces]
        T = np.stack([uvt[:, 1] - uvt[:, 0], uvt[:, 2] - uvt[:, 0]], axis=-1)  # (m, 2, 2)
        self.uv_map = T @ np.linalg.pinv(E)  # (m, 2, 3)
        self.uv_tri = uvt
        # one gather table per hit: normal (3), uv0 (2), uv edges t1, t2 (4), M rows (6)
        self._face_table = np.ascontiguousarray(
            np.concatenate(
                [self.normals, uvt[:, 0], T[:, :, 0], T[:, :, 1], self.uv_map.reshape(-1, 6)], axis=1
            )
        )

    @classmethod
    def from_mesh(cls, mesh, backend: str = "embree", depth_scale: int = 1,
                  depth_options: DepthOptions = DepthOptions()) -> "RayCaster":
        """From a :class:`~texfusion_rt.mesh.PreparedMesh`."""
        return cls(mesh.vertices, mesh.faces, mesh.uv, backend=backend, depth_scale=depth_scale,
                   depth_options=depth_options)

    def with_depth(self, depth_scale: int, depth_options: DepthOptions | None = None) -> "RayCaster":
        """This ray caster (the same scene, shared) with another ``depth_scale`` and, unless None,
        other ``depth_options``: the depth maps a model reads (``Model.depth_scale``,
        ``Model.depth_options``)."""
        other = copy.copy(self)
        other.depth_scale = _depth_scale(depth_scale)
        if depth_options is not None:
            other.depth_options = depth_options
        return other

    def intersect(self, origins: np.ndarray, directions: np.ndarray):
        """Backend hits for rays: see :class:`RayBackend`."""
        return self.backend.intersect(origins, directions.reshape(-1, 3))

    def _intersect_coarse(self, origins: np.ndarray, directions: np.ndarray):
        """Hits where float32 t is enough (depth supersamples)."""
        return self.backend.intersect(origins, directions, refine=False)

    def buffers(
        self,
        camera: Camera,
        tex_shape: tuple[int, int],
        resolution: int | tuple[int, int] = 64,
        depth: DepthOptions | None | str = "own",
        within: np.ndarray | None = None,
    ) -> ViewBuffers:
        """All geometry buffers of ``camera`` at ``resolution`` for a ``tex_shape`` texture.

        depth : the depth map's options, ``"own"`` (default) the ray caster's ``depth_options``;
        None skips the depth map (zeros, and no ``depth_image``), e.g. for decoded-view ray
        casts. With ``depth_scale`` > 1 the depth map is also cast at that many times the
        resolution (``depth_image``). within : (h, w) bool, cast only these pixels' rays (the
        others are misses), e.g. a footprint write's subpixels inside the hit pixels; needs
        depth None.
        """
        h, w = (resolution, resolution) if np.isscalar(resolution) else tuple(resolution)
        H, W = int(tex_shape[0]), int(tex_shape[1])
        depth = self._depth_options(depth)
        eye, dirs = camera.pixel_rays(h, w)
        if within is None:
            face, t, bu, bv = self.intersect(eye, dirs)
        else:
            if depth is not None or np.shape(within) != (h, w):
                raise ValueError(f"buffers: within must be ({h}, {w}) bool and depth None")
            sel = np.flatnonzero(np.asarray(within, bool))
            face, t = np.full(h * w, -1, np.int64), np.full(h * w, np.inf)
            bu, bv = np.zeros(h * w), np.zeros(h * w)
            face[sel], t[sel], bu[sel], bv[sel] = self.intersect(eye, dirs.reshape(-1, 3)[sel])
        hit_flat = face >= 0
        pix = np.flatnonzero(hit_flat)
        f = face[pix]
        tk, uk, vk = t[pix], bu[pix], bv[pix]
        b = np.empty((pix.size, 3))
        b[:, 0] = 1.0 - uk - vk
        b[:, 1] = uk
        b[:, 2] = vk
        d = dirs.reshape(-1, 3)[pix]
        xyz_k = eye + tk[:, None] * d
        tab = np.take(self._face_table, f, axis=0)
        nrm = tab[:, 0:3]
        uv_k = tab[:, 3:5] + uk[:, None] * tab[:, 5:7] + vk[:, None] * tab[:, 7:9]
        nd = _dot(nrm, d)
        nrm_out = nrm * np.where(nd > 0, -1.0, 1.0)[:, None]

        jac_k = uv_jacobian(camera, (h, w), (H, W), tk, d, nrm, nd, tab[:, 9:15].reshape(-1, 2, 3))

        n = h * w
        hit = hit_flat.reshape(h, w)
        face_img = face.astype(np.int32).reshape(h, w)
        # one allocation for the per-pixel float images: bary (3), xyz (3), normal (3), uv (2)
        packed = np.zeros((n, 11), np.float32)
        packed[pix] = np.concatenate([b, xyz_k, nrm_out, uv_k], axis=1)
        packed = packed.reshape(h, w, 11)
        bary, xyz, normal, uv = packed[..., 0:3], packed[..., 3:6], packed[..., 6:9], packed[..., 9:11]
        texel_k = uv_to_texel(uv_k, (H, W))
        texel = np.full(n, -1, np.int64)
        texel[pix] = texel_k
        jac = np.zeros(n, np.float32)
        jac[pix] = jac_k
        depth_img = (
            sd2_depth(camera, h, w, hit_flat, t, self._intersect_coarse, depth) if depth is not None else np.zeros((h, w), np.float32)
        )
        s = self.depth_scale
        depth_hi = self.depth_map(camera, (s * h, s * w), depth) if depth is not None and s > 1 else None
        return ViewBuffers(
            camera=camera,
            height=h,
            width=w,
            tex_shape=(H, W),
            hit=hit,
            face=face_img,
            bary=bary,
            xyz=xyz,
            normal=normal,
            uv=uv,
            texel=texel.reshape(h, w),
            jacobian=jac.reshape(h, w),
            depth=depth_img,
            pix=pix.astype(np.int64),
            pix_texel=texel_k.astype(np.int64),
            depth_image=depth_hi,
        )

    def depth_map(self, camera: Camera, resolution: int | tuple[int, int],
                  depth: DepthOptions | str = "own") -> np.ndarray:
        """The depth map alone (h, w) float32 at ``resolution``: pixel-center rays (float32 hits,
        enough for inverse depth), then :func:`~texfusion_rt.depth.sd2_depth`'s supersampling and
        normalization (``depth``: as :meth:`buffers`)."""
        depth = self._depth_options(depth)
        h, w = (resolution, resolution) if np.isscalar(resolution) else tuple(resolution)
        # the broadcast form of the pixel-center rays (a zero offset): at 512 x 512 it is several
        # times faster than the matrix product pixel_rays uses without offsets
        eye, dirs = camera.pixel_rays(h, w, offsets=np.zeros((1, 2)))
        face, t, _, _ = self._intersect_coarse(eye, dirs.reshape(-1, 3))
        return sd2_depth(camera, h, w, face >= 0, t, self._intersect_coarse, depth)

    def _depth_options(self, depth: DepthOptions | None | str) -> DepthOptions | None:
        if isinstance(depth, str):
            if depth != "own":
                raise ValueError(f"depth {depth!r}: expected DepthOptions, None or 'own'")
            return self.depth_options
        return depth

    def surface_points(
        self, camera: Camera, resolution: int | tuple[int, int], offset: tuple[float, float] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Surface point of every pixel center, for decoded views (paper 4.2.2).

        offset : optional (dp, dq) sub-pixel shift of every ray (e.g. (0.5, 0.5): pixel corners).
        Returns xyz (h, w, 3) float32 (zeros on background) and hit (h, w) bool.
        """
        h, w = (resolution, resolution) if np.isscalar(resolution) else tuple(resolution)
        if offset is None:
            eye, dirs = camera.pixel_rays(h, w)
        else:
            eye, dirs = camera.pixel_rays(h, w, offsets=np.array([offset], np.float64))
        face, t, _, _ = self.intersect(eye, dirs)
        hit = face >= 0
        xyz = np.zeros((h * w, 3), np.float32)
        xyz[hit] = eye + t[hit, None] * dirs.reshape(-1, 3)[hit]
        return xyz.reshape(h, w, 3), hit.reshape(h, w)

    def visibility(self, cameras, points: np.ndarray) -> np.ndarray:
        """(len(cameras), n) bool: which camera sees which surface point."""
        pts = np.asarray(points, np.float64)
        out = np.zeros((len(cameras), len(pts)), bool)
        for i, cam in enumerate(cameras):
            pq, z = cam.project(pts, 2, 2)
            inside = (z > 0) & (pq[:, 0] >= 0) & (pq[:, 0] <= 2) & (pq[:, 1] >= 0) & (pq[:, 1] <= 2)
            idx = np.flatnonzero(inside)
            if idx.size == 0:
                continue
            eye = np.asarray(cam.eye, np.float64)
            d = pts[idx] - eye
            face, t, _, _ = self.backend.intersect(eye, d)
            out[i, idx] = (face >= 0) & (np.abs(t - 1.0) * np.linalg.norm(d, axis=1) < 1e-4)
        return out


def _depth_scale(value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"depth_scale {value!r} must be a positive integer")
    return int(value)


def uv_jacobian(camera: Camera, resolution: tuple[int, int], tex_shape: tuple[int, int], t: np.ndarray,
                d: np.ndarray, normal: np.ndarray, nd: np.ndarray, uv_map: np.ndarray) -> np.ndarray:
    """Screen-space UV Jacobian determinant, in texels per pixel, of hit pixels (module docstring).

    Notation: the pixel ray ``o + s d(p, q)`` hits the plane ``n . x = n . p0`` at ``s = t``, so
    ``dX/dp = t (d_p - d (n . d_p) / (n . d))`` (same for q) and ``duv/dp = M dX/dp``;
    ``J = W H |du/dp dv/dq - du/dq dv/dp|``.

    resolution : (h, w) of the view; tex_shape : (H, W) of the texture. t : (k,) float64 ray
    parameters, d : (k, 3) float64 ray directions, normal : (k, 3) float64 face normals n,
    nd : (k,) float64 ``n . d``, uv_map : (k, 2, 3) float64 per-face UV maps M of the hits.
    Returns (k,) float64.
    """
    h, w = resolution
    H, W = tex_shape
    # X(p, q) = o + s d with s = t; dX/dp = t (d_p - d (n.d_p) / (n.d)); duv/dp = M dX/dp
    right, up, _ = camera.basis()
    tanh = camera.tan_half_fov
    d_p = (2.0 * tanh / w) * right  # dd/dp
    d_q = -(2.0 * tanh / h) * up  # dd/dq
    M = uv_map
    Md = np.einsum("kij,kj->ki", M, d)  # (k, 2)
    Mpq = M.reshape(-1, 3) @ np.stack([d_p, d_q], axis=1)  # (2k, 2): rows (M d_p, M d_q) per uv axis
    Mpq = Mpq.reshape(-1, 2, 2)
    nd_safe = np.where(np.abs(nd) > 1e-300, nd, 1e-300)
    a = (normal @ d_p) / nd_safe
    c = (normal @ d_q) / nd_safe
    duv_dp = Mpq[:, :, 0] - Md * a[:, None]
    duv_dq = Mpq[:, :, 1] - Md * c[:, None]
    return (W * H) * t * t * np.abs(duv_dp[:, 0] * duv_dq[:, 1] - duv_dq[:, 0] * duv_dp[:, 1])
