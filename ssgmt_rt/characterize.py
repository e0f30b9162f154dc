"""``ssgmt characterize``: the paper's rig experiments on the simulated rig (work in progress)."""

from __future__ import annotations


def register(subparsers, parent) -> None:
    p = subparsers.add_parser("characterize", parents=[parent],
                              help="run the paper's rig experiments on the simulated rig")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--plot", metavar="DIR", default=None, help="write PNG figures into DIR")
    p.set_defaults(func=run)


def run(args) -> int:
    from ssgmt_rt.cli import UserError

    raise UserError("characterize is not implemented yet (issue 2, in progress)")
