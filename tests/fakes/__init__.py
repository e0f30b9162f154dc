"""Fakes of the lab devices, for tests and for running the lab rig without hardware.

* ``crio_server``: a real UDP server in another process speaking docs/CRIO-FRAMES.md.
* ``nifpga_fake``: a stand-in for ``nifpga.Session`` built from a real ``.lvbitx`` description.
* ``labone``: a stand-in for ``zhinst.core.ziDAQServer`` that rejects any node path or type not in
  ``shared/hardware/mfli-nodedoc.json``.
* ``bp4610_fake``: a Python BP4610 where state interacts (mode vs output, latched faults).

Importable as ``fakes`` with ``tests/`` on ``sys.path`` (tests/conftest.py puts it there for the tests; for
the command line: ``PYTHONPATH=tests``).
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from pathlib import Path

TESTS_DIR = Path(__file__).resolve().parent.parent
REPO_DIR = TESTS_DIR.parent
LAB_FAKES_CONFIG = Path(__file__).resolve().parent / "lab-fakes.yaml"


@contextlib.contextmanager
def start_crio_server(
    config: str | os.PathLike = LAB_FAKES_CONFIG,
    *args: str,
    physics: str = "linear",
    sim_config: str | os.PathLike | None = None,
    timeout_s: float = 30.0,
    idle_exit_s: float = 60.0,
):
    """Start ``fakes.crio_server`` in a subprocess; yields its UDP port; stops it on exit.
    The server also exits by itself after ``idle_exit_s`` without frames, or when its parent dies."""
    cmd = [
        sys.executable,
        "-m",
        "fakes.crio_server",
        "--config",
        str(config),
        "--physics",
        physics,
        "--idle-exit-s",
        f"{idle_exit_s:g}",
        *args,
    ]
    if sim_config is not None:
        cmd += ["--sim-config", str(sim_config)]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(TESTS_DIR), str(REPO_DIR), env.get("PYTHONPATH", "")])
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = proc.stdout.readline()
        if not line.startswith("PORT "):
            proc.kill()
            _, err = proc.communicate(timeout=timeout_s)
            raise RuntimeError(f"fake cRIO server did not start: {line!r} {err}")
        yield int(line.split()[1])
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        proc.stdout.close()
        proc.stderr.close()


def lab_fakes_config(
    *,
    udp_port: int | None = None,
    fpga_bitfile: str | os.PathLike | None = None,
    fpga_mode: str = "registers",
    fpga_resource: str = "RIO-FAKE",
    encoder_counts_per_rev: int | None = None,
) -> dict:
    """The ``rig`` section of lab-fakes.yaml, for the UDP fake (``udp_port``) or the FPGA fake;
    with ``encoder_counts_per_rev``, a spindle encoder on the cRIO (``rig.crio.encoder``)."""
    import copy

    import yaml

    rig = copy.deepcopy(yaml.safe_load(LAB_FAKES_CONFIG.read_text())["rig"])
    crio = rig["crio"]
    if udp_port is not None:
        crio["udp"]["port"] = udp_port
    if encoder_counts_per_rev is not None:
        crio["encoder"] = {"counts_per_rev": int(encoder_counts_per_rev)}
    if fpga_bitfile is not None:
        crio["transport"] = "fpga"
        crio["fpga"] = {
            "bitfile": str(fpga_bitfile),
            "resource": fpga_resource,
            "mode": fpga_mode,
            "session_factory": "fakes.nifpga_fake:FakeSession",
            "watchdog_ms": 5000,
            "ai_fifo": "AI FIFO",
            "ao_fifo": "AO FIFO",
            "timeout_ms": 0,
        }
        for name, ch in crio["inputs"].items():
            ch["register"] = f"AI{ch['slot']} (V)"
        for name, ch in crio["outputs"].items():
            ch["register"] = f"AO{ch['slot']} (V)"
    return rig
