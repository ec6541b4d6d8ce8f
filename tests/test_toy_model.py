"""A model that paints: the bundled toy SD2-depth (``models/toy-sd2-depth``, trained by
``texfusion-rt export toy`` on procedural shapes) on real meshes it never saw, bunny and suzanne.

* named colours: "a <colour> object" bakes to a texture whose median colour is nearest (Lab) to
  that colour among the 8 the model knows;
* two-tone: "a <first> and <second> object" puts the first colour above mid-height (world up) and
  the second below, on at least 90 % of the seen texels each (the depth channel is read the right
  way up), and each half's median colour is nearest to the colour it is named for;
* the two-tone ceiling: the exact split as a run's cameras see it bakes to the bar, and through
  the VAE's round trip to halves in their own colours (what any UNet of this VAE can reach);
* model gate: single views of the colour-free "an object" (plain DDIM, the runtime's guidance)
  are one saturated colour and cover several colour classes, so the model can judge a sampler's
  3D consistency;
* colour-free consistency: "an object" bakes to one saturated colour, SIMS's decoded views agree
  far better than independently denoised views, and the seeds keep several colours.

The texture runs use the product's configuration at ``rounds.steps=20`` (the bench reports 10, 20
and 50) and a 256 output texture (:data:`texfusion_rt.evaluation.MEASURE_OVERRIDES`).
"""

from __future__ import annotations

from pathlib import Path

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


