"""The simulated rig in a process of its own (drivers/sim/process.py): the same samples as the
in-process rig for the same calls, calls and errors carried across, the child's life tied to the
parent's, and the configuration that selects it (only for the daemon: ``realtime=True``).

The daemon on it, as a real process: tests/system/test_daemon.py's end-to-end run is repeated there with
``rig.process.enabled`` (test_daemon_runs_on_the_rig_process_and_sigkill_makes_it_safe below)."""

from __future__ import annotations

import math
import os
import signal
import time

import pytest

from drivers.interface import Flag, RigError
from drivers.registry import rig_from_config
from drivers.sim.process import SimProcessRig
from drivers.sim.rig import SimRig
from ssgmt_rt.config import ConfigError, default_config_path, read_yaml

PERIOD_S = 2e-4


def sim_section(**process) -> dict:
    sec = dict(read_yaml(default_config_path("sim.yaml"))["rig"])
    if process:
        sec["process"] = process
    return sec


@pytest.fixture
def pair():
    a = rig_from_config(sim_section())
    b = rig_from_config(sim_section(enabled=True), realtime=True)
    assert isinstance(a, SimRig) and isinstance(b, SimProcessRig)
    yield a, b
    a.close()
    b.close()


def drive(rig, n: int, *, extra=None) -> list:
    """The loop's order: read, (the tick's calls), write; ``extra(rig, k)`` between read and write."""
    out = []
    for k in range(n):
        out.append(rig.read())
        if extra is not None:
            extra(rig, k)
        rig.write(
            1.2
            + 0.4 * math.sin(2 * math.pi * 3.0 * k * PERIOD_S)
            + 0.01 * math.sin(2 * math.pi * 170.0 * k * PERIOD_S)
        )
    return out


def test_same_samples_bit_for_bit_as_the_in_process_rig(pair):
    a, b = pair
    caps_a, caps_b = a.open(PERIOD_S), b.open(PERIOD_S)
    assert caps_a == caps_b

    def tick_calls(rig, k):  # what a supervisor and a fault do within a tick
        if k == 5:
            rig.enable_output(True)
        if k == 900:
            rig.set_load_force_n(40.0)
        if k == 1500:
            rig.amplifier.inject_fault("test: over-temperature")
        if k == 1510:
            rig.amplifier.clear_faults()
        if k == 1520:
            rig.enable_output(True)

    sa, sb = drive(a, 2000, extra=tick_calls), drive(b, 2000, extra=tick_calls)
    assert sa == sb  # every field of every sample, exactly
    assert any(s.flags & Flag.AMP_FAULT for s in sb[1500:1512])
    assert sb[-1].current_a > 0.5 and sb[-1].lockin_r_v > 0
    assert b.status()["amplifier"]["on"] and b.status()["process"]["pid"] > 0
    # a query sees the child's rig with the period under way already computed: one read ahead
    t_b = b.temperature_c()
    a.read()
    assert t_b == a.temperature_c() and b.read() == a._last_sample


def test_calls_after_the_write_take_effect_one_period_later(pair):
    """The child computes a period at the tick's write: a call after it reaches the next period
    (module docstring), a second write before the read too."""
    a, b = pair
    for r in pair:
        r.open(PERIOD_S)
        r.enable_output(True)
        r.write(1.0)
        r.read()
        r.write(1.0)
    a.enable_output(False)  # in-process: this period already has the output off
    b.enable_output(False)  # the process: the period under way had it on
    sa, sb = a.read(), b.read()
    assert sa.flags & Flag.AMP_DISABLED and not sb.flags & Flag.AMP_DISABLED
    b.write(1.0)
    assert b.read().flags & Flag.AMP_DISABLED
    b.write(2.0)  # the advance starts with 2.0 ...
    b.write(0.5)  # ... this one is the command of the period after
    assert b.read().t_s == pytest.approx(sb.t_s + 2 * PERIOD_S)


