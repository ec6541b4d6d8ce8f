"""Consistency instruments: how much decoded views disagree on the surface, and what colour a
baked texture is (DESIGN.md, "How we know it is right", item 6: a model that paints), numpy only.

This is where the paper's central claim, 3D consistency, is measured: SIMS
(:func:`~texfusion_rt.rounds.texfusion_rounds`) against the independent per-view baseline
(:func:`~texfusion_rt.rounds.independent_rounds`), with the toy model's named colours as ground
truth. Nothing here imports Embree: :func:`cross_view_disagreement` receives a
:class:`~texfusion_rt.raycast.RayCaster` of the mesh.

Colour. sRGB values are in [0, 1] (IEC 61966-2-1 transfer curve), converted to CIE XYZ with the
sRGB primaries and then to CIE L*a*b* relative to the D65 white of the same matrix (so sRGB white
is exactly L = 100, a = b = 0). Distances are CIE76 Delta E, the Euclidean distance in Lab
(about 2.3 is a just-noticeable difference; the eight named colours are 33 to 187 apart).
Chroma is ``sqrt(a^2 + b^2)``: 0 for greys, 38 (cyan) to 100 (blue) for the named colours.

Layouts: colours (..., 3) sRGB channel-last; images (N, H, W, 3); textures (S, S, 3) with
``seen`` (S, S) bool and texel positions (S, S, 3) in the normalized frame (+y up, the mesh
centred on its bounding box, so y = 0 is mid-height), as :class:`~texfusion_rt.pipeline.TexturedAsset`
carries them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence, Union

import numpy as np

from .cameras import Camera
from .raycast import sample_surface

# The eight colours the toy model is trained with, sRGB in [0, 1] (plain dict, imported by the
# training side).
NAMED_COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (0.85, 0.10, 0.10),
    "orange": (0.95, 0.50, 0.05),
    "yellow": (0.95, 0.85, 0.10),
    "green": (0.10, 0.65, 0.15),
    "cyan": (0.10, 0.75, 0.85),
    "blue": (0.10, 0.20, 0.85),
    "purple": (0.50, 0.12, 0.65),
    "pink": (0.95, 0.45, 0.70),
}



def article(word: str) -> str:
    """The indefinite article of the toy model's captions: "an" before a vowel ("an orange vase")."""
    return "an" if word[0] in "aeiou" else "a"


# A texel within this Delta E of the texture's median colour counts as "the same colour".
SAME_COLOUR_DELTA_E = 25.0
# Below this Lab chroma a colour is grey-ish: uniform grey mud is one colour but not a colour.
COLOURFUL_CHROMA = 30.0

# linear sRGB -> CIE XYZ (D65), IEC 61966-2-1; its row sums are the D65 white (0.95047, 1, 1.08883)
_SRGB_TO_XYZ = np.array(
    [
        [0.4124564, 0.3575761, 0.1804375],
        [0.2126729, 0.7151522, 0.0721750],
        [0.0193339, 0.1191920, 0.9503041],
    ]
)
_XYZ_TO_SRGB = np.linalg.inv(_SRGB_TO_XYZ)
_WHITE = _SRGB_TO_XYZ.sum(axis=1)
_DELTA = 6.0 / 29.0

Colour = Union[str, Sequence[float], np.ndarray]


# ------------------------------------------------------------------------------------- colour