# Known shortfalls of the bundled model, kept as strict expected failures so that the suite says
# when a better model fixes one (then drop it). Measured at 20 steps, SIMS, the model's text
# guidance, share of seen texels above mid-height nearer the first colour / below nearer the
# second: bunny red/blue 0.91/0.94 (passes the shares), yellow/purple 0.96/0.87; suzanne 0.52/0.98,
# 0.72/0.75 (before the colour field's silhouette margin: 0.91/0.93, 0.96/0.85; 0.52/0.98,
# 0.73/0.86, the figures the recipes below are compared with; before the round-2 start dropped
# sub-pixel rays past the silhouette: 0.95/0.85 and
# 0.53/0.98; with Algorithm 1's nearest-texel write: 0.87/0.97, 0.96/0.83; 0.49/0.99, 0.73/0.78;
# the sampler settings before the lead view's background: 0.84/0.92, 0.97/0.71; 0.56/0.95,
# 0.71/0.72). The split is right way up, but one colour spreads across mid-height. The best
# horizontal cut (TwoTone.cut, in the normalized frame; bunny is 0.98 tall, suzanne 0.71) sits at
# -0.02 and -0.03 on bunny (fit 0.93, 0.92) and +0.12 and +0.07 on suzanne (fit 0.83 both).
# Not only on unseen shapes: on 8 held-out procedural shapes of the training generator (single
# views, azimuth 0 and 135, elevation 30, 20 steps), the model gives 0.83/0.91 (red/blue) and
# 0.91/0.68 (yellow/purple), and none of the 16 views per pair reaches 0.9 on both halves.
# The model's VAE is part of it (bench_toy.py --two-tone-ceiling): the exact split as the run's
# cameras see it bakes to 0.99/1.00, 1.00/1.00 | 1.00/0.99, 1.00/0.95 (suzanne's purple 0.92 with
# the colour field's silhouette margin), but through the VAE (encode,
# decode) to 0.80/1.00, 1.00/0.67 | 0.95/0.61, 1.00/0.00. Suzanne's seen lower half is a sliver at
# grazing angles (3480 pixels of the nine 128-pixel views against 34498 above mid-height, 71 % of
# them in 8 x 8 latent blocks shared with the upper half or the background), and the toy VAE
# loses it there: its encoder takes the purple chin under a yellow head for green, so no UNet of
# this VAE can paint it. The VAE remedies measured (a decoder trained further; a VAE trained
# afresh with plane-split pictures, `export toy --vae-recipe plane-split`, whose round trip keeps
# 0.63 of suzanne's purple, and whose UNet's weaker half is lower on all four cases under SIMS,
# bunny red/blue failing too: its lower colours climb higher) are recorded in
# export.toy.train_vae's docstring. The split follows the image row more than the height
# (bench_toy.py --two-tone-views), so the lower colour climbs on surfaces nearer the camera than
# its target; a UNet loss weighted along the split (export toy --boundary-weight) made it read
# depth more but sit higher, or, on this model's VAE recipe, lose yellow/purple's lower colour
# (export.toy.boundary_weights); a wider UNet bottleneck (--unet-widths 32,48,96) placed it no
# better (export.recipe.ToyRecipe.unet_widths). The shortfall is in the views, not the fusion: the split the
# final views' majority paints (bench_toy.py --two-tone-by-view) is short too, suzanne red/blue
# 0.64/0.93, yellow/purple 0.73/0.83, bunny yellow/purple 0.94/0.74.
# Nor is it the guidance weight: at 3, 7.5 and 10 (default 5) one colour still takes the middle,
# the lower one the more the stronger the guidance (models/README.md).
# The two pairs are among the model's better ones: over all 56 ordered pairs of the 8 colours
# (bench_toy.py --two-tone-pairs all) it reaches 0.9/0.9 on 5 pairs on bunny and none on suzanne.
# Nor are the halves the colours named: the shares say only which of the two colours a texel is
# nearer, and the bundled model paints both pairs as a pale top over a cyan bottom (the halves'
# median colours, TwoTone.halves): red/blue pink C32 over cyan C37 on bunny (0.92, 0.60, 0.64 over
# 0.04, 0.71, 0.86 in sRGB), a lavender pink over cyan on suzanne; yellow/purple a near-white
# (0.99, 0.88, 0.85; chroma 9) over cyan on both. So bunny red/blue's 0.91/0.94 passed the shares
# with neither half red or blue. The same in single views of held-out procedural shapes (none of
# 16 per pair with each half in its own colour, bench_toy.py --two-tone-views), and in bunny's
# single views at every guidance weight from 2 to 7.5 (at 1, the conditional branch alone, they are
# mottled orange/green and yellow/green): the model does not bind a pair's colours to the halves,
# on the shapes it was trained on either; its training pictures do show them (models/README.md).
# Nor is the text encoder where the second colour is lost: made readable from its own token's
# state (bench_toy.py --text-probe 0.82 -> 1.00, export toy --text-identity), it was read by the
# UNet no better (export.recipe.ToyRecipe.text_identity). Its cross-attention does not bind either
# (bench_toy.py --cross-attention): in the bundled model no head takes the second colour's token
# and both halves look at the padding alike; with the token-identity loss one head binds X above
# and Y below, but its lower half takes X as much as Y (models/README.md); with 8 heads it binds
# less and paints pairs no better (export.recipe.ToyRecipe.unet_heads). Supervised to bind (export
# toy --attention-binding), every layer binds and the lower colour takes the upper half under SIMS
# (export.recipe.ToyRecipe.attention_binding). Fewer pair captions (export toy --pairs, 8 pairs)
# raise the shares and leave the halves pale over cyan (export.recipe.ToyRecipe.pairs). The halves'
# colours are bounded by the VAE on all four cases (VAE_HALVES_SHORTFALL below), but not only by
# it: the bundled decoder trained on alone keeps bunny's halves through the round trip, and the
# texture's stay pink over cyan (export.recipe.ToyRecipe.vae_decoder_steps); a UNet on the
# plane-split VAE, which keeps bunny's halves, painted bunny red over blue with the split too high
# (0.68 above; 0.80 after training on with the rounds' cameras and the boundary loss;
# models/README.md).
TWO_TONE_SHORTFALL = {
    ("bunny.ply", "red"): "toy model: the halves are pink over cyan on bunny (shares 0.91/0.94)",
    ("bunny.ply", "yellow"): "toy model: purple climbs above mid-height on bunny (0.87 below), the "
                             "halves near-white over cyan",
    ("suzanne.ply", "red"): "toy model: blue climbs above mid-height on suzanne (0.52 above), the "
                            "halves pink over cyan",
    ("suzanne.ply", "yellow"): "toy model: purple climbs above mid-height on suzanne (0.72 above), the "
                               "halves near-white over cyan",
}


