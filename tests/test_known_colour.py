"""Known-colour test of stages 9-10: views rendered from a known colour function on a real mesh,
distilled into the colour field and baked, give the colour back at the texel centers."""

from __future__ import annotations

import numpy as np

from texfusion_rt.bake import bake_texture, rasterize_uv, seen_by_samples
from texfusion_rt.cameras import object_cameras
from texfusion_rt.colorfield import ColorFieldConfig, fit_color_field
from texfusion_rt.raycast import RayCaster
from texfusion_rt.texsize import round_layout

from conftest import known_colour


def test_fit_and_bake_give_the_known_colour_back(prepared):
    mesh = prepared("bunny.ply")
    caster = RayCaster.from_mesh(mesh)
    layout = round_layout(mesh)
    xyz, rgb, mask = [], [], []
    for cam in object_cameras(layout.fov2_deg):
        pts, hit = caster.surface_points(cam, 192)
        xyz.append(pts)
        rgb.append(np.where(hit[..., None], known_colour(pts), 0.0).astype(np.float32))
        mask.append(hit)
    field = fit_color_field(xyz, rgb, mask, ColorFieldConfig(), np.random.default_rng(0))
    raster = rasterize_uv(mesh.vertices, mesh.faces, mesh.uv, (512, 512))
    samples = np.concatenate([p[m] for p, m in zip(xyz, mask)])
    seen = seen_by_samples(raster.xyz, samples)
    assert seen.mean() > 0.7
    texture = bake_texture(raster, field.query(raster.xyz), seen=seen, pad_texels=16)
    got = texture.reshape(-1, 3)[raster.texel[seen]]
    want = known_colour(raster.xyz[seen])
    mse = float(np.mean((got - want) ** 2))
    psnr = 10.0 * np.log10(1.0 / mse)
    assert psnr >= 30.0, psnr
    # unseen texels were filled (finite, inside the colour range of the seen ones)
    rest = texture.reshape(-1, 3)[raster.texel[~seen]]
    assert np.all(np.isfinite(rest)) and rest.min() >= got.min() - 1e-6 and rest.max() <= got.max() + 1e-6
