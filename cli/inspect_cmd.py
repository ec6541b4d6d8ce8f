"""``texfusion-rt inspect MESH``: what the pipeline would make of a mesh, without any model."""

from __future__ import annotations

import argparse
import json

import numpy as np

from texfusion_rt.cameras import preset_cameras
from texfusion_rt.errors import ConfigError
from texfusion_rt.geometry import sample_surface
from texfusion_rt.mesh import AXES, load_mesh
from texfusion_rt.raycast import RayCaster
from texfusion_rt.texsize import round_layout


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("inspect", help="load a mesh and report faces, UVs, texture sizes and camera coverage")
    p.add_argument("mesh", help="mesh file (OBJ, PLY, STL, OFF, GLB, glTF)")
    p.add_argument("--preset", choices=("object", "human"), default="object", help="camera preset")
    p.add_argument("--up", default="+y", choices=AXES, metavar="AXIS",
                   help="input axis that points up: +x -x +y -y +z -z (default +y)")
    p.add_argument("--front", default="+x", choices=AXES, metavar="AXIS",
                   help="input axis that points to the front (default +x)")
    p.add_argument("--uv", choices=("auto", "keep", "xatlas"), default="auto", help="UV policy")
    p.add_argument("--resolution", type=int, default=64, help="latent view resolution (default 64)")
    p.add_argument("--samples", type=int, default=20000, help="surface samples for the coverage estimate")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.set_defaults(func=run)


def visible_fraction(caster: RayCaster, cameras, points: np.ndarray) -> float:
    """Fraction of ``points`` (n, 3) on the surface seen by at least one camera.

    A point is seen when it projects inside the image and the ray from the eye towards it
    first hits the surface within 1e-4 (normalized units) of it (:meth:`RayCaster.visibility`).
    """
    seen = caster.visibility(cameras, points)
    return float(seen.any(axis=0).mean())


def inspect_mesh(path: str, preset: str = "object", up: str = "+y", front: str = "+x", uv: str = "auto",
                 resolution: int = 64, samples: int = 20000) -> dict:
    """The report of ``texfusion-rt inspect`` as a dict."""
    if resolution < 8:
        raise ConfigError(f"--resolution {resolution} is too small; expected at least 8")
    mesh = load_mesh(path, up=up, front=front, uv=uv)
    layout = round_layout(mesh, preset=preset, resolution=resolution)
    caster = RayCaster.from_mesh(mesh)
    rng = np.random.default_rng(0)
    pts, _ = sample_surface(mesh.vertices, mesh.faces, max(samples, 1), rng)
    cams2 = preset_cameras(preset, layout.fov2_deg)
    cams1 = preset_cameras(preset, layout.fov1_deg)
    jac = np.concatenate([caster.buffers(c, layout.tex_shape1, resolution, depth=None).jacobian.ravel() for c in cams1])
    jac = jac[jac > 0]
    return {
        "file": path,
        "faces": mesh.n_faces,
        "vertices": mesh.n_vertices,
        "removed_faces": mesh.removed_faces,
        "uv": mesh.uv_source,
        "atlas_utilization": round(mesh.atlas_utilization, 4),
        "preset": preset,
        "cameras": len(cams2),
        "fov_deg": [round(layout.fov1_deg, 2), round(layout.fov2_deg, 2)],
        "latent_texture": [layout.size1, layout.size2],
        "round1_pixels_below_one_texel": round(float((jac < 1.0).mean()) if jac.size else 0.0, 4),
        "surface_seen": round(visible_fraction(caster, cams2, pts), 4),
        "surface_seen_round1_fixed": round(visible_fraction(caster, cams1, pts), 4),
    }


def run(args: argparse.Namespace) -> int:
    rep = inspect_mesh(args.mesh, args.preset, args.up, args.front, args.uv, args.resolution, args.samples)
    if args.json:
        print(json.dumps(rep))
        return 0
    print(f"mesh              {rep['file']}")
    print(f"faces             {rep['faces']}  (removed: {rep['removed_faces']['degenerate']} degenerate, "
          f"{rep['removed_faces']['duplicate']} duplicate)")
    print(f"vertices          {rep['vertices']}")
    print(f"uv                {rep['uv']}  (atlas utilization {rep['atlas_utilization']:.1%})")
    print(f"cameras           {rep['preset']}: {rep['cameras']} views, FOV round 1 {rep['fov_deg'][0]:.1f} deg, "
          f"round 2 {rep['fov_deg'][1]:.1f} deg")
    s1, s2 = rep["latent_texture"]
    print(f"latent texture    round 1 {s1}x{s1}, round 2 {s2}x{s2}  "
          f"({rep['round1_pixels_below_one_texel']:.2%} of round-1 pixels below one texel)")
    print(f"surface seen      {rep['surface_seen']:.1%} by the preset's cameras")
    return 0