def _expect_shortfall(request, shortfalls: dict, mesh, first: str) -> None:
    """Mark the test a strict xfail where ``shortfalls`` names this mesh and first colour."""
    reason = shortfalls.get((Path(mesh.source).name, first))
    if reason:
        request.applymarker(pytest.mark.xfail(strict=True, reason=reason))


@pytest.mark.parametrize("first,second", TWO_TONE)
def test_two_tone_paints_its_colours_the_right_way_up(model, mesh, first, second, request):
    from texfusion_rt.evaluation import texture_figures

    _expect_shortfall(request, TWO_TONE_SHORTFALL, mesh, first)
    f = texture_figures(mesh, f"a {first} and {second} object", model, seed=0, overrides=STEPS)
    tt = f.two_tone
    assert tt.n_upper > 100 and tt.n_lower > 100
    assert tt.upper >= 0.9 and tt.lower >= 0.9, (
        f"{first} above / {second} below: {tt.upper:.3f} / {tt.lower:.3f} of the seen texels, {tt.band()}")
    assert tt.halves_are(first, second), f"{first} above / {second} below: the halves are {tt.halves()}"


_CEILINGS: dict = {}


def _ceiling(model, mesh, first: str, second: str):
    """(the run's figures, :func:`~texfusion_rt.evaluation.two_tone_ceiling`) of "a <first> and
    <second> object" at 2 steps (the ceiling takes the run's cameras and view size, not its
    colours), once per session."""
    from texfusion_rt.evaluation import texture_figures, two_tone_ceiling

    key = (mesh.source, first, second)
    if key not in _CEILINGS:
        overrides = ["rounds.steps=2"]
        f = texture_figures(mesh, f"a {first} and {second} object", model, seed=0, overrides=overrides)
        _CEILINGS[key] = f, two_tone_ceiling(f.asset, model, first, second, overrides=overrides)
    return _CEILINGS[key]


def test_colour_field_and_bake_keep_an_exact_two_tone_split(model, mesh):
    """The decoded views of a run replaced by the exact split as each of its cameras sees it
    bake to the two-tone bar: the colour field and the bake are not what a texture's shortfall
    comes from. Yellow over purple, whose exact bake is the tighter of the two pairs (suzanne's
    lower half 0.92, 0.95 without the colour field's silhouette margin, 0.81 at margin 2; the rest
    0.99-1.00). Its VAE round trip is the model's own ceiling, which
    the bench reports (bench_toy.py --two-tone-ceiling)."""
    f, c = _ceiling(model, mesh, "yellow", "purple")
    for tt in (c.views, c.vae):  # the same seen texels as the run's own split counts
        assert (tt.n_upper, tt.n_lower) == (f.two_tone.n_upper, f.two_tone.n_lower)
    assert c.views.upper >= 0.9 and c.views.lower >= 0.9, c
    assert c.views.halves_are("yellow", "purple"), c.views.halves()


# The bundled VAE's round trip of the exact split (encode, decode, bake), halves' median colours:
# bunny red/blue pink C60 over cyan C46 (shares 0.81/1.00), yellow/purple orange C67 over cyan C7
# (1.00/0.74); suzanne red C75 over pink C38 (0.95/0.59), yellow C79 over yellow C61 (1.00/0.00).
# The exact views themselves bake to red C84 over blue C98 and yellow C83 over purple C76 (bunny).
# So the pale top over cyan that the model paints for the pairs is what its latent space makes of
# a two-tone picture: no UNet trained on these latents paints the halves in their own colours.
# The first VAE measured to keep all four (a plane-split VAE at --vae-widths 24,48,48,48) does so
# at 32x32 latents only (export.recipe.ToyRecipe.vae_widths).
VAE_HALVES_SHORTFALL = {
    ("bunny.ply", "red"): "toy VAE: the exact red over blue round-trips to pink over cyan on bunny",
    ("bunny.ply", "yellow"): "toy VAE: the exact yellow over purple round-trips to orange over cyan on bunny",
    ("suzanne.ply", "red"): "toy VAE: the exact red over blue round-trips to red over pink on suzanne",
    ("suzanne.ply", "yellow"): "toy VAE: the exact yellow over purple round-trips to yellow over yellow on suzanne",
}


