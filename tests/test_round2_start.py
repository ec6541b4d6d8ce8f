"""Round 2's start texture: the dense projection of round 1's last x0 views (``rounds.round2_from
= "views"``) leaves no texel a view sees at 0, where the paper's aggregated last-step texture
("last") after Algorithm 1's nearest-texel write leaves every texel the sparse round-1 reads
missed."""

from __future__ import annotations

import numpy as np

from conftest import FAST, MODEL, shared_mesh_path
from texfusion_rt.cameras import preset_cameras
from texfusion_rt.config import load_config
from texfusion_rt.mesh import load_mesh
from texfusion_rt.models import load_model
from texfusion_rt.pipeline import texture_mesh
from texfusion_rt.projection import plan_view
from texfusion_rt.raycast import RayCaster
from texfusion_rt.rounds import project_views
from texfusion_rt.texsize import round_layout


def test_projected_views_cover_every_texel_a_view_sees():
    mesh = load_mesh(shared_mesh_path("suzanne.ply"))
    layout = round_layout(mesh, "object", resolution=16)
    caster = RayCaster.from_mesh(mesh)
    cams = preset_cameras("object", layout.fov2_deg)
    tex = tuple(layout.tex_shape2)
    x0 = np.stack([np.full((4, 16, 16), n + 1, np.float32) for n in range(len(cams))])  # view n shows n + 1
    z, seen = project_views(x0, cams, caster, tex, 16)
    flat = z.reshape(-1, 4)
    read = np.unique(np.concatenate([plan_view(caster.buffers(c, tex, 16)).texels for c in cams]))
    assert seen.reshape(-1)[read].all()  # every texel a round-2 view reads has a value
    assert not flat[~seen.reshape(-1)].any()  # the unseen ones stay 0
    vals = flat[seen.reshape(-1)]
    assert np.all(vals == vals[:, :1]) and set(np.unique(vals)) <= set(range(1, len(cams) + 1))
    assert len(np.unique(vals)) == len(cams)  # each view wins somewhere (best quality)


def test_projected_views_never_carry_a_background_pixel_onto_the_surface():
    """A texel just past a view's silhouette is seen by sub-pixel rays of a latent pixel whose
    centre missed the mesh; that pixel's x0 is background and must not reach the texture."""
    mesh = load_mesh(shared_mesh_path("suzanne.ply"))
    layout = round_layout(mesh, "object", resolution=16)
    caster = RayCaster.from_mesh(mesh)
    cams = preset_cameras("object", layout.fov1_deg)
    tex = tuple(layout.tex_shape2)
    hits = [caster.buffers(c, tex, 16, depth=None).hit for c in cams]
    x0 = np.stack([np.where(h, n + 1, 1000.0)[None].repeat(4, 0).astype(np.float32) for n, h in enumerate(hits)])
    z, seen = project_views(x0, cams, caster, tex, 16)
    vals = z.reshape(-1, 4)[seen.reshape(-1)]
    assert seen.sum() > 1000
    assert set(np.unique(vals)) <= set(range(1, len(cams) + 1)), "a background pixel's value reached a texel"


def test_round2_from_views_starts_fewer_texels_from_zero():
    model = load_model(MODEL)
    mesh = load_mesh(shared_mesh_path("suzanne.ply"))
    fractions = {}
    for mode, write in (("last", 1), ("last", 3), ("views", 1), ("views", 3)):
        cfg = load_config(None, FAST + [f"rounds.round2_from={mode}", f"rounds.footprint1={write}"])
        a = texture_mesh(mesh, "a toy", model, config=cfg, seed=2)
        fractions[mode, write] = a.report["round2_start_from_zero"]
        assert a.report["config"]["rounds"]["round2_from"] == mode
    # the paper's start after Algorithm 1's nearest-texel write leaves the texels between round 1's
    # pixel centers at 0; round 1's footprint write (the default) fills most of them, the views all
    assert fractions["views", 1] < 0.1 < fractions["last", 1], fractions
    assert fractions["views", 3] < 0.1 and fractions["last", 3] < fractions["last", 1], fractions
    print(fractions)
