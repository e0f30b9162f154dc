"""``ssgmt simulate`` with the lab rig on fakes tracks the 3 Hz sine (issue 5, "What it must show").

End to end, as a user types it: ``python -m fakes.serve_lab --out FILE`` serves a fake cRIO (a real
UDP server in another process whose physics is the simulated rig) and writes the rig configuration;
``ssgmt simulate config/scenarios/sine3hz_22c.yaml --config FILE --json`` then builds the lab rig
from it (fake LabOne, pyvisa-sim BP4610), calibrates it at its one temperature (no chamber), runs
the scenario and scores it against the reference laser, the only displacement a lab rig has.

* default run: the same with short calibration experiments (a ``calibration:`` section added to the
  written file) and the real target's 20 ms watchdog, ~15 s;
* ``-m slow``: the written file unchanged (the default calibration experiments, ~1-1.5 min).

The lab rig on fakes is host-paced (``rig.host_paced: true``): experiments run in simulated time and
the calibration fits models between two frames. The fake target must not count that pause against
its watchdog (``--host-paced``): it did, tripped to the safe output during the first fit, the rest of
the calibration ran on a plant that no longer moved, and the scenario then drove the actuator in
antiphase (RMS ~45 µm).
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time

import pytest
import yaml

from drivers.interface import Flag
from drivers.lab.common import INPUT_FIELDS, load_channels
from drivers.lab.crio_udp import CrioUdp, CrioUdpConfig
from ssgmt_rt.config import load_section, read_yaml

from fakes import LAB_FAKES_CONFIG, REPO_DIR, TESTS_DIR, start_crio_server

SCENARIO = REPO_DIR / "config" / "scenarios" / "sine3hz_22c.yaml"

# Short versions of ssgmt_rt.experiments.calibrate's experiments (~20 s simulated instead of ~2 min): one major
# loop, three minor loops, one static period, 4 s of each frequency response, two validation sines.
QUICK_CALIBRATION = {
    "sensor_inputs": ["r", "theta"],  # what the subset search picks on this rig, without it
    "max_centres": 600,
    "settle_s": 0.5,
    "quasi_static": {
        "frequency_hz": 0.5,
        "major_loops": 1,
        "minor_centres": [0.25, 0.5, 0.75],
        "minor_amplitudes": [0.2],
        "minor_frequency_hz": 1.0,
        "minor_loops": 1,
    },
    "static": {"frequency_hz": 0.5, "periods": 1},
    "frequency_response": {"duration_s": 4.0, "sensing_duration_s": 4.0},
    "validation": {"frequencies_hz": [1.0, 5.0], "periods": 2, "min_duration_s": 1.0},
}


def _env(tmp_path) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(TESTS_DIR), str(REPO_DIR), env.get("PYTHONPATH", "")])
    env["SSGMT_CACHE_DIR"] = str(tmp_path / "cache")  # a fresh cache: the run calibrates
    return env


@contextlib.contextmanager
def served_lab(tmp_path):
    """``PYTHONPATH=tests python -m fakes.serve_lab --out FILE``; yields FILE while it serves."""
    out = tmp_path / "lab-on-fakes.yaml"
    proc = subprocess.Popen(
        [sys.executable, "-m", "fakes.serve_lab", "--out", str(out)],
        cwd=REPO_DIR,
        env=_env(tmp_path),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        if "configuration written" not in line:
            proc.kill()
            _, err = proc.communicate(timeout=30)
            raise RuntimeError(f"fakes.serve_lab did not start: {line!r} {err}")
        yield out
    finally:
        if proc.poll() is None:
            proc.terminate()  # SIGTERM: serve_lab stops its fake cRIO and exits
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        proc.stdout.close()
        proc.stderr.close()


def simulate(config, tmp_path, *args: str) -> dict:
    """``ssgmt simulate SCENARIO --config FILE --json [ARGS]``; the report."""
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "ssgmt_rt",
            "simulate",
            str(SCENARIO),
            "--config",
            str(config),
            "--json",
            "--quiet",
            *args,
        ],
        cwd=REPO_DIR,
        env=_env(tmp_path),
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def assert_tracks(rep: dict, *, rrms_pct: float) -> None:
    assert rep["rig"] == "lab" and rep["scored_against"] == "reference laser"
    assert rep["state_at_end"] == "running", rep.get("fault")
    assert rep["rrms_pct"] <= rrms_pct and rep["nrmse_pp_pct"] <= rrms_pct, rep
    assert rep["max_abs_err_um"] <= 1.5, rep  # of a 40 µm peak-to-peak sine
    assert rep["sensed_rms_err_um"] <= 1.0, rep  # self-sensing vs the laser


def test_simulate_on_the_lab_rig_on_fakes_tracks_the_3hz_sine_quick_calibration(tmp_path):
    with served_lab(tmp_path) as written:
        cfg = read_yaml(written)
        # the real target's watchdog (config/lab.yaml): a fit pause counted in wall-clock time would trip it
        cfg["rig"]["crio"]["udp"]["watchdog_ms"] = 20
        cfg["calibration"] = QUICK_CALIBRATION
        config = tmp_path / "lab-quick.yaml"
        config.write_text(yaml.safe_dump(cfg, sort_keys=False))
        first = simulate(config, tmp_path)
        # the parameter file just made, in a new host session on the same target
        again = simulate(config, tmp_path, "--calibration", first["calibration"]["path"])
    assert not first["calibration"]["cached"]
    assert_tracks(first, rrms_pct=1.5)  # measured 0.29 % (docs/LAB.md)
    # every host session starts the target afresh (protocol and plant): the same figures again
    assert again["rrms_pct"] == pytest.approx(first["rrms_pct"], rel=1e-9)
    assert again["sensed_rms_err_um"] == pytest.approx(first["sensed_rms_err_um"], rel=1e-9)


@pytest.mark.slow
def test_simulate_on_the_lab_rig_on_fakes_tracks_the_3hz_sine(tmp_path):
    with served_lab(tmp_path) as written:
        rep = simulate(written, tmp_path)
    assert not rep["calibration"]["cached"]
    # measured 0.71 %, as the simulated rig calibrated at the same one temperature scored against its
    # laser (docs/LAB.md); 0.17 % on the simulated rig with three levels against its true displacement
    assert_tracks(rep, rrms_pct=1.5)


# --- the fake target's watchdog, host-paced or not ---------------------------------------------

CRIO = read_yaml(LAB_FAKES_CONFIG)["rig"]["crio"]


def _crio(port: int) -> CrioUdp:
    udp = {
        "host": "127.0.0.1",
        "port": port,
        "local_host": "127.0.0.1",
        "timeout_s": 0.5,
        "open_timeout_s": 5.0,
        "watchdog_ms": 50,
    }
    return CrioUdp(
        load_channels(CRIO["inputs"], "rig.crio.inputs", tuple(INPUT_FIELDS), "slot"),
        load_channels(CRIO["outputs"], "rig.crio.outputs", ("drive",), "slot"),
        load_section(CrioUdpConfig, udp, "rig.crio.udp"),
    )


@pytest.mark.parametrize("host_paced", [True, False])
def test_a_host_paced_target_does_not_count_a_host_pause_against_its_watchdog(host_paced):
    with start_crio_server(LAB_FAKES_CONFIG, *(["--host-paced"] if host_paced else [])) as port:
        io = _crio(port)
        io.open()
        io.set_enabled(True)
        for _ in range(20):
            io.send({"drive": 1.0})
            values, flags, _, _ = io.receive()
        assert values["current"] > 0.99 and not flags & Flag.WATCHDOG_TRIPPED
        time.sleep(0.2)  # 4 x watchdog_ms without a frame (a fit)
        for _ in range(20):
            io.send({"drive": 1.0})
            values, flags, _, _ = io.receive()
        io.close()
    if host_paced:  # the target's clock is the frames': no time passed for it
        assert not flags & Flag.WATCHDOG_TRIPPED and values["current"] > 0.99
    else:  # a real target's clock runs on: safe output until an explicit re-enable
        assert flags & Flag.WATCHDOG_TRIPPED and values["current"] < 1e-3
