"""Spindle scenarios through ``ssgmt simulate`` as typed: bad spindle entries and infeasible profiles
refused in one line before any calibration, and (slow) the machinist's figures of a spindle run —
``form_error`` on the true tool tip, the angle within 0.02°, the surface plot, a spindle stop
latched with its cause and the retraction reported. The form-error bars the simulated rig does not
reach (docs/RESULTS.md, "Spindle machining") are reported there, not asserted."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ROOT / "config" / "scenarios"
OVAL = "trajectory: {kind: profile, offset_um: 40, lobes: 2, pv_um: 20}\nduration_s: 4\nscore_after_s: 2\n"


def _ssgmt():
    exe = shutil.which("ssgmt")
    return [exe] if exe else [sys.executable, "-m", "ssgmt_rt"]


def _simulate(tmp_path, *args, timeout=120, cache=None):
    env = {**os.environ, "SSGMT_CACHE_DIR": str(cache or tmp_path / "cache")}
    return subprocess.run(
        _ssgmt() + ["simulate", *args], capture_output=True, text=True, env=env, timeout=timeout, cwd=tmp_path
    )


@pytest.mark.parametrize(
    "body, words",
    [
        ("", "spindle: a profile trajectory needs the scenario's spindle section"),
        ("spindle: {speed_rpm: 60000}", "spindle.speed_rpm: must be <= 12000"),
        ("spindle: {speed_rpm: 600, counts: 3}", "spindle.counts: unknown key"),
        ("spindle: {speed_rpm: 6000}", "feasible up to"),
        ("spindle: {speed_rpm: 0}", "spindle stopped"),
        ("spindle: {speed_rpm: 600}\nspindle_events: [{at_s: -1, rpm: 0}]", "spindle_events[0].at_s"),
    ],
)
def test_bad_spindle_scenarios_are_refused_in_one_line_before_calibration(tmp_path, body, words):
    scen = tmp_path / "s.yaml"
    scen.write_text(OVAL + body + "\n")
    p = _simulate(tmp_path, str(scen), "--json")
    assert p.returncode == 2, (p.stdout, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert words in lines[0], lines[0]
    assert not (tmp_path / "cache").exists()  # refused before any calibration


@pytest.mark.slow
def test_a_spindle_scenario_reports_the_form_error_and_plots_the_surface(tmp_path):
    png = tmp_path / "surface.png"
    p = _simulate(
        tmp_path,
        str(SCENARIOS / "oval20_1500rpm.yaml"),
        "--json",
        "--plot",
        str(png),
        timeout=1800,
        cache=Path.home() / ".cache" / "ssgmt-rt",
    )
    assert p.returncode == 0, p.stderr[-2000:]
    fe = json.loads(p.stdout)["form_error"]
    assert fe["scored_revs"] and len(fe["per_revolution"]) >= len(fe["scored_revs"])
    assert fe["angle_error_deg"]["max_abs"] <= 0.02  # the bar (targets.md)
    assert 0 < fe["rms_um"] < fe["pv_um"] < 20.0  # scored on the true tool tip, not the reference
    assert png.stat().st_size > 10_000


@pytest.mark.slow
def test_a_spindle_stop_mid_cut_latches_its_cause_and_the_tool_retracts(tmp_path):
    p = _simulate(
        tmp_path,
        str(SCENARIOS / "oval20_600rpm_spindle_stop.yaml"),
        "--json",
        timeout=1800,
        cache=Path.home() / ".cache" / "ssgmt-rt",
    )
    assert p.returncode == 0, p.stderr[-2000:]
    rep = json.loads(p.stdout)
    assert rep["state_at_end"] == "fault" and rep["fault"].startswith("spindle.stopped: ")
    ret = rep["form_error"]["retract"]
    assert ret["ramp_ticks"] <= 2 and ret["distance_um"] > 5.0 and ret["t90_s"] <= 0.01
