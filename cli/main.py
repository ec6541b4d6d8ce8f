"""The ``texfusion-rt`` command: argument parsing, one line per error, exit statuses.

Each subcommand lives in its own module with ``register(subparsers)``; every one is imported to
build the parser (a module that fails to import fails the command, it is never dropped), and
each keeps onnxruntime and torch out of its imports, so ``texfusion-rt inspect`` loads neither. Any
:class:`~texfusion_rt.errors.TexFusionError` becomes one line on stderr and exit status 2.
SIGINT (Ctrl-C), SIGTERM and SIGHUP all raise in the main thread, so the same cleanup runs
(temporary files removed, the previous outputs kept), and exit with 128 + the signal number:
130, 143, 129, even where the signal's exception became another one on its way out. The
cleanup gets 60 s: past that, every thread's stack goes to stderr and the process exits 1 (a
stuck cleanup must not outlive the job that a scheduler asked to stop). Python warnings
(numpy's RuntimeWarnings, trimesh's) go to the debug log (-v).
``-v``/``-q`` are accepted before the subcommand and after it; ``--up -z`` (an axis value that
looks like an option) is read as ``--up=-z``.
"""

from __future__ import annotations

import argparse
import faulthandler
import importlib
import logging
import re
import signal
import sys

from texfusion_rt import __version__
from texfusion_rt.errors import TexFusionError
from texfusion_rt.interrupts import STOP_SIGNALS

DESCRIPTION = """\
Paint a texture onto a 3D mesh (OBJ, PLY, STL, OFF, GLB, glTF) from a text prompt with
TexFusion (Cao et al., ICCV 2023): Stable Diffusion 2 depth as ONNX graphs under onnxruntime,
no PyTorch. The result is a textured GLB and OBJ in the input's own coordinates, its texture,
previews and a JSON report."""
EPILOG = """\
example:
  texfusion-rt texture chair.glb -p "a red leather armchair" -o chair
  texfusion-rt batch jobs.tsv -o out --workers 2

texfusion-rt COMMAND --help shows a command's options. Bad input: one line on stderr, exit 2."""

# subcommand name -> module under texfusion_rt.cli that defines register(subparsers)
COMMANDS = {
    "inspect": "inspect_cmd",
    "texture": "texture_cmd",
    "batch": "batch_cmd",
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


# seconds the cleanup after a signal may take before the process dumps its stacks and exits
CLEANUP_LIMIT_S = 60
_received: list[int] = []  # the signal that stopped this run, once one has


def _on_signal(signum, frame) -> None:
    # the first signal wins: another one must not cut short the cleanup that this one starts
    for sig in STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    _received.append(signum)
    _arm_cleanup_watchdog()
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise Terminated(signum)


def _arm_cleanup_watchdog() -> None:
    """faulthandler's timer: a C thread, so arming it takes no lock that the interrupted code
    might hold; it writes to the process's stderr even where sys.stderr is replaced."""
    stream = sys.__stderr__
    try:
        if stream is not None:
            faulthandler.dump_traceback_later(CLEANUP_LIMIT_S, exit=True, file=stream)
    except (ValueError, OSError, AttributeError):  # no file descriptor behind stderr: no watchdog
        pass


def _stopped(signum: int) -> int:
    if signum == signal.SIGINT:
        sys.stderr.write("texfusion-rt: interrupted\n")
    else:
        sys.stderr.write(f"texfusion-rt: stopped by {signal.Signals(signum).name}\n")
    return 128 + signum


def _install_signal_handlers() -> dict:
    """Route SIGINT/SIGTERM/SIGHUP to :func:`_on_signal`; returns the old handlers (none when
    not on the main thread, where Python cannot set handlers)."""
    try:
        return {sig: signal.signal(sig, _on_signal) for sig in STOP_SIGNALS}
    except ValueError:
        return {}


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, as argparse does, no usage dump
        sys.stderr.write(f"texfusion-rt: error: {message}\n")
        raise SystemExit(2)


_VERBOSITY = {"verbose": (("-v", "--verbose"), "debug logging"),
              "quiet": (("-q", "--quiet"), "no progress output, warnings and errors only")}


def _verbosity_everywhere(parser: argparse.ArgumentParser) -> None:
    """Accept ``-v``/``-q`` in every subcommand (at any depth) as well as before it.

    A subcommand's own flag gets the default SUPPRESS, so that leaving it out there keeps what
    was given before the subcommand (argparse copies a subparser's defaults over the top level's).
    """
    for action in parser._actions:
        if not isinstance(action, argparse._SubParsersAction):
            continue
        for sub in dict.fromkeys(action.choices.values()):  # aliases map to the same parser
            for dest, (flags, help_) in _VERBOSITY.items():
                own = [a for a in sub._actions if a.dest == dest]
                if own:
                    for a in own:
                        a.default = argparse.SUPPRESS
                else:
                    free = [f for f in flags if f not in sub._option_string_actions]
                    if free:
                        sub.add_argument(*free, dest=dest, action="store_true", default=argparse.SUPPRESS,
                                         help=help_)
            _verbosity_everywhere(sub)


# options whose values are input axes; "-z" after one of them is its value, not an option
_AXIS_OPTIONS = ("--up", "--front")
_NEGATIVE_AXIS = re.compile(r"-[xyzXYZ]")


def join_axis_values(argv: list[str]) -> list[str]:
    """``--up -z`` -> ``--up=-z`` (argparse would take ``-z`` for an option and report "expected
    one argument"); nothing after a ``--`` is touched."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        tok = argv[i]
        if tok == "--":
            out += argv[i:]
            break
        if tok in _AXIS_OPTIONS and i + 1 < len(argv) and _NEGATIVE_AXIS.fullmatch(argv[i + 1]):
            out.append(f"{tok}={argv[i + 1]}")
            i += 2
            continue
        out.append(tok)
        i += 1
    return out


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="texfusion-rt", description=DESCRIPTION, epilog=EPILOG,
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"texfusion-rt {__version__}")
    for dest, (flags, help_) in _VERBOSITY.items():
        parser.add_argument(*flags, dest=dest, action="store_true", help=help_)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for module in COMMANDS.values():
        importlib.import_module(f"texfusion_rt.cli.{module}").register(sub)
    _verbosity_everywhere(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(join_axis_values(sys.argv[1:] if argv is None else list(argv)))
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO,
        format="texfusion-rt: %(message)s",
        stream=sys.stderr,
    )
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    logging.captureWarnings(True)
    logging.getLogger("py.warnings").setLevel(logging.DEBUG if args.verbose else logging.ERROR)
    _received.clear()
    old_handlers = _install_signal_handlers()
    try:
        return int(args.func(args) or 0)
    except BaseException as exc:
        if _received:  # stopped by a signal, whatever its exception became on the way out
            if not isinstance(exc, KeyboardInterrupt):
                logging.getLogger(__name__).debug("the signal's exception came out as %r", exc)
            return _stopped(_received[0])
        if isinstance(exc, TexFusionError):
            sys.stderr.write(f"texfusion-rt: error: {exc}\n")
            return 2
        if isinstance(exc, KeyboardInterrupt):  # raised by Python's own handler (handlers not ours)
            return _stopped(signal.SIGINT)
        raise
    finally:
        if _received:
            faulthandler.cancel_dump_traceback_later()
        for sig, handler in old_handlers.items():
            if handler is not None:
                signal.signal(sig, handler)
        logging.captureWarnings(False)
        logging.getLogger("py.warnings").setLevel(logging.NOTSET)


if __name__ == "__main__":
    raise SystemExit(main())
