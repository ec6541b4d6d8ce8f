"""The toy-model toolchain (``texfusion-rt export toy``) on a few pictures and a few steps, so the
script cannot rot: procedural shapes in the runtime's frame, pictures and depth in the runtime's
convention, captions of the documented grammar, and a model folder written through the diffusers
export path that the runtime loads and runs. It never trains the bundled model (that takes tens of
minutes: ``models/README.md``). Needs the ``export`` extra."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("diffusers")

from texfusion_rt.consistency import NAMED_COLOURS  # noqa: E402
from texfusion_rt.depth import DepthOptions  # noqa: E402

pytestmark = pytest.mark.export
REPO = Path(__file__).resolve().parents[1]
TOKENIZER = REPO / "models" / "tiny-sd2-depth" / "tokenizer.json"


def test_procedural_shapes_are_normalized_and_varied():
    from texfusion_rt.export.toy import procedural_mesh

    rng = np.random.default_rng(3)
    extents, faces = [], []
    for _ in range(12):
        v, f = procedural_mesh(rng)
        lo, hi = v.min(axis=0), v.max(axis=0)
        assert np.allclose(0.5 * (lo + hi), 0.0, atol=1e-9)  # bounding box centred
        assert np.isclose(np.max(hi - lo), 1.0)  # largest side 1
        extents.append(tuple(np.round(hi - lo, 2)))
        faces.append(len(f))
    assert len(set(extents)) == 12 and len(set(faces)) > 3


def test_area_median_height_is_the_height_that_halves_the_surface():
    import trimesh

    from texfusion_rt.export.toy import area_median_height

    box = trimesh.creation.box(extents=[1.0, 0.5, 1.0]).subdivide().subdivide()
    assert abs(area_median_height(box.vertices, box.faces)) < 0.02
    # a thin rod below adds height, hardly any surface: the surface's median moves above mid-height
    rod = trimesh.creation.cylinder(radius=0.01, height=0.5, sections=8)
    rod.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    rod.apply_translation([0.0, -0.5, 0.0])
    both = trimesh.util.concatenate([box, rod])
    assert 0.15 < area_median_height(both.vertices, both.faces) < 0.3
    flipped = both.vertices * [1.0, -1.0, 1.0]
    assert np.isclose(area_median_height(flipped, both.faces), -area_median_height(both.vertices, both.faces))


def test_stalked_shapes_hold_their_surface_off_mid_height_either_way():
    from texfusion_rt.export.toy import area_median_height, procedural_mesh

    rng = np.random.default_rng(0)
    medians = []
    for _ in range(60):
        v, f = procedural_mesh(rng, stalked_share=1.0)
        lo, hi = v.min(axis=0), v.max(axis=0)
        assert np.allclose(0.5 * (lo + hi), 0.0, atol=1e-9) and np.isclose(np.max(hi - lo), 1.0)
        medians.append(area_median_height(v, f))
    medians = np.array(medians)
    # most of them well off mid-height, above and below alike
    assert (np.abs(medians) > 0.1).mean() > 0.6
    assert (medians > 0.1).mean() > 0.25 and (medians < -0.1).mean() > 0.25
    # the other shapes keep their surface nearer mid-height: the family is what moves it
    rng = np.random.default_rng(0)
    others = np.array([area_median_height(*procedural_mesh(rng)) for _ in range(60)])
    assert np.median(np.abs(others)) < 0.5 * np.median(np.abs(medians))
    # share 0 draws nothing: the recipes before it get the same shapes
    a, b = np.random.default_rng(5), np.random.default_rng(5)
    va, _ = procedural_mesh(a)
    vb, _ = procedural_mesh(b, stalked_share=0.0, tapered_share=0.0)
    assert np.array_equal(va, vb) and a.bit_generator.state == b.bit_generator.state


def test_tapered_shapes_are_upright_and_hold_most_surface_on_the_wide_side():
    from texfusion_rt.export.toy import area_median_height, procedural_mesh

    rng = np.random.default_rng(0)
    medians, across = [], []
    for _ in range(60):
        v, f = procedural_mesh(rng, tapered_share=1.0)
        lo, hi = v.min(axis=0), v.max(axis=0)
        assert np.allclose(0.5 * (lo + hi), 0.0, atol=1e-9) and np.isclose(np.max(hi - lo), 1.0)
        medians.append(area_median_height(v, f))
        # surface runs across mid-height: some face spans y = 0 or lies within 2 % of it
        y = v[f][:, :, 1]
        across.append(bool(((y.min(axis=1) <= 0) & (y.max(axis=1) >= 0)).any()))
    medians = np.array(medians)
    assert all(across)
    assert (np.abs(medians) > 0.05).mean() > 0.9
    assert (medians > 0.05).mean() > 0.3 and (medians < -0.05).mean() > 0.3
    # both families at once: each at about its share
    rng = np.random.default_rng(1)
    kinds = []
    for _ in range(200):
        v, f = procedural_mesh(rng, stalked_share=0.25, tapered_share=0.25)
        kinds.append(abs(area_median_height(v, f)) > 0.05)
    assert 0.45 < np.mean(kinds) < 0.9


def test_pictures_follow_the_runtime_conventions():
    from texfusion_rt.cameras import orbit_camera
    from texfusion_rt.export.toy import BACKGROUND, example_mesh, render_view
    from texfusion_rt.raycast import RayCaster

    v, f = example_mesh()
    caster = RayCaster(v, f)
    cam = orbit_camera(0.0, 30.0, 50.0)
    upper, lower = np.array(NAMED_COLOURS["red"]), np.array(NAMED_COLOURS["blue"])
    img, depth = render_view(caster, cam, 128, 16, upper, lower)
    assert img.shape == (128, 128, 3) and img.dtype == np.uint8 and depth.shape == (16, 16)
    # background white, depth -1 there; the object's depth in (-1, 1], near high
    assert tuple(img[0, 0]) == (round(255 * BACKGROUND),) * 3
    assert depth[0, 0] == -1.0 and depth.max() <= 1.0 and depth.max() > 0.9
    # two-tone split at world mid-height: red pixels above blue pixels in the picture
    px = img.reshape(-1, 3).astype(float) / 255
    rows = np.repeat(np.arange(128), 128)
    red = np.linalg.norm(px - upper, axis=1) < 0.05
    blue = np.linalg.norm(px - lower, axis=1) < 0.05
    assert red.sum() > 50 and blue.sum() > 50
    assert rows[red].mean() < rows[blue].mean()
    # depth normalized over the camera's fixed range ("object"): the runtime's map, the same picture
    img_o, depth_o = render_view(caster, cam, 128, 16, upper, lower, normalize="object")
    want = caster.buffers(cam, (8, 8), 16, depth=DepthOptions(normalize="object")).depth
    assert np.array_equal(img_o, img) and np.array_equal(depth_o, want) and not np.allclose(depth_o, depth)
    assert np.array_equal(depth_o == -1.0, depth == -1.0) and depth_o.max() < 0.5


def test_round_cameras_are_the_object_presets_as_the_rounds_place_them():
    from texfusion_rt.cameras import object_cameras
    from texfusion_rt.export.toy import example_mesh, round_camera
    from texfusion_rt.texsize import round_fovs

    v, _ = example_mesh()
    fov1, fov2 = round_fovs(v, "object")
    rng = np.random.default_rng(0)
    cams = [round_camera((fov1, fov2), rng) for _ in range(900)]
    el = np.array([c.elevation_deg for c in cams])
    fov = np.array([c.fov_deg for c in cams])
    exact = np.isin(el, (30.0, 90.0))
    # round 2: exactly the ring's elevation or the top view, at the tight FOV; round 1: jittered
    assert 0.4 < exact.mean() < 0.6 and np.allclose(fov[exact], fov2) and np.allclose(fov[~exact], fov1)
    assert np.all((np.abs(el - 30.0) <= 10.0) | (el >= 80.0))
    top = object_cameras(fov2)[-1]
    tops = [c for c in cams if c.elevation_deg == 90.0]
    assert 0.03 < len(tops) / len(cams) < 0.09 and all(c.eye == top.eye and c.label == "top" for c in tops)
    assert {c.label for c in cams} == {"front", "side", "rear", "top"}


def test_panned_cameras_move_mid_height_off_the_centre_row_and_keep_the_object_in_frame():
    from texfusion_rt.export.toy import example_mesh, panned_camera, round_camera
    from texfusion_rt.texsize import round_fovs

    v, _ = example_mesh()
    fovs = round_fovs(v, "object")
    rng = np.random.default_rng(0)
    rows, fills = [], []
    for _ in range(300):
        cam = round_camera(fovs, rng)
        moved = panned_camera(cam, 0.25, rng)
        right, up, fwd = moved.basis()
        # the same view: direction, distance, label; the FOV widened by 1 / (1 - 0.25)
        assert np.allclose(fwd, cam.basis()[2]) and moved.label == cam.label
        assert np.isclose(np.linalg.norm(np.subtract(moved.eye, moved.target)), np.linalg.norm(cam.eye))
        assert np.isclose(moved.tan_half_fov, cam.tan_half_fov / 0.75)
        origin = -np.asarray(moved.eye)
        rows.append(origin @ up / (origin @ fwd) / moved.tan_half_fov)  # the origin's image row, -1..1
        rel = v - np.asarray(moved.eye)
        fills.append(np.max(np.abs(rel @ up) / (rel @ fwd)) / moved.tan_half_fov)
    rows = np.array(rows)
    # mid-height anywhere in the band of a quarter of the half-height either side of the centre row
    assert np.all(np.abs(rows) <= 0.25 + 1e-9) and rows.min() < -0.2 and rows.max() > 0.2
    assert max(fills) <= 1.0  # the vase stays in the picture
    # no pan, no draw: the recipes without it render the same pictures as before it existed
    cam = round_camera(fovs, rng)
    state = rng.bit_generator.state
    assert panned_camera(cam, 0.0, rng) is cam and rng.bit_generator.state == state


def test_caption_grammar():
    from texfusion_rt.export.toy import NOUNS, random_caption

    rng = np.random.default_rng(0)
    mix = {"named": 1.0, "two_tone": 1.0, "free": 1.0}
    seen = {"named": 0, "two_tone": 0, "free": 0}
    for _ in range(300):
        text, upper, lower = random_caption(rng, mix)
        words = text.split()
        assert words[0] in ("a", "an") and words[-1] in NOUNS
        if " and " in text:
            seen["two_tone"] += 1
            assert words[1] in NAMED_COLOURS and words[3] in NAMED_COLOURS and words[1] != words[3]
            assert np.abs(upper - np.array(NAMED_COLOURS[words[1]])).max() <= 0.05 + 1e-9
            assert np.abs(lower - np.array(NAMED_COLOURS[words[3]])).max() <= 0.05 + 1e-9
        elif len(words) == 3:
            seen["named"] += 1
            assert words[1] in NAMED_COLOURS and np.array_equal(upper, lower)
        else:
            seen["free"] += 1
            assert np.array_equal(upper, lower) and upper.max() - upper.min() > 0.2  # saturated
    assert min(seen.values()) > 50


def test_caption_grammar_keeps_two_tone_captions_to_the_recipes_pairs():
    from texfusion_rt.export.toy import random_caption

    pairs = (("red", "blue"), ("yellow", "purple"), ("blue", "red"))
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(300):
        text, upper, lower = random_caption(rng, {"named": 0.0, "two_tone": 1.0, "free": 0.0}, pairs)
        words = text.split()
        seen.add((words[1], words[3]))
        assert np.abs(upper - np.array(NAMED_COLOURS[words[1]])).max() <= 0.05 + 1e-9
        assert np.abs(lower - np.array(NAMED_COLOURS[words[3]])).max() <= 0.05 + 1e-9
    assert seen == set(pairs)


def test_vae_cache_key_follows_the_two_tone_pairs():
    """The pairs change the pictures, so a VAE cached for one set is not reused for another."""
    from dataclasses import replace

    from texfusion_rt.export.toy import ToyRecipe, vae_cache_key

    r = ToyRecipe()
    assert vae_cache_key(replace(r, pairs=(("red", "blue"),))) != vae_cache_key(r)
    assert vae_cache_key(replace(r, unet_steps=1)) == vae_cache_key(r)


def test_default_recipe_is_the_bundled_models():
    """``export toy`` without recipe options trains the bundled model's recipe (its manifest's
    ``training.recipe``; the documented command adds only ``--minutes``), and the recipe options
    that came after it are off by default."""
    from dataclasses import asdict

    from texfusion_rt.export.toy import PLANE_SPLIT_VAE, TOY, ToyRecipe

    bundled = json.loads((REPO / "models" / "toy-sd2-depth" / "manifest.json").read_text())["training"]["recipe"]
    default = asdict(ToyRecipe(minutes=bundled["minutes"]))
    assert {k: default[k] for k in bundled} == bundled
    later = {k: v for k, v in default.items() if k not in bundled}
    assert later == {"vae_warmup": 0, "vae_decay": "constant", "split_meshes": 0, "split_views": 6,
                     "vae_split_share": 0.5, "vae_balance": 0.0, "boundary_weight": 0.0, "boundary_band": 1,
                     "unet_widths": tuple(TOY["unet"]["block_out_channels"]), "depth_normalize": "view",
                     "unet_heads": TOY["unet"]["attention_head_dim"],
                     "cameras": "orbit", "frame_shift": 0.0, "stalked_share": 0.0, "tapered_share": 0.0, "text_layers": TOY["text_encoder"]["num_hidden_layers"],
                     "text_identity": 0.0, "attention_binding": 0.0, "init": None, "pairs": None,
                     "vae_decoder_steps": 0, "vae_widths": tuple(TOY["vae"]["block_out_channels"]),
                     "vae_from": None}
    assert set(PLANE_SPLIT_VAE) <= set(default)


def test_plane_split_pictures_put_two_colours_either_side_of_planes_of_any_direction():
    from dataclasses import replace

    from texfusion_rt.export.toy import BACKGROUND, ToyRecipe, split_pictures

    recipe = replace(ToyRecipe(), split_meshes=6, split_views=3)
    pics = split_pictures(recipe, np.random.default_rng(4), progress=lambda msg: None)
    assert pics.shape == (18, 128, 128, 3) and pics.dtype == np.uint8
    white = round(255 * BACKGROUND)
    minor_shares, directions = [], []
    for img in pics:
        px = img.reshape(-1, 3).astype(int)
        obj = px[np.any(px != white, axis=1)]
        colours, counts = np.unique(obj, axis=0, return_counts=True)
        order = np.argsort(counts)[::-1]
        # flat albedo: two colours make (nearly) every object pixel, edges antialiased
        assert counts[order[:2]].sum() >= 0.85 * len(obj)
        minor_shares.append(counts[order[1]] / len(obj))
        ys, xs = np.divmod(np.arange(128 * 128), 128)
        first = np.all(img.reshape(-1, 3) == colours[order[0]], axis=1)
        second = np.all(img.reshape(-1, 3) == colours[order[1]], axis=1)
        d = np.array([xs[second].mean() - xs[first].mean(), ys[second].mean() - ys[first].mean()])
        directions.append(np.degrees(np.arctan2(d[1], d[0])))
    # the smaller colour ranges from a sliver to about half the object
    assert min(minor_shares) < 0.15 and max(minor_shares) > 0.3
    # the boundary is not always horizontal in the picture (the plane's normal is any direction)
    assert np.ptp(np.mod(directions, 360.0)) > 90.0


def test_region_weights_balance_a_sliver_against_a_large_region():
    import torch

    from texfusion_rt.export.toy import region_weights

    x = -torch.ones(2, 3, 10, 10)  # black
    x[0, 0, :1] = 1.0  # picture 0: a red row, 10 % of the pixels
    for power in (0.0, 0.5, 1.0):
        w = region_weights(x, power)
        assert w.shape == (2, 1, 10, 10)
        assert torch.allclose(w.mean(dim=(1, 2, 3)), torch.ones(2))
        ratio = float(w[0, 0, :1].sum() / w[0, 0, 1:].sum())  # total weight, sliver / rest
        assert ratio == pytest.approx((0.1 / 0.9) ** (1.0 - power), rel=1e-5)
    assert torch.equal(region_weights(x, 0.5)[1], torch.ones(1, 10, 10))  # one colour: plain L2


def test_split_blocks_mark_where_the_two_tone_split_runs():
    import trimesh

    from texfusion_rt.cameras import orbit_camera
    from texfusion_rt.export.toy import split_blocks
    from texfusion_rt.raycast import RayCaster

    # a unit cube seen from the front: its front face's mid-height crosses the picture in one row
    # of blocks, lower the higher the camera (the face is nearer than the camera's target, which
    # is the picture's middle); level, the split falls on a block edge and marks no block
    box = trimesh.creation.box(extents=[1.0, 1.0, 1.0])
    caster = RayCaster(np.asarray(box.vertices), np.asarray(box.faces))
    for elevation, row in ((5.0, 8), (30.0, 11)):
        b = split_blocks(caster, orbit_camera(0.0, elevation, 60.0), 128, 16)
        assert b.shape == (16, 16) and b.dtype == bool
        rows, cols = np.nonzero(b)
        assert set(rows) == {row} and len(set(cols)) >= 12, (elevation, rows)
    assert not split_blocks(caster, orbit_camera(0.0, 0.0, 60.0), 128, 16).any()
    # seen from above, every hit block is upper surface: no split in the picture
    assert not split_blocks(caster, orbit_camera(0.0, 90.0, 60.0), 128, 16).any()


def test_dataset_marks_split_blocks_on_two_tone_pictures_only():
    from dataclasses import replace

    from texfusion_rt.export.toy import ToyRecipe, caption_kind, make_dataset

    data = make_dataset(replace(ToyRecipe(), meshes=4, views_per_mesh=6, boundary_weight=1.0),
                        np.random.default_rng(2), progress=lambda msg: None)
    kinds = np.array([caption_kind(c) for c in data.captions])
    assert data.boundary.shape == data.depth.shape
    assert not data.boundary[kinds != "two_tone"].any()
    assert (kinds == "two_tone").any() and data.boundary[kinds == "two_tone"].any()


def test_boundary_weights_move_loss_to_the_split_band():
    import torch

    from texfusion_rt.export.toy import boundary_weights

    b = torch.zeros(2, 8, 8, dtype=torch.bool)
    b[0, 4, 2] = True  # picture 0: one split block; picture 1: none
    w = boundary_weights(b, 3.0, 1)
    assert w.shape == (2, 1, 8, 8)
    assert torch.allclose(w.mean(dim=(1, 2, 3)), torch.ones(2))  # each picture's share unchanged
    band = torch.zeros(8, 8, dtype=torch.bool)
    band[3:6, 1:4] = True  # the block dilated by one pixel
    assert torch.allclose(w[0, 0][band], w[0, 0][band][0].expand(9))
    assert float(w[0, 0][band][0] / w[0, 0][~band][0]) == pytest.approx(4.0)
    assert torch.equal(w[1], torch.ones(1, 8, 8))
    assert torch.equal(boundary_weights(b, 3.0, 0)[0, 0] > 1, b[0])


def test_token_identity_recovers_each_caption_token_from_its_own_state():
    """The head scores the caption tokens only (not BOS, EOS or padding), each from the state at
    its position: states that hold their token's identity train to a loss near 0; states that
    hold the same vector everywhere stay at the entropy of the tokens' frequencies."""
    import torch

    from texfusion_rt.export.toy import TokenIdentity

    bos, eos, pad = 49406, 49407, 0
    ids = torch.tensor([[bos, 320, 736, 537, 1746, eos, pad, pad],
                        [bos, 320, 1746, 537, 736, eos, pad, pad],
                        [bos, 320, 736, eos, pad, pad, pad, pad]])
    head = TokenIdentity(ids, 8, (bos, eos, pad), seed=0)
    assert sorted(head.lookup[head.lookup >= 0].tolist()) == [0, 1, 2, 3]  # 320, 537, 736, 1746
    table = torch.randn(50000, 8, generator=torch.Generator().manual_seed(0))
    for states, expect in [(table[ids], "low"), (torch.ones(3, 8, 8), "high")]:
        opt = torch.optim.Adam(head.parameters(), lr=0.1)
        for _ in range(300):
            loss = head(states, ids)
            opt.zero_grad()
            loss.backward()
            opt.step()
        if expect == "low":
            assert loss.item() < 0.05
        else:  # the best constant guess: the tokens' frequencies (320 x3, 736 x3, 537 x2, 1746 x2)
            p = torch.tensor([3, 3, 2, 2]) / 10
            assert loss.item() == pytest.approx(float(-(p * p.log()).sum()), abs=0.02)
    # a batch whose text was all dropped (only BOS, EOS and padding) has nothing to score: 0, not nan
    empty = torch.tensor([[bos, eos, pad, pad, pad, pad, pad, pad]] * 3)
    states = torch.randn(3, 8, 8, requires_grad=True)
    loss = head(states, empty)
    loss.backward()
    assert loss.item() == 0.0 and torch.isfinite(states.grad).all()