def test_errors_cross_the_process_boundary():
    r = rig_from_config(sim_section(enabled=True), realtime=True)
    with pytest.raises(RigError, match="capabilities"):
        r.capabilities()
    with pytest.raises(ValueError, match="period_s"):  # the child's SimRig refuses it
        r.open(0.123456)
    r.open(PERIOD_S)  # the same child, now open
    with pytest.raises(ValueError, match="finite current"):
        r.write(math.nan)
    with pytest.raises(ValueError, match="ambient_c"):
        r.set_ambient_c(1e6)
    r.write(0.1)
    assert r.read().seq == 1  # still in step
    r.close()
    r.close()  # idempotent
    with pytest.raises(RigError):
        r.read()
    r.safe()  # never raises


def test_a_dead_child_is_a_rig_error_that_names_its_exit():
    r = rig_from_config(sim_section(enabled=True, timeout_s=2.0), realtime=True)
    r.open(PERIOD_S)
    pid = r.status()["process"]["pid"]
    os.kill(pid, signal.SIGKILL)
    r._proc.wait(5)
    t0 = time.monotonic()
    with pytest.raises(RigError, match=r"exited with code -9"):
        r.write(0.5)
        r.read()
    assert time.monotonic() - t0 < 2.5
    r.safe()
    r.close()


def test_the_child_ignores_the_signals_meant_for_the_daemon():
    """`systemctl stop` sends SIGTERM to every process of the service, Ctrl-C SIGINT to the
    foreground group: the child keeps serving so that the daemon can still ramp to safe."""
    r = rig_from_config(sim_section(enabled=True), realtime=True)
    r.open(PERIOD_S)
    pid = r.status()["process"]["pid"]
    for sig in (signal.SIGTERM, signal.SIGINT):
        os.kill(pid, sig)
    time.sleep(0.3)
    assert r._proc.poll() is None
    r.write(0.2)
    assert r.read().seq == 1
    r.close()
    assert r._proc is None


def test_the_child_exits_and_goes_safe_when_its_parent_closes_the_socket():
    r = rig_from_config(sim_section(enabled=True), realtime=True)
    r.open(PERIOD_S)
    proc = r._proc
    r._sock.close()  # as when the parent dies: the child sees EOF
    assert proc.wait(10) == 0
    r._sock = None
    r.close()


def test_configuration_selects_it_only_for_the_daemon_and_checks_its_keys():
    sec = sim_section(enabled=True, cpus=[0], priority=0, timeout_s=0.5)
    assert isinstance(rig_from_config(sec), SimRig)  # simulated time: in-process
    assert isinstance(rig_from_config(sim_section(enabled=False), realtime=True), SimRig)
    with pytest.raises(ConfigError, match=r"rig\.process\.bogus"):
        rig_from_config(sim_section(bogus=1), realtime=True)
    with pytest.raises(ConfigError, match=r"rig\.process\.timeout_s"):
        rig_from_config(sim_section(enabled=True, timeout_s=-1), realtime=True)
    with pytest.raises(ConfigError, match=r"rig\.process\.bogus"):
        rig_from_config(sim_section(bogus=1))  # checked either way


def test_hosting_does_not_change_the_calibration_cache_key():
    """rig.process is how the rig is run, not what it is: the daemon on the process rig uses the
    calibration made for the in-process one."""
    from ssgmt_rt.experiments.simulate import _sim_rig_config

    cfg = read_yaml(default_config_path("sim.yaml"))
    with_proc = {**cfg, "rig": {**cfg["rig"], "process": {"enabled": True, "cpus": [0]}}}
    path = default_config_path("sim.yaml")
    assert _sim_rig_config(cfg, path) == _sim_rig_config(with_proc, path)


def _children(pid: int) -> list[int]:
    with open(f"/proc/{pid}/task/{pid}/children") as f:
        return [int(x) for x in f.read().split()]


