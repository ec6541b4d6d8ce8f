"""``texfusion-rt preview TEXTURED_MESH -o PNG``: a turntable grid of any textured mesh."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from texfusion_rt.errors import ConfigError, OutputError
from texfusion_rt.mesh import input_files
from texfusion_rt.outputs import check_destination, refuse_inputs, write_texture
from texfusion_rt.preview import load_textured, render_turntable

log = logging.getLogger("texfusion_rt.preview")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "preview",
        help="render a textured mesh as a turntable grid (PNG)",
        description=(
            "Render any mesh file trimesh reads (GLB/glTF, OBJ+MTL, PLY, ...) from cameras circling it, "
            "with bilinear texture lookup, into one PNG grid."
        ),
    )
    p.add_argument("mesh", metavar="TEXTURED_MESH", help="mesh file to render")
    p.add_argument("-o", "--output", required=True, metavar="PNG", help="output image (.png)")
    p.add_argument("--views", type=int, default=8, help="number of turntable views (default 8)")
    p.add_argument("--size", type=int, default=256, help="pixels per view side (default 256)")
    p.add_argument("--elevation", type=float, default=20.0, help="camera elevation in degrees (default 20)")
    p.add_argument("--cols", type=int, default=None, help="views per grid row (default 4 for 8 views)")
    p.add_argument("--ssaa", type=int, default=2, help="rays per pixel side, box-filtered (default 2)")
    p.set_defaults(func=run)


def _check(args: argparse.Namespace) -> None:
    if not 1 <= args.views <= 64:
        raise ConfigError(f"--views {args.views}: expected 1..64")
    if not 16 <= args.size <= 2048:
        raise ConfigError(f"--size {args.size}: expected 16..2048 pixels")
    if not -89.0 <= args.elevation <= 89.0:
        raise ConfigError(f"--elevation {args.elevation}: expected -89..89 degrees")
    if args.cols is not None and not 1 <= args.cols <= args.views:
        raise ConfigError(f"--cols {args.cols}: expected 1..{args.views}")
    if not 1 <= args.ssaa <= 4:
        raise ConfigError(f"--ssaa {args.ssaa}: expected 1..4")
    if Path(args.output).suffix.lower() != ".png":
        raise OutputError(f"cannot write {args.output}: the preview is a PNG; use a .png file name")


def run(args: argparse.Namespace) -> int:
    _check(args)
    check_destination(args.output)
    refuse_inputs([args.output], input_files(args.mesh))
    parts = load_textured(args.mesh)
    grid = render_turntable(
        parts, n_views=args.views, size=args.size, elevation_deg=args.elevation, cols=args.cols, ssaa=args.ssaa
    )
    out = write_texture(args.output, grid, bits=8)
    log.info("wrote %s (%dx%d, %d views)", out, grid.shape[1], grid.shape[0], args.views)
    return 0
