"""Oracle recovery and re-noising marginals on real meshes (bunny, suzanne) with the Embree ray
caster, and the two-round driver end to end with a field oracle.

Camera choice: the re-noising statistics use the object preset's nine cameras without jitter (at
round 1's FOV and texture size) so that every seen texel is visited at every step. With round 1's
jitter most texels are missed by every view of some step (a J > 1 view reads only part of the
texels it covers) and, as Algorithm 1 prescribes, keep z_i there: they stay one level behind and
their standardized spread grows to about 1.06 (bunny, 50 steps); bench/bench_sims.py prints that
table. Point-mass recovery (s = 0) is exact either way and is tested with jitter.
"""

from __future__ import annotations

import numpy as np
import pytest

from texfusion_rt.cameras import jitter_cameras, object_cameras
from texfusion_rt.config import load_config
from texfusion_rt.errors import ConfigError
from texfusion_rt.mesh import load_mesh
from texfusion_rt.oracle import FieldOracle, NullDenoiser, OracleDenoiser, PlaneWaveField, WriteTracker, smooth_field
from texfusion_rt.raycast import RayCaster
from texfusion_rt.guidance import guidance_for
from texfusion_rt.rounds import RoundsConfig, footprint_source, project_views, round_schedules, texfusion_rounds, upsample_nearest
from texfusion_rt.schedule import alphas_cumprod, ddim_schedule
from texfusion_rt.sims import sims
from texfusion_rt.texsize import round_layout

from conftest import SD2_SCHEDULER as SD2, shared_mesh_path

AB = alphas_cumprod(SD2)
C = 4
_CACHE: dict = {}


@pytest.fixture(autouse=True)
def _session_meshes(request):
    """Reuse the suite's per-session prepared meshes (conftest ``prepared``) when there is one,
    so bunny's atlas is built once per test run."""
    try:
        _CACHE.setdefault("_prepared", request.getfixturevalue("prepared"))
    except pytest.FixtureLookupError:
        pass


def _scene(name):
    """(mesh, layout, ray caster) of a shared mesh, once per session."""
    if name not in _CACHE:
        loader = _CACHE.get("_prepared")
        m = loader(name) if loader is not None else load_mesh(shared_mesh_path(name))
        _CACHE[name] = (m, round_layout(m), RayCaster.from_mesh(m))
    return _CACHE[name]


def run_oracle(name, s, renoise, steps, jitter, tau=1.0, seed=0, mu=None, footprint=1, **options):
    """SIMS on round 1's cameras and texture under ``OracleDenoiser(mu, s)`` (mu: a smooth
    field in texture space unless given); footprint s > 1 writes through s x s rays per pixel."""
    m, lay, rc = _scene(name)
    tex = lay.tex_shape1
    base = object_cameras(lay.fov1_deg)
    sched = ddim_schedule(AB, steps=steps)
    cam_rng = np.random.default_rng(seed)
    plan = [jitter_cameras(base, cam_rng) for _ in range(steps)] if jitter else [base] * steps
    if footprint > 1:
        options["footprint"] = footprint_source(rc, tex, 64, footprint)
    if mu is None:
        mu = smooth_field(tex, C, np.random.default_rng(seed + 1))
    track = WriteTracker(tex[0] * tex[1])
    z_T = np.random.default_rng(seed + 2).standard_normal(tex + (C,)).astype(np.float32)
    res = sims(OracleDenoiser(mu, s, AB), z_T, plan, lambda cam: rc.buffers(cam, tex, 64), sched,
               np.random.default_rng(seed + 3), eta=1.0, tau=tau, renoise=renoise, callback=track, **options)
    a0 = sched.abar[0]
    zs = (res.texture.reshape(-1, C) - np.sqrt(a0) * mu.reshape(-1, C)) / np.sqrt(a0 * s * s + 1 - a0)
    return res, mu, zs, track


@pytest.mark.parametrize("name", ["bunny.ply", "suzanne.ply"])
def test_point_mass_oracle_recovers_mu_with_jitter(name):
    """s = 0, round-1 cameras (18 jittered per step, 10 steps: recovery is exact at any count)."""
    res, mu, _, _ = run_oracle(name, 0.0, "shared", steps=10, jitter=True, tau=0.5)
    seen = res.x0_seen.reshape(-1)
    assert seen.sum() > 1000
    err = np.abs(res.x0_texture.reshape(-1, C)[seen] - mu.reshape(-1, C)[seen]).max()
    assert err <= 1e-3
    # x0 predictions of all views agree on pixels that map to the same texel.
    n_tex = mu.shape[0] * mu.shape[1]
    lo = np.full((n_tex, C), np.inf)
    hi = np.full((n_tex, C), -np.inf)
    shared = np.zeros(n_tex, int)
    for n, buf in enumerate(res.views):
        vals = res.x0_views[n].reshape(C, -1)[:, buf.pix].T
        np.minimum.at(lo, buf.pix_texel, vals)
        np.maximum.at(hi, buf.pix_texel, vals)
        shared[np.unique(buf.pix_texel)] += 1
    multi = shared >= 2
    assert multi.sum() > 100  # views do overlap
    assert np.max(hi[multi] - lo[multi]) <= 1e-3


