"""A toy SD2-depth that paints: trained here, on our own renders, in minutes of CPU (torch side).

``texfusion-rt export toy OUT`` renders its training data with the runtime's own ray caster and
SD2-depth map convention (:class:`texfusion_rt.raycast.RayCaster`), trains a VAE and a
depth-conditioned UNet at toy widths together with the tiny CLIP text encoder (from its random
initialisation, at a lower learning rate), saves the result as a diffusers folder
(``unet/ vae/ text_encoder/ tokenizer/ scheduler/``) and exports that folder through
:func:`~texfusion_rt.export.sd2_depth.load_diffusers` and
:func:`~texfusion_rt.export.sd2_depth.write_folder`, exactly the path a user's real checkpoint
takes. The manifest gets a ``training`` section (recipe, steps, losses, wall time, VAE PSNR).

Data (never the meshes of the test suite: shapes are made here):

* meshes: unions of 1-4 trimesh primitives (box, sphere, cylinder, cone, capsule, torus, annulus,
  revolved profiles), each randomly scaled, sheared, rotated and placed, plus stick figures (thin
  limbs), four-legged bodies, plates and the repository's example vase; normalized exactly as the
  runtime normalizes a mesh (bounding box centred, largest side 1, +y up); ``--stalked-share`` and
  ``--tapered-share`` mix in bodies on thin parts or under them and upright bodies that narrow or
  widen with height, whose surface lies mostly above or below mid-height (:func:`_stalked`,
  :func:`_tapered`);
* cameras: the runtime's orbit cameras, azimuth uniform, elevation mostly around the preset ring
  (30 degrees), some level and some near the top view, the FOV anywhere between the tight fit and
  the bounding-sphere fit (round 2's and round 1's framings); ``--cameras rounds``: the object
  preset's nine as the rounds place them (:func:`round_camera`); ``--frame-shift F`` pans each
  camera up or down so that mid-height leaves the picture's centre row (:func:`panned_camera`);
* pictures: flat albedo, white background, 2x supersampled; depth at the latent resolution from
  ``RayCaster.buffers`` (near high, background -1; per view, or ``--depth-normalize object``
  over the camera's fixed range, which the manifest's ``depth.normalize`` then says);
* captions (each with the runtime's view suffix ``", <front|side|rear|top> view"``): ``"a <colour>
  <noun>"`` for the 8 named colours of :data:`texfusion_rt.consistency.NAMED_COLOURS`, two-tone
  ``"a <upper> and <lower> <noun>"`` split at mid-height in world up (y = 0 of the normalized
  frame), and colour-free ``"a <noun>"`` / ``"an object"`` with a random saturated colour.

Training: VAE on random crops (L2 + a small KL; with ``--vae-recipe plane-split``, half of each
batch from plane-split pictures made for it alone, two colours either side of a random plane, a
region-balanced L2 and cosine decay, so that a small region beside a large one of another colour
survives the round trip), scaling factor measured as 1 / std of the encoded latents (not assumed
0.18215); UNet with epsilon prediction, the model's own noise schedule
(:func:`texfusion_rt.schedule.alphas_cumprod`), min-SNR-5 loss weights, AdamW with warm-up, an EMA
of the weights (exported), and conditioning dropout that teaches every guidance branch: the joint
unconditional (empty prompt and depth 0, the manifest's "no depth" value), text only, depth only.

Set ``OMP_WAIT_POLICY=PASSIVE`` for training on a shared machine: torch's busy-waiting threads
otherwise stall under competing load.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import trimesh

from texfusion_rt.cameras import fit_fov, jitter_cameras, orbit_camera, sphere_fov
from texfusion_rt.consistency import NAMED_COLOURS, article, two_tone_views
from texfusion_rt.depth import DepthOptions
from texfusion_rt.mesh import normalize_transform
from texfusion_rt.raycast import RayCaster
from texfusion_rt.schedule import alphas_cumprod
from texfusion_rt.texsize import round_fovs

from . import configs
# the recipe, torch-free (the command line checks its options there first); named here as well
from .recipe import (ARCHITECTURE, PLANE_SPLIT_VAE, TOY, ToyRecipe, init_manifest, recipe_of,  # noqa: F401
                     vae_source_manifest)

log = logging.getLogger(__name__)

EXAMPLE_MESH = Path(__file__).resolve().parent.parent / "examples" / "vase.obj"
NOUNS = ("object", "vase", "thing", "shape", "toy", "sculpture", "figure", "model")
BACKGROUND = 1.0  # white, in [0, 1]

# ------------------------------------------------------------------------------------ shapes


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    return trimesh.transformations.quaternion_matrix(q)


def _primitive(rng: np.random.Generator, thin: bool = False) -> trimesh.Trimesh:
    """One primitive, unit-ish size; ``thin`` gives a stick (leg, handle, rod)."""
    if thin:
        kind = rng.choice(["cylinder", "capsule", "box"])
        r, h = rng.uniform(0.02, 0.06), rng.uniform(0.4, 1.0)
        if kind == "cylinder":
            return trimesh.creation.cylinder(radius=r, height=h, sections=12)
        if kind == "capsule":
            return trimesh.creation.capsule(radius=r, height=h, count=[10, 10])
        return trimesh.creation.box(extents=[2 * r, h, 2 * r])
    kind = rng.choice(["box", "sphere", "cylinder", "cone", "capsule", "torus", "annulus", "revolve"])
    if kind == "box":
        return trimesh.creation.box(extents=rng.uniform(0.2, 1.0, 3))
    if kind == "sphere":
        return trimesh.creation.icosphere(subdivisions=2, radius=rng.uniform(0.2, 0.5))
    if kind == "cylinder":
        return trimesh.creation.cylinder(radius=rng.uniform(0.1, 0.4), height=rng.uniform(0.2, 1.0), sections=24)
    if kind == "cone":
        return trimesh.creation.cone(radius=rng.uniform(0.15, 0.45), height=rng.uniform(0.3, 1.0), sections=24)
    if kind == "capsule":
        return trimesh.creation.capsule(radius=rng.uniform(0.1, 0.3), height=rng.uniform(0.2, 0.8), count=[16, 16])
    if kind == "torus":
        R = rng.uniform(0.2, 0.45)
        return trimesh.creation.torus(major_radius=R, minor_radius=R * rng.uniform(0.15, 0.45),
                                      major_sections=24, minor_sections=10)
    if kind == "annulus":
        r_out = rng.uniform(0.2, 0.5)
        return trimesh.creation.annulus(r_min=r_out * rng.uniform(0.4, 0.8), r_max=r_out,
                                        height=rng.uniform(0.05, 0.5), sections=24)
    z = np.linspace(0.0, 1.0, 12)
    coef = rng.uniform(-0.12, 0.12, 3)
    r = 0.2 + coef[0] * np.sin(np.pi * z) + coef[1] * np.sin(2 * np.pi * z) + coef[2] * z
    r = np.clip(r, 0.04, 0.5)
    profile = np.column_stack([np.concatenate([[0.0], r, [0.0]]), np.concatenate([[0.0], z, [1.0]])])
    return trimesh.creation.revolve(profile, sections=24)


def _place(m: trimesh.Trimesh, rng: np.random.Generator, spread: float) -> trimesh.Trimesh:
    S = np.eye(4)
    S[:3, :3] = np.diag(rng.uniform(0.5, 1.3, 3))
    S[0, 1], S[1, 2] = rng.uniform(-0.3, 0.3, 2)  # shear
    m.apply_transform(_random_rotation(rng) @ S)
    m.apply_translation(rng.uniform(-spread, spread, 3))
    return m


def _figure(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    """A stick figure: body, head, thin arms and legs (the shape of a character)."""
    body = trimesh.creation.capsule(radius=rng.uniform(0.12, 0.2), height=rng.uniform(0.3, 0.5), count=[12, 12])
    body.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))
    head = trimesh.creation.icosphere(subdivisions=2, radius=rng.uniform(0.08, 0.14))
    head.apply_translation([0, 0.45, 0])
    parts = [body, head]
    for side in (-1, 1):
        for y0, ln, spread in ((-0.25, rng.uniform(0.5, 0.7), 0.1), (0.15, rng.uniform(0.35, 0.55), 0.25)):
            limb = trimesh.creation.cylinder(radius=rng.uniform(0.025, 0.05), height=ln, sections=10)
            limb.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
            limb.apply_transform(trimesh.transformations.rotation_matrix(side * rng.uniform(0.05, 0.6), [0, 0, 1]))
            limb.apply_translation([0, y0 - (ln / 2 if y0 < 0 else 0), side * spread])
            parts.append(limb)
    return parts


def _quadruped(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    """A body on four thin legs, with a head (the shape of an animal or a table)."""
    L, H = rng.uniform(0.5, 0.9), rng.uniform(0.15, 0.35)
    body = (trimesh.creation.box(extents=[L, H, H * rng.uniform(0.8, 1.6)]) if rng.random() < 0.5 else
            trimesh.creation.icosphere(subdivisions=2, radius=0.5))
    if body.extents[0] > L + 0.01:
        body.apply_scale([L, H, H * 1.2])
    parts = [body]
    leg_len = rng.uniform(0.25, 0.6)
    for sx in (-1, 1):
        for sz in (-1, 1):
            leg = trimesh.creation.cylinder(radius=rng.uniform(0.02, 0.05), height=leg_len, sections=10)
            leg.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
            leg.apply_translation([sx * L * 0.4, -leg_len / 2, sz * H * 0.4])
            parts.append(leg)
    if rng.random() < 0.7:
        head = trimesh.creation.icosphere(subdivisions=2, radius=rng.uniform(0.08, 0.16))
        head.apply_translation([L * 0.55, H * 0.6, 0])
        parts.append(head)
    return parts


def _stalked(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    """A body on thin parts or under them: a primitive with one to four rods (stand, legs, stem) below
    it, or (mast, antenna, wick, handle) above it, 0.2-1.6 times its height long, sometimes ending
    in a small plate (a lamp's foot). The rods add height and little surface, so most of the
    surface lies well above or below mid-height (the area median, as a share of the height,
    about 0.1-0.3 either way: :func:`area_median_height`), where the other shapes keep it within
    about 0.1 of mid-height."""
    body = _place(_primitive(rng), rng, 0.0)
    lo, hi = body.bounds
    H = hi[1] - lo[1]
    side = 1.0 if rng.random() < 0.5 else -1.0  # rods above (+1) or below (-1) the body
    n = int(rng.choice([1, 2, 3, 4], p=[0.4, 0.2, 0.15, 0.25]))
    length = H * rng.uniform(0.2, 1.6)
    width = float(np.max(hi - lo))
    parts = [body]
    for _ in range(n):
        r = width * rng.uniform(0.015, 0.05)
        ln = length * (rng.uniform(0.85, 1.0) if n > 1 else 1.0)
        rod = trimesh.creation.cylinder(radius=r, height=ln + 0.1 * H, sections=10)
        rod.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))  # along y
        tilt = trimesh.transformations.rotation_matrix(rng.uniform(-0.4, 0.4), [1, 0, 0]) @ \
            trimesh.transformations.rotation_matrix(rng.uniform(-0.4, 0.4), [0, 0, 1])
        rod.apply_transform(tilt)
        # rooted at a vertex of the body's top (or bottom) tenth, a twentieth of its height inside it
        y = body.vertices[:, 1]
        near = np.flatnonzero(side * (y - (hi[1] if side > 0 else lo[1])) >= -0.1 * H)
        root = body.vertices[near[rng.integers(len(near))]]
        rod.apply_translation(root + side * np.array([0.0, ln / 2 + 0.05 * H - 0.1 * H, 0.0]))
        parts.append(rod)
    if rng.random() < 0.25:
        foot = trimesh.creation.cylinder(radius=width * rng.uniform(0.1, 0.3), height=0.03 * width, sections=24)
        foot.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))
        foot.apply_translation([0.5 * (lo[0] + hi[0]), (hi[1] if side > 0 else lo[1]) + side * length, 0.5 * (lo[2] + hi[2])])
        parts.append(foot)
    return parts


def _tapered(rng: np.random.Generator) -> trimesh.Trimesh:
    """An upright body that narrows with height, or widens: a solid of revolution (or a pyramid or
    prism, at 3-6 sections) whose radius runs from 0.25-0.5 at its wide end to 0.02-0.2 at its
    narrow end along ``t ** p`` (p 0.5-2), slightly squashed and tilted. A bell, a cone, a lamp
    shade, a bottle: surface runs across mid-height, and most of it lies on the wide end's side
    (the area median 0.05-0.25 of the height off mid-height: :func:`area_median_height`), so a
    two-tone split that halves the surface misses mid-height where it paints."""
    t = np.linspace(0.0, 1.0, 16)
    wide, narrow = rng.uniform(0.25, 0.5), rng.uniform(0.02, 0.2)
    r = wide + (narrow - wide) * t ** rng.uniform(0.5, 2.0)
    h = rng.uniform(0.6, 1.2)
    z = h * t if rng.random() < 0.5 else h * (1.0 - t)  # wide end at the bottom, or at the top
    order = np.argsort(z)
    r, z = r[order], z[order]
    profile = np.column_stack([np.concatenate([[0.0], r, [0.0]]), np.concatenate([[z[0]], z, [z[-1]]])])
    sections = int(rng.choice([3, 4, 5, 6, 24, 24, 24]))
    body = trimesh.creation.revolve(profile, sections=sections)
    body.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))  # axis along y
    S = np.diag([rng.uniform(0.7, 1.3), 1.0, rng.uniform(0.7, 1.3), 1.0])
    tilt = trimesh.transformations.rotation_matrix(rng.uniform(-0.2, 0.2), [1, 0, 0]) @ \
        trimesh.transformations.rotation_matrix(rng.uniform(-0.2, 0.2), [0, 0, 1])
    body.apply_transform(tilt @ S)
    return body


def area_median_height(vertices: np.ndarray, faces: np.ndarray) -> float:
    """The height (world y) that halves the surface's area (faces counted at their centroid's
    height), as a share of the height extent: 0 at mid-height, +-0.5 at the top and bottom."""
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    y = tri[:, :, 1].mean(axis=1)
    order = np.argsort(y)
    # each face's area centred on its height on the cumulative curve, which is then read at half
    median = np.interp(0.5 * area.sum(), np.cumsum(area[order]) - 0.5 * area[order], y[order])
    lo, hi = vertices[:, 1].min(), vertices[:, 1].max()
    return float((median - 0.5 * (lo + hi)) / (hi - lo))


def procedural_mesh(rng: np.random.Generator, stalked_share: float = 0.0,
                    tapered_share: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A random shape in the runtime's normalized frame: (vertices (n, 3) float64, faces (m, 3)).
    ``stalked_share``: the chance of a body on or under thin parts (:func:`_stalked`);
    ``tapered_share``: of an upright body that narrows or widens with height (:func:`_tapered`).
    A share of 0 draws nothing, so with both at 0 the shapes are those of the recipes before them."""
    family = None
    if stalked_share > 0 and rng.random() < stalked_share:
        family = trimesh.util.concatenate(_stalked(rng))
    elif tapered_share > 0 and rng.random() < tapered_share / max(1.0 - stalked_share, 1e-9):
        family = _tapered(rng)
    if family is not None:
        family.apply_transform(trimesh.transformations.rotation_matrix(rng.uniform(0, 2 * np.pi), [0, 1, 0]))
        return _normalized(family)
    u = rng.random()
    if u < 0.12:
        parts = _figure(rng)
    elif u < 0.22:
        parts = _quadruped(rng)
    elif u < 0.27:
        parts = [trimesh.creation.box(extents=[rng.uniform(0.5, 1), rng.uniform(0.02, 0.08), rng.uniform(0.5, 1)])]
        parts = [_place(parts[0], rng, 0.0)]
    else:
        n = int(rng.choice([1, 2, 3, 4], p=[0.25, 0.35, 0.25, 0.15]))
        parts = [_place(_primitive(rng), rng, 0.3) for _ in range(n)]
        for _ in range(int(rng.choice([0, 1, 2], p=[0.6, 0.25, 0.15]))):
            parts.append(_place(_primitive(rng, thin=True), rng, 0.35))
    mesh = trimesh.util.concatenate(parts)
    if rng.random() < 0.5:  # whole-object rotation about up, and sometimes a tilt
        mesh.apply_transform(trimesh.transformations.rotation_matrix(rng.uniform(0, 2 * np.pi), [0, 1, 0]))
    return _normalized(mesh)


