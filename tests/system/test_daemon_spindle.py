"""The daemon as a process with a spindle on its simulated rig, driven by the CLI as typed: ``ssgmt
track profile --file`` follows the spindle angle, telemetry carries the angle, a profile infeasible
at the spindle's speed is refused in one line naming the speed (nothing moves, the daemon keeps
running), and a rig without a spindle refuses the angle-indexed kinds. (The controller is the
laser-PI stand-in of the daemon tests; the spindle's behaviour does not depend on it.)"""

from __future__ import annotations

import time

import numpy as np
import pytest

from daemon_harness import Running, collect, sim_config, state_rows


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("spindle")
    cfg = sim_config(tmp)
    cfg["rig"]["spindle"] = {**(cfg["rig"].get("spindle") or {}), "enabled": True, "speed_rpm": 600.0}
    d = Running(tmp, config=cfg)
    yield d
    d.stop()


def test_track_profile_from_a_file_follows_the_spindle_and_telemetry_has_the_angle(daemon, tmp_path):
    oval = tmp_path / "oval.yaml"
    oval.write_text("offset_um: 40\nlobes: 2\npv_um: 20\nlead_in_revs: 2\n")
    daemon.cli("arm")
    time.sleep(0.3)
    daemon.cli("track", "profile", "--file", str(oval))
    st = daemon.wait_state("running")
    assert "profile" in st.get("activity", "")
    time.sleep(1.0)  # the move onto the offset and the lead-in
    with daemon.client.subscribe(["state"]) as sub:
        rows = state_rows(collect(sub, lambda m: sum(len(x["cols"]["t_s"]) for x in m) > 400, 5.0))["cols"]
    ang, d = rows["spindle_angle_rad"], rows["desired_um"]
    assert np.all(np.isfinite(ang)) and np.all((ang >= 0) & (ang < 2 * np.pi))
    assert np.ptp(ang) > 5.0  # it turns (10 rev/s)
    # the desired value is the oval: 2 lobes per revolution about 40 µm, 20 µm peak to valley
    assert 19.0 < np.ptp(d) < 20.5 and abs(np.mean(d) - 40.0) < 1.0
    expect = 40.0 + 10.0 * np.cos(2 * ang)  # the sample's angle lags the predicted one by 1 ms
    assert np.max(np.abs(d - expect)) < 10.0 * 2 * 2 * np.pi * 10 * 2.5e-3
    daemon.cli("stop")
    daemon.wait_state("armed", 5.0)


def test_an_infeasible_profile_is_refused_naming_the_speed_and_nothing_moves(daemon):
    daemon.wait_state("armed", 5.0)
    r = daemon.cli("track", "profile", "offset_um=40", "lobes=20", "pv_um=40", check=False)
    assert r.returncode != 0
    msg = (r.stderr + r.stdout).strip()
    assert "feasible up to" in msg and "rpm" in msg and len(msg.splitlines()) == 1
    assert daemon.client.status()["state"] == "armed"


def test_a_file_key_is_refused_over_the_protocol(daemon):
    from ssgmt_rt.service.client import DaemonError

    with pytest.raises(DaemonError, match="does not read client files"):
        daemon.client.track({"kind": "profile", "file": "/etc/passwd", "offset_um": 40})
    assert daemon.client.status()["state"] == "armed"


def test_a_rig_without_a_spindle_refuses_the_angle_kinds_in_one_line(tmp_path):
    d = Running(tmp_path / "nospindle")
    try:
        d.cli("arm")
        time.sleep(0.2)
        r = d.cli("track", "profile", "offset_um=40", "lobes=2", "pv_um=20", check=False)
        msg = (r.stderr + r.stdout).strip()
        assert r.returncode != 0 and "no spindle" in msg and len(msg.splitlines()) == 1
        assert d.client.status()["state"] == "armed"
    finally:
        d.stop()
