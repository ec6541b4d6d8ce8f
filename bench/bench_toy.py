"""What the toy model paints, and how 3D-consistent each sampler is, on meshes it never saw.

    OMP_WAIT_POLICY=PASSIVE python bench/bench_toy.py [--model models/toy-sd2-depth]
        [--steps 10,20,50] [--seeds 4] [--meshes bunny.ply,suzanne.ply] [--grid docs/toy-grid.png]
        [--only named,two-tone,free] [--set KEY=VALUE ...] [--ablation ROWS] [--two-tone-views]
        [--two-tone-by-view] [--two-tone-steps] [--two-tone-seeds] [--two-tone-elevations] [--two-tone-ceiling] [--two-tone-pairs all|FIRST:SECOND,...]
        [--two-tone-reading] [--text-probe] [--cross-attention]

Prints, from the model's manifest, the training's wall time per phase and final losses; the model
gate (16 single-view plain-DDIM samples of "an object": how many are one saturated colour, how
many colour classes); then per step count and sampler (``sims``, ``independent``) on each mesh:

* named colours: how many of the 8 prompts "a <colour> object" bake to a median colour nearest
  (Lab) to the named one, with the mean single-colour fraction and chroma;
* two-tone: for "a red and blue object" and "a yellow and purple object", the share of seen
  texels above mid-height nearer the first colour and below nearer the second, and the named
  colour nearest to each half's median with its chroma (are the halves the colours named at all?),
  and where the split sits: the height of the horizontal cut that fits the painted halves best,
  from mid-height, and the share of texels on their side of it (``TwoTone.cut``: a clean band
  too high or too low, or a mottled split?);
* colour-free: "an object" over ``--seeds`` seeds: single-colour fraction, chroma, the median
  colour's name, and the cross-view disagreement of the decoded views (Delta E), with the ratio
  SIMS / independent.

``--grid`` writes a picture grid (prompt x mesh turntable previews) for the README.
``--two-tone-views`` measures the two-tone split of single views alone (no sampler), on the
meshes and on held-out procedural shapes: is a shortfall the model's or the sampler's?
``--two-tone-by-view`` splits each two-tone SIMS texture and, alone, each of its final decoded
views: is a texture's shortfall every view's, or the one view's that owns those texels?
``--two-tone-seeds`` splits single views of the ring cameras over ``--seeds`` seeds: how far does
the model's own split move from one seed to the next?
``--two-tone-elevations`` splits single views from four azimuths at elevations 20, 30 and 40
over ``--seeds`` seeds: does the band the model paints move with the camera's elevation?
``--two-tone-steps`` splits, under each sampler, every step's decoded x0 views: at which step of
which round does a sampler lose the split that another keeps?
``--two-tone-ceiling`` bakes, from each two-tone SIMS run's cameras, the exact split and its VAE
round trip (``evaluation.two_tone_ceiling``): what a perfect UNet would get, with and without
the model's latent space; each with its halves' median colours (a round trip can keep the shares
and still repaint the halves: the bundled VAE turns bunny's exact red over blue into pink over cyan).
``--two-tone-reading`` asks the UNet without a sampler: the x0 its conditional branch predicts
from noised training-renderer pictures of held-out shapes, for every pair caption, and how often
each half comes out nearest the colour the caption names there (:func:`two_tone_reading`).
``--cross-attention`` asks where the UNet looks: the attention mass each half's queries put on
each part of a pair caption, per cross-attention layer (:func:`cross_attention`).
``--text-probe`` asks the text encoder alone: can a linear map read each colour of a pair caption
from the states the UNet attends to (:func:`text_probe`)?
``--two-tone-pairs`` splits the SIMS texture (seed 0, first of ``--steps``) of every ordered pair
of the 8 named colours (``all``: 56 prompts per mesh) or of the pairs listed, and prints how many
reach 0.9/0.9, the median shares, how often one colour takes both halves and how many pairs
paint each half in its own named colour: is the shortfall of the two pairs above theirs, or the
shape's?
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
MESHES = REPO.parent / "shared" / "meshes"
MODEL = REPO / "models" / "toy-sd2-depth"
TWO_TONE = ("a red and blue object", "a yellow and purple object")
# Candidate remedies for views that disagree on a colour-free prompt, each a row of the ablation
# table (``--ablation``): the settings it changes from the defaults (which are the remedies kept:
# the lead view's background, tau1 1, round 2 from the views, texels advanced; RoundsConfig).
ABLATION = {
    "defaults": [],
    "the paper's: own backgrounds, tau1 0.5, round 2 from the last x0, texels left behind, nearest-texel write": [
        "rounds.background=carry", "rounds.tau1=0.5", "rounds.round2_from=last", "rounds.advance_unvisited=false",
        "rounds.footprint1=1", "rounds.footprint2=1"],
    "nearest-texel write in both rounds (Algorithm 1's R^-1)": ["rounds.footprint1=1", "rounds.footprint2=1"],
    "nearest-texel write in round 2": ["rounds.footprint2=1"],
    "footprint write, 5 x 5 rays per pixel": ["rounds.footprint1=5", "rounds.footprint2=5"],
    "each view carries its own background": ["rounds.background=carry"],
    "the paper's N(0, 1) background": ["rounds.background=unit"],
    "tau1 0.5 (the paper)": ["rounds.tau1=0.5"],
    "tau2 1": ["rounds.tau2=1"],
    "round 2 from the last step's x0 (the paper)": ["rounds.round2_from=last"],
    "round 2 from each texel's latest x0": ["rounds.round2_from=latest"],
    "texels no view visited left a level behind (Algorithm 1)": ["rounds.advance_unvisited=false"],
    "jitter off": ["rounds.jitter=false"],
    "renoise fresh": ["rounds.renoise=fresh"],
    "eta 0 (deterministic DDIM)": ["rounds.eta=0"],
    "one prompt for all views": ["rounds.view_prompts=false"],
    "the paper's joint guidance": ["guidance.mode=joint"],
    "synchronized x0, first 10 steps": ["rounds.sync_steps=10"],
    "lead view alone, first 6 steps": ["rounds.lead_steps=6"],
    "lead view alone, first 14 steps": ["rounds.lead_steps=14"],
    "lead view alone up to round 1's last step, jitter off": ["rounds.lead_steps=1000", "rounds.jitter=false"],
}
GRID_PROMPTS = ("a red object", "a green object", "a blue object", "a red and blue object", "an object")


def training_figures(model_dir: Path) -> None:
    manifest = json.loads((model_dir / "manifest.json").read_text())
    tr = manifest.get("training")
    if not tr:
        print(f"{model_dir.name}: no training section")
        return
    print(f"training of {model_dir.name} (seed {tr['recipe']['seed']}): total {tr.get('wall_s', 0):.0f} s")
    print(f"  data   {tr['data']['pictures']} pictures of {tr['data']['meshes']} meshes, "
          f"{tr['data']['captions']} captions: {tr['data']['wall_s']:.0f} s")
    v, u = tr["vae"], tr["unet"]
    if "from_init" in v and "decoder" in v:  # trained on from another toy model: its encoder kept
        d = v["decoder"]
        print(f"  vae    from {v['from_init']} ({v['init_vae']['steps']} steps there), decoder trained on "
              f"{d['steps']} steps: {d['wall_s']:.0f} s, final L2 {d['final_mse']:.4f}, PSNR {v['psnr_db']:.2f} dB, "
              f"scaling factor {v['scaling_factor']:.4f}")
    elif "from_init" in v:  # trained on from another toy model: its VAE kept
        print(f"  vae    kept from {v['from_init']} ({v['init_vae']['steps']} steps there), PSNR {v['psnr_db']:.2f} dB, "
              f"scaling factor {v['scaling_factor']:.4f}")
    elif "from_folder" in v:  # another toy model's VAE taken as it is
        print(f"  vae    taken from {v['from_folder']} ({v['source_vae']['steps']} steps there at "
              f"{v['source_image_size']} pixels, {v['source_vae']['psnr_db']:.2f} dB), PSNR here {v['psnr_db']:.2f} dB, "
              f"scaling factor {v['scaling_factor']:.4f}, encoding {v['encode_s']:.0f} s")
    else:
        print(f"  vae    {v['steps']} steps: {v['wall_s']:.0f} s, final L2 {v['final_mse']:.4f}, PSNR {v['psnr_db']:.2f} dB, "
              f"scaling factor {v['scaling_factor']:.4f}")
    extra = "".join(f", {label} {u[key]:.4f}" for key, label in (("final_token_identity", "token identity"),
                                                                ("final_attention_binding", "attention binding"))
                    if u.get(key) is not None)
    if "kept_from_init" in u:
        print(f"  unet   kept from {u['kept_from_init']} (and its text encoder)")
    else:
        print(f"  unet   {u['steps']} steps: {u['wall_s']:.0f} s, final eps MSE {u['final_eps_mse']:.4f}{extra}")
    print(f"  export {tr.get('export_s', 0):.0f} s")


def gate(model, mesh, seeds: int = 16) -> None:
    from texfusion_rt.evaluation import single_view_samples

    t0 = time.perf_counter()
    samples = single_view_samples(model, mesh, "an object", range(seeds))
    clean = [s for s in samples if s.clean]
    classes = sorted({s.colour.name for s in clean})
    mode = model.guidance or "joint"
    print(f"model gate ({seeds} single views of 'an object', plain DDIM 50 steps, {mode} guidance 5): "
          f"clean {len(clean)}/{seeds}, {len(classes)} classes {classes} ({time.perf_counter() - t0:.0f} s)")
    print("  " + " ".join(f"{s.colour.name}:{s.colour.fraction:.2f}/{s.colour.chroma:.0f}" for s in samples))


def measure(mesh, model, steps: int, sampler: str, seeds: int, only: set, extra: list) -> dict:
    from texfusion_rt.consistency import NAMED_COLOURS
    from texfusion_rt.evaluation import texture_figures

    over = [f"rounds.steps={steps}", f"rounds.sampler={sampler}"] + extra
    row: dict = {}
    if "named" in only:
        hits, frac, chroma = 0, [], []
        for name in NAMED_COLOURS:
            f = texture_figures(mesh, f"a {name} object", model, seed=0, overrides=over)
            hits += f.colour.name == name
            frac.append(f.colour.fraction)
            chroma.append(f.colour.chroma)
        row["named"] = f"{hits}/8 (fraction {np.mean(frac):.2f}, chroma {np.mean(chroma):.0f})"
    if "two-tone" in only:
        parts = []
        for prompt in TWO_TONE:
            f = texture_figures(mesh, prompt, model, seed=0, overrides=over)
            parts.append(f"{f.two_tone.upper:.2f}/{f.two_tone.lower:.2f} ({f.two_tone.halves()}, {f.two_tone.band()})")
        row["two-tone"] = " ".join(parts)
    if "free" in only:
        fr, ch, dis, names = [], [], [], []
        for seed in range(seeds):
            f = texture_figures(mesh, "an object", model, seed=seed, overrides=over)
            fr.append(f.colour.fraction)
            ch.append(f.colour.chroma)
            dis.append(f.disagreement.mean)
            names.append(f.colour.name)
        row["free"] = (f"fraction {np.mean(fr):.2f} [{min(fr):.2f}-{max(fr):.2f}], chroma {np.mean(ch):.0f} "
                       f"[{min(ch):.0f}-{max(ch):.0f}], {' '.join(names)}")
        row["disagreement"] = float(np.mean(dis))
    return row


def picture_grid(model, meshes: list, path: Path, extra: list) -> None:
    from PIL import Image

    from texfusion_rt.evaluation import texture_figures
    from texfusion_rt.outputs import tile_images
    from texfusion_rt.preview import TexturedPart, normalize_parts, render_views, turntable_cameras

    tiles = []
    for prompt in GRID_PROMPTS:
        for mesh in meshes:
            a = texture_figures(mesh, prompt, model, seed=0, overrides=extra).asset
            norm = normalize_parts([TexturedPart(a.mesh.vertices, a.mesh.faces, a.mesh.uv, a.texture)])
            cams = turntable_cameras(np.concatenate([p.vertices for p in norm]), 2, 20.0)
            tiles.extend(render_views(norm, cams, 112, ssaa=2, background=1.0))
    grid = tile_images(tiles, cols=2 * len(meshes), gap=4, background=1.0)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.round(np.clip(grid, 0, 1) * 255).astype(np.uint8)).quantize(colors=128).save(path, optimize=True)
    print(f"wrote {path} ({path.stat().st_size // 1024} KB): rows {', '.join(GRID_PROMPTS)}; "
          f"columns {' | '.join(m.source.split('/')[-1] for m in meshes)}, two azimuths each")


def _logistic(X: np.ndarray, y: np.ndarray, iters: int = 50) -> np.ndarray:
    """Newton's method for a logistic regression of y (0/1) on the columns of X."""
    w = np.zeros(X.shape[1])
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-np.clip(X @ w, -30, 30)))
        H = (X * (p * (1 - p))[:, None]).T @ X + 1e-6 * np.eye(len(w))
        w += np.linalg.solve(H, X.T @ (y - p))
    return w


