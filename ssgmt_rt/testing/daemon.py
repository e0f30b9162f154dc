"""The daemon tests' harness, also for scripts that start the same daemon: a real ``ssgmt run``
process on the simulated rig with the stand-in controller (ssgmt_rt/testing/standins.py), its
client, and the observation log from which scripts/reliability_table.py builds docs/RELIABILITY.md.

``record(section, fault, test, observed, **data)`` appends one JSON line to the file named by
``$SSGMT_RELIABILITY_OUT`` (a no-op without it): the tests that inject a fault say what they saw.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

from ssgmt_rt.service.client import Client
from ssgmt_rt.cli.daemon import start_daemon_process, wait_ready
from ssgmt_rt.config import default_config_path, read_yaml

# the directory that holds this package (the source tree, when it is run from one): first on the
# daemon's PYTHONPATH so that the daemon runs the same code as the process that starts it
REPO = Path(__file__).resolve().parents[2]


def env(extra: dict | None = None) -> dict:
    """This process's environment for a daemon: the package first on PYTHONPATH, no systemd
    variables (the daemon would notify or place its directories by them), then ``extra``."""
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join([str(REPO), e.get("PYTHONPATH", "")])
    e.pop("NOTIFY_SOCKET", None)
    e.pop("WATCHDOG_USEC", None)
    e.pop("STATE_DIRECTORY", None)
    e.pop("RUNTIME_DIRECTORY", None)
    e.update(extra or {})
    return e


def sim_config(tmp: Path, **daemon) -> dict:
    """The shipped simulated rig, a 1 kHz loop tolerant of a shared machine, the stand-in PI."""
    cfg = read_yaml(default_config_path("sim.yaml"))
    cfg["loop"] = {
        "rate_hz": 1000,
        "wait_policy": "sleep",
        "max_consecutive_misses": 1000,
    }  # a shared test machine misses some
    cfg["supervisor"] = {
        "stroke_min_um": 0,
        "stroke_max_um": 90,
        "bias_current_a": 1.2,
        "move_speed_um_per_s": 400,
    }
    cfg["daemon"] = {
        "runtime_dir": str(tmp / "run"),
        "state_dir": str(tmp / "state"),
        "allow_debug": True,
        "controller_factory": "ssgmt_rt.testing.standins:laser_pi_factory",
        **daemon,
    }
    return cfg


def free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class Running:
    """``ssgmt run`` in a subprocess on ``config`` (default :func:`sim_config`); ``client`` talks
    to it over its IPC endpoints (or pass ``client_factory(cfg) -> Client``)."""

    def __init__(
        self,
        tmp: Path,
        env_extra: dict | None = None,
        config: dict | None = None,
        client_factory: Callable[[dict], Client] | None = None,
        ready_s: float = 60.0,
        **daemon,
    ):
        tmp.mkdir(parents=True, exist_ok=True)
        self.tmp = tmp
        self.env = env(env_extra)
        self.config = config if config is not None else sim_config(tmp, **daemon)
        self.proc, self.cfg_path = start_daemon_process(self.config, tmp, env=self.env)
        cfg = read_yaml(self.cfg_path)
        if client_factory is not None:
            self.client = client_factory(cfg)
        else:
            run = Path(cfg["daemon"]["runtime_dir"])
            self.client = Client(f"ipc://{run}/command.sock", f"ipc://{run}/telemetry.sock", timeout_s=10)
        try:
            wait_ready(self.client, self.proc, ready_s)
        except BaseException:
            self.stop()
            raise

    def cli(self, *args: str, check: bool = True, subprocess_: bool = False):
        """``ssgmt ARGS --config CFG`` as typed: a new interpreter (``subprocess_``) or, to keep the
        suite fast (each interpreter imports scipy for the other commands), the same ``main(argv)``
        in this process. Either way: argv in, exit status and printed text out."""
        return run_cli(
            *args, "--config", str(self.cfg_path), check=check, subprocess_=subprocess_, env=self.env
        )

    def wait_state(self, state: str, timeout_s: float = 10.0) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            st = self.client.status()
            if st["state"] == state:
                return st
            time.sleep(0.02)
        raise AssertionError(f"state {state!r} not reached: {self.client.status()['state']}")

    def log(self) -> str:
        return (self.tmp / "daemon.log").read_text()

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.client.close()
        return self.proc.returncode


def run_cli(
    *argv: str,
    check: bool = True,
    subprocess_: bool = False,
    env: dict | None = None,
    timeout_s: float = 60.0,
) -> subprocess.CompletedProcess:
    if subprocess_:
        r = subprocess.run(
            [sys.executable, "-m", "ssgmt_rt", *argv],
            capture_output=True,
            text=True,
            timeout=timeout_s,
            env=env,
        )
    else:
        from ssgmt_rt.cli import main

        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = main(list(argv))
        r = subprocess.CompletedProcess(["ssgmt", *argv], rc, out.getvalue(), err.getvalue())
    if check and r.returncode != 0:
        raise AssertionError(f"ssgmt {' '.join(argv)} -> {r.returncode}\n{r.stdout}\n{r.stderr}")
    return r


def collect(sub, until: Callable[[list], bool], timeout_s: float = 5.0) -> list[dict]:
    """Telemetry messages until ``until(messages)`` is true or ``timeout_s`` passed."""
    out: list[dict] = []
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        m = sub.next(0.05)
        if m is not None:
            out.append(m)
            if until(out):
                break
    return out


def state_rows(msgs: list[dict]) -> dict[str, Any]:
    """The ``state`` frames among ``msgs`` as concatenated columns (numpy), with their enums."""
    import numpy as np

    frames = [m for m in msgs if m.get("topic") == "state"]
    if not frames:
        return {"cols": {}, "enums": {}}
    cols = {k: np.concatenate([f["cols"][k] for f in frames]) for k in frames[0]["cols"]}
    return {"cols": cols, "enums": frames[-1]["enums"]}


def record(section: str, fault: str, test: str, observed: str, **data: Any) -> None:
    """One observation for docs/RELIABILITY.md (see the module docstring)."""
    path = os.environ.get("SSGMT_RELIABILITY_OUT")
    if not path:
        return
    row = {"section": section, "fault": fault, "test": test, "observed": observed, **data}
    with open(path, "a") as fh:
        fh.write(json.dumps(row, default=str) + "\n")


def nodeid(request) -> str:
    """``tests/file.py::test_name[param]`` of the running test."""
    return request.node.nodeid
