"""Cameras, geometry buffers (Embree vs the numpy reference), Jacobian, depth, texture size.
Render / inverse-render properties are in test_projection.py."""

from __future__ import annotations

import builtins
import logging
import subprocess
import sys

import numpy as np
import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from conftest import REPO, modules_loaded_by

from texfusion_rt.cameras import (
    fit_fov,
    human_cameras,
    jitter_cameras,
    object_cameras,
    orbit_camera,
    sphere_fov,
    view_label,
)
from texfusion_rt import raycast
from texfusion_rt.depth import DepthOptions
from texfusion_rt.raycast import EmbreeBackend, NumpyBackend, RayCaster
from texfusion_rt.texsize import round_layout


# ---------------------------------------------------------------- cameras


def test_object_preset_geometry():
    cams = object_cameras(50.0)
    assert len(cams) == 9
    front = cams[0]
    assert np.allclose(front.eye, [1.5 * np.cos(np.radians(30)), 1.5 * np.sin(np.radians(30)), 0.0])
    assert front.label == "front"
    right, up, fwd = front.basis()
    assert fwd[0] < 0 and up[1] > 0  # looks towards -x, image up is world up
    top = cams[-1]
    assert np.allclose(top.eye, [0, 1.5, 0]) and top.label == "top"
    assert np.allclose(top.basis()[2], [0, -1, 0])
    assert [c.label for c in cams] == ["front", "front", "side", "rear", "rear", "rear", "side", "front", "top"]
    for c in cams:
        assert np.isclose(np.linalg.norm(c.eye), 1.5)
        r, u, f = c.basis()
        assert np.allclose([r @ u, r @ f, u @ f], 0, atol=1e-12)
        assert np.isclose(np.linalg.det(np.stack([r, u, -f])), 1.0)  # right-handed camera frame


def test_human_preset():
    cams = human_cameras(40.0)
    assert len(cams) == 24
    ys = sorted({round(c.eye[1], 6) for c in cams})
    assert ys == [-0.3, 0.0, 0.3]
    for c in cams:
        assert np.isclose(c.basis()[2][1], 0.0)  # horizontal, looking at the y axis
        assert np.isclose(np.hypot(c.eye[0], c.eye[2]), 1.5)


def test_view_labels():
    assert view_label(0, 30) == "front" and view_label(180, 0) == "rear"
    assert view_label(90, 10) == "side" and view_label(270, -20) == "side"
    assert view_label(20, 61) == "top" and view_label(20, 59) == "front"
    assert view_label(-30, 0) == "front" and view_label(350, 0) == "front"


def test_jitter_is_bounded_and_reproducible():
    base = object_cameras(50.0)
    a = jitter_cameras(base, np.random.default_rng(3))
    b = jitter_cameras(base, np.random.default_rng(3))
    c = jitter_cameras(base, np.random.default_rng(4))
    assert len(a) == 18
    assert [x.eye for x in a] == [x.eye for x in b]
    assert [x.eye for x in a] != [x.eye for x in c]
    for k, cam in enumerate(a):
        src = base[k % 9]
        d_az = (cam.azimuth_deg - src.azimuth_deg + 180) % 360 - 180
        assert abs(d_az) <= 10 + 1e-9
        assert abs(cam.elevation_deg - src.elevation_deg) <= 10 + 1e-9
        assert cam.elevation_deg <= 90
        assert np.isclose(np.linalg.norm(cam.eye), 1.5)


def test_fov_fitting_keeps_object_in_view(prepared):
    m = prepared("bunny.ply")
    r = float(np.max(np.linalg.norm(m.vertices, axis=1)))
    fov1 = sphere_fov(r)
    jittered = jitter_cameras(object_cameras(fov1), np.random.default_rng(0))
    for cam in jittered:
        pq, z = cam.project(m.vertices, 64, 64)
        assert np.all(z > 0) and pq.min() >= 0 and pq.max() <= 64
    fov2 = fit_fov(m.vertices, object_cameras(fov1), margin=1.0)
    assert fov2 < fov1
    pq_max = max(np.abs(c.project(m.vertices, 64, 64)[0] - 32).max() for c in object_cameras(fov2))
    assert np.isclose(pq_max, 32.0)  # tight: the extreme vertex touches the image border


# ---------------------------------------------------------------- Embree vs numpy reference


