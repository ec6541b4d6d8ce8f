"""Entry point of the ``texfusion-rt`` command.

Each subcommand lives in its own module with ``register(subparsers)``; the module is imported only
when needed so that ``texfusion-rt inspect`` never loads onnxruntime or torch. Any
:class:`~texfusion_rt.errors.TexFusionError` becomes one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from texfusion_rt.errors import TexFusionError

# subcommand name -> module under texfusion_rt.cli that defines register(subparsers)
COMMANDS = {
    "inspect": "inspect_cmd",
    "texture": "texture_cmd",
    "preview": "preview_cmd",
    "model": "model_cmd",
    "doctor": "doctor_cmd",
    "export": "export_cmd",
}


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, as argparse does, no usage dump
        sys.stderr.write(f"texfusion-rt: error: {message}\n")
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="texfusion-rt", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, module in COMMANDS.items():
        try:
            mod = importlib.import_module(f"texfusion_rt.cli.{module}")
        except ModuleNotFoundError as exc:
            if exc.name == f"texfusion_rt.cli.{module}":
                continue  # subcommand not built yet in this checkout
            raise
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="texfusion-rt: %(message)s",
        stream=sys.stderr,
    )
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args.func(args) or 0)
    except TexFusionError as exc:
        sys.stderr.write(f"texfusion-rt: error: {exc}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("texfusion-rt: interrupted\n")
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