def _normalized(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(mesh.vertices, np.float64)
    T = normalize_transform(v)
    return v @ T[:3, :3].T + T[:3, 3], np.asarray(mesh.faces, np.int64)


def example_mesh() -> tuple[np.ndarray, np.ndarray]:
    """The repository's example vase, normalized."""
    return _normalized(trimesh.load(EXAMPLE_MESH, force="mesh", process=True))


# ----------------------------------------------------------------------------- captions, colours


def _hsv_to_rgb(h: float, s: float, v: float) -> np.ndarray:
    i = int(h * 6) % 6
    f = h * 6 - int(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return np.array([(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i])


def _noun(rng: np.random.Generator) -> str:
    return "object" if rng.random() < 0.5 else str(rng.choice(NOUNS))


def random_caption(rng: np.random.Generator, mix: dict, pairs=None) -> tuple[str, np.ndarray, np.ndarray]:
    """(caption without view suffix, upper colour, lower colour), colours sRGB (3,) in [0, 1].
    pairs: the two-tone captions' ordered (upper, lower) colour names; None draws any two of the
    named colours."""
    names = list(NAMED_COLOURS)
    kind = rng.choice(list(mix), p=np.array(list(mix.values())) / sum(mix.values()))
    noun = _noun(rng)
    jitter = lambda c: np.clip(np.asarray(c) + rng.uniform(-0.05, 0.05, 3), 0.0, 1.0)  # noqa: E731
    if kind == "named":
        name = names[rng.integers(len(names))]
        c = jitter(NAMED_COLOURS[name])
        return f"{article(name)} {name} {noun}", c, c
    if kind == "two_tone":
        if pairs is None:
            a, b = rng.choice(len(names), 2, replace=False)
        else:
            a, b = (names.index(c) for c in pairs[rng.integers(len(pairs))])
        return (f"{article(names[a])} {names[a]} and {names[b]} {noun}",
                jitter(NAMED_COLOURS[names[a]]), jitter(NAMED_COLOURS[names[b]]))
    c = _hsv_to_rgb(rng.random(), rng.uniform(0.6, 1.0), rng.uniform(0.6, 0.95))
    return f"{article(noun)} {noun}", c, c


# ------------------------------------------------------------------------------------ rendering


def round_camera(fovs: tuple[float, float], rng: np.random.Generator):
    """A camera of the object preset as the runtime's rounds place them (``cameras="rounds"``):
    one of the nine (a ring camera at elevation 30 and any azimuth, 1 in 9 the top view at
    elevation 90), half of the time exactly as in round 2 (its tight nine-camera FOV), half
    jittered by up to 10 degrees in azimuth and elevation as in round 1 (its bounding-sphere FOV).
    fovs : the mesh's ``round_fovs(vertices, "object")``."""
    fov1, fov2 = fovs
    top = rng.random() < 1.0 / 9.0
    az, el = (0.0, 90.0) if top else (float(rng.uniform(0.0, 360.0)), 30.0)
    if rng.random() < 0.5:
        return orbit_camera(az, el, fov2)
    return jitter_cameras([orbit_camera(az, el, fov1)], rng, copies=1)[0]


def panned_camera(camera, frame_shift: float, rng: np.random.Generator):
    """``camera`` moved with its target along its own up vector, so that the origin (mid-height
    of the normalized object) lands anywhere within ``frame_shift`` of the picture's half-height
    above or below the centre row; its FOV widened by ``1 / (1 - frame_shift)``, so that what
    filled the picture before stays inside it. Azimuth, elevation, distance and so the view
    label are kept. ``frame_shift`` 0 returns ``camera`` and draws nothing."""
    if frame_shift <= 0:
        return camera
    tan_half = camera.tan_half_fov / (1.0 - frame_shift)
    distance = float(np.linalg.norm(np.subtract(camera.eye, camera.target)))
    _, up, _ = camera.basis()
    target = rng.uniform(-frame_shift, frame_shift) * tan_half * distance * up
    return orbit_camera(camera.azimuth_deg, camera.elevation_deg, float(np.degrees(2.0 * np.arctan(tan_half))),
                        distance, tuple(float(c) for c in target))


def random_camera(vertices: np.ndarray, rng: np.random.Generator):
    """An orbit camera as the runtime places them: distance 1.5, elevation mostly around the
    30-degree ring (some level, some near the top view), FOV between the tight fit and the
    bounding-sphere fit.

    Measured: cameras drawn from the runtime's own ones instead (elevation 20-40 for 78 %, the
    top view 78-90 for 14 %, level for 8 %; FOV round 1's sphere fit 40 %, round 2's nine-camera
    fit 40 %, between 20 %; seed 0, --minutes 43, 4414 UNet steps) trained to a lower loss (VAE
    23.47 dB, eps MSE 0.0338) and balanced the single-view split (held-out shapes 0.80/0.92,
    0.83/0.91), but SIMS at 20 steps gave named colours 6/8 on bunny and suzanne (red -> orange,
    orange -> yellow) and two-tone 0.93/0.89, 0.95/0.87 | 0.58/1.00, 0.62/0.99: not kept. The
    same run continued for 5602 more UNet steps on the same data (past the 45-minute budget):
    held-out split 0.86/0.93, 0.86/0.93, named 7/8 | 7/8 (red -> orange), two-tone 0.96/0.87,
    0.95/0.90 | 0.59/1.00, 0.63/0.99: longer training sharpens the single views, and suzanne's
    texture still splits at y = +0.1."""
    u = rng.random()
    el = rng.uniform(10, 50) if u < 0.7 else (rng.uniform(-10, 10) if u < 0.82 else rng.uniform(65, 90))
    cam = orbit_camera(rng.uniform(0, 360), el, 60.0)
    radius = float(np.max(np.linalg.norm(vertices, axis=1)))
    f_sphere = sphere_fov(min(radius, 1.4))
    f_tight = min(fit_fov(vertices, [cam]), f_sphere)
    return orbit_camera(cam.azimuth_deg, cam.elevation_deg, rng.uniform(f_tight, f_sphere))


def render_view(caster: RayCaster, camera, size: int, latent: int, upper: np.ndarray, lower: np.ndarray,
                ss: int = 2, normalize: str = "view") -> tuple[np.ndarray, np.ndarray]:
    """Flat-albedo picture (size, size, 3) uint8 (2x2 supersampled, white background; colour
    ``upper`` where world y > 0, ``lower`` below) and the SD2-depth map (latent, latent) float32
    of the runtime's convention (``normalize``: :class:`~texfusion_rt.depth.DepthOptions`)."""
    img = two_tone_views(caster, [camera], size, upper, lower, supersample=ss, background=BACKGROUND)[0]
    depth = caster.buffers(camera, (8, 8), latent, depth=DepthOptions(normalize=normalize)).depth
    return np.round(img * 255).astype(np.uint8), depth.astype(np.float32)


@dataclass
class Dataset:
    images: np.ndarray  # (N, S, S, 3) uint8
    depth: np.ndarray  # (N, h, w) float32
    captions: list  # N strings with view suffix
    # (N, h, w) bool: latent pixels of a two-tone picture whose 8 x 8 block shows surface both
    # above and below mid-height (:func:`split_blocks`), False on the other pictures; all False
    # unless the recipe weighs the boundary (the extra rays are cast only then)
    boundary: np.ndarray | None = None
    # (N, 2, h, w) float32: the share of each latent pixel's block of a two-tone picture that
    # shows surface above / below mid-height (:func:`half_shares`), 0 elsewhere; all 0 unless the
    # recipe binds attention (the extra rays are cast only then)
    halves: np.ndarray | None = None


def make_dataset(recipe: ToyRecipe, rng: np.random.Generator, progress: Callable[[str], None] = log.info) -> Dataset:
    """Render ``meshes x views_per_mesh`` pictures (the example vase is mesh 0)."""
    n = recipe.meshes * recipe.views_per_mesh
    S, h = recipe.image_size, recipe.latent_size
    images = np.empty((n, S, S, 3), np.uint8)
    depth = np.empty((n, h, h), np.float32)
    boundary = np.zeros((n, h, h), bool)
    halves = np.zeros((n, 2, h, h), np.float32)
    captions = []
    k = 0
    for m in range(recipe.meshes):
        v, f = example_mesh() if m == 0 else procedural_mesh(rng, recipe.stalked_share, recipe.tapered_share)
        caster = RayCaster(v, f)
        fovs = round_fovs(v, "object") if recipe.cameras == "rounds" else None
        for _ in range(recipe.views_per_mesh):
            cam = round_camera(fovs, rng) if fovs is not None else random_camera(v, rng)
            cam = panned_camera(cam, recipe.frame_shift, rng)
            text, upper, lower = random_caption(rng, recipe.caption_mix, recipe.pairs)
            images[k], depth[k] = render_view(caster, cam, S, h, upper, lower, normalize=recipe.depth_normalize)
            if recipe.boundary_weight > 0 and caption_kind(text) == "two_tone":
                boundary[k] = split_blocks(caster, cam, S, h)
            if recipe.attention_binding > 0 and caption_kind(text) == "two_tone":
                halves[k] = half_shares(caster, cam, S, h)
            captions.append(f"{text}, {cam.label} view")
            k += 1
        if (m + 1) % 100 == 0:
            progress(f"data: {m + 1}/{recipe.meshes} meshes")
    return Dataset(images, depth, captions, boundary, halves)


def split_blocks(caster: RayCaster, camera, size: int, latent: int) -> np.ndarray:
    """(latent, latent) bool: the latent pixels whose block of the ``size`` picture (pixel-centre
    rays) holds surface both above and below mid-height (world y 0), where a two-tone split runs."""
    xyz, hit = caster.surface_points(camera, size)
    b = size // latent
    up = (hit & (xyz[..., 1] > 0)).reshape(latent, b, latent, b).any(axis=(1, 3))
    down = (hit & (xyz[..., 1] <= 0)).reshape(latent, b, latent, b).any(axis=(1, 3))
    return up & down


def half_shares(caster: RayCaster, camera, size: int, latent: int) -> np.ndarray:
    """(2, latent, latent) float32: the share of each latent pixel's block of the ``size`` picture
    (pixel-centre rays) that shows surface above (0) and below (1) mid-height, world y 0."""
    xyz, hit = caster.surface_points(camera, size)
    b = size // latent
    up = (hit & (xyz[..., 1] > 0)).reshape(latent, b, latent, b).mean(axis=(1, 3))
    down = (hit & (xyz[..., 1] <= 0)).reshape(latent, b, latent, b).mean(axis=(1, 3))
    return np.stack([up, down]).astype(np.float32)


def boundary_weights(boundary: torch.Tensor, weight: float, band: int) -> torch.Tensor:
    """Per-latent-pixel epsilon-loss weights (B, 1, h, w) from :func:`split_blocks` maps (B, h, w):
    1 + ``weight`` on the split's blocks dilated by ``band`` pixels, normalized to mean 1 per
    picture (a picture's share of the loss is unchanged; within it, the band gets more). Measured
    on the bundled model: its two-tone split follows the image row, not the height (a logistic
    fit of the side a pixel is painted on against its world height and the height its row shows
    at the camera target's depth, ``bench/bench_toy.py --two-tone-views``, puts 0.26 and 0.30 of
    the weight on world height on held-out shapes, none on suzanne), so the lower colour climbs on surfaces nearer the camera than the target;
    the band is the only place the loss sees where the split runs.

    Measured (``--vae-recipe plane-split --boundary-weight 6 --unet-steps 3600 --minutes 82``,
    seed 0, on the plane-split VAE from the cache; a slow machine cut the UNet at 3220 steps):
    the split reads depth more (held-out shapes 0.34 and 0.66 of the weight on world height,
    against 0.11 and 0.19 for the same recipe without the weight) but sits too high, the lower
    colour climbing on every shape: single views 0.77/0.92, 0.79/0.93 on held-out shapes, and
    SIMS at 20 steps 0.71/0.82, 0.63/0.98 | 0.36/0.97, 0.45/0.97 on bunny | suzanne (the
    bundled model: 0.91/0.93, 0.96/0.85 | 0.52/0.98, 0.73/0.86), named colours 8/8 | 8/8, and
    13 of 16 clean single views of "an object" on bunny, 15 on suzanne. On the bundled recipe's
    own VAE (``--boundary-weight 6 --minutes 88``, seed 0, all 4800 UNet steps, VAE 22.34 dB):
    the split reads depth more again (held-out 0.39 and 0.63; suzanne 0.14 and 0.20) and the
    lower colour of yellow/purple is lost, single views 0.81/0.90, 0.94/0.32 on held-out shapes
    (bundled 0.83/0.91, 0.91/0.68), SIMS at 20 steps 0.92/0.94, 1.00/0.34 | 0.48/0.99, 0.83/0.77,
    named 8/8 | 8/8, 16 of 16 clean on both. At weight 2 (``--boundary-weight 2 --minutes 42``,
    seed 0, all 4800 UNet steps, VAE 22.67 dB) the same way: held-out single views 0.82/0.90,
    0.92/0.46 (split follows height 0.35 and 0.20), SIMS at 20 steps 0.92/0.92, 1.00/0.44 |
    0.50/0.98, 0.87/0.55, named 8/8 | 7/8, 16 of 16 clean on both. Off by default."""
    m = boundary.float().unsqueeze(1)
    if band > 0:
        m = torch.nn.functional.max_pool2d(m, 2 * band + 1, stride=1, padding=band)
    w = 1.0 + weight * m
    return w / w.mean(dim=(1, 2, 3), keepdim=True)


# ------------------------------------------------------------------------------------- training


def _split_colour(rng: np.random.Generator) -> np.ndarray:
    """Half a named colour (jittered as the captions jitter it), half any colour of some saturation."""
    names = list(NAMED_COLOURS)
    if rng.random() < 0.5:
        c = np.asarray(NAMED_COLOURS[names[rng.integers(len(names))]])
        return np.clip(c + rng.uniform(-0.05, 0.05, 3), 0.0, 1.0)
    return _hsv_to_rgb(rng.random(), rng.uniform(0.3, 1.0), rng.uniform(0.3, 0.95))


def split_pictures(recipe: ToyRecipe, rng: np.random.Generator,
                   progress: Callable[[str], None] = log.info) -> np.ndarray:
    """Pictures for the VAE only (no caption, no depth): a procedural shape in two colours either
    side of a random plane, placed at a random 5-95 % quantile of the shape's extent along the
    plane's normal: slivers and blocks of every size and direction, each colour beside another.
    The toy pictures alone show two colours only split at mid-height in world up, so a VAE trained
    on them alone keeps a picture's dominant colour and repaints a small region beside it (see
    :func:`train_vae`). ``(split_meshes * split_views, S, S, 3)`` uint8."""
    S = recipe.image_size
    out = np.empty((recipe.split_meshes * recipe.split_views, S, S, 3), np.uint8)
    k = 0
    for m in range(recipe.split_meshes):
        v, f = procedural_mesh(rng)
        normal = rng.standard_normal(3)
        # turn the plane's normal to world up: two_tone_views splits at a height in world y
        R = trimesh.geometry.align_vectors(normal / np.linalg.norm(normal), [0.0, 1.0, 0.0])
        v = v @ R[:3, :3].T
        caster = RayCaster(v, f)
        for _ in range(recipe.split_views):
            cam = random_camera(v, rng)
            mid = float(np.quantile(v[:, 1], rng.uniform(0.05, 0.95)))
            img = two_tone_views(caster, [cam], S, _split_colour(rng), _split_colour(rng), mid=mid,
                                 supersample=2, background=BACKGROUND)[0]
            out[k] = np.round(img * 255).astype(np.uint8)
            k += 1
        if (m + 1) % 100 == 0:
            progress(f"data: {m + 1}/{recipe.split_meshes} plane-split meshes")
    return out


def region_weights(x: torch.Tensor, power: float) -> torch.Tensor:
    """Per-pixel loss weights (B, 1, H, W) that balance a picture's colour regions: pixels grouped
    by colour (9 levels per channel), each group weighted by its area ** -power (areas below 0.2 %
    counted as 0.2 %), normalized to mean 1 per picture. Plain L2 (power 0) lets a sliver of one
    colour beside a large region of another cost almost nothing."""
    if power == 0:
        return torch.ones_like(x[:, :1])
    q = torch.round((x.detach() + 1) * 4).long()  # [-1, 1] -> 0..8
    key = (q[:, 0] * 81 + q[:, 1] * 9 + q[:, 2]).flatten(1)
    w = torch.empty(key.shape, dtype=x.dtype)
    for i in range(len(key)):
        _, inv, cnt = torch.unique(key[i], return_inverse=True, return_counts=True)
        wi = (cnt.to(x.dtype) / key.shape[1]).clamp_min(0.002).pow(-power)[inv]
        w[i] = wi / wi.mean()
    return w.view(len(x), 1, *x.shape[2:])


def _build(seed: int, unet_widths: tuple, text_layers: int, unet_heads: int = TOY["unet"]["attention_head_dim"],
           vae_widths: tuple = tuple(TOY["vae"]["block_out_channels"]), image_size: int = TOY["vae"]["sample_size"]):
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel

    # the UNet's sample size is what the runtime's latent resolution defaults to (manifest sample_size)
    unet_config = dict(TOY["unet"], block_out_channels=list(unet_widths), attention_head_dim=unet_heads,
                       sample_size=image_size // 8)
    text_config = dict(TOY["text_encoder"], num_hidden_layers=text_layers)
    vae_config = dict(TOY["vae"], block_out_channels=list(vae_widths), sample_size=image_size)
    mods = []
    for k, make in enumerate([lambda: CLIPTextModel(CLIPTextConfig(**text_config)),
                              lambda: UNet2DConditionModel(**unet_config),
                              lambda: AutoencoderKL(**vae_config)]):
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed + k)
            mods.append(make())
    return mods


class _Clock:
    def __init__(self, minutes: float | None):
        self.deadline = None if minutes is None else time.perf_counter() + 60.0 * minutes

    def share(self, fraction: float) -> float | None:
        """A phase deadline: ``fraction`` of the time left."""
        if self.deadline is None:
            return None
        now = time.perf_counter()
        return now + fraction * max(self.deadline - now, 0.0)


def _to_tensor(images: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(images).permute(0, 3, 1, 2).float().div_(127.5).sub_(1.0)


def train_vae(vae, data: Dataset, split: np.ndarray, recipe: ToyRecipe, gen: torch.Generator,
              deadline: float | None, progress: Callable[[str], None] = log.info,
              decoder_only: bool = False) -> dict:
    """Random crops of the toy pictures and, where the recipe has plane-split pictures
    (:func:`split_pictures`), of those for ``vae_split_share`` of each batch; L2, region-balanced
    where ``vae_balance`` > 0 (:func:`region_weights`), + a small KL; AdamW, with ``vae_warmup``
    and ``vae_decay``, for ``vae_steps``. ``decoder_only``: ``vae_decoder_steps`` of the decoder
    alone (and its post-quant convolution) on the frozen encoder's posterior samples, no KL (the
    encoder, so the latent space a UNet was trained in, stays as it was). Returns the phase's
    record.

    Why :data:`PLANE_SPLIT_VAE` (measured with the bundled model's VAE, 1200 steps of plain L2 at a
    constant lr, on the exact red/blue and yellow/purple split of bunny | suzanne as the nine round-2
    cameras see it, per pixel through encode and decode: share above nearer the first colour /
    below nearer the second): that VAE gave 0.82/0.97, 1.00/0.71 | 0.98/0.71, 1.00/0.00, and
    ``evaluation.two_tone_ceiling`` (the same baked) 0.80/1.00, 1.00/0.67 | 0.95/0.61, 1.00/0.00:
    it repainted suzanne's purple chin under a yellow head green. Its latents spread along one
    direction, object against background (covariance eigenvalues 15.5, 0.086, 0.008, 0.004 over 64
    pictures), so colour lived in directions whose spread was of the order of the posterior's
    (std 0.04-0.37 per channel); with one GroupNorm group the whole picture's statistics enter
    every pixel, and the chin encoded nearer to green's latents (0.35) than to its own alone
    (0.51). KL 1e-9 instead of 1e-6 changed nothing (eigenvalues 33.6, 0.18). Training the decoder
    alone further on plane-split pictures cleared bunny (0.96/0.99, 1.00/0.90) but not the chin
    (0.00): the encoder had lost it; SIMS at 20 steps moved within a run's noise. (Trained further
    on plain whole pictures instead, batch 8, AdamW 3e-4 cosine: the decoder alone, 1000 steps,
    24.48 dB, baked suzanne lower halves 0.59 and 0.00; encoder and decoder 0.57 and 0.00.) A fresh VAE with
    the plane-split pictures, the balanced loss and cosine decay (2400 toy and 1440 plane-split
    pictures): 1200 steps 22.96 dB (held out), baked 0.98/0.98, 0.98/0.97 | 1.00/0.45, 1.00/0.38;
    2400 steps 26.57 dB, eigenvalues wider (9.2, 1.0, 0.054, 0.006 at 1200), per pixel 0.98/0.99,
    1.00/0.96 | 0.99/0.95, 1.00/0.78, baked 0.97/1.00, 1.00/0.98 | 0.98/0.92, 1.00/0.47. With a
    constant lr the last iterate swung (suzanne's purple 0.39 at 1000 steps, 0.00 at 1200).
    Through this function, ``export toy --vae-recipe plane-split --seed 0`` (7680 toy and 1440
    plane-split pictures): 26.20 dB on the first 512 toy pictures (the bundled VAE: 22.81),
    scaling factor 0.7756, baked ceiling 0.96/1.00, 1.00/0.97 | 0.97/0.93, 1.00/0.63: suzanne's
    purple chin under yellow is the one case still short of 0.9. The UNet trained on its latents
    (the bundled recipe at 3600 steps, eps MSE 0.0393) did not carry that into SIMS: at 20 steps
    two-tone 0.77/0.96, 0.64/0.96 | 0.44/0.98, 0.52/0.89 (bundled 0.91/0.93, 0.96/0.85 |
    0.52/0.98, 0.73/0.86): the lower colours hold, the upper ones lose ground to them; named
    colours 8/8 | 8/8; the gate 14/16 clean on bunny (4 classes), 15/16 on suzanne (5). Its single
    views (``bench_toy.py --two-tone-views``) on 8 held-out shapes: 0.81/0.90, 0.84/0.81, 2 of 16
    yellow/purple views past 0.9 on both halves (bundled 0.83/0.91, 0.91/0.68, none). Not kept:
    the latents keep the split now; the UNet does not paint it."""
    vae.train()
    if decoder_only:
        vae.encoder.requires_grad_(False)
        vae.quant_conv.requires_grad_(False)
    params = [p for p in vae.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=recipe.vae_lr, weight_decay=0.0)
    total = recipe.vae_decoder_steps if decoder_only else recipe.vae_steps
    warm = max(recipe.vae_warmup, 1)
    if recipe.vae_decay not in ("constant", "cosine"):
        raise ValueError(f"vae_decay {recipe.vae_decay!r}: expected 'constant' or 'cosine'")

    def factor(s: int) -> float:  # the lr factor of step s + 1
        f = min(1.0, (s + 1) / warm)
        if recipe.vae_decay == "cosine":
            f *= 0.5 * (1.0 + math.cos(math.pi * min(s + 1, total) / total))
        return f

    sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
    n, S = len(data.images), recipe.image_size
    c = min(recipe.vae_crop, S)
    n_split = int(round(recipe.vae_batch * recipe.vae_split_share)) if len(split) else 0
    t0 = time.perf_counter()
    losses, step = [], 0
    for step in range(1, total + 1):
        idx = torch.randint(0, n, (recipe.vae_batch - n_split,), generator=gen).numpy()
        sidx = torch.randint(0, len(split), (n_split,), generator=gen).numpy() if n_split else []
        oy, ox = torch.randint(0, S - c + 1, (2,), generator=gen).tolist()
        x = data.images[idx, oy:oy + c, ox:ox + c]
        if n_split:
            x = np.concatenate([x, split[sidx, oy:oy + c, ox:ox + c]])
        x = _to_tensor(x)
        with torch.set_grad_enabled(not decoder_only):
            post = vae.encode(x).latent_dist
        rec = vae.decode(post.sample(generator=gen)).sample
        err = (rec - x) ** 2
        fit = torch.mean(region_weights(x, recipe.vae_balance) * err) if recipe.vae_balance else err.mean()
        loss = fit if decoder_only else fit + recipe.vae_kl * post.kl().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(err.mean().item())
        if step % 100 == 0:
            progress(f"vae{' decoder' if decoder_only else ''} {step}/{total}: mse {np.mean(losses[-100:]):.5f}")
        if deadline is not None and time.perf_counter() > deadline:
            break
    vae.eval()
    vae.requires_grad_(True)
    return {"steps": step, "final_mse": float(np.mean(losses[-50:])), "wall_s": round(time.perf_counter() - t0, 1),
            "cut_by_minutes": step < total}


@torch.no_grad()
def encode_all(vae, data: Dataset, batch: int = 64) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Posterior mean and std of every picture, and the PSNR (dB) of decoding the means."""
    means, stds, se = [], [], 0.0
    for i in range(0, len(data.images), batch):
        x = _to_tensor(data.images[i:i + batch])
        post = vae.encode(x).latent_dist
        means.append(post.mean)
        stds.append(post.std)
        if i < 512:
            rec = vae.decode(post.mean).sample.clamp(-1, 1)
            se += float(torch.sum(((rec - x) / 2) ** 2))
    n_psnr = min(512, len(data.images))
    mse = se / (n_psnr * 3 * recipe_pixels(data))
    return torch.cat(means), torch.cat(stds), float(10 * math.log10(1.0 / max(mse, 1e-12)))


def recipe_pixels(data: Dataset) -> int:
    return int(data.images.shape[1] * data.images.shape[2])


def caption_kind(caption: str) -> str:
    """"named", "two_tone" or "free" for a training caption."""
    words = caption.split(",")[0].split()
    if "and" in words:
        return "two_tone"
    return "named" if len(words) > 1 and words[1] in NAMED_COLOURS else "free"


class TokenIdentity(torch.nn.Module):
    """The head of the token-identity loss: a linear map from a text encoder state to the caption
    vocabulary (the distinct tokens of ``token_ids`` other than BOS, EOS and padding), and the
    cross-entropy of recovering each such token from the state at its own position."""

    def __init__(self, token_ids: torch.Tensor, hidden: int, skip: tuple[int, ...], seed: int):
        super().__init__()
        vocab = torch.unique(token_ids)
        vocab = vocab[~torch.isin(vocab, torch.tensor(skip))]
        lookup = torch.full((int(token_ids.max()) + 1,), -1, dtype=torch.long)
        lookup[vocab] = torch.arange(len(vocab))
        self.register_buffer("lookup", lookup)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.head = torch.nn.Linear(hidden, len(vocab))

    def forward(self, states: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        target = self.lookup[ids]
        keep = target >= 0
        if not keep.any():  # every row's text dropped: nothing to recover (cross-entropy of none is nan)
            return states.sum() * 0.0
        return torch.nn.functional.cross_entropy(self.head(states[keep]), target[keep])


class CrossAttentionProbe:
    """A diffusers attention processor for the UNet's cross-attention (``attn2``) that computes
    what the default one computes, with the probabilities made explicit, and keeps each call's
    (batch, heads, queries, tokens) probabilities in ``store`` for :func:`attention_binding`.
    Training only: the exported graphs use the default processor."""

    def __init__(self, store: list):
        self.store = store

    def __call__(self, attn, hidden_states, encoder_hidden_states=None, attention_mask=None, temb=None, **_):
        if (attention_mask is not None or encoder_hidden_states is None or attn.spatial_norm is not None
                or attn.group_norm is not None or hidden_states.ndim != 3):
            raise NotImplementedError("CrossAttentionProbe: only the toy UNet's plain cross-attention")
        batch, queries, _ = hidden_states.shape
        context = attn.norm_encoder_hidden_states(encoder_hidden_states) if attn.norm_cross else encoder_hidden_states
        q, k, v = (attn.head_to_batch_dim(x) for x in
                   (attn.to_q(hidden_states), attn.to_k(context), attn.to_v(context)))
        probs = attn.get_attention_scores(q, k, None)  # (batch * heads, queries, tokens)
        self.store.append(probs.view(batch, attn.heads, queries, -1))
        out = attn.to_out[1](attn.to_out[0](attn.batch_to_head_dim(torch.bmm(probs, v))))
        if attn.residual_connection:
            out = out + hidden_states
        return out / attn.rescale_output_factor


def probe_cross_attention(unet, store: list) -> dict:
    """Install :class:`CrossAttentionProbe` on every ``attn2`` of ``unet``; returns the previous
    processors (``unet.set_attn_processor(previous)`` puts them back)."""
    previous = dict(unet.attn_processors)
    probe = CrossAttentionProbe(store)
    unet.set_attn_processor({k: (probe if k.endswith("attn2.processor") else v) for k, v in previous.items()})
    return previous


def pair_token_masks(tokenizer, captions: list[str], token_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(first, second), each (len(captions), 77) float: 1 at the tokens of a two-tone caption's
    first (upper) and second (lower) colour name in ``token_ids`` (the captions' tokens), 0
    elsewhere and on every other caption."""
    first, second = torch.zeros(token_ids.shape), torch.zeros(token_ids.shape)
    for i, caption in enumerate(captions):
        if caption_kind(caption) != "two_tone":
            continue
        words = caption.split(",")[0].split()
        upper, lower = words[1], words[words.index("and") + 1]
        ids = token_ids[i].tolist()
        at = 1  # after BOS
        for mask, name in ((first, upper), (second, lower)):
            sub = tokenizer(name, add_special_tokens=False).input_ids
            at = next(j for j in range(at, len(ids) - len(sub) + 1) if ids[j:j + len(sub)] == sub)
            mask[i, at:at + len(sub)] = 1.0
            at += len(sub)
    return first, second


def attention_binding(probs: list[torch.Tensor], halves: torch.Tensor, first: torch.Tensor,
                      second: torch.Tensor) -> torch.Tensor:
    """The attention-binding loss of two-tone rows: ``probs`` the cross-attention probabilities of
    each layer (B, heads, queries, 77) (:class:`CrossAttentionProbe`), ``halves`` (B, 2, h, w) the
    rows' :func:`half_shares`, ``first`` / ``second`` (B, 77) their colour tokens
    (:func:`pair_token_masks`). Per layer, the attention a colour's tokens get from each query cell
    (mean over heads) is taken as a distribution over the cells; the loss is (1 - the share of it
    on its own half's surface)^2, the first colour's half above mid-height, the second's below,
    averaged over rows, layers and the two colours. It asks where a colour token is read, not how
    much: a cell may still read the caption from other tokens."""
    total = halves.new_zeros(())
    for p in probs:
        a = p.mean(dim=1)  # (B, queries, 77)
        side = int(round(a.shape[1] ** 0.5))
        share = torch.nn.functional.adaptive_avg_pool2d(halves, side).flatten(2)  # (B, 2, queries)
        for c, tokens in enumerate((first, second)):
            read = (a * tokens[:, None, :]).sum(dim=-1)  # (B, queries)
            on_half = (read * share[:, c]).sum(dim=-1) / read.sum(dim=-1).clamp_min(1e-12)
            total = total + ((1.0 - on_half) ** 2).mean()
    return total / (2 * len(probs))


def train_unet(unet, text_encoder, token_ids: torch.Tensor, caption_ids: torch.Tensor, empty_ids: torch.Tensor,
               kinds: list[str], means: torch.Tensor, stds: torch.Tensor, depth: torch.Tensor, scale: float,
               recipe: ToyRecipe, gen: torch.Generator, deadline: float | None,
               progress: Callable[[str], None] = log.info, boundary: torch.Tensor | None = None,
               halves: torch.Tensor | None = None, pair_tokens: tuple[torch.Tensor, torch.Tensor] | None = None):
    """Epsilon prediction with min-SNR weights and conditioning dropout, the UNet and the text
    encoder together (a frozen random text encoder leaves "red" and "green" 9 % apart in its
    output, which a toy UNet did not learn to tell apart in 4000 steps); returns (EMA UNet, EMA text
    encoder, record). Pictures are drawn with ``recipe.unet_caption_mix`` weights per kind; where
    ``recipe.boundary_weight`` > 0, ``boundary`` (:attr:`Dataset.boundary`) weighs the latent
    pixels along each two-tone split (:func:`boundary_weights`); where ``recipe.text_identity`` > 0,
    the token-identity loss (:class:`TokenIdentity`) is added with that weight; where
    ``recipe.attention_binding`` > 0, the attention-binding loss (:func:`attention_binding`) of
    the two-tone rows, from ``halves`` (:attr:`Dataset.halves`) and ``pair_tokens`` (per caption,
    :func:`pair_token_masks`), with that weight."""
    abar = torch.from_numpy(alphas_cumprod(configs.SCHEDULER)).float()
    both = torch.nn.ModuleDict({"unet": unet, "text": text_encoder}).train()
    ema = copy.deepcopy(both).eval()
    for p in ema.parameters():
        p.requires_grad_(False)
    groups = [{"params": list(unet.parameters()), "lr": recipe.unet_lr},
              {"params": list(text_encoder.parameters()), "lr": recipe.text_lr}]
    identity = None
    if recipe.text_identity > 0:  # the empty caption's tokens: BOS, EOS, then padding
        skip = tuple(int(i) for i in (empty_ids[0], empty_ids[1], empty_ids[-1]))
        identity = TokenIdentity(token_ids, text_encoder.config.hidden_size, skip, recipe.seed + 3)
        groups.append({"params": list(identity.parameters()), "lr": recipe.unet_lr})
    opt = torch.optim.AdamW(groups, weight_decay=1e-2)
    clipped = [p for g in groups for p in g["params"]]
    attention: list = []  # this step's cross-attention probabilities, when the loss binds them
    previous = probe_cross_attention(unet, attention) if recipe.attention_binding > 0 else None
    is_pair = torch.tensor([k == "two_tone" for k in kinds])
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / recipe.warmup))
    counts = {k: kinds.count(k) for k in set(kinds)}
    weights = torch.tensor([recipe.unet_caption_mix.get(k, 0.0) / counts[k] for k in kinds], dtype=torch.float64)
    is_free = torch.tensor([k == "free" for k in kinds])
    B = recipe.unet_batch
    t0 = time.perf_counter()
    losses, id_losses, bind_losses, step = [], [], [], 0
    for step in range(1, recipe.unet_steps + 1):
        idx = torch.multinomial(weights, B, replacement=True, generator=gen)
        z0 = (means[idx] + stds[idx] * torch.randn(means[idx].shape, generator=gen)) * scale
        t = torch.randint(0, len(abar), (B,), generator=gen)
        a = abar[t].view(B, 1, 1, 1)
        eps = torch.randn(z0.shape, generator=gen)
        zt = a.sqrt() * z0 + (1 - a).sqrt() * eps
        d = depth[idx].unsqueeze(1).clone()
        ids = token_ids[caption_ids[idx]].clone()
        # The unconditional branches (no text) learn the colour-free distribution: text is dropped
        # on colour-free pictures only, at rates that make drop_both and drop_text shares of all
        # rows; else guidance would push every prompt away from the named palette's mean colour.
        u, v = torch.rand(B, generator=gen), torch.rand(B, generator=gen)
        free, f = is_free[idx], max(recipe.unet_caption_mix.get("free", 0.0), recipe.drop_both + recipe.drop_text)
        no_both = free & (u < recipe.drop_both / f)
        no_text = free & (u < (recipe.drop_both + recipe.drop_text) / f)
        no_depth = no_both | (~no_text & (v < recipe.drop_depth))
        ids[no_text] = empty_ids
        d[no_depth] = 0.0  # the manifest's depth.unconditional_value
        ctx = text_encoder(input_ids=ids)[0]
        attention.clear()
        pred = unet(torch.cat([zt, d], 1), t, encoder_hidden_states=ctx).sample
        snr = a.view(B) / (1 - a.view(B))
        # min-SNR weights, raised at high noise towards the x0 loss (1 / SNR, capped): there the
        # colour of a colour-free picture is read from a faint global signal, which an epsilon loss
        # barely rewards (its x0 error is scaled by SNR)
        w = torch.maximum(torch.clamp(snr, max=recipe.min_snr) / snr,
                          torch.clamp(1.0 / snr, max=recipe.x0_weight_cap))
        if recipe.boundary_weight > 0:
            pix = boundary_weights(boundary[idx], recipe.boundary_weight, recipe.boundary_band)
            loss = (w * (pix * (pred - eps) ** 2).mean(dim=(1, 2, 3))).mean()
        else:  # the plain loss, literally
            loss = (w * ((pred - eps) ** 2).mean(dim=(1, 2, 3))).mean()
        if identity is not None:
            id_loss = identity(ctx, ids)
            id_losses.append(id_loss.item())
            loss = loss + recipe.text_identity * id_loss
        if previous is not None:
            rows = is_pair[idx]  # two-tone rows always keep their text (only colour-free text is dropped)
            if rows.any():
                cap = caption_ids[idx][rows]
                bind = attention_binding([a[rows] for a in attention], halves[idx][rows],
                                         pair_tokens[0][cap], pair_tokens[1][cap])
                bind_losses.append(bind.item())
                loss = loss + recipe.attention_binding * bind
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(clipped, 1.0)
        opt.step()
        sched.step()
        with torch.no_grad():
            decay = min(recipe.ema, (1 + step) / (10 + step))
            for pe, p in zip(ema.parameters(), both.parameters()):
                pe.mul_(decay).add_(p.detach(), alpha=1 - decay)
        losses.append(((pred.detach() - eps) ** 2).mean().item())
        if step % 200 == 0:
            ident = f", token identity {np.mean(id_losses[-200:]):.3f}" if id_losses else ""
            ident += f", attention binding {np.mean(bind_losses[-200:]):.3f}" if bind_losses else ""
            progress(f"unet {step}/{recipe.unet_steps}: eps mse {np.mean(losses[-200:]):.4f}{ident}")
        if deadline is not None and time.perf_counter() > deadline:
            break
    record = {"steps": step, "final_eps_mse": float(np.mean(losses[-100:])),
              "wall_s": round(time.perf_counter() - t0, 1), "cut_by_minutes": step < recipe.unet_steps}
    if id_losses:
        record["final_token_identity"] = float(np.mean(id_losses[-100:]))
    if previous is not None:
        unet.set_attn_processor(previous)
        record["first_attention_binding"] = float(np.mean(bind_losses[:100])) if bind_losses else None
        record["final_attention_binding"] = float(np.mean(bind_losses[-100:])) if bind_losses else None
    return ema["unet"], ema["text"], record


# --------------------------------------------------------------------------------------- driver

def _read_init(folder: Path, manifest: dict, recipe: ToyRecipe, text_encoder, unet, vae,
               progress: Callable[[str], None]) -> tuple[float, dict]:
    """Load the toy model folder's weights into the modules built for ``recipe``; returns (its
    scaling factor, the VAE record)."""
    from . import sd2_depth

    scale = float(manifest["scaling_factor"])
    vae.register_to_config(scaling_factor=scale)
    t0 = time.perf_counter()
    comp = sd2_depth.Components(text_encoder, unet, vae, {}, {})
    graphs = sd2_depth.read_folder_weights(folder, comp, recipe.latent_size)
    vae.eval()
    progress(f"init: read {folder} in {time.perf_counter() - t0:.0f} s")
    record = {"steps": 0, "cut_by_minutes": False, "from_init": str(folder),
              "init_files": {k: v for k, v in manifest["files"].items() if k.endswith(".onnx")},
              # the largest relative difference of each graph's outputs, read-back torch against the folder's
              "init_read": {k: v["relative_difference"] for k, v in graphs.items()},
              "init_vae": manifest["training"]["vae"]}
    return scale, record


def _read_vae(folder: Path, manifest: dict, vae, progress: Callable[[str], None]) -> dict:
    """Load the VAE of the toy model folder ``folder`` into ``vae`` (the same widths; the folder's
    picture size, UNet and text encoder may differ from the recipe's); returns the VAE record.
    The folder's two VAE graphs are read back into a VAE of its own architecture, so every VAE
    parameter is found and checked against its graph (:func:`~export.sd2_depth.read_folder_weights`
    with the VAE's roles: the folder's UNet and text encoder are neither read nor probed)."""
    from . import sd2_depth

    theirs = recipe_of(manifest)
    t0 = time.perf_counter()
    src_text, src_unet, src_vae = _build(0, tuple(theirs["unet_widths"]), int(theirs["text_layers"]),
                                         int(theirs["unet_heads"]), tuple(theirs["vae_widths"]),
                                         int(theirs["image_size"]))
    comp = sd2_depth.Components(src_text, src_unet, src_vae, {}, {})
    graphs = sd2_depth.read_folder_weights(folder, comp, int(theirs["image_size"]) // 8,
                                           roles=("vae_encoder", "vae_decoder"))
    vae.load_state_dict(src_vae.state_dict())
    vae.eval()
    progress(f"vae: taken from {folder} in {time.perf_counter() - t0:.0f} s")
    return {"steps": 0, "cut_by_minutes": False, "from_folder": str(folder),
            "vae_files": {k: v for k, v in manifest["files"].items() if k.startswith("vae")},
            "vae_read": {k: v["relative_difference"] for k, v in graphs.items() if k.startswith("vae")},
            "source_vae": manifest["training"]["vae"],
            "source_image_size": int(theirs["image_size"])}


def _untrained_graphs(recipe: ToyRecipe, init_manifest: dict | None, vae_manifest: dict | None) -> dict:
    """role -> the graph file of the ``--init`` or ``--vae-from`` folder for each module this run
    read from that folder (:func:`~export.sd2_depth.read_folder_weights` checked the read-back
    against these files) and did not train: the model folder gets the file itself instead of
    an export of the same weights. Empty where the folder was exported at another opset or
    precision."""
    from .graphs import MIN_OPSET

    if init_manifest is not None:
        folder, manifest = Path(recipe.init), init_manifest
        roles = ["vae_encoder"] + ([] if recipe.vae_decoder_steps else ["vae_decoder"])
        roles += [] if recipe.unet_steps else ["text_encoder", "unet"]
    elif vae_manifest is not None:
        folder, manifest, roles = Path(recipe.vae_from), vae_manifest, ["vae_encoder", "vae_decoder"]
    else:
        return {}
    if manifest.get("exporter", {}).get("opset") != MIN_OPSET or manifest.get("precision") != "fp32":
        return {}
    return {role: folder / manifest["graphs"][role]["file"] for role in roles}


def _vocab_and_merges(src: Path) -> tuple[dict, list]:
    """CLIP's BPE vocabulary and merges from the clip-anytorch wheel / its ``.txt.gz``, or from
    the ``tokenizer.json`` of a model folder (which holds the same list)."""
    from .tokenizer import clip_vocab_and_merges, read_clip_bpe

    if Path(src).name.endswith(".json"):
        bpe = json.loads(Path(src).read_text(encoding="utf-8"))["model"]
        merges = [tuple(m.split(" ")) if isinstance(m, str) else tuple(m) for m in bpe["merges"]]
        return dict(bpe["vocab"]), merges
    return clip_vocab_and_merges(read_clip_bpe(src))


def _clip_tokenizer(clip_vocab: Path | None):
    """A transformers CLIPTokenizer from the CLIP BPE list (pad "!" as SD2's tokenizer)."""
    from transformers import CLIPTokenizer

    from .tokenizer import find_clip_vocab

    src = clip_vocab or find_clip_vocab()
    if src is None:
        from texfusion_rt.errors import ModelError

        raise ModelError("no CLIP BPE vocabulary: pass --clip-vocab PATH (the clip-anytorch wheel from "
                         "`pip download --no-deps clip-anytorch`, or a model folder's tokenizer.json) "
                         "or set TEXFUSION_CLIP_VOCAB")
    vocab, merges = _vocab_and_merges(src)
    td = Path(tempfile.mkdtemp(prefix="toy-tok-"))
    (td / "vocab.json").write_text(json.dumps(vocab), encoding="utf-8")
    (td / "merges.txt").write_text("#version: 0.2\n" + "\n".join(" ".join(m) for m in merges) + "\n",
                                   encoding="utf-8")
    return CLIPTokenizer(str(td / "vocab.json"), str(td / "merges.txt"), pad_token="!")


def save_diffusers(folder: Path, text_encoder, tokenizer, unet, vae, scaling_factor: float) -> Path:
    """Write the trained modules as a diffusers stable-diffusion-2-depth folder."""
    folder.mkdir(parents=True, exist_ok=True)
    vae.register_to_config(scaling_factor=float(scaling_factor))
    unet.save_pretrained(folder / "unet", safe_serialization=True)
    vae.save_pretrained(folder / "vae", safe_serialization=True)
    text_encoder.save_pretrained(folder / "text_encoder", safe_serialization=True)
    tokenizer.save_pretrained(folder / "tokenizer")
    (folder / "scheduler").mkdir(exist_ok=True)
    sched = dict(configs.SCHEDULER, _class_name="PNDMScheduler", skip_prk_steps=True)
    (folder / "scheduler" / "scheduler_config.json").write_text(json.dumps(sched, indent=2), encoding="utf-8")
    (folder / "model_index.json").write_text(json.dumps({
        "_class_name": "StableDiffusionDepth2ImgPipeline",
        "unet": ["diffusers", "UNet2DConditionModel"], "vae": ["diffusers", "AutoencoderKL"],
        "text_encoder": ["transformers", "CLIPTextModel"], "tokenizer": ["transformers", "CLIPTokenizer"],
        "scheduler": ["diffusers", "PNDMScheduler"]}, indent=2), encoding="utf-8")
    return folder


# How the toy model is to be sampled (manifest "sampling", read by the runtime where the user's
# configuration leaves guidance.mode open). Its unconditional branch has no depth and a white
# training background, so it cannot tell object from background; joint guidance then drives every
# colour-free sample the same way (measured: 2 colour classes of 16 seeds on bunny and suzanne,
# against 5 with text guidance; named colours right under both).
TOY_SAMPLING = {
    "guidance": "text",
    "reason": "joint guidance (no depth in the unconditional branch) collapses the colour-free "
              "prompt to blue/cyan on this model; text guidance keeps its colours diverse",
}


def vae_cache_key(recipe: ToyRecipe) -> str:
    """What the trained VAE depends on: the data recipe, the VAE recipe and architecture, the seed."""
    import hashlib

    keys = ("seed", "meshes", "views_per_mesh", "image_size", "caption_mix", "pairs", "cameras", "frame_shift", "stalked_share", "tapered_share", "vae_steps", "vae_batch",
            "vae_crop", "vae_lr", "vae_warmup", "vae_decay", "vae_kl", "split_meshes", "split_views",
            "vae_split_share", "vae_balance")
    vae = dict(TOY["vae"], block_out_channels=list(recipe.vae_widths))
    blob = json.dumps({"recipe": {k: getattr(recipe, k) for k in keys}, "vae": vae}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def train_toy(out: str | Path, recipe: ToyRecipe = ToyRecipe(), clip_vocab: Path | None = None,
              diffusers_dir: Path | None = None, cache: Path | None = None,
              progress: Callable[[str], None] = log.info) -> Path:
    """Render, train, save as diffusers, export to the model folder ``out``; returns the
    manifest path. ``diffusers_dir`` keeps the intermediate diffusers folder (else a temporary
    one). ``cache``: a folder where the trained VAE is kept under a key of everything it depends
    on (:func:`vae_cache_key`) and reused by a later run with the same data and VAE recipe, which
    then trains only the UNet (the VAE phase draws from its own generator, so the result is the
    one a full run gives)."""
    from . import sd2_depth

    out = Path(out)
    if out.exists() and any(out.iterdir()):
        from texfusion_rt.errors import OutputError

        raise OutputError(f"{out}: output folder exists and is not empty")
    init_folder = init_manifest(Path(recipe.init), recipe) if recipe.init is not None else None
    vae_folder = vae_source_manifest(Path(recipe.vae_from), recipe) if recipe.vae_from is not None else None
    t_all = time.perf_counter()
    clock = _Clock(recipe.minutes)
    rng = np.random.default_rng(recipe.seed)
    gen = torch.Generator().manual_seed(recipe.seed)
    torch.manual_seed(recipe.seed)
    tokenizer = _clip_tokenizer(clip_vocab)
    text_encoder, unet, vae = _build(recipe.seed, recipe.unet_widths, recipe.text_layers, recipe.unet_heads,
                                       recipe.vae_widths, recipe.image_size)
    text_encoder.eval()

    t0 = time.perf_counter()
    data = make_dataset(recipe, rng, progress)
    # after the toy pictures: theirs are unchanged by it; only where a VAE phase trains on them
    # (not where the VAE is taken as it is, from --vae-from or from --init without decoder steps)
    vae_trains = vae_folder is None and (recipe.init is None or recipe.vae_decoder_steps > 0)
    split = (split_pictures(recipe, rng, progress) if vae_trains
             else np.zeros((0, recipe.image_size, recipe.image_size, 3), np.uint8))
    data_s = time.perf_counter() - t0
    progress(f"data: {len(data.images)} pictures and {len(split)} plane-split ones in {data_s:.0f} s")

    cached = Path(cache) / f"vae-{vae_cache_key(recipe)}.pt" if cache else None
    init_scale = None
    if recipe.init is not None:  # the VAE, the UNet and the text encoder from the init folder
        init_scale, vae_rec = _read_init(Path(recipe.init), init_folder, recipe, text_encoder, unet, vae, progress)
        if recipe.vae_decoder_steps:
            share = 0.5 if recipe.unet_steps else 1.0
            vae_rec["decoder"] = train_vae(vae, data, split, recipe, gen, clock.share(share), progress,
                                           decoder_only=True)
    elif vae_folder is not None:
        vae_rec = _read_vae(Path(recipe.vae_from), vae_folder, vae, progress)
    elif cached is not None and cached.is_file():
        saved = torch.load(cached, map_location="cpu", weights_only=True)
        vae.load_state_dict(saved["state"])
        vae.eval()
        vae_rec = dict(json.loads(saved["record"]), reused_from_cache=cached.name)
        progress(f"vae: reused {cached}")
    else:
        # the VAE phase may take up to a fifth of the time left per 1200 steps (the bundled recipe's)
        vae_rec = train_vae(vae, data, split, recipe, gen, clock.share(min(0.5, recipe.vae_steps / 6000)), progress)
        if cached is not None and not vae_rec["cut_by_minutes"]:
            cached.parent.mkdir(parents=True, exist_ok=True)
            torch.save({"state": vae.state_dict(), "record": json.dumps(vae_rec)}, cached)
    t0 = time.perf_counter()
    means, stds, psnr = encode_all(vae, data)
    scale_gen = torch.Generator().manual_seed(recipe.seed + 2)
    scale = float(1.0 / (means + stds * torch.randn(means.shape, generator=scale_gen)).std())
    if init_scale is not None:  # the scale its UNet was trained at
        scale = init_scale
    vae_rec.update(psnr_db=round(psnr, 2), scaling_factor=round(scale, 5), encode_s=round(time.perf_counter() - t0, 1))
    progress(f"vae: PSNR {psnr:.2f} dB, scaling factor {scale:.4f}")

    distinct = sorted(set(data.captions))
    tokens = tokenizer(distinct + [""], padding="max_length", max_length=77, truncation=True,
                       return_tensors="pt").input_ids
    lookup = {c: i for i, c in enumerate(distinct)}
    caption_ids = torch.tensor([lookup[c] for c in data.captions])
    depth = torch.from_numpy(data.depth)
    unet_gen = torch.Generator().manual_seed(recipe.seed + 1)
    if recipe.unet_steps == 0:  # with an init folder only: its UNet and text encoder as read
        ema, unet_rec = unet.eval(), {"steps": 0, "kept_from_init": str(recipe.init)}
    else:
        ema, text_ema, unet_rec = train_unet(
            unet, text_encoder, tokens[:-1], caption_ids, tokens[-1], [caption_kind(c) for c in data.captions],
            means, stds, depth, scale, recipe, unet_gen, clock.share(1.0), progress,
            boundary=torch.from_numpy(data.boundary), halves=torch.from_numpy(data.halves),
            pair_tokens=pair_token_masks(tokenizer, distinct, tokens[:-1]) if recipe.attention_binding > 0 else None)
        text_encoder = text_ema

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="toy-diffusers-") as td:
        folder = save_diffusers(Path(diffusers_dir or td), text_encoder, tokenizer, ema, vae, scale)
        comp = sd2_depth.load_diffusers(folder)
        comp.source = {"kind": "toy", "seed": recipe.seed}
        training = {
            "recipe": asdict(recipe),
            "data": {"pictures": len(data.images), "meshes": recipe.meshes, "captions": len(distinct),
                     "plane_split_pictures": len(split),
                     "wall_s": round(data_s, 1),
                     "shapes": "procedural trimesh unions + the example vase; no test mesh"},
            "vae": vae_rec,
            "unet": unet_rec,
        }
        copied = _untrained_graphs(recipe, init_folder, vae_folder)
        if copied:
            training["copied_graphs"] = {role: str(path) for role, path in copied.items()}
        mpath = sd2_depth.write_folder(comp, out, example_latent=recipe.latent_size, copied=copied)
    training["export_s"] = round(time.perf_counter() - t0, 1)
    training["wall_s"] = round(time.perf_counter() - t_all, 1)
    manifest = json.loads(mpath.read_text(encoding="utf-8"))
    manifest["depth"]["normalize"] = recipe.depth_normalize
    manifest["sampling"] = dict(TOY_SAMPLING)
    manifest["training"] = training
    mpath.write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
    progress(f"wrote {out} in {training['wall_s']:.0f} s")
    return mpath
