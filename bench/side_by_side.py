"""Running one benchmark script in several source trees, side by side (bench_rig, bench_tick)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path


def fresh_runs(
    script: Path, args: list[str], trees: list[tuple[str, Path]], rounds: int
) -> dict[str, list[dict]] | None:
    """``python SCRIPT --json ARGS`` in each tree (its directory as cwd and PYTHONPATH), a fresh
    process per tree and round, the trees taking turns for ``rounds`` rounds: each tree's runs,
    their JSON output in order. None, after printing the failed run's stderr, if one fails."""
    runs: dict[str, list[dict]] = {label: [] for label, _ in trees}
    for _ in range(rounds):
        for label, tree in trees:
            env = dict(os.environ, PYTHONPATH=str(tree))
            done = subprocess.run(
                [sys.executable, str(script), "--json", *args],
                cwd=tree,
                env=env,
                capture_output=True,
                text=True,
            )
            if done.returncode != 0:
                print(done.stderr, file=sys.stderr)
                return None
            runs[label].append(json.loads(done.stdout))
    return runs