def test_half_shares_split_each_block_between_upper_and_lower_surface():
    import trimesh

    from texfusion_rt.cameras import orbit_camera
    from texfusion_rt.export.toy import half_shares, split_blocks
    from texfusion_rt.raycast import RayCaster

    box = trimesh.creation.box(extents=[1.0, 1.0, 1.0])
    caster = RayCaster(np.asarray(box.vertices), np.asarray(box.faces))
    cam = orbit_camera(0.0, 30.0, 60.0)
    shares = half_shares(caster, cam, 128, 16)
    assert shares.shape == (2, 16, 16) and shares.dtype == np.float32
    up, down = shares
    assert (up >= 0).all() and (down >= 0).all() and (up + down <= 1 + 1e-6).all()
    # both halves in a block exactly where the split runs; the top face and upper front above it
    assert np.array_equal((up > 0) & (down > 0), split_blocks(caster, cam, 128, 16))
    rows_up, rows_down = np.nonzero(up.sum(axis=1))[0], np.nonzero(down.sum(axis=1))[0]
    assert rows_up.min() < rows_down.min() and rows_up.max() < rows_down.max()
    assert up[0].sum() == down[0].sum() == 0  # the top row of blocks is background


def test_cross_attention_probe_computes_what_the_default_does_and_keeps_the_probabilities():
    import torch

    from texfusion_rt.export.toy import _build, probe_cross_attention

    _, unet, _ = _build(0, (16, 24, 32), 1, 4)
    unet.eval()
    g = torch.Generator().manual_seed(0)
    x, ctx = torch.randn(2, 5, 16, 16, generator=g), torch.randn(2, 77, 16, generator=g)
    t = torch.tensor([900, 100])
    with torch.no_grad():
        want = unet(x, t, encoder_hidden_states=ctx).sample
        store: list = []
        previous = probe_cross_attention(unet, store)
        got = unet(x, t, encoder_hidden_states=ctx).sample
        unet.set_attn_processor(previous)
        again = unet(x, t, encoder_hidden_states=ctx).sample
    assert torch.allclose(got, want, atol=1e-5) and torch.equal(again, want)
    n_cross = sum(name.endswith("attn2") for name, _ in unet.named_modules())
    assert n_cross > 0 and len(store) == n_cross
    for p in store:  # (batch, heads, queries, tokens), each query's attention a distribution
        assert p.shape[0] == 2 and p.shape[1] == 4 and p.shape[3] == 77
        assert int(round(p.shape[2] ** 0.5)) ** 2 == p.shape[2]
        assert torch.allclose(p.sum(dim=-1), torch.ones(p.shape[:3]), atol=1e-5)


