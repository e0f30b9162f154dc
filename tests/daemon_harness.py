"""The daemon tests' harness, kept importable as ``daemon_harness`` for the tests: it lives in
ssgmt_rt/testing/daemon.py, where scripts can import it too."""

from pathlib import Path

from ssgmt_rt.testing.daemon import (  # noqa: F401  (re-exported)
    REPO,
    Running,
    collect,
    env,
    free_port,
    nodeid,
    read_yaml,
    record,
    run_cli,
    sim_config,
    state_rows,
)

TESTS = Path(__file__).resolve().parent
