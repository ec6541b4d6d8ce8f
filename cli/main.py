"""Entry point of the ``texfusion-rt`` command.

Each subcommand lives in its own module with ``register(subparsers)``; the module is imported only
when needed so that ``texfusion-rt inspect`` never loads onnxruntime or torch. Any
:class:`~texfusion_rt.errors.TexFusionError` becomes one line on stderr and exit status 2.
SIGINT (Ctrl-C), SIGTERM and SIGHUP all raise in the main thread, so the same cleanup runs
(temporary files removed, the previous outputs kept), and exit with 128 + the signal number:
130, 143, 129. Python warnings (numpy's RuntimeWarnings, trimesh's) go to the debug log (-v).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import signal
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


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP as an exception, so that everything Ctrl-C cleans up is cleaned up."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))


def _on_signal(signum, frame) -> None:
    # the first signal wins: another one must not cut short the cleanup that this one starts
    for sig in _SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise Terminated(signum)


def _install_signal_handlers() -> dict:
    """Route SIGINT/SIGTERM/SIGHUP to :func:`_on_signal`; returns the old handlers (none when
    not on the main thread, where Python cannot set handlers)."""
    try:
        return {sig: signal.signal(sig, _on_signal) for sig in _SIGNALS}
    except ValueError:
        return {}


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
    logging.captureWarnings(True)
    logging.getLogger("py.warnings").setLevel(logging.DEBUG if args.verbose else logging.ERROR)
    old_handlers = _install_signal_handlers()
    try:
        return int(args.func(args) or 0)
    except TexFusionError as exc:
        sys.stderr.write(f"texfusion-rt: error: {exc}\n")
        return 2
    except Terminated as exc:
        sys.stderr.write(f"texfusion-rt: stopped by {signal.Signals(exc.signum).name}\n")
        return 128 + exc.signum
    except KeyboardInterrupt:
        sys.stderr.write("texfusion-rt: interrupted\n")
        return 128 + signal.SIGINT
    finally:
        for sig, handler in old_handlers.items():
            if handler is not None:
                signal.signal(sig, handler)
        logging.captureWarnings(False)
        logging.getLogger("py.warnings").setLevel(logging.NOTSET)


if __name__ == "__main__":
    raise SystemExit(main())