@pytest.mark.parametrize("name", ["bunny.ply", "suzanne.ply"])
def test_advanced_texels_stay_on_the_level_of_the_texture(name):
    """``advance_unvisited`` (the default of the rounds): under the point-mass oracle, 18
    jittered views per step and 20 steps, every texel some view has seen ends at t = 300 as
    N(sqrt(alpha) mu, 1 - alpha): standardized std within 5 % of 1, the texels the last step's
    views missed included. Algorithm 1 as printed leaves those a level or more behind (std 1.46
    on bunny, 1.55 on suzanne, measured), which this check catches."""
    groups = {}
    for advance in (False, True):
        res, _, zs, _ = run_oracle(name, 0.0, "fresh", steps=20, jitter=True, advance_unvisited=advance,
                                   keep_latest=True)
        ever, last = res.x0_any.reshape(-1), res.x0_seen.reshape(-1)
        assert (ever & ~last).sum() > 3000
        groups[advance] = (float(zs[ever].std()), float(zs[ever & ~last].std()))
    assert abs(groups[True][0] - 1) < 0.05 and abs(groups[True][1] - 1) < 0.05, groups
    assert groups[False][1] > 1.2, groups


@pytest.mark.parametrize("name", ["bunny.ply", "suzanne.ply"])
def test_gaussian_oracle_fresh_renoise_is_calibrated(name):
    """s = 0.5, eta = 1, tau = 1, renoise = fresh, 50 steps: standardized texture at t = 300 over
    clean texels has mean within 0.05 of 0 and std within 5 % of 1, in every write-count group."""
    _, _, zs, track = run_oracle(name, 0.5, "fresh", steps=50, jitter=False)
    ok = track.clean
    assert ok.sum() > 3000
    assert abs(zs[ok].mean()) < 0.05
    assert abs(zs[ok].std() - 1) < 0.05
    for k in range(1, 6):
        sel = ok & (track.writes == k)
        if sel.sum() >= 200:
            assert abs(zs[sel].std() - 1) < 0.05, (k, zs[sel].std())


@pytest.mark.parametrize("name", ["bunny.ply", "suzanne.ply"])
def test_gaussian_oracle_shared_renoise_table(name):
    """The paper's eps_i once per step: report std by writes per texel in the last step; single
    writes are calibrated (more writes re-add the same noise; see the closing note's table)."""
    _, _, zs, track = run_oracle(name, 0.5, "shared", steps=50, jitter=False)
    ok = track.clean
    table = {k: (int((ok & (track.writes == k)).sum()), float(zs[ok & (track.writes == k)].std()))
             for k in range(1, 5) if (ok & (track.writes == k)).sum() >= 20}
    print(f"\n{name} shared renoise: writes -> (texels, std) {table}")
    assert abs(table[1][1] - 1) < 0.05


@pytest.mark.parametrize("name", ["bunny.ply", "suzanne.ply"])
def test_footprint_writes_keep_the_marginals(name):
    """The rounds' footprint write-back (3 x 3 rays per pixel, a texel takes the x_{i-1} of the
    pixel that covers it): under the Gaussian oracle with a constant mean (a texel and its
    neighbours under one pixel share their prior, so the check measures the noise alone), the
    texture at t = 300 is N(sqrt(alpha) mu, 1 - alpha + alpha s^2) on the texels written from one
    pixel: mean within 0.05, std within 5 % of 1, with and without jitter; the footprint writes
    more than twice the texels the pixel centers show. A texture-space field with chart seams
    under one pixel would measure the seams instead (std 1.22 on bunny, measured)."""
    mu = np.full(_scene(name)[1].tex_shape1 + (C,), 0.7, np.float32)
    for jitter in (False, True):
        res, _, zs, track = run_oracle(name, 0.5, "fresh", steps=50, jitter=jitter, mu=mu, footprint=3,
                                       advance_unvisited=True, keep_latest=True)
        near, _, _, _ = run_oracle(name, 0.5, "fresh", steps=2, jitter=jitter, mu=mu)
        assert res.x0_seen.sum() > 1.5 * near.x0_seen.sum()
        one = res.x0_any.reshape(-1) & track.single
        assert one.sum() > 3000
        assert abs(zs[one].mean()) < 0.05 and abs(zs[one].std() - 1) < 0.05, (jitter, zs[one].mean(), zs[one].std())