def split_follows_height(cam, xyz: np.ndarray, first: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per hit pixel, (world height, the height its image row shows at the camera target's
    depth): a split that reads depth follows the first, one that does not follows the second
    (they differ on surfaces nearer or farther than the target). ``first``: painted nearer the
    first colour. Feed the stacked rows of many views to :func:`_logistic`."""
    eye = np.asarray(cam.eye, np.float64)
    _, _, fwd = cam.basis()
    rel = xyz.astype(np.float64) - eye
    dist = np.linalg.norm(np.asarray(cam.target, np.float64) - eye)
    row_height = (eye + rel / (rel @ fwd)[:, None] * dist)[:, 1]
    return np.stack([xyz[:, 1].astype(np.float64), row_height], 1), first


def two_tone_views(model, meshes, shapes: int = 8, steps: int = 20) -> None:
    """The two-tone split of the model's single views (plain DDIM, seed 0, azimuth 0 and 135,
    elevation 30, tight FOV), no sampler involved: on each test mesh, and on ``shapes`` held-out
    procedural shapes of the training generator (``export.toy.procedural_mesh`` on its own seed;
    needs the ``export`` extra), and on ``shapes`` held-out stalked and tapered ones each (a body
    on thin parts or under them; an upright body narrowing or widening with height: the surface
    mostly above or below mid-height). The share of hit pixels above y = 0 nearer the first colour /
    below nearer the second, how many views reach 0.9 on both halves, how many paint each half in
    its own named colour (the nearest of the 8 to the half's median), and what the split follows:
    a logistic fit of the side each pixel is painted on against its world height and the height
    its image row shows at the camera target's depth (:func:`split_follows_height`), as the share
    of the fit's weight on world height (1: the split reads depth; 0: it follows the image row)."""
    from types import SimpleNamespace

    from texfusion_rt.cameras import fit_fov, orbit_camera
    from texfusion_rt.consistency import nearer_first, two_tone_split
    from texfusion_rt.evaluation import single_view_samples, two_tone_colours
    from texfusion_rt.raycast import RayCaster

    sets = [(Path(m.source).name, [m]) for m in meshes]
    try:
        from texfusion_rt.export.toy import procedural_mesh
    except ImportError as e:  # torch is not installed: the test meshes only
        print(f"two-tone views: no procedural shapes ({e})")
    else:
        rng = np.random.default_rng(12345)  # not the training seed's stream
        held = [procedural_mesh(rng) for _ in range(shapes)]
        sets.append((f"{shapes} held-out procedural shapes",
                     [SimpleNamespace(vertices=v.astype(np.float32), faces=f.astype(np.int32), uv=None) for v, f in held]))
        # drawn after the others, so those stay the shapes they were
        stalked = [procedural_mesh(rng, stalked_share=1.0) for _ in range(shapes)]
        tapered = [procedural_mesh(rng, tapered_share=1.0) for _ in range(shapes)]
        for name, group in (("stalked", stalked), ("tapered", tapered)):
            sets.append((f"{shapes} held-out {name} shapes (the surface mostly off mid-height)",
                         [SimpleNamespace(vertices=v.astype(np.float32), faces=f.astype(np.int32), uv=None)
                          for v, f in group]))
    for label, group in sets:
        t0 = time.perf_counter()
        parts = []
        for prompt in TWO_TONE:
            first, second = two_tone_colours(prompt)
            shares, heights, sides, own = [], [], [], 0
            for mesh in group:
                caster = RayCaster.from_mesh(mesh)
                for az in (0.0, 135.0):
                    cam = orbit_camera(az, 30.0, fit_fov(mesh.vertices, [orbit_camera(az, 30.0, 60.0)]))
                    view = single_view_samples(model, mesh, prompt, [0], steps=steps, camera=cam)[0]
                    xyz, _ = caster.surface_points(cam, view.image.shape[0])
                    tt = two_tone_split(xyz, view.image, first, second, mask=view.hit)
                    shares.append((tt.upper, tt.lower))
                    own += tt.halves_are(first, second)
                    h, side = split_follows_height(cam, xyz[view.hit], nearer_first(view.image[view.hit], first, second))
                    heights.append(h)
                    sides.append(side)
            sh = np.array(shares)
            h, side = np.concatenate(heights), np.concatenate(sides).astype(np.float64)
            w = _logistic(np.concatenate([np.ones((len(h), 1)), h], 1), side)
            parts.append(f"{prompt}: {sh[:, 0].mean():.2f}/{sh[:, 1].mean():.2f}, "
                         f"{int((sh >= 0.9).all(axis=1).sum())}/{len(sh)} views >= 0.9 on both, "
                         f"{own}/{len(sh)} with each half in its own named colour, "
                         f"split follows height {w[1] / (w[1] + w[2]):.2f}")
        print(f"two-tone single views, {label}: " + " | ".join(parts) + f" ({time.perf_counter() - t0:.0f} s)", flush=True)


def _single_view_splits(model, mesh, caster, prompt: str, cam, seeds: int, steps: int) -> list:
    """The two-tone split (:class:`~texfusion_rt.consistency.TwoTone`) of the single views
    (plain DDIM) of ``prompt`` from ``cam``, seeds 0 .. ``seeds`` - 1."""
    from texfusion_rt.consistency import two_tone_split
    from texfusion_rt.evaluation import single_view_samples, two_tone_colours

    first, second = two_tone_colours(prompt)
    views = single_view_samples(model, mesh, prompt, list(range(seeds)), steps=steps, camera=cam)
    xyz, _ = caster.surface_points(cam, views[0].image.shape[0])
    return [two_tone_split(xyz, v.image, first, second, mask=v.hit) for v in views]


def two_tone_seeds(model, meshes, seeds: int, steps: int = 20) -> None:
    """How much the model's single views (plain DDIM, no sampler) move the two-tone split from one
    seed to the next: each two-tone prompt on each mesh from the object preset's ring cameras at
    round 2's FOV (elevation 30, every 45 degrees), seeds 0 .. ``seeds`` - 1; per camera the mean
    shares over the seeds and the lowest of each, then how many of all the views reach 0.9 on both
    halves. A sampler that makes the views agree on one split cannot do better than the views' own
    spread lets it; the independent sampler's fusion averages the spread."""
    from texfusion_rt.cameras import preset_cameras
    from texfusion_rt.raycast import RayCaster
    from texfusion_rt.texsize import round_fovs

    for mesh in meshes:  # prepared meshes (load_mesh): normalized, y up
        caster = RayCaster.from_mesh(mesh)
        ring = [c for c in preset_cameras("object", round_fovs(mesh.vertices, "object")[1]) if c.elevation_deg < 60.0]
        for prompt in TWO_TONE:
            t0 = time.perf_counter()
            parts, both, total = [], 0, 0
            for cam in ring:
                sh = np.array([(t.upper, t.lower) for t in
                               _single_view_splits(model, mesh, caster, prompt, cam, seeds, steps)])
                both += int((sh >= 0.9).all(axis=1).sum())
                total += len(sh)
                parts.append(f"{cam.azimuth_deg:.0f}: {sh[:, 0].mean():.2f}/{sh[:, 1].mean():.2f} "
                             f"(lowest {sh[:, 0].min():.2f}/{sh[:, 1].min():.2f})")
            print(f"two-tone single views by seed, {Path(mesh.source).name}, {prompt}, seeds 0-{seeds - 1}: "
                  f"{both}/{total} views >= 0.9 on both ({time.perf_counter() - t0:.0f} s)", flush=True)
            print("  " + " ".join(parts), flush=True)


def two_tone_elevations(model, meshes, seeds: int, steps: int = 20,
                        elevations: tuple = (20.0, 30.0, 40.0)) -> None:
    """Where the model's single views (plain DDIM, no sampler) put the two-tone band, by camera
    elevation: each two-tone prompt on each mesh from azimuths 0, 90, 180 and 270 at each of
    ``elevations`` (round 2's FOV and distance), seeds 0 .. ``seeds`` - 1; per elevation the
    mean and spread of the best cut's height (``TwoTone.cut``), its fit and the mean shares. The
    object preset's cameras sit at 30 degrees and round 1 jitters them by up to 10: a band that
    moves with elevation is read from the image row, not from the height."""
    from texfusion_rt.cameras import CAMERA_DISTANCE, orbit_camera
    from texfusion_rt.raycast import RayCaster
    from texfusion_rt.texsize import round_fovs

    for mesh in meshes:  # prepared meshes (load_mesh): normalized, y up
        caster = RayCaster.from_mesh(mesh)
        fov = round_fovs(mesh.vertices, "object")[1]
        for prompt in TWO_TONE:
            t0 = time.perf_counter()
            parts = []
            for elevation in elevations:
                splits = []
                for azimuth in (0.0, 90.0, 180.0, 270.0):
                    cam = orbit_camera(azimuth, elevation, fov, CAMERA_DISTANCE)
                    splits += _single_view_splits(model, mesh, caster, prompt, cam, seeds, steps)
                cuts = np.array([t.cut for t in splits])
                parts.append(f"{elevation:.0f}: cut {cuts.mean():+.3f} (sd {cuts.std():.3f}, fit "
                             f"{np.mean([t.cut_fit for t in splits]):.2f}) "
                             f"{np.mean([t.upper for t in splits]):.2f}/{np.mean([t.lower for t in splits]):.2f}")
            print(f"two-tone single views by elevation, {Path(mesh.source).name}, {prompt}, seeds 0-{seeds - 1}: "
                  + " | ".join(parts) + f" ({time.perf_counter() - t0:.0f} s)", flush=True)


def _held_out_pair_views(model, shapes: int):
    """Held-out procedural shapes of the training generator (``export.toy``, its own seed; needs
    the ``export`` extra), each rendered by the training renderer in one of the 56 ordered pairs
    (in turn) from a training camera; views that hardly see one half are skipped. Yields
    (camera, surface points, hit mask, clean latent, depth) per view."""
    from itertools import permutations

    from texfusion_rt.consistency import NAMED_COLOURS
    from texfusion_rt.export.toy import procedural_mesh, random_camera, render_view
    from texfusion_rt.raycast import RayCaster

    pairs = list(permutations(NAMED_COLOURS, 2))
    rng = np.random.default_rng(12345)  # not the training seed's stream
    res, S = int(model.sample_size), int(model.sample_size) * model.vae_scale_factor
    for k in range(shapes):
        v, f = procedural_mesh(rng)
        caster = RayCaster(v, f)
        cam = random_camera(v, rng)
        a, b = pairs[(k * 13) % len(pairs)]
        img, depth = render_view(caster, cam, S, res, np.asarray(NAMED_COLOURS[a]), np.asarray(NAMED_COLOURS[b]),
                                 normalize=model.depth_options.normalize)
        xyz, hit = caster.surface_points(cam, S)
        if min(int((hit & (xyz[..., 1] > 0)).sum()), int((hit & (xyz[..., 1] < 0)).sum())) < 200:
            continue  # a view that hardly sees one half
        z0 = model.vae_encode((img.astype(np.float32) / 127.5 - 1.0).transpose(2, 0, 1)[None], None)
        yield cam, xyz, hit, z0, np.asarray(depth, np.float32)


def two_tone_reading(model, shapes: int = 12, levels: tuple = (500, 800, 950)) -> None:
    """Does the UNet read both colours of a pair? No sampler: held-out shapes
    (:func:`_held_out_pair_views`), noised to each of ``levels`` (one draw), and the x0 the
    conditional branch predicts (the model's guidance at weight 1) decoded for every caption
    "a <X> and <Y> object" (all 56, view suffix) and "a <X> object" (8). Printed per level: how
    often the x0's upper half (surface above y = 0) has its median nearest X ("first colour
    read"), the lower half nearest Y ("second"), both, how often the lower half is nearest X
    instead (the pair read as "a <X> object"), and how often a named caption's whole object is
    nearest X; chance is 1 in 8. At a low level the picture under the noise holds the x0 to its
    own colours (the figures count the captions that move it); at 950 the caption and depth
    decide."""
    from itertools import permutations

    from texfusion_rt.consistency import NAMED_COLOURS, article, single_colour_fraction, two_tone_split
    from texfusion_rt.schedule import alphas_cumprod

    names = list(NAMED_COLOURS)
    pairs = list(permutations(names, 2))
    captions = [f"{article(a)} {a} and {b} object" for a, b in pairs] + [f"{article(a)} {a} object" for a in names]
    wants = pairs + [(a, a) for a in names]
    abar = alphas_cumprod(model.scheduler_config)
    denoiser = model.make_denoiser(guidance=model.guidance or "text", w_joint=1.0)
    noise_rng = np.random.default_rng(0)
    read = {t: np.zeros((5,), int) for t in levels}
    count = {t: np.zeros((2,), int) for t in levels}
    t0 = time.perf_counter()
    for cam, xyz, hit, z0, depth in _held_out_pair_views(model, shapes):
        texts = [f"{c}, {cam.label} view" for c in captions]
        d = np.repeat(depth[None, None], len(texts), axis=0)
        for t in levels:
            zt = np.sqrt(abar[t]) * z0 + np.sqrt(1 - abar[t]) * noise_rng.standard_normal(z0.shape, dtype=np.float32)
            zt = np.repeat(zt.astype(np.float32), len(texts), axis=0)
            eps = denoiser(zt, int(t), d, texts)
            x0 = model.decode_views((zt - np.sqrt(1 - abar[t]) * eps) / np.sqrt(abar[t]))
            for image, (x, y), caption in zip(x0, wants, captions):
                if " and " in caption:
                    tt = two_tone_split(xyz, image, x, y, mask=hit)
                    read[t] += [tt.upper_colour == x, tt.lower_colour == y, tt.halves_are(x, y), 0, tt.lower_colour == x]
                    count[t][0] += 1
                else:
                    read[t][3] += single_colour_fraction(image, hit).name == x
                    count[t][1] += 1
    for t in levels:
        n, m = count[t]
        print(f"two-tone reading, level {t}: first colour read {read[t][0] / max(n, 1):.2f}, second "
              f"{read[t][1] / max(n, 1):.2f}, both {read[t][2] / max(n, 1):.2f}, lower half in the first "
              f"{read[t][4] / max(n, 1):.2f} of {n} pair captions; "
              f"a named colour {read[t][3] / max(m, 1):.2f} of {m} (chance 0.12; "
              f"{time.perf_counter() - t0:.0f} s)", flush=True)


CROSS_ATTENTION_SLOTS = ("start", "X", "and", "Y", "noun", "suffix", "padding")


def cross_attention(model, shapes: int = 12, level: int = 950) -> None:
    """Where do the UNet's cross-attention queries of each half look, for a pair caption? The
    SD2-depth UNet graph with every softmax as an extra output (needs the ``onnx`` package, in the
    ``export`` extra), run on the held-out views (:func:`_held_out_pair_views`) noised to
    ``level`` for all 56 captions "a <X> and <Y> object, <view> view". The softmaxes over the 77
    text positions are the cross-attentions, in the graph's order (down, mid, up). For each, over
    the query cells whose pixels are mostly upper-half (surface above y = 0) or lower-half
    surface, the attention mass on: ``start`` (BOS and the article), X's sub-words, "and", Y's,
    the noun, ``suffix`` (", <view> view" and EOS), the padding after EOS; the heads' mean, and the
    head that binds most: the largest (Y's mass below - above) + (X's above - below). A UNet that
    paints each half its own colour has a head where the upper cells take X and the lower ones Y;
    one that reads the pair as a whole has halves that look alike."""
    from itertools import permutations

    import onnx
    import onnxruntime as ort

    from texfusion_rt.consistency import NAMED_COLOURS, article
    from texfusion_rt.schedule import alphas_cumprod

    if model.manifest.backbone != "sd2-depth":
        raise SystemExit(f"--cross-attention reads an SD2-depth UNet graph; {model.folder} is {model.manifest.backbone}")
    graph = onnx.load(str(model.manifest.path_of(model.manifest.graphs["unet"].file)))
    softmaxes = [n.output[0] for n in graph.graph.node if n.op_type == "Softmax"]
    for name in softmaxes:
        graph.graph.output.append(onnx.helper.make_tensor_value_info(name, onnx.TensorProto.FLOAT, None))
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 2
    session = ort.InferenceSession(graph.SerializeToString(), opts, providers=["CPUExecutionProvider"])
    names = list(NAMED_COLOURS)
    pairs = list(permutations(names, 2))
    eos = model.manifest.text["eos_id"]
    length = {c: int(np.argmax(model.tokenizer.encode([c])[0] == eos)) - 1 for c in names}  # between BOS, EOS
    abar = alphas_cumprod(model.scheduler_config)
    noise_rng = np.random.default_rng(0)
    S = int(model.sample_size) * model.vae_scale_factor
    mass: dict = {}  # (layer, cells) -> half -> list of (heads, slots)
    views, t0 = 0, time.perf_counter()
    for cam, xyz, hit, z0, depth in _held_out_pair_views(model, shapes):
        texts = [f"{article(x)} {x} and {y} object, {cam.label} view" for x, y in pairs]
        ids = np.asarray(model.tokenizer.encode(texts))
        n, width = ids.shape
        zt = (np.sqrt(abar[level]) * z0 + np.sqrt(1 - abar[level]) * noise_rng.standard_normal(z0.shape)).astype(np.float32)
        sample = np.concatenate([np.repeat(zt, n, 0), np.repeat(depth[None, None], n, 0)], axis=1)
        outs = session.run(None, {"sample": sample, "timestep": np.full((n,), level, np.int64),
                                  "encoder_hidden_states": model.encode_text(texts)})[1:]
        end_x = 1 + np.array([length[x] for x, _ in pairs])      # last sub-word of X
        end_y = end_x + 1 + np.array([length[y] for _, y in pairs])
        at_eos = np.argmax(ids == eos, axis=1)
        slot = np.empty((n, width), int)  # each caption's positions -> CROSS_ATTENTION_SLOTS index
        for i in range(n):
            bounds = [0, 2, end_x[i] + 1, end_x[i] + 2, end_y[i] + 1, end_y[i] + 2, at_eos[i] + 1, width]
            for j in range(len(CROSS_ATTENTION_SLOTS)):
                slot[i, bounds[j]:bounds[j + 1]] = j
        onehot = np.eye(len(CROSS_ATTENTION_SLOTS))[slot]  # (n, 77, slots)
        cross = [a for a in outs if a.shape[-1] == width]
        for layer, att in enumerate(cross):
            att = att.reshape(n, -1, att.shape[-2], width)  # (captions, heads, cells, 77)
            side = int(round(np.sqrt(att.shape[2])))
            step = S // side
            for half, mask in (("upper", hit & (xyz[..., 1] > 0)), ("lower", hit & (xyz[..., 1] < 0))):
                cells = mask.reshape(side, step, side, step).mean(axis=(1, 3)).ravel() > 0.5
                if cells.any():
                    per = np.einsum("nhk,nks->nhs", att[:, :, cells].mean(axis=2), onehot)
                    mass.setdefault((layer, side), {}).setdefault(half, []).append(per.mean(axis=0))
        views += 1
    print(f"cross-attention at level {level}, {views} held-out views x {len(pairs)} pair captions; mass on "
          f"{', '.join(CROSS_ATTENTION_SLOTS)} ({time.perf_counter() - t0:.0f} s)")
    X, Y = CROSS_ATTENTION_SLOTS.index("X"), CROSS_ATTENTION_SLOTS.index("Y")
    for (layer, side), halves in sorted(mass.items()):
        if len(halves) < 2:
            continue
        up, lo = (np.mean(halves[h], axis=0) for h in ("upper", "lower"))  # (heads, slots)
        bind = (lo[:, Y] - up[:, Y]) + (up[:, X] - lo[:, X])
        h = int(np.argmax(bind))
        print(f"cross-attention #{layer} ({side}x{side}): heads' mean above "
              + " ".join(f"{v:.2f}" for v in up.mean(axis=0)) + " | below "
              + " ".join(f"{v:.2f}" for v in lo.mean(axis=0))
              + f"; binding head {h}: X {up[h, X]:.2f} above / {lo[h, X]:.2f} below, "
              f"Y {up[h, Y]:.2f} / {lo[h, Y]:.2f} (binding {bind[h]:+.2f})", flush=True)


def text_probe(model) -> None:
    """Can the UNet find both colours of a pair in the text encoder's states? For every ordered
    pair caption "a <X> and <Y> <noun>, <view> view" (56 pairs, the 8 training nouns, 2 views), a
    least-squares linear map from one token's state to the 8 colours, fitted on 6 nouns and scored
    on the other 2: how often it reads X and Y from X's token, Y's token, the token after Y (the
    noun), EOS and the last padding token. A state that holds a colour for the UNet's linear
    cross-attention to take reads it near 1.00; chance is 0.12. Needs the ``export`` extra (the
    training nouns, ``export.toy.NOUNS``)."""
    from itertools import permutations

    from texfusion_rt.consistency import NAMED_COLOURS, article
    from texfusion_rt.export.toy import NOUNS

    names = list(NAMED_COLOURS)
    rows, cols = [], []
    for a, b in permutations(range(len(names)), 2):
        for n, noun in enumerate(NOUNS):
            for view in ("front", "back"):
                rows.append(f"{article(names[a])} {names[a]} and {names[b]} {noun}, {view} view")
                cols.append((a, b, n))
    first, second, noun = (np.array(c) for c in zip(*cols))
    ids = np.asarray(model.tokenizer.encode(rows))
    states = model.encode_text(rows)
    # a colour's state is its last sub-word's ("cyan" is two): BOS, article, X, "and", Y, noun
    eos = model.manifest.text["eos_id"]
    length = {c: int(np.argmax(model.tokenizer.encode([c])[0] == eos)) - 1 for c in names}  # between BOS, EOS
    at = np.arange(len(rows))
    pos_x = 1 + np.array([length[names[a]] for a in first])
    pos_y = pos_x + 1 + np.array([length[names[b]] for b in second])
    pos_eos = np.argmax(ids == eos, axis=1)
    fit = noun < len(NOUNS) - 2

    def read(feats: np.ndarray, target: np.ndarray) -> float:
        f = np.c_[feats, np.ones(len(feats))]
        w = np.linalg.lstsq(f[fit], np.eye(len(names))[target[fit]], rcond=None)[0]
        return float((np.argmax(f[~fit] @ w, axis=1) == target[~fit]).mean())

    for label, pos in (("X's token", pos_x), ("Y's token", pos_y), ("the noun", pos_y + 1), ("EOS", pos_eos),
                       ("last padding", np.full(len(rows), ids.shape[1] - 1))):
        feats = states[at, pos]
        print(f"text probe, {label:12s}: first colour {read(feats, first):.2f}, second {read(feats, second):.2f}")


def ablation(model, meshes, args) -> None:
    """One line per candidate: "an object" over ``--seeds`` seeds on each mesh, SIMS only."""
    rows = list(ABLATION) if args.ablation == "all" else args.ablation.split(";")
    for steps in [int(s) for s in args.steps.split(",")]:
        for row in rows:
            over = ABLATION[row] if row in ABLATION else row.split(",")
            for mesh in meshes:
                t0 = time.perf_counter()
                r = measure(mesh, model, steps, "sims", args.seeds, {"free"}, args.overrides + over)
                print(f"steps {steps:2d} {row:58s} {Path(mesh.source).name:12s} disagreement {r['disagreement']:5.1f} "
                      f"| {r['free']} ({time.perf_counter() - t0:.0f} s)", flush=True)


def two_tone_by_view(model, meshes, steps: int, extra: list) -> None:
    """Each two-tone prompt's SIMS texture (seed 0) split as the texture counts it (seen texels)
    and, on area-uniform surface points, by each final decoded view alone
    (``consistency.two_tone_by_view``): is a shortfall every view's, or one view's that the
    quality aggregation lets own those texels? And the split of the views' majority on the same
    points (``consistency.two_tone_view_vote``): is it in the views, or in the fusion? And, on the
    same seen texels, the shares a split at the surface's area median would score, not at
    mid-height (``export.toy.area_median_height``): does the model halve the surface instead?"""
    from texfusion_rt.consistency import NAMED_COLOURS, two_tone_split, two_tone_view_vote
    from texfusion_rt.consistency import two_tone_by_view as by_view
    from texfusion_rt.evaluation import texture_figures, two_tone_colours
    from texfusion_rt.export.toy import area_median_height
    from texfusion_rt.raycast import RayCaster

    for mesh in meshes:
        median = area_median_height(mesh.vertices, mesh.faces)
        y_median = median * float(np.ptp(mesh.vertices[:, 1]))  # centred on its bounding box
        for prompt in TWO_TONE:
            t0 = time.perf_counter()
            f = texture_figures(mesh, prompt, model, seed=0, overrides=[f"rounds.steps={steps}"] + extra)
            a = f.asset
            caster = RayCaster.from_mesh(a.mesh)
            views = by_view(a.views, a.cameras, caster, *two_tone_colours(prompt), rng=np.random.default_rng(0))
            vote = two_tone_view_vote(a.views, a.cameras, caster, *two_tone_colours(prompt),
                                      rng=np.random.default_rng(0))
            print(f"two-tone by view, {Path(mesh.source).name}, {prompt}, steps {steps}: texture "
                  f"{f.two_tone.upper:.2f}/{f.two_tone.lower:.2f} (halves {f.two_tone.halves()}, {f.two_tone.band()}), "
                  f"the views' majority "
                  f"{vote.upper:.2f}/{vote.lower:.2f} ({time.perf_counter() - t0:.0f} s)")
            first, second = (np.asarray(NAMED_COLOURS[c]) for c in two_tone_colours(prompt))
            at_median = np.where(a.texel_xyz[..., 1:2] > y_median, first, second)
            ref = two_tone_split(a.texel_xyz, at_median, first, second, mask=a.seen)
            print(f"  a split at the surface's area median ({median:+.3f} of the height from mid-height) "
                  f"would score {ref.upper:.2f}/{ref.lower:.2f}")
            print("  " + " ".join(f"{c.azimuth_deg:.0f}/{c.elevation_deg:.0f}: {t.upper:.2f}/{t.lower:.2f}"
                                  for c, t in zip(a.cameras, views)))


def two_tone_steps(model, meshes, steps: int, samplers: list, extra: list) -> None:
    """Where in a run the split is made or lost: each two-tone prompt (seed 0) under each sampler,
    every denoiser call's x0 prediction decoded, and per step of each round the share of the ring
    views' hit pixels above mid-height nearer the first colour and below nearer the second (a
    latent pixel's colour: the mean of the 8 x 8 block it decodes to; height: its surface point in
    the normalized frame), as the mean over the step's ring views with the worst lower share and its
    camera, and the top views' lower share. A latent pixel's block mean is coarser than the bake,
    so these shares sit below the texture's; compare them between samplers and steps. First, per
    pair, which colour the latent midpoint of the two halves' flat pictures decodes to, and which
    half it counts for: where views' outputs blend, the band goes to that half."""
    from contextlib import closing

    from texfusion_rt.config import load_config
    from texfusion_rt.consistency import NAMED_COLOURS, nearer_first, nearest_named, two_tone_split
    from texfusion_rt.evaluation import MEASURE_OVERRIDES, two_tone_colours
    from texfusion_rt.pipeline import start_job, texture_steps
    from texfusion_rt.sims import drive

    def recorded(requests, calls: list):
        """Pass a run's requests through unchanged, keeping each with its answer in ``calls``."""
        with closing(requests):
            request = next(requests)
            while True:
                eps = yield request
                calls.append((request, np.asarray(eps, np.float32).reshape(request.x.shape)))
                try:
                    request = requests.send(eps)
                except StopIteration as done:
                    return done.value

    def mean(shares: list) -> float:  # over the views that see that half
        seen = [v for v in shares if not np.isnan(v)]
        return float(np.mean(seen)) if seen else float("nan")

    for prompt in TWO_TONE:  # where a blend of the two halves' latents counts
        pair = two_tone_colours(prompt)
        flat = np.stack([np.broadcast_to(np.asarray(NAMED_COLOURS[c], np.float32)[:, None, None] * 2.0 - 1.0,
                                         (3, 64, 64)) for c in pair])
        z = model.vae_encode(np.ascontiguousarray(flat), None)
        blend = model.decode_views(0.5 * (z[:1] + z[1:]))[0, 16:48, 16:48].reshape(-1, 3).mean(axis=0)
        print(f"{prompt}: the latent midpoint of flat {pair[0]} and {pair[1]} pictures decodes to "
              f"{nearest_named(blend)}, counted for {pair[0] if nearer_first(blend, *pair) else pair[1]}")
    for mesh in meshes:
        for prompt in TWO_TONE:
            first, second = two_tone_colours(prompt)
            for sampler in samplers:
                t0 = time.perf_counter()
                cfg = load_config(None, list(MEASURE_OVERRIDES) + [f"rounds.steps={steps}",
                                                                    f"rounds.sampler={sampler}"] + extra)
                job = start_job(mesh, prompt, model, cfg, 0, None, None)
                calls: list = []
                asset = drive(recorded(texture_steps(job), calls), job.make_denoiser())
                tt = two_tone_split(asset.texel_xyz, asset.texture, first, second, mask=asset.seen)
                print(f"two-tone by step, {Path(mesh.source).name}, {prompt}, {sampler}, steps {steps}: texture "
                      f"{tt.upper:.2f}/{tt.lower:.2f} ({time.perf_counter() - t0:.0f} s)", flush=True)
                rows: dict = {}
                rnd, last_t = 1, None
                for request, eps in calls:
                    if last_t is not None and request.t > last_t:  # round 2 starts over from t 500
                        rnd = 2
                    last_t = request.t
                    a = float(job.abar[request.t])
                    images = model.decode_views((request.x - np.sqrt(1.0 - a) * eps) / np.sqrt(a))  # x0
                    for image, buf in zip(images, request.views):
                        s = image.shape[0] // buf.height
                        colour = image.reshape(buf.height, s, buf.width, s, 3).mean(axis=(1, 3))
                        y = buf.xyz[..., 1]
                        near = nearer_first(colour, first, second)
                        up, low = buf.hit & (y > 0), buf.hit & (y < 0)
                        rows.setdefault((rnd, request.t), []).append(
                            (buf.camera, float(near[up].mean()) if up.any() else np.nan,
                             float((~near[low]).mean()) if low.any() else np.nan))
                for (rnd, t), views in rows.items():
                    ring = [v for v in views if v[0].elevation_deg < 60.0]
                    top = [v[2] for v in views if v[0].elevation_deg >= 60.0]
                    worst = min(ring, key=lambda v: np.nan_to_num(v[2], nan=2.0))
                    print(f"  round {rnd} t {t:4d}: ring {mean([v[1] for v in ring]):.2f}/"
                          f"{mean([v[2] for v in ring]):.2f}, lowest lower share {worst[2]:.2f} at "
                          f"{worst[0].azimuth_deg:.0f}/{worst[0].elevation_deg:.0f}; top lower {mean(top):.2f}")


def two_tone_ceiling(model, meshes, steps: int, extra: list) -> None:
    """Each two-tone prompt's SIMS texture (seed 0) beside the texture baked from the exact split
    as its cameras see it, and from the exact split's VAE round trip."""
    from texfusion_rt.evaluation import texture_figures, two_tone_colours
    from texfusion_rt.evaluation import two_tone_ceiling as ceiling

    overrides = [f"rounds.steps={steps}"] + extra
    for mesh in meshes:
        for prompt in TWO_TONE:
            t0 = time.perf_counter()
            f = texture_figures(mesh, prompt, model, seed=0, overrides=overrides)
            c = ceiling(f.asset, model, *two_tone_colours(prompt), overrides=overrides)
            print(f"two-tone ceiling, {Path(mesh.source).name}, {prompt}, steps {steps}: SIMS "
                  f"{f.two_tone.upper:.2f}/{f.two_tone.lower:.2f} ({f.two_tone.halves()}, {f.two_tone.band()}) | exact views "
                  f"{c.views.upper:.2f}/{c.views.lower:.2f} ({c.views.halves()}) | exact views through the "
                  f"VAE {c.vae.upper:.2f}/{c.vae.lower:.2f} ({c.vae.halves()}) "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)


def two_tone_pairs(model, meshes, steps: int, pairs: str, extra: list) -> None:
    """Every pair's two-tone split (seed 0), one line per pair, then per mesh the count at
    >= 0.9 / 0.9, the median upper and lower shares, and how many pairs one colour paints over
    both halves (the other's share under 0.2)."""
    from texfusion_rt.consistency import NAMED_COLOURS, article
    from texfusion_rt.evaluation import texture_figures

    names = list(NAMED_COLOURS)
    chosen = ([(a, b) for a in names for b in names if a != b] if pairs == "all"
              else [tuple(p.split(":")) for p in pairs.split(",")])
    for pair in chosen:
        if len(pair) != 2 or pair[0] == pair[1] or not set(pair) <= set(names):
            raise SystemExit(f"--two-tone-pairs: {':'.join(pair)!r} is not two different colours of {', '.join(names)}")
    for mesh in meshes:
        up, lo, good, own = [], [], [], []
        for a, b in chosen:
            t0 = time.perf_counter()
            f = texture_figures(mesh, f"{article(a)} {a} and {b} object", model, seed=0,
                                overrides=[f"rounds.steps={steps}"] + extra)
            up.append(f.two_tone.upper)
            lo.append(f.two_tone.lower)
            if f.two_tone.upper >= 0.9 and f.two_tone.lower >= 0.9:
                good.append(f"{a}/{b}")
            if f.two_tone.halves_are(a, b):
                own.append(f"{a}/{b}")
            print(f"two-tone pair, {Path(mesh.source).name}, {a} and {b}, steps {steps}: "
                  f"{f.two_tone.upper:.2f}/{f.two_tone.lower:.2f}, halves {f.two_tone.halves()}, {f.two_tone.band()} "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
        print(f"two-tone pairs, {Path(mesh.source).name}, steps {steps}: {len(good)}/{len(chosen)} at 0.9/0.9 "
              f"({' '.join(good) or 'none'}); median upper {np.median(up):.2f}, lower {np.median(lo):.2f}; "
              f"both >= 0.8: {sum(u >= 0.8 and v >= 0.8 for u, v in zip(up, lo))}; one colour over both halves "
              f"(a share under 0.2): {sum(min(u, v) < 0.2 for u, v in zip(up, lo))}; each half in its own "
              f"named colour: {len(own)}/{len(chosen)} ({' '.join(own) or 'none'})", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", type=Path, default=MODEL)
    ap.add_argument("--steps", default="10,20,50")
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--meshes", default="bunny.ply,suzanne.ply")
    ap.add_argument("--samplers", default="sims,independent")
    ap.add_argument("--only", default="named,two-tone,free")
    ap.add_argument("--grid", type=Path, default=None)
    ap.add_argument("--no-gate", action="store_true")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--two-tone-views", action="store_true",
                    help="only the two-tone split of single views, on the meshes and on held-out procedural shapes")
    ap.add_argument("--two-tone-ceiling", action="store_true",
                    help="only the two-tone split a perfect UNet would bake, with and without the model's VAE")
    ap.add_argument("--two-tone-by-view", action="store_true",
                    help="only the two-tone split of each SIMS texture and of each of its final views (first of --steps)")
    ap.add_argument("--two-tone-seeds", action="store_true",
                    help="only how far the single views' two-tone split moves between seeds (--seeds of them)")
    ap.add_argument("--two-tone-elevations", action="store_true",
                    help="only where single views put the two-tone band, by camera elevation (--seeds per camera)")
    ap.add_argument("--two-tone-steps", action="store_true",
                    help="only the two-tone split of every step's x0 views, per sampler of --samplers (first of --steps)")
    ap.add_argument("--two-tone-pairs", default=None,
                    help="only the two-tone split of these ordered pairs FIRST:SECOND,... (or 'all' 56), first of --steps")
    ap.add_argument("--two-tone-reading", action="store_true",
                    help="only how often the UNet's x0 paints each colour a pair caption names (held-out shapes)")
    ap.add_argument("--cross-attention", action="store_true",
                    help="only where the UNet's cross-attention looks from each half, for pair captions (held-out shapes)")
    ap.add_argument("--text-probe", action="store_true",
                    help="only how well a linear map reads each colour of a pair from the text encoder's states")
    ap.add_argument("--ablation", default=None,
                    help="comma-separated rows of ABLATION to run (or 'all') on the colour-free prompt")
    args = ap.parse_args()

    from texfusion_rt.mesh import load_mesh
    from texfusion_rt.models import load_model

    model = load_model(args.model)
    meshes = [load_mesh(MESHES / name) for name in args.meshes.split(",")]
    if args.ablation:
        ablation(model, meshes, args)
        return
    if args.two_tone_views:
        two_tone_views(model, meshes)
        return
    if args.two_tone_reading:
        two_tone_reading(model)
        return
    if args.text_probe:
        text_probe(model)
        return
    if args.cross_attention:
        cross_attention(model)
        return
    if args.two_tone_ceiling:
        two_tone_ceiling(model, meshes, int(args.steps.split(",")[0]), args.overrides)
        return
    if args.two_tone_pairs:
        two_tone_pairs(model, meshes, int(args.steps.split(",")[0]), args.two_tone_pairs, args.overrides)
        return
    if args.two_tone_seeds:
        two_tone_seeds(model, meshes, args.seeds)
        return
    if args.two_tone_elevations:
        two_tone_elevations(model, meshes, args.seeds)
        return
    if args.two_tone_steps:
        two_tone_steps(model, meshes, int(args.steps.split(",")[0]), args.samplers.split(","), args.overrides)
        return
    if args.two_tone_by_view:
        two_tone_by_view(model, meshes, int(args.steps.split(",")[0]), args.overrides)
        return
    training_figures(args.model)
    if not args.no_gate:
        for mesh in meshes:
            print(f"{Path(mesh.source).name}: ", end="")
            gate(model, mesh)
    only = set(args.only.split(","))
    for steps in [int(s) for s in args.steps.split(",")]:
        for mesh in meshes:
            rows = {}
            for sampler in args.samplers.split(","):
                t0 = time.perf_counter()
                rows[sampler] = measure(mesh, model, steps, sampler, args.seeds, only, args.overrides)
                print(f"steps {steps:2d} {Path(mesh.source).name:12s} {sampler:11s} "
                      + " | ".join(f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}" for k, v in rows[sampler].items())
                      + f" ({time.perf_counter() - t0:.0f} s)", flush=True)
            if "free" in only and {"sims", "independent"} <= set(rows):
                ratio = rows["sims"]["disagreement"] / max(rows["independent"]["disagreement"], 1e-9)
                print(f"steps {steps:2d} {Path(mesh.source).name:12s} disagreement SIMS / independent = {ratio:.2f}")
    if args.grid:
        picture_grid(model, meshes, args.grid, args.overrides)


if __name__ == "__main__":
    main()
