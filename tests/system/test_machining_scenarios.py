"""Machining scenarios (issue 16): bad ``cutting:``, ``thermal:`` and ``control:`` entries refused by
``ssgmt simulate`` as a user types it (one line naming the key, before any calibration), and, slow,
the loaded and warm-up scenarios against the bars they reach (targets.md, machining bars).
"""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from ssgmt_rt.config import default_config_path, read_yaml
from ssgmt_rt.experiments.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ROOT / "config" / "scenarios"
HEAD = "trajectory: {kind: sine, amplitude_um: 20, frequency_hz: 3, offset_um: 40}\nduration_s: 4\n"


def _ssgmt():
    exe = shutil.which("ssgmt")
    return [exe] if exe else [sys.executable, "-m", "ssgmt_rt"]


BAD = [
    ("cutting: {material: wood}", "cutting.material", "one of"),
    ("cutting: {depth_mm: -1, material: steel}", "cutting.depth_mm", ">= 0"),
    ("cutting: {harmonics: [{order: 0}], force_n: 10}", "cutting.harmonics[0].order", ">= 1"),
    ("thermal: {ambient: [[0, 22], [0, 45]]}", "thermal.ambient[1][0]", "times must increase"),
    ("thermal: {ambient: [[0, 22], [10, 400]]}", "thermal.ambient[1][1]", "[-20, 120]"),
    ("thermal: {ambient: [[0, 22, 3]]}", "thermal.ambient[0]", "pair"),
    ("thermal: {time_compression: 0.5}", "thermal.time_compression", ">= 1"),
    ("thermal: {ambient: 22}", "thermal.ambient", "list"),
    ("control: {coordinate: polar}", "control.coordinate", "one of"),
    (
        "control: {thermal_extrapolate_c: 9, thermal_fault_c: 3}",
        "control.thermal_fault_c",
        ">= thermal_extrapolate_c",
    ),
]


@pytest.mark.parametrize("body, key, bound", BAD)
def test_bad_machining_entries_name_the_key(tmp_path, body, key, bound):
    from ssgmt_rt.config import ConfigError

    scen = tmp_path / "bad.yaml"
    scen.write_text(HEAD + body + "\n")
    with pytest.raises(ConfigError) as exc:
        load_scenario(scen)
    assert exc.value.key == key and bound in exc.value.reason


@pytest.mark.parametrize("body, key, bound", [BAD[0], BAD[3], BAD[7], BAD[8]])
def test_ssgmt_simulate_refuses_them_in_one_line(tmp_path, body, key, bound):
    scen = tmp_path / "bad.yaml"
    scen.write_text(HEAD + body + "\n")
    env_cache = {"SSGMT_CACHE_DIR": str(tmp_path / "cache")}
    import os

    p = subprocess.run(
        _ssgmt() + ["simulate", str(scen), "--json"],
        capture_output=True,
        text=True,
        env={**os.environ, **env_cache},
        timeout=120,
        cwd=tmp_path,
    )
    assert p.returncode == 2, (p.stdout, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert f"error: {key}:" in lines[0] and bound in lines[0], lines[0]
    assert not (tmp_path / "cache").exists()  # refused before any calibration


# ------------------------------------------------------------------------------------------ slow
# the bars these scenarios reach (ssgmt simulate SCEN --json, true tool tip, self-sensing loop);
# the ones not reached (docs/RESULTS.md: the step recovery, the periodic loads' RRMS, the load
# estimate of 6_30hz_rand10) are not asserted
BARS = {
    "load100_step_3hz": {"rrms_pct": 1.0, "force_rms_err_n": 5.0, "force_pct": 10.0},
    "load300_step_3hz": {"rrms_pct": 1.5, "force_pct": 10.0},
    "cut_al_finish_3hz": {"rrms_pct": 1.0, "force_pct": 10.0},
    "cut_steel_finish_3hz": {"rrms_pct": 1.0, "force_pct": 10.0},
    "load_periodic_2x10x_3hz": {"force_pct": 10.0},
    "warmup_22_45c": {"rrms_pct": 1.0, "drift_um": 1.0},
}


@pytest.fixture(scope="module")
def loaded_models(tmp_path_factory):
    from ssgmt_rt.experiments.simulate import auto_calibration

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SSGMT_CACHE_DIR", str(tmp_path_factory.mktemp("cal")))
        path = default_config_path("sim.yaml")
        models, _, _ = auto_calibration(read_yaml(path), path, seed=1, variation=0.0)
    assert all(lv.load is not None for lv in models.levels)
    return models


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(BARS))
def test_machining_scenario_within_the_bars_it_reaches(name, loaded_models):
    from ssgmt_rt.experiments.simulate import run_scenario

    r, _ = run_scenario(load_scenario(SCENARIOS / f"{name}.yaml"), models=loaded_models)
    assert r["state_at_end"] == "running", r.get("fault")
    bars = BARS[name]
    why = json.dumps({k: r.get(k) for k in ("rrms_pct", "force_estimate", "tool_tip_drift_um", "absolute")})
    if "rrms_pct" in bars:
        assert r["rrms_pct"] <= bars["rrms_pct"], why
    if "force_pct" in bars:
        assert r["force_estimate"]["rms_err_pct_of_load_rms"] <= bars["force_pct"], why
    if "force_rms_err_n" in bars:
        assert r["force_estimate"]["rms_err_n"] <= bars["force_rms_err_n"], why
    if "drift_um" in bars:
        assert r["displacement_coordinate"].startswith("absolute")
        assert r["tool_tip_drift_um"] <= bars["drift_um"], why
        assert r["absolute"]["rrms_pct"] <= bars["rrms_pct"], why
