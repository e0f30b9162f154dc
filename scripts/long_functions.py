#!/usr/bin/env python3
"""Functions over 80 lines in ssgmt_rt/, drivers/, bench/ and scripts/, from the AST; modules of
ssgmt_rt/ and drivers/ over 600 lines.

    python scripts/long_functions.py [--limit 80] [--all]

A long function is explained when its docstring says why it is kept whole: it contains
``Kept as one`` and the reason (e.g. "Kept as one function: the paper's design equations in the
paper's order."). Prints the unexplained ones (``--all``: every long one) and the long modules,
and exits 1 if there is an unexplained function not in ``REMAINING`` or a long module not in
``REMAINING_MODULES``. tests/unit/scripts/test_long_functions.py runs it.
"""

from __future__ import annotations

import argparse
import ast
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FOLDERS = ("ssgmt_rt", "drivers", "bench", "scripts")
LIMIT = 80
REASON = "Kept as one"

#: long functions not yet shortened nor explained, in files being changed by other work (issue 15's
#: remaining items): this list only shrinks
REMAINING = frozenset(
    {
        "bench/bench_dashboard.py::main",
        "bench/bench_loop.py::main",
        "bench/bench_opcua.py::main",
        "bench/bench_recorder.py::main",
        "bench/bench_telemetry.py::main",
        "drivers/sim/plant.py::Plant.step",
        "ssgmt_rt/archive/capture.py::capture",
        "ssgmt_rt/cli/archive.py::register",
        "ssgmt_rt/cli/fleet.py::register",
        "ssgmt_rt/control/composite.py::CompositeController.step",
        "ssgmt_rt/design/plot.py::plot_front",
    }
)


MODULE_FOLDERS = ("ssgmt_rt", "drivers")
MODULE_LIMIT = 600

#: modules over MODULE_LIMIT lines, not yet split, in files other work is changing today (or, for
#: service/protocol.py, whose command table and telemetry frames would split only with a cycle or
#: with changes to their importers): this list only shrinks
REMAINING_MODULES = frozenset(
    {
        "drivers/sim/plant.py",
        "ssgmt_rt/archive/recorder.py",
        "ssgmt_rt/archive/runfile.py",
        "ssgmt_rt/cli/daemon.py",
        "ssgmt_rt/control/composite.py",
        "ssgmt_rt/control/trajectory.py",
        "ssgmt_rt/experiments/calibrate/runner.py",
        "ssgmt_rt/experiments/characterize.py",
        "ssgmt_rt/runtime/loop.py",
        "ssgmt_rt/service/daemon.py",
        "ssgmt_rt/service/protocol.py",
    }
)


@dataclass(frozen=True)
class Long:
    where: str  # path::Qualified.name
    line: int
    lines: int
    explained: bool


def long_functions(source: str, path: str, limit: int = LIMIT) -> list[Long]:
    """The functions and methods of ``source`` longer than ``limit`` lines (decorators excluded)."""
    out: list[Long] = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                name = f"{prefix}{child.name}"
                n = (child.end_lineno or child.lineno) - child.lineno + 1
                if n > limit:
                    doc = ast.get_docstring(child) or ""
                    out.append(Long(f"{path}::{name}", child.lineno, n, REASON in doc))
                visit(child, f"{name}.")
            elif isinstance(child, ast.ClassDef):
                visit(child, f"{prefix}{child.name}.")
            else:
                visit(child, prefix)

    visit(ast.parse(source), "")
    return out


def scan(root: Path = ROOT, limit: int = LIMIT) -> list[Long]:
    found: list[Long] = []
    for folder in FOLDERS:
        for p in sorted((root / folder).rglob("*.py")):
            found += long_functions(p.read_text(encoding="utf-8"), p.relative_to(root).as_posix(), limit)
    return found


def long_modules(root: Path = ROOT, limit: int = MODULE_LIMIT) -> dict[str, int]:
    """Path → line count of the modules over ``limit`` lines."""
    out = {}
    for folder in MODULE_FOLDERS:
        for p in sorted((root / folder).rglob("*.py")):
            n = len(p.read_text(encoding="utf-8").splitlines())
            if n > limit:
                out[p.relative_to(root).as_posix()] = n
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--limit", type=int, default=LIMIT, help=f"lines (default {LIMIT})")
    ap.add_argument("--all", action="store_true", help="also the explained ones")
    args = ap.parse_args(argv)
    found = scan(limit=args.limit)
    new = [f for f in found if not f.explained and f.where not in REMAINING]
    for f in found:
        if args.all or not f.explained:
            tag = "kept" if f.explained else ("remaining" if f.where in REMAINING else "NEW")
            print(f"{f.lines:4d} lines  {f.where} (line {f.line})  {tag}")
    modules = long_modules()
    new_modules = sorted(m for m in modules if m not in REMAINING_MODULES)
    for m, n in modules.items():
        print(f"{n:4d} lines  {m} (module)  {'remaining' if m in REMAINING_MODULES else 'NEW'}")
    if new_modules:
        print(f"{len(new_modules)} module(s) over {MODULE_LIMIT} lines: split them along their seams")
    if new:
        print(
            f"{len(new)} function(s) over {args.limit} lines without a reason in the docstring ({REASON}: …)"
        )
    return 1 if new or new_modules else 0


if __name__ == "__main__":
    sys.exit(main())