@pytest.mark.parametrize("name,res", [("suzanne.ply", 64), ("rabbit.obj", 64), ("bunny.ply", 32)])
def test_embree_matches_numpy_reference(prepared, name, res):
    m = prepared(name)
    emb = RayCaster.from_mesh(m, backend="embree")
    ref = RayCaster.from_mesh(m, backend="numpy")
    layout = round_layout(m, resolution=res)
    views = ((0, 30), (135, 30), (250, -20), (0, 90)) if res >= 64 else ((20, 30), (200, -10))
    cams = [orbit_camera(az, el, layout.fov1_deg) for az, el in views]
    agree_total, pix_total = 0, 0
    for cam in cams:
        a = emb.buffers(cam, layout.tex_shape1, res)
        b = ref.buffers(cam, layout.tex_shape1, res)
        same = (a.face == b.face)
        agree_total += int(same.sum())
        pix_total += same.size
        both = same & a.hit
        assert np.abs(a.bary[both] - b.bary[both]).max() <= 1e-4
        assert np.abs(a.xyz[both] - b.xyz[both]).max() <= 1e-4
        assert np.mean(a.texel[both] == b.texel[both]) > 0.999
        # depth maps agree except where a pixel's face differs (an edge ray grazing another face)
        dd = np.abs(a.depth - b.depth)
        assert np.quantile(dd, 0.999) <= 1e-4
        assert np.abs(a.jacobian[both] - b.jacobian[both]).max() <= 1e-3 * max(1.0, a.jacobian.max())
    assert agree_total / pix_total >= 0.999


# ---------------------------------------------------------------- Jacobian


def test_analytic_jacobian_matches_finite_differences(prepared):
    m = prepared("suzanne.ply")
    rc = RayCaster.from_mesh(m, backend="numpy")  # float64 for clean differences
    tex = (512, 512)
    delta = 1e-3
    offs = np.array([[delta, 0], [-delta, 0], [0, delta], [0, -delta]])
    checked = 0
    for cam in object_cameras(45.0)[:3]:
        buf = rc.buffers(cam, tex, 32, depth=None)
        eye, dirs = cam.pixel_rays(32, 32, offsets=offs)  # (h, w, 4, 3)
        face, _, bu, bv = rc.intersect(eye, dirs)
        face = face.reshape(32, 32, 4)
        b = np.stack([1 - bu - bv, bu, bv], -1).reshape(32, 32, 4, 3)
        ok = buf.hit & np.all(face == buf.face[..., None], axis=-1)
        rows, cols = np.nonzero(ok)
        f = buf.face[rows, cols]
        uvt = m.uv[m.faces[f]]  # (k, 3, 2)
        uv = np.einsum("ksj,kjc->ksc", b[rows, cols], uvt)  # (k, 4, 2)
        x = uv[..., 0] * tex[1]
        y = (1 - uv[..., 1]) * tex[0]
        dxdp = (x[:, 0] - x[:, 1]) / (2 * delta)
        dydp = (y[:, 0] - y[:, 1]) / (2 * delta)
        dxdq = (x[:, 2] - x[:, 3]) / (2 * delta)
        dydq = (y[:, 2] - y[:, 3]) / (2 * delta)
        jfd = np.abs(dxdp * dydq - dxdq * dydp)
        jan = buf.jacobian[rows, cols]
        rel = np.abs(jan - jfd) / np.maximum(jfd, 1e-12)
        assert rel.max() <= 0.01
        checked += rows.size
    assert checked > 500


def test_texture_size_gives_at_least_one_texel_per_pixel(prepared):
    m = prepared("bunny.ply")
    layout = round_layout(m)
    rc = RayCaster.from_mesh(m)
    for fov, shape in ((layout.fov1_deg, layout.tex_shape1), (layout.fov2_deg, layout.tex_shape2)):
        jac = np.concatenate([rc.buffers(c, shape, 64, depth=None).jacobian.ravel() for c in object_cameras(fov)])
        jac = jac[jac > 0]
        assert np.mean(jac >= 1.0) >= 0.99
    ratio = np.tan(np.radians(layout.fov1_deg) / 2) / np.tan(np.radians(layout.fov2_deg) / 2)
    assert abs(layout.size2 - layout.size1 * ratio) <= 8  # squared tangent ratio in texel count


# ---------------------------------------------------------------- depth


