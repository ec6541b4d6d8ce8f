"""Writes examples/vase.obj, the repository's own example mesh (no UVs: the run builds an atlas).

    python examples/make_example.py

A vase made with trimesh: a revolved profile (foot, belly, neck, lip) plus a torus handle, so the
object has a front (+x, the handle is at the back, -x) for the view-dependent prompts.
"""

from pathlib import Path

import numpy as np
import trimesh


def make_vase() -> trimesh.Trimesh:
    # profile (radius, height), bottom to top, revolved around +z then rotated to +y up
    z = np.linspace(0.0, 1.0, 24)
    r = 0.22 + 0.16 * np.sin(np.pi * z * 1.1) - 0.09 * z + 0.05 * np.exp(-((z - 0.95) / 0.04) ** 2)
    profile = np.column_stack([np.concatenate([[0.0], r, [0.0]]), np.concatenate([[0.0], z, [1.0]])])
    body = trimesh.creation.revolve(profile, sections=48)
    handle = trimesh.creation.torus(major_radius=0.17, minor_radius=0.035, major_sections=32, minor_sections=12)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    handle.apply_translation([-0.33, 0.0, 0.6])
    vase = trimesh.util.concatenate([body, handle])
    vase.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))  # z up -> y up
    return vase


if __name__ == "__main__":
    out = Path(__file__).resolve().parent / "vase.obj"
    make_vase().export(out)
    print(f"wrote {out}")
