"""Shared set-up of the test suite, laid out like the code: tests/unit/<layer>/, tests/contract/,
tests/system/ (daemon processes and the CLI as a user types it).

The harness and the stand-ins live in ssgmt_rt/testing/ (scripts and benchmarks import them
there); tests/daemon_harness.py, standins_*.py and dashboard_harness.py re-export them, and the
lab fakes are ``fakes`` (tests/fakes/). tests/ goes on ``sys.path`` once here, whichever test file
pytest imports first and whatever its import mode, and on ``PYTHONPATH`` for the processes the
tests start (a daemon whose config names ``fakes.labone:...`` or ``standins_loop:...``). The test
folders are packages (``unit.control.test_control_composite``), so a basename may repeat.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

TESTS_DIR = Path(__file__).resolve().parent
REPO_DIR = TESTS_DIR.parent

if str(TESTS_DIR) not in sys.path:
    sys.path.insert(0, str(TESTS_DIR))
_path = os.environ.get("PYTHONPATH", "")
if str(TESTS_DIR) not in _path.split(os.pathsep):
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(TESTS_DIR), _path) if p)