def test_depth_conventions(prepared):
    m = prepared("bunny.ply")
    rc = RayCaster.from_mesh(m)
    cam = object_cameras(55.0)[0]
    buf = rc.buffers(cam, (128, 128), 64)
    d = buf.depth
    assert d.dtype == np.float32 and d.shape == (64, 64)
    assert d.min() >= -1.0 and d.max() <= 1.0 and np.isclose(d.max(), 1.0, atol=0.05)
    # background far from any surface is exactly -1
    ring = np.ones((64, 64), bool)
    ring[2:-2, 2:-2] = False
    assert np.all(d[ring & ~buf.hit] == -1.0)
    # near is high: the nearest hit pixel has the highest depth among interior pixels
    z = np.where(buf.hit, np.einsum("hwc,c->hw", buf.xyz - np.asarray(cam.eye), cam.basis()[2]), np.inf)
    interior = buf.hit.copy()
    interior[1:-1, 1:-1] &= buf.hit[:-2, 1:-1] & buf.hit[2:, 1:-1] & buf.hit[1:-1, :-2] & buf.hit[1:-1, 2:]
    near = np.unravel_index(np.argmin(np.where(interior, z, np.inf)), z.shape)
    far = np.unravel_index(np.argmax(np.where(interior, z, -np.inf)), z.shape)
    assert d[near] > d[far]
    # silhouette pixels are partial: strictly between background and their surface value
    assert np.any(~buf.hit & (d > -1.0))


def test_depth_of_a_plane_is_exact_without_supersampling():
    # a quad facing the camera at constant depth fills the view: every pixel the same inverse depth
    v = np.array([[0, -1, -1], [0, 1, -1], [0, 1, 1], [0, -1, 1]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    rc = RayCaster(v, f, uv)
    cam = orbit_camera(0, 0, 40.0)
    buf = rc.buffers(cam, (64, 64), 16)
    assert buf.hit.all()
    assert np.allclose(buf.depth, 1.0)



def _object_depth(z: np.ndarray, centre: float, gap: float = 0.1) -> np.ndarray:
    """The "object" normalization written out: inverse z-depth over [centre -+ sqrt(3) / 2], centre
    the z-depth of the origin."""
    r = np.sqrt(3.0) / 2.0
    lo, hi = 1.0 / (centre + r), 1.0 / (centre - r)
    return -1.0 + 2.0 * gap + (2.0 - 2.0 * gap) * (1.0 / z - lo) / (hi - lo)


def test_object_depth_normalization_is_absolute(prepared):
    """depth normalize "object": a pixel's value is its z-depth through one fixed map, the same in
    every view and for every mesh (the toy model reads depth this way); the per-view default maps
    each view's own nearest surface to 1."""
    # a plane through the target, facing the camera: z = 1.5 everywhere, 1.0 per view
    v = np.array([[0, -1, -1], [0, 1, -1], [0, 1, 1], [0, -1, 1]], float)
    quad = RayCaster(v, np.array([[0, 1, 2], [0, 2, 3]]), np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float))
    cam = orbit_camera(0, 0, 40.0)
    absolute = quad.buffers(cam, (64, 64), 16, depth=DepthOptions(normalize="object")).depth
    assert np.allclose(absolute, _object_depth(1.5, 1.5), atol=1e-6) and absolute.max() < 0.5
    assert np.allclose(quad.buffers(cam, (64, 64), 16).depth, 1.0)
    # a camera aimed above the origin (a human-preset ring's target): the map is centred on the
    # origin's z-depth, 1.5 + 0.3 sin 30 = 1.65 (0.3 below the target), not on the target's 1.5
    high = orbit_camera(0, 30, 40.0, target=(0.0, 0.3, 0.0))
    buf = quad.buffers(high, (64, 64), 16, depth=DepthOptions(normalize="object"))
    z = np.einsum("hwc,c->hw", buf.xyz - np.asarray(high.eye), high.basis()[2])
    assert buf.hit.all()
    assert np.allclose(buf.depth, _object_depth(z, 1.65), atol=1e-5)
    # bunny from the ring and from above: every interior pixel (no supersampling there) is the map
    # of its own z-depth; the caster's own options apply unless a call says otherwise
    m = prepared("bunny.ply")
    rc = RayCaster.from_mesh(m, depth_options=DepthOptions(normalize="object"))
    for cam in (object_cameras(55.0)[0], object_cameras(55.0)[-1]):
        buf = rc.buffers(cam, (8, 8), 64)
        z = np.einsum("hwc,c->hw", buf.xyz - np.asarray(cam.eye), cam.basis()[2])
        inner = buf.hit.copy()
        inner[1:-1, 1:-1] &= buf.hit[:-2, 1:-1] & buf.hit[2:, 1:-1] & buf.hit[1:-1, :-2] & buf.hit[1:-1, 2:]
        inner[[0, -1], :] = inner[:, [0, -1]] = False
        want = _object_depth(z, 1.5)
        close = np.abs(buf.depth - want) < 1e-4
        assert close[inner].mean() > 0.9  # the rest: depth discontinuities, supersampled
        assert np.all(buf.depth[~buf.hit & (buf.depth > -1)] < buf.depth[buf.hit].max())
        assert np.allclose(rc.depth_map(cam, 64), buf.depth, atol=1e-4)  # float32 hits there
        per_view = rc.buffers(cam, (8, 8), 64, depth=DepthOptions()).depth
        assert np.isclose(per_view.max(), 1.0, atol=0.05) and buf.depth.max() < 0.5
    with pytest.raises(ValueError, match="depth normalize 'far' must be one of 'view', 'object'"):
        DepthOptions(normalize="far")


# ---------------------------------------------------------------- buffers of the object preset


@pytest.fixture(scope="module")
def bunny_buffers(prepared):
    m = prepared("bunny.ply")
    layout = round_layout(m)
    rc = RayCaster.from_mesh(m)
    return [rc.buffers(c, layout.tex_shape1, 64) for c in object_cameras(layout.fov1_deg)]


def test_buffer_fields_are_consistent(bunny_buffers, prepared):
    m = prepared("bunny.ply")
    for buf in bunny_buffers:
        assert buf.face[~buf.hit].max() == -1 and buf.texel[~buf.hit].max() == -1
        assert np.allclose(buf.bary[buf.hit].sum(-1), 1.0, atol=1e-5)
        assert np.all(buf.jacobian[buf.hit] > 0) and np.all(buf.jacobian[~buf.hit] == 0)
        n = buf.normal[buf.hit]
        assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
        view = buf.xyz[buf.hit] - np.asarray(buf.camera.eye)
        assert np.all(np.einsum("kc,kc->k", n, view) <= 1e-6)  # normals face the camera
        assert np.array_equal(buf.pix, np.flatnonzero(buf.hit.ravel()))
        assert np.array_equal(buf.pix_texel, buf.texel.ravel()[buf.pix])


# ---------------------------------------------------------------- backend seam and fallback


def test_coarse_hits_go_through_the_backend_protocol(prepared):
    m = prepared("suzanne.ply")
    cam = orbit_camera(30.0, 20.0, 40.0)
    eye, dirs = cam.pixel_rays(32, 32)
    d = dirs.reshape(-1, 3)
    for backend in (EmbreeBackend(m.vertices, m.faces), NumpyBackend(m.vertices, m.faces)):
        fine = backend.intersect(eye, d)
        coarse = backend.intersect(eye, d, refine=False)
        hit = fine[0] >= 0
        assert hit.any() and np.mean(coarse[0] == fine[0]) > 0.999
        same = hit & (coarse[0] == fine[0])
        assert np.abs(coarse[1][same] - fine[1][same]).max() <= 1e-5


def _block_embreex(monkeypatch):
    """Make every ``import embreex...`` fail, as on a platform without an embreex wheel."""
    for name in [k for k in sys.modules if k.split(".")[0] == "embreex"]:
        monkeypatch.delitem(sys.modules, name)
    real_import = builtins.__import__

    def no_embreex(name, *args, **kwargs):
        if name.split(".")[0] == "embreex":
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_embreex)
    raycast._warn_numpy_fallback.cache_clear()


