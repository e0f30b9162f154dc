"""The ``ssgmt`` command line. Each command lives in its own module with a ``register(subparsers,
parent)`` function that adds its parser (with ``parent`` holding the shared ``--config`` option) and
sets ``func``; this file only collects them.

Errors a user can fix (bad config, bad arguments, a daemon that is not running) print one line naming
what was wrong and exit with status 2; nothing prints a traceback for them.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from ssgmt_rt.config import ConfigError

# Modules that contribute commands, in the order they appear in --help.
COMMAND_MODULES = [
    "ssgmt_rt.characterize",
    "ssgmt_rt.design.cli",
    "ssgmt_rt.commands_daemon",
    "ssgmt_rt.simulate",
    "ssgmt_rt.commands_keys",
    "ssgmt_rt.calibrate",
    "ssgmt_rt.resolution",
]


class UserError(Exception):
    """An error the user can fix; printed as one line, exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    parent = argparse.ArgumentParser(add_help=False)
    parent.add_argument("--config", metavar="FILE", default=None,
                        help="configuration file (default: config/sim.yaml, the simulated rig)")
    parser = argparse.ArgumentParser(
        prog="ssgmt",
        description="Control software for the self-sensing giant magnetostrictive turning tool.",
    )
    from ssgmt_rt import __version__

    parser.add_argument("--version", action="version", version=f"ssgmt-rt {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub, parent)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        rc = args.func(args)
    except (ConfigError, UserError) as exc:
        print(f"ssgmt {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"ssgmt {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
