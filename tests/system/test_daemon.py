"""The daemon as a real process on the simulated rig, driven by the CLI as a user types it.

The controller in these runs is a test stand-in (tests/standins_loop.py: a PI on the laser, plugged
in through ``daemon.controller_factory``) so the daemon can be exercised without calibrated models;
the real composite controller is exercised by test_daemon_composite.py.
"""

from __future__ import annotations

import signal
import socket
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import yaml

from ssgmt_rt.service.client import DaemonError
from ssgmt_rt.service.recording import load_recording

from daemon_harness import Running, nodeid, record


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    d = Running(tmp_path_factory.mktemp("daemon"))
    yield d
    d.stop()


def test_a_user_session_through_the_cli(daemon):
    st = yaml.safe_load(daemon.cli("status", "--json", subprocess_=True).stdout)
    assert st["state"] == "idle" and st["loop"]["rate_hz"] == 1000 and st["loop"]["ticks"] > 0
    for key in ("p50", "p99", "max"):
        assert key in st["loop"]["late_us"] and key in st["loop"]["compute_us"]
    assert "overruns" in st["loop"] and st["mode"] == "hybrid"
    table = daemon.cli("status").stdout
    assert "state" in table and "late" in table and "p99" in table
    wait = next(line for line in table.splitlines() if line.startswith("wait "))
    assert wait.split(None, 1)[1] == f"{st['loop']['wait_policy']}, " + (
        f"SCHED_FIFO {st['loop']['priority']}" if st["loop"]["priority"] else "normal scheduling"
    )

    r = daemon.cli("setpoint", "40", check=False, subprocess_=True)  # illegal transition
    assert r.returncode == 2
    assert "illegal_state: setpoint is allowed in state armed, running; the state is idle" in r.stderr

    daemon.cli("arm")
    assert daemon.client.status()["state"] == "armed"
    r = daemon.cli("setpoint", "500", check=False)  # beyond the stroke
    assert r.returncode == 2 and "out_of_range" in r.stderr and "[0, 90] um" in r.stderr

    daemon.cli("setpoint", "50")
    time.sleep(1.0)
    st = daemon.client.status()
    assert st["state"] == "running" and st["desired_um"] == pytest.approx(50.0)

    daemon.cli("track", "sine", "amplitude_um=10", "frequency_hz=3", "offset_um=50")
    time.sleep(0.3)  # the move onto the sine (0 um)
    rec = daemon.tmp / "rec.npz"
    r = daemon.cli("telemetry", "--duration", "1.5", "--record", str(rec))
    assert "gaps=0" in r.stderr and "lost_ticks=0" in r.stderr
    data, enums = load_recording(rec)
    tick = data["tick"].astype(np.int64)
    assert len(tick) == 1500 and np.all(np.diff(tick) == 1)  # no tick missing
    d = data["desired_um"]
    assert np.nanmax(d) == pytest.approx(60.0, abs=0.2) and np.nanmin(d) == pytest.approx(40.0, abs=0.2)
    assert np.corrcoef(d, data["reference_um"])[0, 1] > 0.6  # the rig follows (a slow PI)
    assert {enums["state"][int(c)] for c in data["state"]} == {"running"}

    r = daemon.cli("telemetry", "--count", "250", "--every", "50")
    rows = [ln for ln in r.stdout.splitlines()[1:] if ln.strip()]
    assert len(rows) == 5 and all("running" in ln for ln in rows)

    png = daemon.tmp / "rec.png"
    r = daemon.cli("plot", str(rec), "--out", str(png))
    assert png.stat().st_size > 10_000

    daemon.cli("stop")
    daemon.wait_state("armed")
    daemon.cli("disarm")
    st = daemon.wait_state("idle")
    time.sleep(0.3)
    assert daemon.client.status()["output_on"] is False


def _expect(client, code, cmd, **args):
    with pytest.raises(DaemonError) as ei:
        client.call(cmd, **args)
    assert ei.value.code == code, ei.value
    return ei.value.message


