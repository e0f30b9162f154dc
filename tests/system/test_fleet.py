"""Two real daemons (axes ``x`` and ``z``, 1 kHz, the harness's tolerant miss limit) and the fleet
CLI as a user types it: status of both, a coordinated ``track --start-at`` whose first tick of
motion is within 2 ms on both axes (from their telemetry), a miswired fleet file noticed, the
software interlock stopping one axis when the other faults, and one daemon stopped: its row says
unavailable, the exit status is non-zero, the other row is intact."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import yaml

from daemon_harness import Running, collect, env, nodeid, record, run_cli

SINE = ["sine", "amplitude_um=10", "frequency_hz=2", "offset_um=40"]


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fleet")
    ds = {}
    try:
        for name in ("x", "z"):
            ds[name] = Running(tmp / name, axis=name)
        path = tmp / "fleet.yaml"
        path.write_text(
            yaml.safe_dump(
                {
                    "axes": {n: {"config": str(d.cfg_path)} for n, d in ds.items()},
                    "timeout_s": 3,
                    "interlock": {"action": "stop", "poll_s": 0.05},
                }
            )
        )
        yield ds, path
    finally:
        for d in ds.values():
            d.stop()


def fleet_cli(path, *args, check=True):
    return run_cli("fleet", *args, "--fleet", str(path), check=check)


def to_idle(ds):
    for d in ds.values():
        st = d.client.status()
        if st["state"] == "fault":
            deadline = time.monotonic() + 5
            while d.client.status()["state"] == "fault" and time.monotonic() < deadline:
                try:
                    d.client.reset()
                except Exception:
                    time.sleep(0.05)
        elif st["state"] in ("armed", "running"):
            d.client.disarm()
        d.wait_state("idle")


def test_status_json_shows_both_axes_with_their_loop_figures(fleet):
    ds, path = fleet
    r = fleet_cli(path, "status", "--json")
    out = json.loads(r.stdout)
    assert out["ok"] is True and set(out["axes"]) == {"x", "z"}
    for name, d in ds.items():
        row = out["axes"][name]
        st = row["result"]
        assert row["ok"] and st["axis"] == name and st["state"] == "idle"
        assert st["daemon"]["pid"] == d.proc.pid
        assert st["loop"]["rate_hz"] == 1000 and st["loop"]["ticks"] > 0
    table = fleet_cli(path, "status").stdout.splitlines()
    assert table[0].split()[:3] == ["axis", "state", "mode"]
    assert [ln.split()[0:2] for ln in table[1:]] == [["x", "idle"], ["z", "idle"]]
    assert "1000 Hz" in table[1] and "1000 Hz" in table[2]


def _first_motion_wall(msgs, hold_um: float, period_s: float) -> tuple[int, float]:
    """The first tick after the hold at ``hold_um`` whose desired value leaves it, and that tick's
    deadline in wall time (from its frame's t_wall0, minus the first row's lateness and compute)."""
    ticks, walls, desired = [], [], []
    for m in msgs:
        if m.get("topic") != "state" or not m["n"]:
            continue
        c = m["cols"]
        base = m["t_wall0"] - (float(c["late_us"][0]) + float(c["compute_us"][0])) * 1e-6
        ticks.append(c["tick"])
        walls.append(base + (c["tick"] - m["tick0"]) * period_s)
        desired.append(c["desired_um"])
    tick, wall, d = (np.concatenate(a) for a in (ticks, walls, desired))
    held = np.isfinite(d) & (np.abs(d - hold_um) < 1e-9)
    i_hold = np.flatnonzero(held)
    assert len(i_hold) > 50, "no hold before the start"
    after = np.flatnonzero(~held & (np.arange(len(d)) > i_hold[0]) & np.isfinite(d))
    assert len(after), "no motion after the hold"
    i = int(after[0])
    assert held[i - 1], "the trajectory did not start from the hold"
    return int(tick[i]), float(wall[i])


def test_fleet_track_start_at_starts_both_axes_within_2_ms(fleet, request):
    ds, path = fleet
    to_idle(ds)
    fleet_cli(path, "arm")
    subs = {n: d.client.subscribe(["state"]) for n, d in ds.items()}
    got: dict[str, list] = {}
    try:
        time.sleep(0.3)  # the subscriptions are joined
        t_start = time.time() + 1.5
        threads = [
            threading.Thread(target=lambda n=n: got.__setitem__(n, collect(subs[n], lambda m: False, 2.6)))
            for n in ds
        ]
        for t in threads:
            t.start()
        r = fleet_cli(path, "track", *SINE, "--start-at", f"{t_start:.6f}", "--json")
        for t in threads:
            t.join()
    finally:
        for s in subs.values():
            s.close()
    out = json.loads(r.stdout)
    assert out["ok"] and all(out["axes"][n]["result"]["start_at"] == pytest.approx(t_start) for n in ds)
    first = {n: _first_motion_wall(got[n], 40.0, 1e-3) for n in ds}
    dt = abs(first["x"][1] - first["z"][1])
    for n, (_, wall) in first.items():
        assert t_start - 1e-3 <= wall <= t_start + 3e-3, (n, wall - t_start)
    assert dt <= 2e-3, first
    record(
        "fleet",
        "coordinated start of two axes (track --start-at)",
        nodeid(request),
        f"first tick of motion {1e3 * dt:.3f} ms apart; x {1e3 * (first['x'][1] - t_start):+.3f} ms, "
        f"z {1e3 * (first['z'][1] - t_start):+.3f} ms from start_at",
        dt_s=dt,
    )
    r = fleet_cli(path, "stop")
    assert "x     ok" in r.stdout and "z     ok" in r.stdout
    fleet_cli(path, "disarm")
    for d in ds.values():
        d.wait_state("idle")


def test_start_at_in_the_past_or_too_soon_is_refused_naming_the_bound(fleet):
    from ssgmt_rt.service.client import DaemonError

    ds, path = fleet
    to_idle(ds)
    fleet_cli(path, "arm")
    try:
        r = fleet_cli(path, "track", *SINE, "--start-at", f"{time.time() - 1:.6f}", check=False)
        assert r.returncode == 2 and "--start-at: -1." in r.stderr and "in the future" in r.stderr
        traj = {"kind": "sine", "amplitude_um": 10, "frequency_hz": 2, "offset_um": 80}
        c = ds["x"].client
        for start_at, words in (
            (time.time() - 0.5, "start_at must be in the future, at most 3600 s"),
            (time.time() + 7200, "at most 3600 s ahead"),
            (time.time() + 0.03, "start later"),
        ):
            with pytest.raises(DaemonError) as ei:
                c.call("track", trajectory=traj, start_at=start_at)
            assert ei.value.code == "out_of_range" and words in ei.value.message, ei.value
        assert c.status()["state"] == "armed"  # nothing moved
        r = run_cli("track", *SINE, "--start-at", "soon", "--config", str(ds["x"].cfg_path), check=False)
        assert r.returncode == 2 and "--start-at: expected Unix seconds" in r.stderr
    finally:
        fleet_cli(path, "disarm")


def test_a_miswired_fleet_file_is_noticed_and_nothing_is_sent(fleet, tmp_path, request):
    ds, path = fleet
    to_idle(ds)
    x, z = ds["x"].client, ds["z"].client
    wrong = tmp_path / "wrong.yaml"  # the two axes' endpoints swapped
    wrong.write_text(
        yaml.safe_dump(
            {
                "axes": {
                    "x": {"command_endpoint": z.command_endpoint, "telemetry_endpoint": z.telemetry_endpoint},
                    "z": {"command_endpoint": x.command_endpoint, "telemetry_endpoint": x.telemetry_endpoint},
                }
            }
        )
    )
    r = run_cli("fleet", "arm", "--json", "--fleet", str(wrong), check=False)
    assert r.returncode == 1, r.stdout
    out = json.loads(r.stdout)
    for name, other in (("x", "z"), ("z", "x")):
        err = out["axes"][name]["error"]
        assert err["code"] == "miswired", err
        assert f"is axis '{other}', the fleet file says '{name}'" in err["message"]
    assert x.status()["state"] == "idle" and z.status()["state"] == "idle"  # nothing sent
    record(
        "fleet",
        "fleet file names the wrong daemon for an axis",
        nodeid(request),
        "row `miswired` naming both axis names, nothing sent to it, exit 1",
    )
    bad = tmp_path / "bad.yaml"
    bad.write_text("axes: {X!: {config: a.yaml}}\n")
    r = run_cli("fleet", "status", "--fleet", str(bad), check=False)
    assert (
        r.returncode == 2 and "axes.X!: an axis name must match" in r.stderr and "Traceback" not in r.stderr
    )


def test_interlock_stops_the_other_axis_when_one_faults(fleet, request):
    ds, path = fleet
    to_idle(ds)
    for d in ds.values():
        d.client.arm()
        d.client.setpoint(45)
    ds["x"].wait_state("running")
    ds["z"].wait_state("running")
    proc = subprocess.Popen(
        [sys.executable, "-m", "ssgmt_rt", "fleet", "interlock", "--fleet", str(path), "--duration", "6"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env(),
    )
    try:
        line = proc.stdout.readline()  # "watching x, z; ..." once subscribed
        assert "watching x, z" in line, line + (proc.stderr.read() if proc.poll() is not None else "")
        time.sleep(0.5)  # the subscriptions are joined
        ds["x"].client.call("debug_fault", fault={"kind": "over_temperature", "duration_s": 0.3})
        ds["x"].wait_state("fault", 5)
        try:
            ds["z"].wait_state("armed", 5)  # stopped: back at rest, holding the bias
        finally:
            proc.send_signal(2)
            out, err = proc.communicate(timeout=20)
        assert "x: fault" in out and "stop on z" in out, out + err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert "x: fault" in out and "stop on z" in out, out + err
    record(
        "fleet",
        "a fault on one axis (interlock running)",
        nodeid(request),
        "the interlock process stops the other axis (running -> armed, holding the bias); the "
        "faulted axis stays latched until reset",
    )
    to_idle(ds)


def test_one_daemon_stopped_its_row_says_unavailable_and_the_exit_is_non_zero(fleet, request):
    ds, path = fleet
    to_idle(ds)
    ds["z"].stop()
    r = fleet_cli(path, "status", "--json", check=False)
    assert r.returncode == 1
    out = json.loads(r.stdout)
    assert out["ok"] is False
    assert out["axes"]["z"]["ok"] is False and out["axes"]["z"]["error"]["code"] == "unavailable"
    x = out["axes"]["x"]
    assert x["ok"] and x["result"]["state"] == "idle" and x["result"]["loop"]["rate_hz"] == 1000
    assert "1 of 2 axes failed: z" in r.stderr
    table = fleet_cli(path, "status", check=False).stdout.splitlines()
    assert table[1].split()[:2] == ["x", "idle"] and table[2].split()[:2] == ["z", "unavailable"]
    r = fleet_cli(path, "arm", "--axis", "x", "--json")
    assert json.loads(r.stdout)["axes"]["x"]["result"]["state"] == "armed"
    ds["x"].client.disarm()
    record(
        "fleet",
        "one axis's daemon stopped",
        nodeid(request),
        "its row `unavailable` with the reason, the other row intact (state, loop figures), exit 1",
    )
