"""What the loop's statistics cost: ``LoopStats.record`` (every tick, the loop's thread) and
``LoopStats.summary`` (10 Hz, the publisher thread, GIL held), on 200 000 recorded ticks.

    python bench/bench_stats.py [--against DIR ...]

``--against DIR``: another source tree (e.g. ``git archive COMMIT | tar -x -C DIR``) measured the
same way in its own process, taking turns with this one, so the two are side by side in one run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent

_MEASURE = r"""
import json, random, timeit
from ssgmt_rt.runtime.loop import LoopStats
random.seed(1)
st = LoopStats(2e-4)
for _ in range(200_000):
    st.record(random.expovariate(1 / 25e-6), abs(random.gauss(50e-6, 10e-6)), False, 0.0)
summary = min(timeit.repeat(st.summary, number=200, repeat=7)) / 200 * 1e6
record = min(timeit.repeat(lambda: st.record(25e-6, 50e-6, False, 0.0), number=100_000,
                           repeat=7)) / 100_000 * 1e6
print(json.dumps({"summary_us": summary, "record_us": record, "late_p99_us": st.summary()["late_us"]["p99"]}))
"""


def measure(tree: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))  # that tree's package, not this one's
    out = subprocess.run(
        [sys.executable, "-c", _MEASURE], capture_output=True, text=True, check=True, cwd=tree, env=env
    )
    return json.loads(out.stdout)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--against", action="append", default=[], type=Path, help="another source tree")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args(argv)
    trees = [("this tree", HERE)] + [(str(p), p.resolve()) for p in args.against]
    rows = {name: [] for name, _ in trees}
    for _ in range(args.rounds):
        for name, tree in trees:
            rows[name].append(measure(tree))
    print("best of 7 x 200 summaries / 7 x 100 000 records per round; median over rounds")
    print(f"{'tree':40s} {'summary us':>11s} {'record us':>10s} {'late p99':>9s}")
    for name, rs in rows.items():
        med = lambda k: sorted(r[k] for r in rs)[len(rs) // 2]  # noqa: E731
        print(f"{name:40s} {med('summary_us'):11.1f} {med('record_us'):10.3f} {med('late_p99_us'):9.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