def test_without_embreex_the_numpy_backend_casts_the_same_buffers(prepared, monkeypatch, caplog):
    m = prepared("suzanne.ply")
    cam = orbit_camera(0.0, 30.0, 40.0)
    want = RayCaster.from_mesh(m, backend="numpy").buffers(cam, (64, 64), 32)
    _block_embreex(monkeypatch)
    with caplog.at_level(logging.WARNING, logger="texfusion_rt.raycast"):
        first = RayCaster.from_mesh(m)  # backend="embree" asked for
        second = RayCaster.from_mesh(m)
    assert isinstance(first.backend, NumpyBackend) and isinstance(second.backend, NumpyBackend)
    warnings = [r for r in caplog.records if "embreex is not installed" in r.getMessage()]
    assert len(warnings) == 1 and "\n" not in warnings[0].getMessage()  # one line, once
    got = first.buffers(cam, (64, 64), 32)
    for name in ("face", "bary", "xyz", "texel", "jacobian", "depth"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
    with pytest.raises(ImportError, match="embreex"):
        EmbreeBackend(m.vertices, m.faces)


def test_pyproject_installs_without_embreex_where_no_wheel_exists():
    deps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    embree = [d for d in deps if d.lower().startswith("embreex")]
    assert len(embree) == 1 and "platform_machine" in embree[0].split(";", 1)[1]


def test_geometry_module_imports_numpy_only():
    """Importing the geometry module loads numpy and nothing else outside the standard library."""
    assert [m for m in modules_loaded_by("texfusion_rt.geometry") if not m.startswith("texfusion_rt")] == ["numpy"]