def test_marginals_on_bunny():
    """Re-noised marginals on a real mesh: null data distribution, nine cameras, renoise = fresh:
    re-noised texels have the variance of unvisited ones at the same step, within 2 %."""
    m, lay, rc = _scene("bunny.ply")
    tex = lay.tex_shape1
    base = object_cameras(lay.fov1_deg)
    sched = ddim_schedule(AB, steps=25)
    acc = {True: [0.0, 0], False: [0.0, 0]}

    def cb(ev):
        v = 1.0 - sched.abar[ev.level]
        for key in (True, False):
            vals = ev.z_in[ev.renoised == key].astype(np.float64)
            acc[key][0] += float(np.sum(vals**2) / v)
            acc[key][1] += vals.size

    z_T = np.random.default_rng(0).standard_normal(tex + (C,)).astype(np.float32)
    sims(NullDenoiser(AB), z_T, [base] * sched.steps, lambda cam: rc.buffers(cam, tex, 64), sched,
         np.random.default_rng(1), eta=1.0, tau=1.0, renoise="fresh", callback=cb)
    re = acc[True][0] / acc[True][1]
    un = acc[False][0] / acc[False][1]
    assert acc[True][1] > 10_000 and acc[False][1] > 10_000
    assert abs(re / un - 1) < 0.02, (re, un)


def test_two_rounds_with_field_oracle():
    m, lay, rc = _scene("suzanne.ply")
    field = PlaneWaveField(C, np.random.default_rng(5))
    oracle = FieldOracle(field, 0.0, AB)
    events = []
    cfg = RoundsConfig(steps=10, round2_from="last")  # the paper's round-2 start, checked below
    out = texfusion_rounds(oracle, m, "a monkey", AB, np.random.default_rng(6), cfg, raycaster=rc, layout=lay,
                           callback=lambda ev: events.append((ev.round, ev.step, ev.view)))
    s1, s2 = out.schedules
    assert s2.timesteps[-1] == 500 and s2.timesteps[0] == 300 and s2.steps == 3
    assert oracle.unet_calls == 10 * 18 + 3 * 9 == len(events)
    assert events[0] == (1, 0, 0) and events[-1] == (2, 2, 8)
    # Round 2's outputs are the field at round 2's texels, in every view.
    mu2 = field.texture(lay.tex_shape2)
    assert out.x0_views.shape == (9, C, 64, 64)
    for n, buf in enumerate(out.views):
        got = out.x0_views[n].reshape(C, -1)[:, buf.pix].T
        assert np.abs(got - mu2.reshape(-1, C)[buf.pix_texel]).max() <= 1e-3
    # The round-2 start is the upsampled round-1 x0 texture encoded with q(z_500 | z_0).
    r1 = out.round1
    z0 = np.where(r1.x0_seen[..., None], r1.x0_texture, 0.0)
    up = upsample_nearest(z0, lay.tex_shape2)
    a = s2.abar[-1]
    assert a == pytest.approx(AB[500])
    std = (out.round2_start - np.sqrt(a) * up) / np.sqrt(1 - a)
    assert abs(std.mean()) < 0.02 and abs(std.std() - 1) < 0.02
    # Default configuration: 50 x 18 + 14 x 9 = 1026 denoiser calls.
    d1, d2 = round_schedules(AB, RoundsConfig())
    assert (d1.steps, d2.steps) == (50, 14)


def test_round2_start_from_the_views_with_field_oracle():
    """The default round-2 start (``round2_from = "views"``): round 1's last x0 views projected
    densely onto round 2's texture, encoded with q(z_500 | z_0); under the field oracle those views
    show the field, so the start's signal is the field sampled at round 1's texels, and round 2's
    outputs are still the field at round 2's texels in every view."""
    m, lay, rc = _scene("suzanne.ply")
    field = PlaneWaveField(C, np.random.default_rng(5))
    cfg = RoundsConfig(steps=6)
    assert cfg.round2_from == "views"
    out = texfusion_rounds(FieldOracle(field, 0.0, AB), m, "a monkey", AB, np.random.default_rng(6), cfg,
                           raycaster=rc, layout=lay)
    r1, (_, s2) = out.round1, out.schedules
    mu1 = field.texture(lay.tex_shape1).reshape(-1, C)
    for n, buf in enumerate(r1.views):
        got = r1.x0_views[n].reshape(C, -1)[:, buf.pix].T
        assert np.abs(got - mu1[buf.pix_texel]).max() <= 1e-3
    z0, seen = project_views(r1.x0_views, r1.cameras, rc, tuple(lay.tex_shape2), cfg.latent_resolution)
    a = s2.abar[-1]
    std = (out.round2_start - np.sqrt(a) * z0) / np.sqrt(1 - a)
    assert abs(std.mean()) < 0.02 and abs(std.std() - 1) < 0.02
    assert seen.mean() > 0.3 and out.round2_from_zero < 0.05
    mu2 = field.texture(lay.tex_shape2).reshape(-1, C)
    for n, buf in enumerate(out.views):
        got = out.x0_views[n].reshape(C, -1)[:, buf.pix].T
        assert np.abs(got - mu2[buf.pix_texel]).max() <= 1e-3


