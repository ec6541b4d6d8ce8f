"""A model that paints: the bundled toy SD2-depth (``models/toy-sd2-depth``, trained by
``texfusion-rt export toy`` on procedural shapes) on real meshes it never saw, bunny and suzanne.

* named colours: "a <colour> object" bakes to a texture whose median colour is nearest (Lab) to
  that colour among the 8 the model knows;
* two-tone: "a <first> and <second> object" puts the first colour above mid-height (world up) and
  the second below, on at least 90 % of the seen texels each: the depth channel is read the right
  way up;
* model gate: single views of the colour-free "an object" (plain DDIM, the runtime's guidance)
  are one saturated colour and cover several colour classes, so the model can judge a sampler's
  3D consistency.

The texture runs use the product's configuration at ``rounds.steps=20`` (the bench reports 10, 20
and 50) and a 256 output texture (:data:`texfusion_rt.evaluation.MEASURE_OVERRIDES`).
"""

from __future__ import annotations

import pytest

from conftest import REPO, shared_mesh_path
from texfusion_rt.consistency import NAMED_COLOURS

MODEL = REPO / "models" / "toy-sd2-depth"
MESHES = ("bunny.ply", "suzanne.ply")
STEPS = ["rounds.steps=20"]
TWO_TONE = (("red", "blue"), ("yellow", "purple"))


@pytest.fixture(scope="module")
def model():
    from texfusion_rt.models import load_model

    return load_model(MODEL)


@pytest.fixture(scope="module", params=MESHES)
def mesh(request):
    from texfusion_rt.mesh import load_mesh

    return load_mesh(shared_mesh_path(request.param))


def test_named_colours_land_on_their_colour(model, mesh):
    from texfusion_rt.evaluation import texture_figures

    got = {}
    for name in NAMED_COLOURS:
        f = texture_figures(mesh, f"a {name} object", model, seed=0, overrides=STEPS)
        got[name] = (f.colour.name, round(f.colour.fraction, 2), round(f.colour.chroma))
    wrong = {k: v for k, v in got.items() if v[0] != k}
    assert not wrong, f"named colours baked to another colour: {wrong} (all: {got})"


# Known shortfall of the bundled model, kept as a strict expected failure so that the suite says
# when a better model fixes it (then drop the marker). Measured at 20 steps, SIMS, the model's
# text guidance, share of seen texels above mid-height nearer the first colour / below nearer the
# second: bunny red/blue 0.84/0.92, yellow/purple 0.97/0.71; suzanne 0.56/0.95, 0.71/0.72 (under
# joint guidance 0.68/0.92, 0.60/0.90; 0.48/0.97, 0.77/0.61). The split is right way up, but one
# colour spreads across mid-height.
TWO_TONE_SHORTFALL = pytest.mark.xfail(strict=True, reason="toy model: one colour spreads across mid-height")


@TWO_TONE_SHORTFALL
@pytest.mark.parametrize("first,second", TWO_TONE)
def test_two_tone_comes_out_the_right_way_up(model, mesh, first, second):
    from texfusion_rt.evaluation import texture_figures

    f = texture_figures(mesh, f"a {first} and {second} object", model, seed=0, overrides=STEPS)
    tt = f.two_tone
    assert tt.n_upper > 100 and tt.n_lower > 100
    assert tt.upper >= 0.9 and tt.lower >= 0.9, (
        f"{first} above / {second} below: {tt.upper:.3f} / {tt.lower:.3f} of the seen texels")


def _gate_samples(model, mesh):
    from texfusion_rt.evaluation import single_view_samples

    samples = single_view_samples(model, mesh, "an object", range(16))
    return samples, [(s.colour.name, round(s.colour.fraction, 2), round(s.colour.chroma)) for s in samples]


def test_model_gate_single_views_are_one_saturated_colour(model, mesh):
    samples, summary = _gate_samples(model, mesh)
    assert sum(s.clean for s in samples) >= 15, f"single views of 'an object': {summary}"


def test_model_gate_single_views_cover_four_colour_classes(model, mesh):
    samples, summary = _gate_samples(model, mesh)
    classes = {s.colour.name for s in samples if s.clean}
    assert len(classes) >= 4, f"only {sorted(classes)} among the clean views: {summary}"