def test_daemon_runs_on_the_rig_process_and_sigkill_makes_it_safe(tmp_path):
    """``ssgmt run`` with ``rig.process.enabled``: the CLI session of tests/system/test_daemon.py in short
    (arm, setpoint, track, telemetry without a gap); then SIGKILL: nothing in the daemon reacts,
    the rig's process sees its socket close, makes the output safe and exits."""
    import numpy as np

    from daemon_harness import Running, sim_config
    from ssgmt_rt.service.recording import load_recording

    cfg = sim_config(tmp_path)
    cfg["rig"]["process"] = {"enabled": True}
    d = Running(tmp_path, config=cfg)
    try:
        kids = _children(d.proc.pid)
        assert len(kids) == 1
        with open(f"/proc/{kids[0]}/cmdline") as f:
            assert "drivers.sim.process" in f.read()
        d.cli("arm")
        d.cli("setpoint", "50")
        time.sleep(1.0)
        assert d.client.status()["state"] == "running"
        d.cli("track", "sine", "amplitude_um=10", "frequency_hz=3", "offset_um=50")
        time.sleep(0.3)
        rec = tmp_path / "rec.npz"
        r = d.cli("telemetry", "--duration", "1.0", "--record", str(rec))
        assert "gaps=0" in r.stderr and "lost_ticks=0" in r.stderr
        data, _ = load_recording(rec)
        assert np.all(np.diff(data["tick"].astype(np.int64)) == 1)
        assert np.corrcoef(data["desired_um"], data["reference_um"])[0, 1] > 0.6
        assert np.nanmax(data["current_meas_a"]) > 0.1  # the child's amplifier drives

        d.proc.send_signal(signal.SIGKILL)
        d.proc.wait(10)
        deadline = time.monotonic() + 10
        while os.path.exists(f"/proc/{kids[0]}") and time.monotonic() < deadline:
            try:
                with open(f"/proc/{kids[0]}/stat") as f:
                    if f.read().split(")")[1].split()[0] == "Z":
                        break
            except OSError:
                break
            time.sleep(0.05)
        assert "output made safe, amplifier off" in d.log()
    finally:
        d.stop()


def test_sigterm_to_the_daemon_and_its_rig_process_ramps_to_safe_and_exits_0(tmp_path):
    """As `systemctl stop` does (SIGTERM to every process of the service): the daemon ramps the
    output to safe through its rig process, which ignored the signal, and both exit."""
    from daemon_harness import Running, sim_config

    cfg = sim_config(tmp_path)
    cfg["rig"]["process"] = {"enabled": True}
    d = Running(tmp_path, config=cfg)
    try:
        (child,) = _children(d.proc.pid)
        d.cli("arm")
        d.cli("setpoint", "50")
        time.sleep(1.0)
        assert d.client.status()["current_a"] > 0.5
        with d.client.subscribe(["event"]) as sub:
            time.sleep(0.2)
            for pid in (child, d.proc.pid):
                os.kill(pid, signal.SIGTERM)
            events = []
            end = time.monotonic() + 10
            while time.monotonic() < end and d.proc.poll() is None:
                m = sub.next(0.1)
                if m is not None:
                    events.append(m)
        assert d.proc.wait(20) == 0
        assert ("shutdown", "output safe, amplifier off") in [(e["kind"], e.get("status")) for e in events]
        deadline = time.monotonic() + 10
        while os.path.exists(f"/proc/{child}") and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not os.path.exists(f"/proc/{child}")
    finally:
        d.stop()


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs two CPUs")
def test_daemon_cpus_and_the_rig_process_cpus_are_applied(tmp_path):
    """daemon.cpus: every thread of the daemon but the loop's runs on them, those started at import
    (OpenBLAS's pool) too; the loop pins itself to loop.cpus; rig.process.cpus: the child's. A cpu_latency_us without daemon.cpus is a warning."""
    from daemon_harness import Running, sim_config

    cfg = sim_config(tmp_path, cpus=[0], cpu_latency_us=-1)
    cfg["loop"]["cpus"] = [1]
    cfg["rig"]["process"] = {"enabled": True, "cpus": [1]}  # not what it inherits
    d = Running(tmp_path / "a", config=cfg)
    try:
        tids = [int(t) for t in os.listdir(f"/proc/{d.proc.pid}/task")]
        masks = [os.sched_getaffinity(t) for t in tids]
        assert masks.count({1}) == 1  # the loop thread
        assert all(m == {0} for m in masks if m != {1}) and len(masks) > 3, masks
        (child,) = _children(d.proc.pid)
        assert os.sched_getaffinity(child) == {1}
    finally:
        d.stop()
    cfg = sim_config(tmp_path, cpu_latency_us=0)
    d = Running(tmp_path / "b", config=cfg)
    try:
        warnings = d.client.status()["loop"]["warnings"]
        assert any("daemon.cpu_latency_us needs daemon.cpus" in w for w in warnings)
    finally:
        d.stop()