def test_human_preset_rounds():
    assert guidance_for("human") == {"guidance": "joint+text", "w_joint": 5.0, "w_text": 3.0}
    assert guidance_for("object") == {"guidance": "joint", "w_joint": 5.0}
    m, _, rc = _scene("suzanne.ply")
    prompts = []

    class Spy(NullDenoiser):
        def __call__(self, x, t, depth, p):
            prompts.extend(p)
            return super().__call__(x, t, depth, p)

    out = texfusion_rounds(Spy(AB), m, "a bust", AB, np.random.default_rng(0), RoundsConfig(preset="human", steps=3),
                           raycaster=rc)
    assert len(out.round1.cameras) == 24 and len(out.round2.cameras) == 24
    assert len(prompts) == 3 * 24 + 1 * 24
    assert {p.split(", ")[-1] for p in prompts} <= {"front view", "side view", "rear view"}


def test_two_rounds_determinism():
    """Determinism at the driver level: same seed, same bytes (jitter, z_T, encode, both rounds);
    another seed differs."""
    m, lay, rc = _scene("suzanne.ply")
    field = PlaneWaveField(C, np.random.default_rng(5))
    cfg = RoundsConfig(steps=4)

    def run(seed):
        return texfusion_rounds(FieldOracle(field, 0.5, AB), m, "a monkey", AB, np.random.default_rng(seed), cfg,
                                raycaster=rc, layout=lay)

    a, b, c = run(1), run(1), run(2)
    assert a.x0_views.tobytes() == b.x0_views.tobytes()
    assert a.round2.texture.tobytes() == b.round2.texture.tobytes()
    assert [cam.eye for cam in a.round1.cameras] == [cam.eye for cam in b.round1.cameras]
    assert not np.array_equal(a.x0_views, c.x0_views)
    assert [cam.eye for cam in a.round1.cameras] != [cam.eye for cam in c.round1.cameras]


@pytest.mark.parametrize("background", ["unit", "sigma"])
def test_background_noise_against_the_oracle_prior_marginal(background):
    """Which background keeps the rendered latent image on the marginal of level i: under the
    oracle's Gaussian prior (unit-variance x0 on the object, N(0, 1) x0 on the background) every
    pixel of x_{i,n} has std 1 at every level. Object pixels do (s = 0.5, mu scaled to
    E[x0^2] = 1); the background does with "unit", and with "sigma" it is sqrt(1 - alpha_i),
    the noise of level i alone (a background x0 of exactly 0): 0.66 at t = 314."""
    m, lay, rc = _scene("bunny.ply")
    tex = lay.tex_shape1
    s = 0.5
    mu = smooth_field(tex, C, np.random.default_rng(1))
    mu = mu / mu.std() * np.sqrt(1 - s * s)
    sched = ddim_schedule(AB, steps=10)
    stats = {}

    def cb(ev):
        x = ev.x_in.reshape(C, -1)
        acc = stats.setdefault(ev.level, [[], []])
        acc[0].append(x[:, ev.plan.buf.pix].ravel())
        acc[1].append(x[:, ev.plan.background].ravel())

    z_T = np.random.default_rng(2).standard_normal(tex + (C,)).astype(np.float32)
    sims(OracleDenoiser(mu, s, AB), z_T, [object_cameras(lay.fov1_deg)] * sched.steps,
         lambda cam: rc.buffers(cam, tex, 64), sched, np.random.default_rng(3), eta=1.0, tau=1.0,
         renoise="fresh", callback=cb, background=background)
    assert len(stats) == 10
    for level, (obj, bg) in stats.items():
        obj, bg = np.concatenate(obj), np.concatenate(bg)
        assert bg.size > 50_000 and abs(obj.std() - 1) < 0.03, (level, obj.std())
        expected = 1.0 if background == "unit" else np.sqrt(1 - sched.abar[level])
        assert abs(bg.std() / expected - 1) < 0.01, (level, bg.std(), expected)
    assert load_config(None, [f"rounds.background={background!r}"]).rounds.background == background
    with pytest.raises(ConfigError, match="rounds.background"):
        load_config(None, ["rounds.background='gaussian'"])