def test_bad_input_gets_errors_and_leaves_the_daemon_running(daemon):
    c = daemon.client
    ticks0 = c.status()["loop"]["ticks"]
    assert "unknown command 'fly'" in _expect(c, "unknown_command", "fly")
    assert "um must be a number" in _expect(c, "bad_argument", "setpoint", um="forty")
    assert "must be finite" in _expect(c, "bad_argument", "setpoint", um=float("nan"))
    assert "unknown argument 'speed'" in _expect(c, "bad_argument", "setpoint", um=40, speed=3)
    assert "is required" in _expect(c, "bad_argument", "setpoint")
    assert "trajectory.kind" in _expect(c, "bad_argument", "track", trajectory={"kind": "spiral"})
    assert "reset is allowed in state fault" in _expect(c, "illegal_state", "reset")
    c.arm()
    assert "beyond the stroke" in _expect(c, "out_of_range", "setpoint", um=1e4)
    assert "beyond the stroke" in _expect(
        c,
        "out_of_range",
        "track",
        trajectory={"kind": "sine", "amplitude_um": 80, "frequency_hz": 1, "offset_um": 50},
    )
    assert "arm is allowed in state idle" in _expect(c, "illegal_state", "arm")
    assert "unknown mode" in _expect(c, "bad_argument", "mode", name="warp")
    assert "unknown parameter" in _expect(c, "bad_argument", "set_params", params={"kd": 1})
    c.disarm()
    # malformed frames
    for payload in (
        b"\xc1\xc1\xc1",
        b"",
        msgpack.packb([1, 2, 3]),
        msgpack.packb({"cmd": 5}),
        msgpack.packb({"v": 99, "cmd": "ping"}),
        b"\x81" * 5000,
    ):
        reply = c.call_raw(payload)
        assert reply["ok"] is False and reply["error"]["code"] == "bad_request", reply
    # a client that vanishes mid-request
    import zmq

    ctx = zmq.Context.instance()
    s = ctx.socket(zmq.DEALER)
    s.connect(c.command_endpoint)
    s.send_multipart([b"", msgpack.packb({"v": 1, "id": 1, "cmd": "status"})])
    s.close(0)
    # still there, still ticking, nothing changed
    assert c.ping()["pong"] is True
    st = c.status()
    assert st["state"] == "idle" and st["loop"]["ticks"] > ticks0 and st["loop"]["running"]
    assert st["daemon"]["request_errors"] >= 15


def _events(sub, seconds):
    out = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        m = sub.next(0.1)
        if m is not None:
            out.append(m)
    return out


def test_stats_and_model_frames_come_at_their_rates_with_the_loops_figures(daemon):
    """``stats`` at daemon.stats_hz (10 Hz) with the loop's counters, ``model`` at model_hz (1 Hz);
    both made by the loop's thread (Daemon._make_observer), numbered without a gap."""
    with daemon.client.subscribe(["stats", "model"]) as sub:
        msgs = _events(sub, 2.3)
    stats = [m for m in msgs if m["topic"] == "stats"]
    models = [m for m in msgs if m["topic"] == "model"]
    assert 18 <= len(stats) <= 25 and 1 <= len(models) <= 3
    assert [m["seq"] for m in stats] == list(range(stats[0]["seq"], stats[0]["seq"] + len(stats)))
    ticks = [m["loop"]["ticks"] for m in stats]
    assert all(90 <= b - a <= 110 for a, b in zip(ticks, ticks[1:]))  # 1 kHz / 10 Hz
    last = stats[-1]
    assert last["loop"]["rate_hz"] == 1000 and last["loop"]["late_us"]["p99"] > 0
    assert last["telemetry"]["ticks_captured"] > 0 and last["state"] in ("idle", "armed", "running")
    # daemon.telemetry_sender: loop (the default): the loop's thread sends most frames itself
    tel = last["telemetry"]
    assert tel["frames_sent_by_loop"] > tel["frames_sent"] // 2
    assert "weights" in models[-1] and models[-1]["t_s"] > 0


def test_sigterm_ramps_to_safe_disables_the_amplifier_and_exits_0(daemon, request):
    """(Last user of the module's daemon: it ends it.)"""
    c = daemon.client
    c.arm()
    c.setpoint(60)
    time.sleep(0.6)
    sub = c.subscribe(["state", "event"])
    time.sleep(0.3)
    daemon.proc.send_signal(signal.SIGTERM)
    msgs = _events(sub, 3.0)
    rc = daemon.proc.wait(20)
    assert rc == 0
    states = [m for m in msgs if m["topic"] == "state"]
    events = [m for m in msgs if m["topic"] == "event"]
    cur = np.concatenate([m["cols"]["current_a"] for m in states])
    assert cur[0] > 0.5 and cur[-1] == 0.0  # was driving, ended at safe
    assert np.max(np.abs(np.diff(cur))) <= 20.0 * 1e-3 + 1e-9  # ramped at the current slew
    kinds = [(e["kind"], e.get("status"), e.get("new")) for e in events]
    assert ("state", None, "off") in kinds
    assert ("shutdown", "output safe, amplifier off", None) in kinds
    assert not Path(c.command_endpoint[len("ipc://") :]).exists()  # sockets removed
    names = states[-1]["enums"]["state"]
    st_col = np.concatenate([m["cols"]["state"] for m in states])
    off = np.array([names[int(k)] == "off" for k in st_col])
    i_off = int(np.argmax(off))
    n_ramp = int(np.count_nonzero(off & (cur > 0)))
    record(
        "process",
        "SIGTERM",
        nodeid(request),
        f"exit 0; from {cur[i_off]:.2f} A the command ramped to 0 A at <= 20 A/s in {n_ramp} ticks; "
        f"events state → off and `shutdown: output safe, amplifier off`; socket files removed",
    )


