"""The ``ssgmt`` command line. Each command lives in its own module with a ``register(subparsers,
parent)`` function that adds its parser (with ``parent`` holding the shared ``--config`` option) and
sets ``func``; this file only collects them.

Errors a user can fix (bad config, bad arguments, a daemon that is not running) print one line naming
what was wrong and exit with status 2; nothing prints a traceback for them.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import sys

from ssgmt_rt.config import ConfigError, UserError  # UserError: re-exported for the command modules

# Modules that contribute commands, in the order they appear in --help.
COMMAND_MODULES = [
    "ssgmt_rt.cli.experiments",
    "ssgmt_rt.cli.design",
    "ssgmt_rt.cli.daemon",
    "ssgmt_rt.cli.keys",
    "ssgmt_rt.cli.calibrate",
    "ssgmt_rt.dashboard",
    "ssgmt_rt.cli.fleet",
    "ssgmt_rt.cli.opcua",
    "ssgmt_rt.cli.archive",
]


# -- argument types: a bad value is argparse's one-line usage error (exit 2), before any work ------


def number(lo: float | None = None, hi: float | None = None, *, integer: bool = False, lo_open: bool = False):
    """An argparse type: a finite number (an integer with ``integer``) within ``[lo, hi]``
    (``(lo, hi]`` with ``lo_open``)."""

    def parse(text: str):
        try:
            v = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected {'an integer' if integer else 'a number'}, got {text[:40]!r}"
            ) from None
        if not integer and not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be finite, got {text[:40]!r}")
        below = lo is not None and (v <= lo if lo_open else v < lo)
        if below or (hi is not None and v > hi):
            left = "(" if lo_open else "["
            raise argparse.ArgumentTypeError(
                f"must be in {left}{lo if lo is not None else '-inf'}, "
                f"{hi if hi is not None else 'inf'}], got {text[:40]}"
            )
        return v

    parse.__name__ = "integer" if integer else "number"
    return parse


def input_file(max_bytes: int):
    """An argparse type: an existing regular file of at most ``max_bytes`` (a FIFO, a device such
    as /dev/zero or a directory is refused at once, never opened)."""

    def parse(text: str) -> str:
        import stat

        try:
            st = os.stat(text)
        except FileNotFoundError:
            raise argparse.ArgumentTypeError(f"{text}: no such file") from None
        except OSError as exc:
            raise argparse.ArgumentTypeError(f"{text}: {exc.strerror or exc}") from None
        if not stat.S_ISREG(st.st_mode):
            kind = (
                "a directory"
                if stat.S_ISDIR(st.st_mode)
                else "a FIFO"
                if stat.S_ISFIFO(st.st_mode)
                else "a device"
                if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode)
                else "not a regular file"
            )
            raise argparse.ArgumentTypeError(f"{text}: is {kind}, not a regular file")
        if st.st_size > max_bytes:
            raise argparse.ArgumentTypeError(
                f"{text}: {st.st_size} bytes, above the limit of {max_bytes} bytes"
            )
        return text

    parse.__name__ = "file"
    return parse


def output_file(suffixes: tuple[str, ...] = ()):
    """An argparse type: a file that can be written: its folder exists and is writable, it is
    not a directory, and (with ``suffixes``) its name ends in one of them."""

    def parse(text: str) -> str:
        from pathlib import Path

        p = Path(text).expanduser()
        if suffixes and p.suffix not in suffixes:
            raise argparse.ArgumentTypeError(f"{text}: the file must end in {' or '.join(suffixes)}")
        if p.is_dir():
            raise argparse.ArgumentTypeError(f"{text}: is a directory")
        folder = p.parent
        if not folder.is_dir():
            raise argparse.ArgumentTypeError(f"{text}: no such directory: {folder}")
        if not os.access(folder, os.W_OK | os.X_OK):
            raise argparse.ArgumentTypeError(f"{text}: directory {folder} is not writable")
        return text

    parse.__name__ = "output file"
    return parse


# Which module provides each command, so that `ssgmt status` imports the daemon client alone and not
# scipy and the whole control core (≈ 1.5 s). tests/system/test_cli.py checks this table against what the
# modules register.
COMMANDS = {
    "characterize": "ssgmt_rt.cli.experiments",
    "design": "ssgmt_rt.cli.design",
    **{
        name: "ssgmt_rt.cli.daemon"
        for name in (
            "run",
            "status",
            "arm",
            "disarm",
            "reset",
            "setpoint",
            "track",
            "stop",
            "mode",
            "params",
            "save-models",
            "load-models",
            "telemetry",
            "plot",
            "demo",
        )
    },
    "simulate": "ssgmt_rt.cli.experiments",
    "compare": "ssgmt_rt.cli.experiments",
    "keys": "ssgmt_rt.cli.keys",
    "calibrate": "ssgmt_rt.cli.calibrate",
    "resolution": "ssgmt_rt.cli.experiments",
    "dashboard": "ssgmt_rt.dashboard",
    "fleet": "ssgmt_rt.cli.fleet",
    "opcua": "ssgmt_rt.cli.opcua",
    **{name: "ssgmt_rt.cli.archive" for name in ("recorder", "runs", "capture")},
}


def _first_command(argv: list[str]) -> str | None:
    for arg in argv:
        if not arg.startswith("-"):
            return arg
    return None


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; with ``argv`` naming a known command only that command's module is imported."""
    parent = argparse.ArgumentParser(add_help=False)
    parent.add_argument(
        "--config",
        metavar="FILE",
        default=None,
        help="configuration file (default: config/sim.yaml, the simulated rig)",
    )
    parser = argparse.ArgumentParser(
        prog="ssgmt",
        description="Control software for the self-sensing giant magnetostrictive turning tool.",
    )
    from ssgmt_rt import __version__

    parser.add_argument("--version", action="version", version=f"ssgmt-rt {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    first = _first_command(argv) if argv is not None else None
    modules = [COMMANDS[first]] if first in COMMANDS else COMMAND_MODULES
    for name in modules:
        importlib.import_module(name).register(sub, parent)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, or a usage error (printed): the status, also in-process
        return exc.code if isinstance(exc.code, int) else 2
    try:
        rc = args.func(args)
    except (ConfigError, UserError) as exc:
        print(f"ssgmt {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"ssgmt {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # stdout closed early (`ssgmt ... | head`): not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except Exception as exc:  # a case no check foresaw: still one line (SSGMT_TRACEBACK=1: all)
        if os.environ.get("SSGMT_TRACEBACK"):
            raise
        msg = " ".join(str(exc).split())[:300]
        print(
            f"ssgmt {args.command}: error: unexpected {type(exc).__name__}: {msg} (a bug; "
            f"SSGMT_TRACEBACK=1 shows where)",
            file=sys.stderr,
        )
        return 1
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