def test_attention_binding_scores_where_each_colour_token_is_read():
    import torch

    from texfusion_rt.export.toy import attention_binding

    halves = torch.zeros(1, 2, 16, 16)
    halves[0, 0, :8, 4:12] = 1.0  # upper surface
    halves[0, 1, 8:, 4:12] = 1.0  # lower surface
    first, second = torch.zeros(1, 77), torch.zeros(1, 77)
    first[0, 2], second[0, 4] = 1.0, 1.0

    def probs(side: int, on_first, on_second) -> torch.Tensor:
        p = torch.zeros(1, 2, side, side, 77)
        p[..., 10] = 1.0  # padding takes what the colours do not
        for token, where in ((2, on_first), (4, on_second)):
            m = torch.zeros(side, side)
            m[where(side)] = 0.5
            p[..., token] += m
            p[..., 10] -= m
        return p.reshape(1, 2, side * side, 77)

    top = lambda s: (slice(0, s // 2), slice(s // 4, 3 * s // 4))  # noqa: E731
    bottom = lambda s: (slice(s // 2, s), slice(s // 4, 3 * s // 4))  # noqa: E731
    everywhere = lambda s: (slice(None), slice(None))  # noqa: E731
    bound = attention_binding([probs(8, top, bottom), probs(4, top, bottom)], halves, first, second)
    swapped = attention_binding([probs(8, bottom, top), probs(4, bottom, top)], halves, first, second)
    spread = attention_binding([probs(8, everywhere, everywhere)], halves, first, second)
    assert float(bound) == pytest.approx(0.0, abs=1e-6)
    assert float(swapped) == pytest.approx(1.0, abs=1e-6)
    # read everywhere: each colour's own half holds 64 of the picture's 256 pixels
    assert float(spread) == pytest.approx((1 - 64 / 256) ** 2, abs=1e-6)


def test_pair_token_masks_mark_each_colour_name_of_two_tone_captions():
    from texfusion_rt.export.toy import _clip_tokenizer, pair_token_masks

    tok = _clip_tokenizer(TOKENIZER)
    captions = ["an orange and blue vase, front view", "a red object, left view", "a pink and red object, back view"]
    ids = tok(captions, padding="max_length", max_length=77, truncation=True, return_tensors="pt").input_ids
    first, second = pair_token_masks(tok, captions, ids)
    assert first.shape == second.shape == (3, 77)
    for row, (a, b) in ((0, ("orange", "blue")), (2, ("pink", "red"))):
        assert tok.decode(ids[row][first[row] > 0]) == a and tok.decode(ids[row][second[row] > 0]) == b
    assert first[1].sum() == second[1].sum() == 0


TINY_ARCHITECTURE = ["--image-size", "64", "--unet-widths", "16,24,32", "--unet-heads", "8", "--text-layers", "3",
                     "--vae-widths", "8,16,16,16"]


@pytest.fixture(scope="module")
def toy_folder(tmp_path_factory) -> Path:
    """A toy model trained for a few steps on a few pictures, with most recipe options set."""
    out = tmp_path_factory.mktemp("toy") / "toy"
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
    # the CLIP BPE list from a model folder's tokenizer.json (no wheel needed)
    cmd = [sys.executable, "-m", "texfusion_rt.cli.main", "export", "toy", str(out), "--meshes", "3",
           "--views-per-mesh", "4", "--vae-recipe", "plane-split", "--split-meshes", "2", "--vae-steps", "2",
           "--unet-steps", "2", "--boundary-weight", "4", *TINY_ARCHITECTURE, "--text-lr", "2e-3",
           "--text-identity", "0.5",
           "--unet-caption-mix", "named=1,two_tone=1,free=2", "--seed", "5", "-q",
           "--depth-normalize", "object", "--cameras", "rounds", "--pairs", "red/blue,yellow/purple",
           "--clip-vocab", str(TOKENIZER)]
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    return out


def test_export_toy_writes_a_model_the_runtime_runs(toy_folder):
    from texfusion_rt.models import load_model

    out = toy_folder
    manifest = json.loads((out / "manifest.json").read_text())
    tr = manifest["training"]
    assert manifest["sample_size"] == 8 and tr["recipe"]["image_size"] == 64  # latents of 64-pixel pictures
    assert tr["data"]["pictures"] == 12 and tr["vae"]["steps"] == 2 and tr["unet"]["steps"] == 2
    # the plane-split VAE recipe, its step count and plane-split meshes overridden
    assert tr["data"]["plane_split_pictures"] == 2 * tr["recipe"]["split_views"]
    assert tr["recipe"]["vae_decay"] == "cosine" and tr["recipe"]["vae_balance"] == 0.5
    assert tr["recipe"]["boundary_weight"] == 4.0 and tr["recipe"]["text_lr"] == 2e-3
    assert tr["recipe"]["unet_caption_mix"] == {"named": 1.0, "two_tone": 1.0, "free": 2.0}
    assert tr["recipe"]["text_layers"] == 3 and tr["recipe"]["text_identity"] == 0.5
    assert tr["recipe"]["pairs"] == [["red", "blue"], ["yellow", "purple"]]
    assert np.isfinite(tr["unet"]["final_token_identity"])
    # the UNet built at the widths asked for: its first convolution has 16 output channels
    import onnx

    graph = onnx.load(out / manifest["graphs"]["unet"]["file"]).graph
    assert tr["recipe"]["unet_widths"] == [16, 24, 32] and tr["recipe"]["unet_heads"] == 8
    assert [16, 5, 3, 3] in [list(t.dims) for t in graph.initializer]
    # and the VAE at its widths: the encoder's first convolution has 8 output channels
    assert tr["recipe"]["vae_widths"] == [8, 16, 16, 16]
    encoder = onnx.load(out / manifest["graphs"]["vae_encoder"]["file"]).graph
    assert [8, 3, 3, 3] in [list(t.dims) for t in encoder.initializer]
    # with the heads asked for: every attention softmax is (batch, 8 heads, queries, keys)
    import onnxruntime as ort

    probe = onnx.load(out / manifest["graphs"]["unet"]["file"])
    for node in [n for n in probe.graph.node if n.op_type == "Softmax"]:
        probe.graph.output.append(onnx.helper.make_tensor_value_info(node.output[0], onnx.TensorProto.FLOAT, None))
    session = ort.InferenceSession(probe.SerializeToString(), providers=["CPUExecutionProvider"])
    attention = session.run(None, {"sample": np.zeros((1, 5, 8, 8), np.float32), "timestep": np.array([500]),
                                   "encoder_hidden_states": np.zeros((1, 77, 16), np.float32)})[1:]
    assert attention and {a.shape[1] for a in attention} == {8}
    # and the text encoder at the depth asked for: three transformer layers' weights
    text = onnx.load(out / manifest["graphs"]["text_encoder"]["file"]).graph
    assert {n.name.split(".layers.")[1].split(".")[0] for n in text.initializer if ".layers." in n.name} == {"0", "1", "2"}
    assert manifest["exporter"]["source"]["kind"] == "toy" and "copied_graphs" not in tr  # all exported
    assert manifest["sampling"]["guidance"] == "text"
    assert manifest["depth"]["normalize"] == tr["recipe"]["depth_normalize"] == "object"
    assert tr["recipe"]["cameras"] == "rounds"
    assert 0.0 < manifest["scaling_factor"] == pytest.approx(tr["vae"]["scaling_factor"], rel=1e-4)
    model = load_model(out)
    assert model.guidance == "text" and model.depth_options.normalize == "object"
    rng = np.random.default_rng(0)
    x = rng.standard_normal((1, 4, 8, 8)).astype(np.float32)
    depth = np.zeros((1, 1, 8, 8), np.float32)
    eps = model.make_denoiser()(x, 500, depth, ["a red object, front view"])
    assert eps.shape == x.shape and np.isfinite(eps).all()
    img = model.vae_decode(x)
    assert img.shape == (1, 3, 64, 64)


def _train_on(init: Path, out: Path, *options: str) -> tuple[dict, dict]:
    """``export toy OUT --init INIT`` on 2 meshes x 4 views at the tiny architecture with
    ``options``; returns (the init's manifest, the new one)."""
    cmd = [sys.executable, "-m", "texfusion_rt.cli.main", "export", "toy", str(out), "--init", str(init),
           "--meshes", "2", "--views-per-mesh", "4", *TINY_ARCHITECTURE, *options, "-q", "--clip-vocab", str(TOKENIZER)]
    res = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, OMP_WAIT_POLICY="PASSIVE"),
                         timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads((init / "manifest.json").read_text()), json.loads((out / "manifest.json").read_text())


def test_export_toy_trains_on_from_an_init_folder(toy_folder, tmp_path):
    """``--init``: the folder's weights read back exactly (the VAE, not trained on, is the init
    folder's graphs, copied), the UNet and text encoder train on from them, here with the
    attention-binding loss on two-tone rows."""
    from texfusion_rt.models import load_model

    out = tmp_path / "again"
    before, after = _train_on(toy_folder, out, "--unet-steps", "2", "--attention-binding", "0.5",
                              "--unet-caption-mix", "named=0,two_tone=1,free=1", "--seed", "6",
                              "--vae-recipe", "plane-split", "--split-meshes", "2")
    tr = after["training"]
    assert tr["data"]["plane_split_pictures"] == 0  # the VAE as it is: no pictures for a VAE phase
    assert tr["recipe"]["init"] == str(toy_folder) and tr["vae"]["from_init"] == str(toy_folder)
    assert tr["vae"]["steps"] == 0 and set(tr["vae"]["init_read"]) == {"text_encoder", "unet", "vae_encoder", "vae_decoder"}
    assert all(d < 1e-4 for d in tr["vae"]["init_read"].values())
    assert after["scaling_factor"] == before["scaling_factor"]
    for graph in ("vae_encoder.onnx", "vae_decoder.onnx"):
        assert after["files"][graph] == before["files"][graph]
    assert set(tr["copied_graphs"]) == {"vae_encoder", "vae_decoder"}
    assert after["files"]["unet.onnx"] != before["files"]["unet.onnx"]  # trained on
    assert tr["unet"]["steps"] == 2 and np.isfinite(tr["unet"]["final_attention_binding"])
    assert 0.0 <= tr["unet"]["final_attention_binding"] <= 1.0
    x = np.random.default_rng(0).standard_normal((1, 4, 16, 16)).astype(np.float32)
    eps = load_model(out).make_denoiser()(x, 500, np.zeros((1, 1, 16, 16), np.float32), ["a red and blue object, front view"])
    assert eps.shape == x.shape and np.isfinite(eps).all()


def test_export_toy_trains_an_init_folders_decoder_alone(toy_folder, tmp_path):
    """``--init --vae-decoder-steps N --unet-steps 0``: the decoder trains on, and everything else
    (text encoder, UNet, VAE encoder, scaling factor) is the init folder's: its graphs copied."""
    before, after = _train_on(toy_folder, tmp_path / "decoder", "--vae-recipe", "plane-split", "--split-meshes", "2",
                              "--vae-decoder-steps", "2", "--unet-steps", "0", "--seed", "7")
    tr = after["training"]
    assert tr["recipe"]["vae_decoder_steps"] == 2 and tr["recipe"]["unet_steps"] == 0
    assert tr["vae"]["decoder"]["steps"] == 2 and np.isfinite(tr["vae"]["decoder"]["final_mse"])
    assert tr["data"]["plane_split_pictures"] == 2 * tr["recipe"]["split_views"]  # the decoder's
    assert tr["unet"] == {"steps": 0, "kept_from_init": str(toy_folder)}
    assert after["scaling_factor"] == before["scaling_factor"]
    for graph in ("text_encoder.onnx", "unet.onnx", "vae_encoder.onnx"):
        assert after["files"][graph] == before["files"][graph], graph
    assert set(tr["copied_graphs"]) == {"text_encoder", "unet", "vae_encoder"}
    assert after["files"]["vae_decoder.onnx"] != before["files"]["vae_decoder.onnx"]


def test_export_toy_takes_a_vae_from_a_folder_of_another_picture_size(toy_folder, tmp_path):
    """``--vae-from``: the folder's VAE, trained at 64 pixels, read back and its graphs copied into a model
    whose pictures are 128 pixels (16x16 latents), whose UNet (other widths) and text encoder
    train from scratch, and whose scaling factor is measured on its own pictures."""
    from texfusion_rt.models import load_model

    out = tmp_path / "wider"
    cmd = [sys.executable, "-m", "texfusion_rt.cli.main", "export", "toy", str(out), "--vae-from", str(toy_folder),
           "--meshes", "2", "--views-per-mesh", "4", "--image-size", "128", "--unet-widths", "16,16,16",
           "--unet-heads", "4", "--vae-widths", "8,16,16,16", "--vae-recipe", "plane-split", "--unet-steps", "2",
           "--seed", "8", "-q", "--clip-vocab", str(TOKENIZER)]
    res = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, OMP_WAIT_POLICY="PASSIVE"),
                         timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    before = json.loads((toy_folder / "manifest.json").read_text())
    after = json.loads((out / "manifest.json").read_text())
    tr = after["training"]
    assert after["sample_size"] == 16 and tr["recipe"]["vae_from"] == str(toy_folder)
    assert tr["vae"]["steps"] == 0 and tr["vae"]["from_folder"] == str(toy_folder)
    assert tr["vae"]["source_image_size"] == 64 and set(tr["vae"]["vae_read"]) == {"vae_encoder", "vae_decoder"}
    assert all(d < 1e-4 for d in tr["vae"]["vae_read"].values())
    assert tr["data"]["plane_split_pictures"] == 0  # no VAE phase, no pictures for it
    for graph in ("vae_encoder.onnx", "vae_decoder.onnx"):
        assert after["files"][graph] == before["files"][graph], graph
    assert set(tr["copied_graphs"]) == {"vae_encoder", "vae_decoder"}
    assert after["scaling_factor"] != before["scaling_factor"]  # measured on the 128-pixel pictures
    assert tr["unet"]["steps"] == 2 and tr["recipe"]["unet_widths"] == [16, 16, 16]
    x = np.random.default_rng(0).standard_normal((1, 4, 16, 16)).astype(np.float32)
    model = load_model(out)
    eps = model.make_denoiser()(x, 500, np.zeros((1, 1, 16, 16), np.float32), ["a red object, front view"])
    assert eps.shape == x.shape and np.isfinite(eps).all()
    assert model.vae_decode(x).shape == (1, 3, 128, 128)
    # a folder of other VAE widths, or --init beside it, is one line naming what is wrong
    for extra, what in ((["--vae-widths", "16,32,32,32"], "vae_widths"),
                        (["--vae-widths", "8,16,16,16", "--init", str(toy_folder)], "--vae-from")):
        line = _refused(["export", "toy", str(tmp_path / "m"), "--vae-from", str(toy_folder), *extra])
        assert what in line, line
        assert not (tmp_path / "m").exists()


def _refused(argv: list[str]) -> str:
    """The one stderr line with which ``texfusion-rt ARGV`` (run in this process) refuses its
    options, exit status 2, before any training: options that pass the checks fail the test at
    once instead of training (the exporter is never reached)."""
    import contextlib
    import io

    from texfusion_rt.cli import export_cmd
    from texfusion_rt.cli.main import main

    def training_would_start():
        raise AssertionError(f"the options passed every check: {argv}")

    err = io.StringIO()
    saved = export_cmd._exporter
    export_cmd._exporter = training_would_start
    try:
        with contextlib.redirect_stderr(err):
            try:
                code = main(argv)
            except SystemExit as exc:  # argparse's own refusals (a choice not offered)
                code = exc.code
    finally:
        export_cmd._exporter = saved
    lines = err.getvalue().strip().splitlines()
    assert code == 2 and len(lines) == 1 and "Traceback" not in err.getvalue(), (code, err.getvalue())
    return lines[0]


def test_export_toy_init_of_another_architecture_is_one_line(toy_folder, tmp_path):
    # the first field that differs is named, in the order image size, UNet widths, heads, text
    # layers, VAE widths
    for extra, what in (([], "image_size"),
                        (TINY_ARCHITECTURE[:2], "unet_widths"),
                        (TINY_ARCHITECTURE[:4], "unet_heads"),
                        (TINY_ARCHITECTURE[:8], "vae_widths"),
                        (TINY_ARCHITECTURE, "not a toy model")):
        init = toy_folder if what != "not a toy model" else REPO / "models" / "tiny-sd2-depth"
        line = _refused(["export", "toy", str(tmp_path / "m"), "--init", str(init), *extra])
        assert what in line and "manifest.json" in line, line
        assert not (tmp_path / "m").exists()


@pytest.mark.parametrize("option,value", [("--init", "no-such-folder"), ("--attention-binding", "-1"),
                                          ("--attention-binding", "nan"), ("--unet-steps", "0"), ("--split-meshes", "-1"),
                                          ("--vae-recipe", "sharp"), ("--boundary-weight", "-1"),
                                          ("--boundary-weight", "nan"), ("--unet-widths", "32,48"),
                                          ("--unet-widths", "32,48,x"), ("--unet-widths", "30,48,64"),
                                          ("--unet-heads", "0"), ("--unet-heads", "5"),
                                          ("--depth-normalize", "far"), ("--cameras", "random"),
                                          ("--frame-shift", "-0.1"), ("--frame-shift", "0.5"), ("--frame-shift", "nan"),
                                          ("--stalked-share", "-0.1"), ("--stalked-share", "1.5"), ("--stalked-share", "nan"),
                                          ("--tapered-share", "-0.1"), ("--tapered-share", "nan"),
                                          ("--text-lr", "0"), ("--text-lr", "nan"), ("--text-layers", "0"),
                                          ("--text-identity", "-1"), ("--text-identity", "nan"),
                                          ("--unet-caption-mix", "named=0.5,free=0.5"),
                                          ("--unet-caption-mix", "named=1,two_tone=-1,free=1"),
                                          ("--unet-caption-mix", "named=1,two_tone=1,free=1,named=2"),
                                          ("--unet-caption-mix", "named=0,two_tone=0,free=0"),
                                          ("--pairs", "red/red"), ("--pairs", "red/teal"), ("--pairs", "red"),
                                          ("--pairs", "red/blue,red/blue"), ("--pairs", ""),
                                          ("--vae-decoder-steps", "0"), ("--vae-decoder-steps", "2"),
                                          ("--vae-widths", "16,32,32"), ("--vae-widths", "16,32,32,30"),
                                          ("--image-size", "100"), ("--image-size", "32"), ("--image-size", "96"),
                                          ("--vae-from", "no-such-folder")])
def test_export_toy_bad_option_is_one_line(tmp_path, option, value):
    line = _refused(["export", "toy", str(tmp_path / "m"), option, value])
    assert option in line, line
    assert not (tmp_path / "m").exists()


def test_export_toy_bad_option_is_one_line_from_the_command(tmp_path):
    """The same refusal from the installed command in a process of its own (the checks above run
    in this one): exit status 2, one line, no output folder."""
    res = subprocess.run([sys.executable, "-m", "texfusion_rt.cli.main", "export", "toy", str(tmp_path / "m"),
                          "--text-lr", "nan"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    assert len(res.stderr.strip().splitlines()) == 1 and "--text-lr" in res.stderr, res.stderr
    assert not (tmp_path / "m").exists()


def test_export_toy_refuses_shape_families_over_the_whole(tmp_path):
    line = _refused(["export", "toy", str(tmp_path / "m"), "--stalked-share", "0.6", "--tapered-share", "0.6"])
    assert "--stalked-share" in line and "--tapered-share" in line and "at most 1" in line, line
    assert not (tmp_path / "m").exists()
