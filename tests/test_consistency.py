"""The consistency instruments on constructed cases: Lab against reference values, views that
agree (or disagree) by construction on a real mesh, one-colour, grey and two-tone textures."""

from __future__ import annotations

import numpy as np
import pytest

from texfusion_rt.cameras import object_cameras
from texfusion_rt.consistency import (
    COLOURFUL_CHROMA,
    NAMED_COLOURS,
    chroma,
    cross_view_disagreement,
    delta_e,
    lab_to_srgb,
    nearest_named,
    single_colour_fraction,
    srgb_to_lab,
    two_tone_by_view,
    two_tone_view_vote,
    two_tone_split,
    two_tone_views,
)
from texfusion_rt.raycast import RayCaster
from texfusion_rt.texsize import round_fovs

SIZE = 128  # decoded view side of these tests (the pipeline's is 8 x the latent side)


# ------------------------------------------------------------------------------------- colour


def test_lab_reference_values():
    np.testing.assert_allclose(srgb_to_lab([1.0, 1.0, 1.0]), [100.0, 0.0, 0.0], atol=1e-3)
    np.testing.assert_allclose(srgb_to_lab([0.0, 0.0, 0.0]), [0.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(srgb_to_lab([1.0, 0.0, 0.0]), [53.24, 80.09, 67.20], atol=0.05)
    np.testing.assert_allclose(srgb_to_lab([0.0, 1.0, 0.0]), [87.73, -86.18, 83.18], atol=0.05)
    np.testing.assert_allclose(srgb_to_lab([0.0, 0.0, 1.0]), [32.30, 79.19, -107.86], atol=0.05)
    # mid grey (sRGB 0.5): L = 53.39, neutral
    np.testing.assert_allclose(srgb_to_lab([0.5, 0.5, 0.5]), [53.39, 0.0, 0.0], atol=0.01)


def test_lab_round_trip_and_shapes():
    rgb = np.random.default_rng(0).random((4, 5, 3))
    lab = srgb_to_lab(rgb)
    assert lab.shape == (4, 5, 3)
    np.testing.assert_allclose(lab_to_srgb(lab), rgb, atol=1e-9)


def test_delta_e_and_chroma():
    a = np.array([50.0, 10.0, -20.0])
    assert delta_e(a, a) == 0.0
    assert delta_e(a, a + [3.0, 4.0, 0.0]) == pytest.approx(5.0)
    assert delta_e(np.zeros((7, 3)), a).shape == (7,)
    assert chroma(a) == pytest.approx(np.hypot(10.0, 20.0))
    assert chroma(srgb_to_lab([0.3, 0.3, 0.3])) < 1e-3


def test_named_colours_palette():
    assert type(NAMED_COLOURS) is dict
    assert list(NAMED_COLOURS) == ["red", "orange", "yellow", "green", "cyan", "blue", "purple", "pink"]
    assert NAMED_COLOURS["red"] == (0.85, 0.10, 0.10) and NAMED_COLOURS["pink"] == (0.95, 0.45, 0.70)
    assert all(isinstance(v, tuple) and len(v) == 3 for v in NAMED_COLOURS.values())
    for name, rgb in NAMED_COLOURS.items():
        assert nearest_named(rgb) == name
        assert nearest_named(np.clip(np.array(rgb) + 0.04, 0, 1)) == name
    assert nearest_named([1.0, 0.0, 0.0]) == "red" and nearest_named([0.0, 0.1, 1.0]) == "blue"
    with pytest.raises(ValueError):
        nearest_named(np.zeros((2, 3)))


# ------------------------------------------------------------------------- views on a surface


@pytest.fixture(scope="module")
def bunny_scene(request):
    """Bunny mesh (loaded with load_mesh through the suite's session cache), its ray caster and
    the object preset's nine cameras at round 2's FOV."""
    mesh = request.getfixturevalue("prepared")("bunny.ply")
    caster = RayCaster(mesh.vertices, mesh.faces)
    _, fov2 = round_fovs(mesh.vertices, "object")
    return mesh, caster, object_cameras(fov2)


def _render(caster, cameras, colour_of_view):
    """(N, SIZE, SIZE, 3) views: colour_of_view(n, xyz (k, 3)) -> (k, 3) sRGB on hit pixels,
    mid grey on the background."""
    views = np.full((len(cameras), SIZE, SIZE, 3), 0.5, np.float32)
    for n, cam in enumerate(cameras):
        xyz, hit = caster.surface_points(cam, SIZE)
        views[n][hit] = colour_of_view(n, xyz[hit])
    return views


def _smooth_colour(n, xyz):
    """A known colour function of the surface point, the same in every view."""
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    return np.stack([0.5 + 0.4 * np.sin(3 * x + 1), 0.5 + 0.4 * np.cos(2.5 * y), 0.5 + 0.4 * np.sin(2 * z + 2 * x)], -1)


def test_views_that_agree_score_near_zero(bunny_scene):
    _, caster, cams = bunny_scene
    views = _render(caster, cams, _smooth_colour)
    res = cross_view_disagreement(views, cams, caster, n_points=5000, rng=np.random.default_rng(1))
    assert res.points > 2000 and res.views_per_point >= 2
    assert res.spread.shape == (res.points,) and res.view_lab.shape == (9, 3)
    assert res.mean < 1.0, res.mean
    # deterministic for a given rng seed; given points are used as they are
    again = cross_view_disagreement(views, cams, caster, n_points=5000, rng=np.random.default_rng(1))
    assert again.mean == res.mean and again.points == res.points


def test_views_that_disagree_score_high(bunny_scene):
    mesh, caster, cams = bunny_scene
    red, blue = np.array(NAMED_COLOURS["red"]), np.array(NAMED_COLOURS["blue"])
    views = _render(caster, cams, lambda n, xyz: np.broadcast_to(red if n % 2 == 0 else blue, xyz.shape))
    from texfusion_rt.raycast import sample_surface

    pts, _ = sample_surface(mesh.vertices, mesh.faces, 5000, np.random.default_rng(2))
    res = cross_view_disagreement(views, cams, caster, points=pts)
    assert res.points > 2000
    assert res.mean > 30.0, res.mean
    # the per-view means tell which views were painted which colour
    lab_red, lab_blue = srgb_to_lab(red), srgb_to_lab(blue)
    for n in range(len(cams)):
        if np.isfinite(res.view_lab[n]).all():
            target, other = (lab_red, lab_blue) if n % 2 == 0 else (lab_blue, lab_red)
            assert delta_e(res.view_lab[n], target) < delta_e(res.view_lab[n], other)
    # the same red everywhere agrees
    same = _render(caster, cams, lambda n, xyz: np.broadcast_to(red, xyz.shape))
    assert cross_view_disagreement(same, cams, caster, points=pts).mean < 1e-6


def test_two_tone_by_view_tells_the_view_that_is_upside_down(bunny_scene):
    _, caster, cams = bunny_scene
    red, blue = np.array(NAMED_COLOURS["red"]), np.array(NAMED_COLOURS["blue"])

    def split(n, xyz):  # red above mid-height, blue below; view 2 upside down
        up = (xyz[:, 1:2] > 0) != (n == 2)
        return np.where(up, red, blue)

    views = _render(caster, cams, split)
    res = two_tone_by_view(views, cams, caster, "red", "blue", n_points=8000, rng=np.random.default_rng(3))
    assert len(res) == len(cams)
    for n, t in enumerate(res):
        assert t.n_upper > 200 and t.n_lower > 200, (n, t)
        if n == 2:
            assert t.upper < 0.05 and t.lower < 0.05, t
        else:  # nearest-pixel sampling misses only along the boundary
            assert t.upper > 0.95 and t.lower > 0.9, (n, t)
    # a half no view sees has a NaN share, not 0 or 1
    above_all = two_tone_by_view(views, cams, caster, "red", "blue", n_points=2000, mid=10.0)
    assert all(t.n_upper == 0 and np.isnan(t.upper) and t.n_lower > 0 for t in above_all)
    with pytest.raises(ValueError):
        two_tone_by_view(views[:3], cams, caster, "red", "blue")


def test_two_tone_view_vote_follows_the_majority_of_the_views(bunny_scene):
    _, caster, cams = bunny_scene
    red, blue = np.array(NAMED_COLOURS["red"]), np.array(NAMED_COLOURS["blue"])

    def painter(flipped):
        def split(n, xyz):  # red above mid-height, blue below; the views in `flipped` upside down
            up = (xyz[:, 1:2] > 0) != (n in flipped)
            return np.where(up, red, blue)
        return split

    rng = lambda: np.random.default_rng(3)  # noqa: E731  the same points for every case
    right = two_tone_view_vote(_render(caster, cams, painter(())), cams, caster, "red", "blue",
                               n_points=8000, rng=rng())
    assert right.n_upper > 500 and right.n_lower > 500, right
    assert right.upper > 0.95 and right.lower > 0.9, right
    # one view upside down is outvoted where others see the point: the split stays right, except
    # on points that view alone sees (it turns them)
    one = two_tone_view_vote(_render(caster, cams, painter((2,))), cams, caster, "red", "blue",
                             n_points=8000, rng=rng())
    assert (one.n_upper, one.n_lower) == (right.n_upper, right.n_lower)
    assert 0.5 < one.upper < right.upper and 0.5 < one.lower < right.lower, (one, right)
    # every view upside down: the vote is upside down
    flipped = two_tone_view_vote(_render(caster, cams, painter(tuple(range(len(cams))))), cams, caster,
                                 "red", "blue", n_points=8000, rng=rng())
    assert flipped.upper < 0.05 and flipped.lower < 0.1, flipped
    nobody = two_tone_view_vote(_render(caster, cams, painter(())), cams, caster, "red", "blue",
                                n_points=2000, mid=10.0)
    assert nobody.n_upper == 0 and np.isnan(nobody.upper) and nobody.n_lower > 0


def test_two_tone_views_paint_the_split_each_camera_sees(bunny_scene):
    _, caster, cams = bunny_scene
    red, blue = np.array(NAMED_COLOURS["red"]), np.array(NAMED_COLOURS["blue"])
    one = two_tone_views(caster, cams, SIZE, "red", "blue", supersample=1, background=0.5)
    ref = _render(caster, cams, lambda n, xyz: np.where(xyz[:, 1:2] > 0, red, blue))
    np.testing.assert_allclose(one, ref, atol=1e-6)
    # supersampled: each pixel is the mean of its sub-pixel rays, so most pixels inside one half
    # keep its colour exactly (those at the split or the silhouette blend)
    ss = two_tone_views(caster, cams[:2], SIZE, red, blue, supersample=2)
    assert ss.shape == (2, SIZE, SIZE, 3) and ss.min() >= 0 and ss.max() <= 1
    inside = np.all(one[:2] == red, axis=-1)
    assert inside.sum() > 100
    assert (np.abs(ss[inside] - red).max(axis=-1) < 1e-9).mean() > 0.8
    # a mid above the mesh paints every hit pixel the second colour
    low = two_tone_views(caster, cams[:1], SIZE, "red", "blue", mid=10.0, supersample=1, background=0.5)
    hit = np.any(ref[0] != 0.5, axis=-1)
    np.testing.assert_allclose(low[0][hit], np.broadcast_to(blue, (hit.sum(), 3)))
    with pytest.raises(ValueError):
        two_tone_views(caster, cams, SIZE, "red", "mauve")


def test_disagreement_rejects_mismatched_views(bunny_scene):
    _, caster, cams = bunny_scene
    with pytest.raises(ValueError):
        cross_view_disagreement(np.zeros((3, 8, 8, 3)), cams, caster)


# ------------------------------------------------------------------------ colour of a texture


def test_split_texture_is_not_one_colour():
    tex = np.zeros((64, 64, 3))
    tex[:32] = NAMED_COLOURS["red"]
    tex[32:] = NAMED_COLOURS["blue"]
    res = single_colour_fraction(tex, np.ones((64, 64), bool))
    assert res.fraction <= 0.55 and res.texels == 64 * 64
    # only seen texels count: hide the blue half
    seen = np.zeros((64, 64), bool)
    seen[:32] = True
    only_red = single_colour_fraction(tex, seen)
    assert only_red.fraction == 1.0 and only_red.name == "red"


@pytest.mark.parametrize("name", list(NAMED_COLOURS))
def test_uniform_saturated_texture_is_one_colour(name):
    rng = np.random.default_rng(0)
    tex = np.clip(np.array(NAMED_COLOURS[name]) + rng.normal(0, 0.01, (32, 32, 3)), 0, 1)
    res = single_colour_fraction(tex, np.ones((32, 32), bool))
    assert res.fraction == 1.0
    assert res.chroma >= COLOURFUL_CHROMA
    assert res.name == name
    np.testing.assert_allclose(res.median_rgb, NAMED_COLOURS[name], atol=0.02)
    np.testing.assert_allclose(res.median_lab, srgb_to_lab(res.median_rgb), atol=1e-6)


def test_uniform_grey_is_one_colour_without_chroma():
    tex = np.full((32, 32, 3), 0.45)
    res = single_colour_fraction(tex, np.ones((32, 32), bool))
    assert res.fraction == 1.0 and res.chroma < COLOURFUL_CHROMA
    with pytest.raises(ValueError):
        single_colour_fraction(tex, np.zeros((32, 32), bool))


def test_two_tone_split_right_way_up_and_upside_down():
    S = 32
    y = np.linspace(-0.5, 0.5, S)[::-1]  # row 0 at the top
    xyz = np.zeros((S, S, 3))
    xyz[..., 1] = y[:, None]
    tex = np.where(xyz[..., 1:2] > 0, NAMED_COLOURS["yellow"], NAMED_COLOURS["purple"])
    right = two_tone_split(xyz, tex, "yellow", "purple")
    assert (right.upper, right.lower) == (1.0, 1.0) and right.n_upper == right.n_lower == S * S // 2
    flipped = two_tone_split(xyz, tex, "purple", "yellow")
    assert (flipped.upper, flipped.lower) == (0.0, 0.0)
    # heights alone, a mask, and sRGB triples work too
    mask = np.zeros((S, S), bool)
    mask[:4] = True
    top_only = two_tone_split(xyz[..., 1], tex, NAMED_COLOURS["yellow"], NAMED_COLOURS["purple"], mask=mask)
    assert top_only.upper == 1.0 and top_only.n_lower == 0 and np.isnan(top_only.lower)
    assert (right.upper_colour, right.lower_colour) == ("yellow", "purple")
    assert (top_only.upper_colour, top_only.lower_colour) == ("yellow", "")


def test_two_tone_split_names_the_colour_each_half_is():
    """The shares count a pale pink over a cyan as red over blue (each is nearer the right one of
    the two); the halves' own colours say what was painted."""
    S = 32
    xyz = np.zeros((S, S, 3))
    xyz[..., 1] = np.linspace(-0.5, 0.5, S)[::-1][:, None]
    tex = np.where(xyz[..., 1:2] > 0, [0.9, 0.6, 0.65], [0.1, 0.7, 0.85])
    tt = two_tone_split(xyz, tex, "red", "blue")
    assert (tt.upper, tt.lower) == (1.0, 1.0)
    assert (tt.upper_colour, tt.lower_colour) == ("pink", "cyan")
    assert tt.halves_are("pink", "cyan") and not tt.halves_are("red", "blue")
    # a near-white upper half: yellow over purple in the shares, no colour in its chroma
    tex = np.where(xyz[..., 1:2] > 0, [0.99, 0.88, 0.85], [0.15, 0.7, 0.79])
    tt = two_tone_split(xyz, tex, "yellow", "purple")
    assert (tt.upper, tt.lower) == (1.0, 1.0)
    assert tt.upper_chroma < COLOURFUL_CHROMA / 2 and tt.lower_chroma > COLOURFUL_CHROMA
    assert tt.halves().startswith(f"{tt.upper_colour} C") and not tt.halves_are("yellow", "purple")


def test_two_tone_split_finds_where_a_shifted_band_sits():
    """The best cut tells a clean band at the wrong height (the cut's height, fit 1) from a
    mottled split (fit near a half), wherever each is."""
    y = np.linspace(-0.5, 0.5, 201)
    xyz = np.zeros((y.size, 3))
    xyz[:, 1] = y
    high = np.where(y[:, None] > 0.1, NAMED_COLOURS["red"], NAMED_COLOURS["blue"])
    tt = two_tone_split(xyz, high, "red", "blue")
    assert abs(tt.cut - 0.1) < 0.01 and tt.cut_fit == 1.0 and tt.upper < 0.9 and tt.lower == 1.0
    assert tt.band() == "cut +0.10 (fit 1.00)"
    # measured from ``mid``: the same band is at mid-height when mid is its height
    at_mid = two_tone_split(xyz, high, "red", "blue", mid=0.1)
    assert abs(at_mid.cut) < 0.01 and (at_mid.upper, at_mid.lower) == (1.0, 1.0)
    low = np.where(y[:, None] > -0.2, NAMED_COLOURS["red"], NAMED_COLOURS["blue"])
    assert abs(two_tone_split(xyz, low, "red", "blue").cut + 0.2) < 0.01
    mottled = np.where(np.random.default_rng(0).random((y.size, 1)) < 0.5, NAMED_COLOURS["red"],
                       NAMED_COLOURS["blue"])
    assert two_tone_split(xyz, mottled, "red", "blue").cut_fit < 0.65
    # one colour everywhere: every point is on its side with the cut beyond an end
    all_red = np.broadcast_to(NAMED_COLOURS["red"], (y.size, 3))
    one = two_tone_split(xyz, all_red, "red", "blue")
    assert one.cut_fit == 1.0 and one.cut < -0.5
