"""The daemon with the real composite controller on the simulated rig (slow: it needs the cached
calibration of ``ssgmt simulate``, made here if missing — minutes).

    python -m pytest -m slow tests/system/test_daemon_composite.py
"""

from __future__ import annotations

import signal
import time

import pytest

from ssgmt_rt.service.client import Client, DaemonError
from ssgmt_rt.cli.daemon import ensure_sim_calibration, record_telemetry, start_daemon_process, wait_ready
from ssgmt_rt.config import default_config_path, read_yaml
from ssgmt_rt.control.params import load_models
from ssgmt_rt.experiments.metrics import tracking_metrics

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def composite(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("composite")
    path = default_config_path("sim.yaml")
    cfg = ensure_sim_calibration(read_yaml(path), path, "test")
    cfg["loop"] = {**cfg.get("loop", {}), "wait_policy": "sleep", "max_consecutive_misses": 1000}
    cfg["daemon"] = {**cfg["daemon"], "runtime_dir": str(tmp / "run")}
    proc, _ = start_daemon_process(cfg, tmp)
    c = Client(f"ipc://{tmp}/run/command.sock", f"ipc://{tmp}/run/telemetry.sock", timeout_s=10)
    wait_ready(c, proc, 120)
    models = load_models(cfg["daemon"]["models"])
    yield c, proc, tmp, models
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
    c.close()


def _wait(c, state, timeout=10.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if c.status()["state"] == state:
            return
        time.sleep(0.05)
    raise AssertionError(f"not {state}: {c.status()['state']}")


def test_tracks_a_sine_on_self_sensing_and_streams_every_tick(composite):
    c, proc, tmp, models = composite
    p = c.get_params()
    eff, sup = p["controller"]["effective"], p["supervisor"]
    lo = max(eff["stroke_min_um"], sup["stroke_min_um"])
    hi = min(eff["stroke_max_um"], sup["stroke_max_um"])
    mid, amp = 0.5 * (lo + hi), 0.3 * (hi - lo)
    c.mode("hybrid")
    c.arm()
    time.sleep(0.5)
    with c.subscribe(["state", "model"]) as sub:
        time.sleep(0.2)
        res = c.track({"kind": "sine", "amplitude_um": amp, "frequency_hz": 3.0, "offset_um": mid})
        rec = record_telemetry(sub, duration_s=res["starts_at_s"] + 6.0)
        model = None
        while model is None:
            m = sub.next(2.0)
            if m is not None and m["topic"] == "model":
                model = m
    assert rec["gaps"] == 0 and rec["lost_ticks"] == 0
    d = rec["data"]
    win = d["t_s"] >= d["t_s"][0] + res["starts_at_s"] + 3.0
    m = tracking_metrics(d["desired_um"][win], d["reference_um"][win])
    assert m["rms_um"] < 1.0, m  # closed on self-sensing, scored on the laser
    assert len(model["weights"]["g"]) == models.taps and len(model["weights"]["c"]) > 0
    c.stop()
    _wait(c, "armed")


def test_identify_then_save_and_load_models(composite):
    c, proc, tmp, models = composite
    st = c.status()
    if st["state"] == "idle":
        c.arm()
    with pytest.raises(DaemonError) as ei:
        c.identify(duration_s=0.5, rms_a=5.0)
    assert ei.value.code == "out_of_range"
    c.identify(duration_s=1.0, rms_a=0.05, seed=2)
    _wait(c, "armed", 10)
    assert c.status()["daemon"]["last_experiment"] == {"name": "identify", "ticks": 1000}
    out = tmp / "saved.npz"
    assert c.save_models(out)["path"] == str(out)
    saved = load_models(out)
    assert saved.taps == models.taps and "saved_by_daemon" in saved.provenance
    c.disarm()
    _wait(c, "idle")
    assert c.load_models(out)["loaded"] is True
    with pytest.raises(DaemonError) as ei:
        c.load_models(tmp / "missing.npz")
    assert ei.value.code == "bad_argument" and "missing.npz" in ei.value.message
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(30) == 0