def srgb_to_linear(rgb: np.ndarray) -> np.ndarray:
    """sRGB transfer curve decoded: (..., 3) in [0, 1] -> linear (..., 3) float64."""
    c = np.asarray(rgb, np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((np.maximum(c, 0.04045) + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(lin: np.ndarray) -> np.ndarray:
    """Linear (..., 3) -> sRGB (..., 3) float64, clipped to [0, 1]."""
    c = np.clip(np.asarray(lin, np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.maximum(c, 0.0031308) ** (1.0 / 2.4) - 0.055)


def srgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """sRGB (..., 3) in [0, 1] -> CIE L*a*b* (..., 3) float64 (D65; L in [0, 100]).

    ``f(t) = t^(1/3)`` above ``(6/29)^3``, else ``t / (3 (6/29)^2) + 4/29``;
    ``L = 116 f(Y/Yn) - 16``, ``a = 500 (f(X/Xn) - f(Y/Yn))``, ``b = 200 (f(Y/Yn) - f(Z/Zn))``.
    """
    xyz = srgb_to_linear(rgb) @ _SRGB_TO_XYZ.T / _WHITE
    f = np.where(xyz > _DELTA**3, np.cbrt(xyz), xyz / (3.0 * _DELTA**2) + 4.0 / 29.0)
    L = 116.0 * f[..., 1] - 16.0
    a = 500.0 * (f[..., 0] - f[..., 1])
    b = 200.0 * (f[..., 1] - f[..., 2])
    return np.stack([L, a, b], axis=-1)


def lab_to_srgb(lab: np.ndarray) -> np.ndarray:
    """CIE L*a*b* (..., 3) -> sRGB (..., 3) float64 in [0, 1] (out-of-gamut values clipped);
    the inverse of :func:`srgb_to_lab` inside the gamut."""
    lab = np.asarray(lab, np.float64)
    fy = (lab[..., 0] + 16.0) / 116.0
    f = np.stack([fy + lab[..., 1] / 500.0, fy, fy - lab[..., 2] / 200.0], axis=-1)
    xyz = np.where(f > _DELTA, f**3, 3.0 * _DELTA**2 * (f - 4.0 / 29.0)) * _WHITE
    return linear_to_srgb(xyz @ _XYZ_TO_SRGB.T)


def delta_e(lab1: np.ndarray, lab2: np.ndarray) -> np.ndarray:
    """CIE76 colour difference: Euclidean distance of Lab colours (..., 3) (broadcast) -> (...)."""
    d = np.asarray(lab1, np.float64) - np.asarray(lab2, np.float64)
    return np.sqrt(np.sum(d * d, axis=-1))


def chroma(lab: np.ndarray) -> np.ndarray:
    """Lab chroma ``sqrt(a^2 + b^2)``: (..., 3) -> (...)."""
    lab = np.asarray(lab, np.float64)
    return np.hypot(lab[..., 1], lab[..., 2])


_NAMES = list(NAMED_COLOURS)
_NAMED_LAB = srgb_to_lab(np.array([NAMED_COLOURS[n] for n in _NAMES]))


def _nearest_named_lab(lab: np.ndarray) -> str:
    return _NAMES[int(np.argmin(delta_e(_NAMED_LAB, np.asarray(lab, np.float64)[None])))]


def nearest_named(rgb: Sequence[float] | np.ndarray) -> str:
    """Name of the :data:`NAMED_COLOURS` entry nearest (Delta E) to one sRGB colour (3,)."""
    rgb = np.asarray(rgb, np.float64)
    if rgb.shape != (3,):
        raise ValueError(f"nearest_named takes one sRGB colour of shape (3,), got {rgb.shape}")
    return _nearest_named_lab(srgb_to_lab(rgb))


def _as_srgb(colour: Colour) -> np.ndarray:
    """(3,) float64 sRGB of a name in NAMED_COLOURS or of an sRGB triple."""
    if isinstance(colour, str):
        if colour not in NAMED_COLOURS:
            raise ValueError(f"unknown colour name {colour!r}; known: {', '.join(_NAMES)}")
        colour = NAMED_COLOURS[colour]
    rgb = np.asarray(colour, np.float64)
    if rgb.shape != (3,):
        raise ValueError(f"a colour is a name or an sRGB triple, got shape {rgb.shape}")
    return rgb


def _as_lab(colour: Colour) -> np.ndarray:
    """(3,) Lab of a name in NAMED_COLOURS or of an sRGB triple."""
    return srgb_to_lab(_as_srgb(colour))


# ------------------------------------------------------------------------- views on a surface


@dataclass(frozen=True, eq=False)
class Disagreement:
    """Output of :func:`cross_view_disagreement`.

    mean : mean per-point spread (Delta E) over the points used; NaN when there are none.
    points : number of surface points seen by at least ``min_views`` views.
    spread : (points,) float64, each point's mean Delta E of its views to their median.
    view_lab : (N, 3) float64, each view's mean Lab over the used points it sees (NaN for a view
        that sees none): a view painted another colour than the rest stands out here.
    views_per_point : mean number of views that see a used point.
    """

    mean: float
    points: int
    spread: np.ndarray
    view_lab: np.ndarray
    views_per_point: float


def cross_view_disagreement(
    views: np.ndarray,
    cameras: Sequence[Camera],
    caster,
    points: np.ndarray | None = None,
    n_points: int = 20000,
    rng: np.random.Generator | None = None,
    min_views: int = 2,
    pixel_tolerance: float = 2.0,
) -> Disagreement:
    """How much the decoded views disagree about the colour of the same surface point.

    views : (N, H, W, 3) sRGB in [0, 1], e.g. the decoded round-2 views (``TexturedAsset.views``).
    cameras : their N cameras (``TexturedAsset.cameras``).
    caster : a :class:`~texfusion_rt.raycast.RayCaster` of the mesh (its ``vertices``, ``faces``
        and ``visibility`` are used).
    points : (n, 3) surface points; None draws ``n_points`` area-uniform ones
        (:func:`~texfusion_rt.raycast.sample_surface`) from ``rng`` (None: ``default_rng(0)``), so
        a given rng state gives the same result.

    A view sees a point when the ray from its eye reaches the point unoccluded
    (``caster.visibility``), the point projects inside its image, and the nearest pixel
    (``camera.project(points, H, W)``) shows the surface within ``pixel_tolerance`` pixel
    footprints (``2 z tan(fov / 2) / H`` at the point's depth z) of the point (its center ray,
    ``caster.surface_points``): this drops points whose nearest pixel is background or another
    surface at a silhouette, and grazing views. The view's colour there is that pixel's. Per
    point seen by at least ``min_views`` views: median = per-channel median of their Lab
    colours, spread = mean Delta E of the views to that median. Views that agree by construction
    score about 0 (sampling error only); views painted red and blue on alternate cameras score
    far above 30.
    """
    views, pts, per_view = _view_samples(views, cameras, caster, points, n_points, rng, pixel_tolerance)
    N, n = len(views), len(pts)
    sees = np.zeros((N, n), bool)
    lab = np.full((N, n, 3), np.nan)
    for v, (k, r, c) in enumerate(per_view):
        sees[v, k] = True
        lab[v, k] = srgb_to_lab(views[v, r, c])
    count = sees.sum(axis=0)
    use = count >= max(int(min_views), 1)
    sub, sub_sees = lab[:, use], sees[:, use]  # (N, k, 3), (N, k)
    if not use.any():
        return Disagreement(mean=float("nan"), points=0, spread=np.zeros(0), view_lab=np.full((N, 3), np.nan),
                            views_per_point=0.0)
    median = np.nanmedian(sub, axis=0)  # (k, 3); every used point has >= 1 view, no empty slice
    dist = np.where(sub_sees, delta_e(np.nan_to_num(sub), median[None]), 0.0)  # (N, k)
    spread = dist.sum(axis=0) / count[use]
    per_view = sub_sees.sum(axis=1)  # (N,)
    lab_sum = np.where(sub_sees[..., None], np.nan_to_num(sub), 0.0).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        view_lab = np.where(per_view[:, None] > 0, lab_sum / per_view[:, None], np.nan)
    return Disagreement(mean=float(spread.mean()), points=int(use.sum()), spread=spread, view_lab=view_lab,
                        views_per_point=float(count[use].mean()))


def _view_samples(views, cameras: Sequence[Camera], caster, points, n_points: int, rng,
                  pixel_tolerance: float) -> tuple[np.ndarray, np.ndarray, list]:
    """(views, points, per camera (k, row, col)): the views checked against the cameras; the
    points given, or ``n_points`` area-uniform ones drawn from ``rng`` (None: ``default_rng(0)``);
    and per camera the indices of the points it sees and the pixels showing them (the visibility
    rule of :func:`cross_view_disagreement`)."""
    views = np.asarray(views)
    if views.ndim != 4 or views.shape[-1] != 3 or len(views) != len(cameras):
        raise ValueError(f"views must be (N, H, W, 3) for {len(cameras)} cameras, got shape {views.shape}")
    _, H, W, _ = views.shape
    if points is None:
        rng = np.random.default_rng(0) if rng is None else rng
        points, _ = sample_surface(caster.vertices, caster.faces, int(n_points), rng)
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    sees = np.asarray(caster.visibility(list(cameras), pts), bool)  # (N, n)
    per_view = []
    for v, cam in enumerate(cameras):
        pq, z = cam.project(pts, H, W)
        col = np.floor(pq[:, 0])
        row = np.floor(pq[:, 1])
        k = np.flatnonzero(sees[v] & (z > 0) & (col >= 0) & (col < W) & (row >= 0) & (row < H))
        r, c = row[k].astype(np.int64), col[k].astype(np.int64)
        pix_xyz, pix_hit = caster.surface_points(cam, (H, W))
        footprint = 2.0 * z[k] * cam.tan_half_fov / H
        near = pix_hit[r, c] & (np.linalg.norm(pix_xyz[r, c] - pts[k], axis=1) <= pixel_tolerance * footprint)
        per_view.append((k[near], r[near], c[near]))
    return views, pts, per_view


def two_tone_by_view(
    views: np.ndarray,
    cameras: Sequence[Camera],
    caster,
    first: Colour,
    second: Colour,
    points: np.ndarray | None = None,
    n_points: int = 20000,
    rng: np.random.Generator | None = None,
    mid: float = 0.0,
    pixel_tolerance: float = 2.0,
) -> list[TwoTone]:
    """The two-tone split (:func:`two_tone_split`) of each view on its own, over the surface
    points it sees, so a texture's shortfall can be traced to every view or to one of them.

    views, cameras, caster, points, n_points, rng, pixel_tolerance : as for
    :func:`cross_view_disagreement` (area-uniform points by default, seen by the same rule; a
    view's colour at a point is its nearest pixel's). first, second, mid : as for
    :func:`two_tone_split`. Returns one :class:`TwoTone` per view, in camera order (NaN shares
    for a half the view does not see).
    """
    views, pts, per_view = _view_samples(views, cameras, caster, points, n_points, rng, pixel_tolerance)
    return [two_tone_split(pts[k], views[v, r, c], first, second, mid=mid) for v, (k, r, c) in enumerate(per_view)]


def two_tone_view_vote(
    views: np.ndarray,
    cameras: Sequence[Camera],
    caster,
    first: Colour,
    second: Colour,
    points: np.ndarray | None = None,
    n_points: int = 20000,
    rng: np.random.Generator | None = None,
    mid: float = 0.0,
    pixel_tolerance: float = 2.0,
) -> TwoTone:
    """The two-tone split the views' majority paints, before any fusion: each surface point seen
    by at least one view goes to the colour more of those views are nearer (a tie counts for
    neither half, as in :func:`two_tone_split`). Beside the texture's own split it tells whether a
    shortfall is in the views (their majority falls short too) or in the colour field and the
    bake (the majority is right and the texture is not).

    Arguments as for :func:`two_tone_by_view`; shares are over the points some view sees."""
    views, pts, per_view = _view_samples(views, cameras, caster, points, n_points, rng, pixel_tolerance)
    lab_first, lab_second = _as_lab(first)[None], _as_lab(second)[None]
    score = np.zeros(len(pts), np.int64)  # views nearer first minus views nearer second
    seen = np.zeros(len(pts), bool)
    for v, (k, r, c) in enumerate(per_view):
        lab = srgb_to_lab(np.asarray(views[v, r, c], np.float64))
        d_first, d_second = delta_e(lab, lab_first), delta_e(lab, lab_second)
        score[k] += (d_first < d_second).astype(np.int64) - (d_second < d_first).astype(np.int64)
        seen[k] = True
    y = pts[:, 1]
    upper, lower = seen & (y > mid), seen & (y < mid)
    n_up, n_low = int(upper.sum()), int(lower.sum())
    return TwoTone(upper=float(np.mean(score[upper] > 0)) if n_up else float("nan"),
                   lower=float(np.mean(score[lower] < 0)) if n_low else float("nan"),
                   n_upper=n_up, n_lower=n_low)


# ------------------------------------------------------------------------ colour of a texture


@dataclass(frozen=True, eq=False)
class SingleColour:
    """Output of :func:`single_colour_fraction`.

    fraction : share of the seen texels within ``threshold`` Delta E of the median colour.
    chroma : Lab chroma of the median colour. median_lab : (3,) float64 per-channel median in Lab
    of the seen texels; median_rgb : (3,) float64 its sRGB. name : the nearest named colour.
    texels : number of seen texels.

    A colour-free prompt ("a toy") passes only with ``fraction`` high AND ``chroma >=``
    :data:`COLOURFUL_CHROMA` (30): uniform grey mud also has a high fraction, with low chroma,
    so both are reported.
    """

    fraction: float
    chroma: float
    median_rgb: np.ndarray
    median_lab: np.ndarray
    name: str
    texels: int


def single_colour_fraction(
    texture: np.ndarray, seen: np.ndarray, threshold: float = SAME_COLOUR_DELTA_E
) -> SingleColour:
    """Is the texture one colour? texture (S, S, 3) sRGB in [0, 1] (the baked texture), seen
    (S, S) bool (texels the views saw, ``TexturedAsset.seen``). Median colour = per-channel Lab
    median of the seen texels; fraction = share of seen texels within ``threshold`` (25) Delta E
    of it. See :class:`SingleColour` for how to read the result."""
    texture = np.asarray(texture)
    seen = np.asarray(seen, bool)
    if texture.shape[-1] != 3 or texture.shape[:-1] != seen.shape:
        raise ValueError(f"texture {texture.shape} and seen {seen.shape} must be (S, S, 3) and (S, S)")
    if not seen.any():
        raise ValueError("single_colour_fraction: no texel is seen")
    lab = srgb_to_lab(texture[seen])  # (k, 3)
    median = np.median(lab, axis=0)
    fraction = float(np.mean(delta_e(lab, median[None]) <= threshold))
    return SingleColour(fraction=fraction, chroma=float(chroma(median)), median_rgb=lab_to_srgb(median),
                        median_lab=median, name=_nearest_named_lab(median), texels=int(lab.shape[0]))


@dataclass(frozen=True)
class TwoTone:
    """Output of :func:`two_tone_split`.

    upper : share of the points above mid-height (y > mid) nearer (Delta E) to ``first`` than to
    ``second``; lower : share of the points below (y < mid) nearer to ``second``. Both near 1:
    the right way up; both near 0: upside down. n_upper, n_lower : points counted (NaN shares
    when 0). upper_colour, lower_colour (:func:`two_tone_split` only, else ""): the named colour
    nearest to each half's median (per-channel Lab), "" for a half without points; upper_chroma,
    lower_chroma: that median's Lab chroma (NaN without points; under :data:`COLOURFUL_CHROMA`
    the half is near grey or white, whatever colour is nearest). The shares say only which of the
    two colours a point is nearer; these say whether each half is the colour the prompt names at
    all (a pale pink over a cyan scores as red over blue in the shares, and as pink over cyan here;
    a near-white over a cyan scores as yellow over purple, and as an upper chroma near 10 here).
    cut, cut_fit (:func:`two_tone_split` only, else NaN): where the painted split sits. ``cut`` is
    the height, relative to ``mid``, of the horizontal cut that puts the most counted points on
    their colour's side (nearer ``first`` above it, the rest below); ``cut_fit`` is the share of
    points it puts there. A high fit with a cut away from 0 is a clean band at the wrong height
    (> 0: the second colour climbs above mid-height); a low fit is a mottled split, wherever it is.
    """

    upper: float
    lower: float
    n_upper: int
    n_lower: int
    upper_colour: str = ""
    lower_colour: str = ""
    upper_chroma: float = float("nan")
    lower_chroma: float = float("nan")
    cut: float = float("nan")
    cut_fit: float = float("nan")

    def halves_are(self, first: str, second: str) -> bool:
        """Is the upper half's median nearest to ``first`` and the lower half's to ``second``?"""
        return (self.upper_colour, self.lower_colour) == (first, second)

    def halves(self) -> str:
        """The halves' colours as the bench prints them: "pink C32/cyan C37"."""
        return "/".join(f"{name or '-'} C{chroma:.0f}" for name, chroma in
                        ((self.upper_colour, self.upper_chroma), (self.lower_colour, self.lower_chroma)))

    def band(self) -> str:
        """Where the split sits, as the bench prints it: "cut +0.09 (fit 0.97)"."""
        return f"cut {self.cut:+.2f} (fit {self.cut_fit:.2f})"


def best_cut(y: np.ndarray, above: np.ndarray) -> tuple[float, float]:
    """(height, share): the horizontal cut of heights ``y`` (n,) that puts the most points on
    their side, ``above`` (n,) bool saying which side each belongs to, and the share it puts
    there. Cuts run between consecutive distinct heights and beyond both ends; among equally
    good cuts, the one nearest 0. NaNs for no points."""
    y = np.asarray(y, np.float64)
    above = np.asarray(above, bool)
    if y.size == 0:
        return float("nan"), float("nan")
    order = np.argsort(y, kind="stable")
    ys, up = y[order], above[order]
    # wrong[k]: points on the wrong side of a cut below sorted point k (k = 0 .. n).
    below_up = np.concatenate([[0], np.cumsum(up)])
    above_down = np.concatenate([[0], np.cumsum((~up)[::-1])])[::-1]
    wrong = below_up + above_down
    # a cut can only fall between distinct heights
    valid = np.concatenate([[True], ys[1:] != ys[:-1], [True]])
    heights = np.concatenate([[ys[0] - 1e-6], (ys[1:] + ys[:-1]) / 2.0, [ys[-1] + 1e-6]])
    best = np.flatnonzero(valid & (wrong == wrong[valid].min()))
    pick = best[np.argmin(np.abs(heights[best]))]
    return float(heights[pick]), float(1.0 - wrong[pick] / ys.size)


def nearer_first(colours: np.ndarray, first: Colour, second: Colour) -> np.ndarray:
    """(...) bool: which sRGB colours (..., 3) are nearer (Lab Delta E) ``first`` than ``second``."""
    lab = srgb_to_lab(np.asarray(colours, np.float64))
    return delta_e(lab, _as_lab(first)[None]) < delta_e(lab, _as_lab(second)[None])


def two_tone_split(
    positions: np.ndarray,
    colours: np.ndarray,
    first: Colour,
    second: Colour,
    mask: np.ndarray | None = None,
    mid: float = 0.0,
) -> TwoTone:
    """Does "<first> top, <second> bottom" come out the right way up?

    positions : (..., 3) world positions (e.g. ``TexturedAsset.texel_xyz``) or (...) heights y.
    colours : (..., 3) sRGB in [0, 1] at those positions (e.g. ``TexturedAsset.texture``).
    first, second : a name in :data:`NAMED_COLOURS` or an sRGB triple.
    mask : (...) bool, the points to count (e.g. ``TexturedAsset.seen``); None counts all.
    mid : the height that splits top from bottom; 0 is mid-height of the normalized frame
        (the mesh is centred on its bounding box). Points exactly at ``mid`` are not counted.
    """
    colours = np.asarray(colours, np.float64)
    pos = np.asarray(positions, np.float64)
    if pos.shape == colours.shape:
        y = pos[..., 1]
    elif pos.shape == colours.shape[:-1]:
        y = pos
    else:
        raise ValueError(f"positions {pos.shape} must be (..., 3) or (...) for colours {colours.shape}")
    keep = np.ones(y.shape, bool) if mask is None else np.asarray(mask, bool)
    if keep.shape != y.shape:
        raise ValueError(f"mask {keep.shape} must match the points' shape {y.shape}")
    lab = srgb_to_lab(colours[keep])
    yk = y[keep]
    d_first, d_second = delta_e(lab, _as_lab(first)[None]), delta_e(lab, _as_lab(second)[None])
    up, down = yk > mid, yk < mid
    n_up, n_down = int(up.sum()), int(down.sum())
    upper = float((d_first[up] < d_second[up]).mean()) if n_up else float("nan")
    lower = float((d_second[down] < d_first[down]).mean()) if n_down else float("nan")
    up_median = np.median(lab[up], axis=0) if n_up else np.full(3, np.nan)
    down_median = np.median(lab[down], axis=0) if n_down else np.full(3, np.nan)
    cut, cut_fit = best_cut(yk - mid, d_first < d_second)
    return TwoTone(upper=upper, lower=lower, n_upper=n_up, n_lower=n_down,
                   upper_colour=_nearest_named_lab(up_median) if n_up else "",
                   lower_colour=_nearest_named_lab(down_median) if n_down else "",
                   upper_chroma=float(chroma(up_median)), lower_chroma=float(chroma(down_median)),
                   cut=cut, cut_fit=cut_fit)


def two_tone_views(
    caster,
    cameras: Sequence[Camera],
    size: int,
    first: Colour,
    second: Colour,
    mid: float = 0.0,
    supersample: int = 2,
    background: float = 1.0,
) -> np.ndarray:
    """The two-tone answer as each camera shows it: flat ``first`` where the surface lies above
    ``mid`` (world y), ``second`` below, grey level ``background`` where a ray misses the mesh.

    The toy model's two-tone training pictures are these, and decoded views replaced by them
    measure what the colour field and the bake (or a VAE round trip) lose of an exact split.
    caster : a :class:`~texfusion_rt.raycast.RayCaster` of the mesh. Each pixel is the mean of
    ``supersample`` x ``supersample`` sub-pixel rays. Returns (N, size, size, 3) float64 sRGB.
    """
    up, down = _as_srgb(first), _as_srgb(second)
    ss = int(supersample)
    if ss < 1 or size < 1:
        raise ValueError(f"two_tone_views: size {size} and supersample {supersample} must be >= 1")
    out = np.empty((len(cameras), size, size, 3), np.float64)
    for k, camera in enumerate(cameras):
        xyz, hit = caster.surface_points(camera, size * ss)
        colour = np.where(xyz[..., 1:2] > mid, up, down)
        out[k] = np.where(hit[..., None], colour, background).reshape(size, ss, size, ss, 3).mean(axis=(1, 3))
    return out