class NotifySocket:
    def __init__(self, path: Path):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.05)
        self.messages: list[tuple[float, str]] = []
        self._stop = False
        self.th = threading.Thread(target=self._run, daemon=True)
        self.th.start()

    def _run(self):
        while not self._stop:
            try:
                data = self.sock.recv(4096)
            except socket.timeout:
                continue
            except OSError:
                return
            self.messages.append((time.monotonic(), data.decode()))

    def times(self, key: str) -> list[float]:
        return [t for t, m in self.messages if key in m.split("\n")]

    def close(self):
        self._stop = True
        self.th.join(1)
        self.sock.close()


def test_notify_ready_watchdog_and_a_stalled_loop_stops_the_pings(tmp_path):
    ns = NotifySocket(tmp_path / "notify.sock")
    d = None
    try:
        d = Running(
            tmp_path / "wd",
            env_extra={"NOTIFY_SOCKET": str(tmp_path / "notify.sock"), "WATCHDOG_USEC": "200000"},
        )
        time.sleep(1.0)
        assert ns.times("READY=1"), ns.messages
        before = ns.times("WATCHDOG=1")
        assert len(before) >= 5  # every ~100 ms
        assert max(np.diff(before)) < 0.5
        t_stall = time.monotonic()
        d.client.call("debug_stall", seconds=1.5)  # test-only: block the loop
        time.sleep(2.5)
        after = ns.times("WATCHDOG=1")
        during = [t for t in after if t_stall + 0.2 < t < t_stall + 1.4]
        assert during == []  # no pings while stalled
        assert any(t > t_stall + 1.6 for t in after)  # back when the loop is
        assert any("STATUS=" in m for _, m in ns.messages)
        st = d.client.status()
        assert st["loop"]["overruns"] >= 1000 and st["loop"]["longest_miss_run"] >= 1000
        d.proc.send_signal(signal.SIGTERM)
        assert d.proc.wait(20) == 0
        time.sleep(0.1)
        assert ns.times("STOPPING=1")
    finally:
        if d is not None:
            d.stop()
        ns.close()


def test_debug_commands_are_refused_unless_enabled():
    """In-process: the request path alone (no sockets, no loop)."""
    from ssgmt_rt.service.daemon import Daemon
    from ssgmt_rt.service.protocol import encode_request, unpackb
    from standins_loop import FirstOrderRig, StandinController

    d = Daemon(
        {"daemon": {"runtime_dir": "/nonexistent"}}, rig=FirstOrderRig(), controller=StandinController()
    )
    reply = d.handle([b"peer", b"", encode_request("debug_stall", {"seconds": 1}, 3)])
    assert reply[:2] == [b"peer", b""]
    msg = unpackb(reply[-1])
    assert msg["id"] == 3 and msg["ok"] is False and msg["error"]["code"] == "not_supported"
    assert "allow_debug" in msg["error"]["message"]


def test_a_missing_c_accelerator_is_a_warning_naming_it(monkeypatch):
    """Without a C compiler at install the extensions are not built; the daemon still runs (their
    Python) and says which are missing, among its loop warnings (status and the event stream)."""
    import drivers.sim.plant as plant
    import ssgmt_rt.service.protocol as protocol
    from drivers.sim.rig import SimRig
    from ssgmt_rt.service.daemon import accelerator_warnings

    assert accelerator_warnings(SimRig()) == []
    monkeypatch.setattr(plant, "_fast", None)
    monkeypatch.setattr(protocol, "_wire", None)
    (w,) = accelerator_warnings(SimRig())
    assert "drivers.sim._fast" in w and "ssgmt_rt.service._wire" in w and "control" not in w
    assert "drivers.sim._fast" not in accelerator_warnings(object())[0]  # not a sim rig