@pytest.mark.parametrize("first,second", TWO_TONE)
def test_vae_round_trip_keeps_the_two_tone_halves_colours(model, mesh, first, second, request):
    """The model's own ceiling for the two-tone test's colour check: the exact split as the run's
    cameras see it, through the VAE, bakes to halves nearest their own colours."""
    _expect_shortfall(request, VAE_HALVES_SHORTFALL, mesh, first)
    _, c = _ceiling(model, mesh, first, second)
    assert c.vae.halves_are(first, second), f"{first} over {second} through the VAE: {c.vae.halves()}"


_GATE_SAMPLES: dict = {}


def _gate_samples(model, mesh):
    """The 16 single-view samples of "an object" on ``mesh`` and their summary, once per session."""
    from texfusion_rt.evaluation import single_view_samples

    if mesh.source not in _GATE_SAMPLES:
        samples = single_view_samples(model, mesh, "an object", range(16))
        _GATE_SAMPLES[mesh.source] = samples, [(s.colour.name, round(s.colour.fraction, 2), round(s.colour.chroma))
                                               for s in samples]
    return _GATE_SAMPLES[mesh.source]


def test_model_gate_single_views_are_one_saturated_colour(model, mesh):
    samples, summary = _gate_samples(model, mesh)
    assert sum(s.clean for s in samples) >= 15, f"single views of 'an object': {summary}"


def test_model_gate_single_views_cover_four_colour_classes(model, mesh):
    samples, summary = _gate_samples(model, mesh)
    classes = {s.colour.name for s in samples if s.clean}
    assert len(classes) >= 4, f"only {sorted(classes)} among the clean views: {summary}"


# ---------------------------------------------------------------- colour-free prompt: 3D consistency

FREE = "an object"
_FREE_RUNS: dict = {}


def _free_runs(model, mesh, sampler: str, seeds) -> list[tuple[str, float, float, float]]:
    """(colour name, single-colour fraction, chroma, cross-view disagreement) of "an object" per
    seed, each texture run once per session."""
    from texfusion_rt.evaluation import texture_figures

    runs = _FREE_RUNS.setdefault((mesh.source, sampler), {})
    for seed in seeds:
        if seed not in runs:
            f = texture_figures(mesh, FREE, model, seed=seed, overrides=STEPS + [f"rounds.sampler={sampler}"])
            runs[seed] = (f.colour.name, round(f.colour.fraction, 3), round(f.colour.chroma, 1),
                          round(f.disagreement.mean, 2))
    return [runs[s] for s in seeds]


def test_colour_free_prompt_bakes_to_one_saturated_colour(model, mesh):
    from texfusion_rt.consistency import COLOURFUL_CHROMA

    runs = _free_runs(model, mesh, "sims", range(4))
    mixed = [r for r in runs if not (r[1] >= 0.8 and r[2] >= COLOURFUL_CHROMA)]
    assert not mixed, f"'{FREE}' over seeds 0-3 (colour, fraction, chroma, disagreement): {runs}"


def test_sims_views_agree_where_independent_views_do_not(model, mesh):
    """The paper's claim, measured: the decoded views of SIMS disagree at most 0.3 x as much as
    views denoised independently (same cameras, schedule, guidance and decoding)."""
    sims = _free_runs(model, mesh, "sims", range(4))
    independent = _free_runs(model, mesh, "independent", range(4))
    d_sims = sum(r[3] for r in sims) / len(sims)
    d_ind = sum(r[3] for r in independent) / len(independent)
    assert d_sims <= 0.3 * d_ind, f"disagreement SIMS {d_sims:.2f} vs independent {d_ind:.2f}: {sims} / {independent}"


def test_colour_free_seeds_keep_several_colours(model, mesh):
    """Consistency by collapse does not count: 8 seeds of "an object" give 3 or more colour classes."""
    names = [r[0] for r in _free_runs(model, mesh, "sims", range(8))]
    assert len(set(names)) >= 3, f"'{FREE}' over seeds 0-7: {names}"
