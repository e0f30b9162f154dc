"""Process faults of issue 6 on real daemon processes.

- SIGKILL: nothing in the daemon can react, so the output's safety is the amplifier drive's own
  watchdog. The simulated rig runs inside the daemon's process and dies with it, so it cannot show
  this; the lab rig can: here it runs on the fake cRIO target (tests/fakes/crio_server.py, its own
  process), whose watchdog (docs/CRIO-FRAMES.md, "Watchdog and the safe-output rule") must drive
  every AO to its safe value once no command frame has come for ``watchdog_ms``, on its own timer.
  The fake logs each trip (``--trip-log``): the test asserts that it tripped by its timer between
  ``WATCHDOG_MS`` and ``WATCHDOG_MS + TRIP_TOLERANCE_MS`` after the last frame the killed daemon
  sent, drive AO to 0 V. Then it speaks to the target from the daemon's UDP port and finds it
  tripped, AO at 0 V, and deaf to ENABLE without REARM. Then the daemon restarts: ``idle``, output
  off, no fault; ``arm`` re-arms.
- Restart and saved models: ``save_models`` → SIGKILL → restart: ``idle``, the saved models loaded
  (same SHA-256); a corrupted saved file is refused at start (exit 2, the file named) and by
  ``load_models``.
- A client that dies mid-request, subscribers that vanish or stall, a flood of commands: the loop's
  state and counters (ticks handed to telemetry, a keeping-up subscriber's lost ticks, the fault
  latch) are unaffected.
"""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import threading
import time

import msgpack
import pytest
import zmq

from daemon_harness import Running, env, free_port, nodeid, record, run_cli, sim_config
from ssgmt_rt.service.client import DaemonError

# -- SIGKILL: the drive's own watchdog (lab rig on the fake cRIO) ---------------------------------

WATCHDOG_MS = 200
#: how late the fake target's timer may trip after WATCHDOG_MS: it wakes 0.2 ms after the deadline,
#: the rest is the scheduler of a shared machine (measured ~1-2 ms late under load)
TRIP_TOLERANCE_MS = 20.0


def lab_config(tmp, udp_port: int, local_port: int) -> dict:
    from fakes import lab_fakes_config

    rig = lab_fakes_config(udp_port=udp_port)
    rig["host_paced"] = False  # a real-time target: its watchdog counts time
    rig["crio"]["udp"].update(watchdog_ms=WATCHDOG_MS, local_port=local_port, timeout_s=0.05)
    cfg = sim_config(tmp)
    cfg["rig"] = rig
    return cfg


def probe(local_port: int, target_port: int, flags: int, ao_v: float = 1.2):
    """One command frame from the daemon's address (the same target session) → the sample frame."""
    from drivers.lab import crio_udp as fr

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", local_port))
        s.connect(("127.0.0.1", target_port))
        s.settimeout(2.0)
        s.send(fr.pack_command(fr.CommandFrame(1, 0, flags, WATCHDOG_MS, (ao_v, 0.0, 0.0, 0.0))))
        return fr.unpack_sample(s.recv(256))
    finally:
        s.close()


def read_trips(path) -> list[dict]:
    """The fake target's trip log (fakes.crio_server --trip-log): one record per watchdog trip."""
    import json

    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def last_row(client) -> dict:
    with client.subscribe(["state"]) as sub:
        m = sub.next(5.0)
        assert m is not None
        return {k: v[-1] for k, v in m["cols"].items()}


def test_sigkill_the_targets_watchdog_makes_the_output_safe_and_restart_is_idle(tmp_path, request):
    from drivers.interface import Flag
    from drivers.lab import crio_udp as fr
    from fakes import LAB_FAKES_CONFIG, start_crio_server

    trip_log = tmp_path / "trips.jsonl"
    with start_crio_server(
        LAB_FAKES_CONFIG, "--trip-log", str(trip_log), physics="linear", idle_exit_s=30
    ) as port:
        local = free_port()
        cfg = lab_config(tmp_path, port, local)
        d = Running(tmp_path, config=cfg)
        try:
            c = d.client
            assert c.status()["rig"]["name"] == "lab rig on fakes"
            c.arm()
            c.setpoint(30)
            time.sleep(0.5)
            st = c.status()
            assert st["state"] == "running" and st["output_on"] and st["fault"] is None
            row = last_row(c)
            driven_a = float(row["current_meas_a"])
            assert driven_a > 0.3 and not int(row["flags"]) & int(Flag.WATCHDOG_TRIPPED)
            trips_before = len(read_trips(trip_log))  # e.g. a slow start, before arm re-armed
            t_before_kill = time.monotonic()
            d.proc.kill()  # SIGKILL: no ramp, no goodbye frame
            t_kill = time.monotonic()
            d.proc.wait(10)
            assert d.proc.returncode == -signal.SIGKILL
        finally:
            d.stop()
        time.sleep(max(0.0, t_kill + 1.5 * WATCHDOG_MS / 1e3 - time.monotonic()))
        # the target's own timer, with no frame to react to: when did the output go safe?
        trips = [t for t in read_trips(trip_log)[trips_before:] if t["t_trip_s"] > t_before_kill]
        assert len(trips) == 1, trips
        trip = trips[0]
        assert trip["by"] == "timer" and trip["watchdog_ms"] == WATCHDOG_MS
        # the killed daemon's last frame (as the fake stamped it on receipt: at most its wake-up
        # latency after the kill returned)
        assert trip["t_last_frame_s"] <= t_kill + TRIP_TOLERANCE_MS / 1e3
        gap_ms = trip["gap_ms"]
        assert WATCHDOG_MS < gap_ms <= WATCHDOG_MS + TRIP_TOLERANCE_MS, trip
        assert (trip["t_trip_s"] - t_before_kill) * 1e3 <= WATCHDOG_MS + TRIP_TOLERANCE_MS
        ao_before_v = trip["ao_before_v"][0]
        assert ao_before_v > 0.3 and trip["ao_after_v"][0] == 0.0  # driving (1 V/A) → safe 0 V
        f = probe(local, port, fr.CMD_ENABLE)  # ENABLE without REARM
        dt_ms = (time.monotonic() - t_kill) * 1e3
        assert f.status & fr.ST_WATCHDOG_TRIPPED and not f.status & fr.ST_OUTPUT_LIVE
        assert f.ao_v[0] == 0.0  # AO 0 = the drive, at its safe 0 V
        f2 = probe(local, port, fr.CMD_ENABLE)
        assert f2.status & fr.ST_WATCHDOG_TRIPPED and f2.ao_v[0] == 0.0  # latched until REARM

        # restart on the same target: idle, output off, no fault; arming re-arms the target
        d = Running(tmp_path, config=cfg)
        try:
            c = d.client
            st = c.status()
            assert st["state"] == "idle" and not st["output_on"] and st["fault"] is None
            time.sleep(0.3)
            assert c.status()["state"] == "idle"  # never back into motion
            # the fake's plant advances per frame: its current, frozen at the kill, decays over the
            # first frames of the new daemon (not asserted on the first rows, ~300 frames later)
            row = last_row(c)
            assert int(row["flags"]) & int(Flag.WATCHDOG_TRIPPED)  # still tripped, output safe
            assert abs(float(row["current_meas_a"])) < 0.01
            c.arm()
            time.sleep(0.3)
            st = c.status()
            assert st["state"] == "armed" and st["fault"] is None
            row = last_row(c)
            assert not int(row["flags"]) & int(Flag.WATCHDOG_TRIPPED)
            assert float(row["current_meas_a"]) > 0.5  # live again (bias 1.2 A)
            c.disarm()
            d.wait_state("idle")
        finally:
            assert d.stop() == 0
    record(
        "process",
        "SIGKILL",
        nodeid(request),
        f"driving {driven_a:.2f} A; killed; the fake target's own timer tripped {gap_ms:.1f} ms "
        f"after the daemon's last frame (watchdog {WATCHDOG_MS} ms, asserted <= "
        f"{WATCHDOG_MS + TRIP_TOLERANCE_MS:g} ms), drive AO {ao_before_v:.2f} V -> 0 V; a frame "
        f"{dt_ms:.0f} ms after the kill finds WATCHDOG_TRIPPED, OUTPUT_LIVE clear, drive AO 0 V, "
        f"and it stays so on ENABLE without REARM",
        trip_gap_ms=gap_ms,
        watchdog_ms=WATCHDOG_MS,
        tolerance_ms=TRIP_TOLERANCE_MS,
    )
    record(
        "process",
        "restart after SIGKILL",
        nodeid(request),
        "idle, output off, no fault, target still tripped (safe) until `arm` re-arms it",
    )


# -- restart with saved models --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def models_file(tmp_path_factory):
    from ssgmt_rt.control.params import save_models
    from standins_models import tiny_models

    path = tmp_path_factory.mktemp("models") / "cal.npz"
    save_models(tiny_models(), path)
    return path


def composite_config(tmp, models_file) -> dict:
    cfg = sim_config(tmp, models=str(models_file), controller_factory="")
    return cfg


def test_restart_is_idle_and_reloads_the_saved_models_and_a_corrupt_file_is_refused(
    tmp_path, models_file, request
):
    from ssgmt_rt.control.params import load_models
    from ssgmt_rt.service.models import file_sha256

    cfg = composite_config(tmp_path, models_file)
    d = Running(tmp_path, config=cfg)
    try:
        st = d.client.status()
        assert st["models"]["source"] == "config" and st["models"]["path"] == str(models_file)
        r = d.cli("save-models", "--json")  # as typed: the default file
        saved = tmp_path / "state" / "models.npz"
        assert str(saved) in r.stdout and saved.exists()
        sha = file_sha256(saved)
        prov = load_models(saved).provenance["saved_by_daemon"]
        assert prov["based_on_sha256"] == file_sha256(models_file)
        d.client.arm()
        time.sleep(0.2)
        d.proc.kill()
        d.proc.wait(10)
    finally:
        d.stop()
    d = Running(tmp_path, config=cfg)  # stale socket files: no matter
    try:
        st = d.client.status()
        assert st["state"] == "idle" and not st["output_on"] and st["fault"] is None
        assert st["models"] == {**st["models"], "source": "saved", "path": str(saved), "sha256": sha}
        # a load of a corrupt file is refused, the controller stays
        bad = tmp_path / "bad.npz"
        raw = bytearray(saved.read_bytes())
        raw[len(raw) // 2] ^= 0xFF
        bad.write_bytes(bytes(raw))
        with pytest.raises(DaemonError) as ei:
            d.client.load_models(bad)
        assert ei.value.code == "bad_argument" and str(bad) in ei.value.message
        assert d.client.status()["models"]["sha256"] == sha
    finally:
        assert d.stop() == 0
    load_msg = ei.value.message
    # the saved file corrupted: the daemon refuses to start, naming the file and what to do
    saved.write_bytes(bad.read_bytes())
    r = run_cli("run", "--config", str(tmp_path / "daemon.yaml"), check=False, subprocess_=True, env=env())
    assert r.returncode == 2, r.stderr
    assert f"daemon.state_dir: {saved}: the saved models are refused" in r.stderr
    assert "checksum mismatch" in r.stderr or "not a readable parameter file" in r.stderr
    assert "Move the file away" in r.stderr
    record(
        "process",
        "restart",
        nodeid(request),
        "after save-models and SIGKILL: starts idle, output off, no fault, with the saved models "
        "(same SHA-256)",
    )
    short = (
        r.stderr.strip()
        .splitlines()[-1]
        .replace(str(tmp_path), "<tmp>")
        .replace(str(models_file.parent), "<models>")
    )
    record(
        "process",
        "corrupt saved models",
        nodeid(request),
        f"start refused, exit 2: `{short}`; load_models replies "
        f"`bad_argument: {load_msg.replace(str(tmp_path), '<tmp>')}`",
    )


def test_saved_models_of_another_calibration_are_not_used(tmp_path, models_file):
    from ssgmt_rt.control.params import load_models, save_models
    import dataclasses

    other = tmp_path / "other.npz"
    m = load_models(models_file)
    save_models(dataclasses.replace(m, provenance={**m.provenance, "note": "another"}), other)
    (tmp_path / "state").mkdir()
    saved = tmp_path / "state" / "models.npz"
    save_models(dataclasses.replace(m, provenance={"saved_by_daemon": {"based_on_sha256": "0" * 64}}), saved)
    d = Running(tmp_path, config=composite_config(tmp_path, other))
    try:
        st = d.client.status()
        assert st["models"]["source"] == "config" and st["models"]["path"] == str(other)
        assert any("adapted from another calibration" in w for w in st["loop"]["warnings"])
    finally:
        d.stop()


# -- clients and subscribers that misbehave, floods -----------------------------------------------------


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    # 1 s of state frames queued per subscriber at most: a stalled one is cut off within the test
    d = Running(tmp_path_factory.mktemp("misbehave"), telemetry_hwm=500)
    yield d
    d.stop()


class Keeper(threading.Thread):
    """A subscriber that keeps up: reads every state frame and counts lost ticks."""

    def __init__(self, client):
        super().__init__(daemon=True)
        self.sub = client.subscribe(["state"])
        self.stop_event = threading.Event()
        self.ticks = 0

    def run(self):
        while not self.stop_event.is_set():
            m = self.sub.next(0.05)
            if m is not None:
                self.ticks += m["n"]

    def finish(self):
        self.stop_event.set()
        self.join(2)
        self.sub.close()
        return self.sub


CHILD = r"""
import os, sys, time, msgpack, zmq
ctx = zmq.Context()
mode, ep = sys.argv[1], sys.argv[2]
if mode == "request":                     # send requests, then die before any reply arrives
    s = ctx.socket(zmq.DEALER); s.connect(ep)
    for i in range(50):
        s.send_multipart([b"", msgpack.packb({"v": 1, "id": i, "cmd": "status"})])
    time.sleep(0.01)
    os.kill(os.getpid(), 9)
else:                                     # subscribe, read a little, die
    s = ctx.socket(zmq.SUB); s.setsockopt(zmq.SUBSCRIBE, b""); s.connect(ep)
    s.recv_multipart(); print("subscribed", flush=True)
    time.sleep(0.2)
    os.kill(os.getpid(), 9)
"""


def test_misbehaving_clients_and_subscribers_and_floods_do_not_disturb_the_loop(daemon, request):
    c = daemon.client
    c.arm()
    c.track({"kind": "sine", "amplitude_um": 10, "frequency_hz": 2, "offset_um": 45})
    time.sleep(0.3)
    keeper = Keeper(c)
    keeper.start()
    time.sleep(0.3)
    st0 = c.status()
    tel0 = st0["telemetry"]
    assert st0["state"] == "running"

    # 1. clients that die mid-request (a killed process with requests in flight)
    for _ in range(3):
        p = subprocess.run(
            [sys.executable, "-c", CHILD, "request", c.command_endpoint], env=env(), timeout=30
        )
        assert p.returncode == -9
    # 2. subscribers: one killed while subscribed, one that stalls (never reads) with a tiny HWM
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, "subscribe", c.telemetry_endpoint],
        env=env(),
        stdout=subprocess.PIPE,
        text=True,
    )
    assert child.stdout.readline().strip() == "subscribed"
    ctx = zmq.Context()
    stalled = ctx.socket(zmq.SUB)
    stalled.setsockopt(zmq.RCVHWM, 5)
    stalled.setsockopt(zmq.SUBSCRIBE, b"")
    stalled.connect(c.telemetry_endpoint)
    # 3. a flood: 4 clients pipelining 500 requests each (status, ping, invalid, setpoints)
    payloads = [
        msgpack.packb({"v": 1, "id": i, "cmd": cmd, "args": args})
        for i, (cmd, args) in enumerate(
            [
                ("status", {}),
                ("ping", {}),
                ("get_params", {}),
                ("fly", {}),
                ("setpoint", {"um": "x"}),
                ("setpoint", {"um": 45.0}),
            ]
            * 84
        )
    ][:500]
    replies = []

    def flood():
        s = ctx.socket(zmq.DEALER)
        s.connect(c.command_endpoint)
        for p in payloads:
            s.send_multipart([b"", p])
        got = 0
        while got < len(payloads) and s.poll(10_000):
            s.recv_multipart()
            got += 1
        replies.append(got)
        s.close(0)

    flooders = [threading.Thread(target=flood) for _ in range(4)]
    for t in flooders:
        t.start()
    for t in flooders:
        t.join(60)
    child.wait(10)
    time.sleep(1.0)  # the stalled subscriber falls far behind
    from ssgmt_rt.service.protocol import decode_frame

    stalled_got, stalled_gaps, last = 0, 0, None
    while not stalled_gaps and stalled_got < 5000 and stalled.poll(20):  # until its first gap
        m = decode_frame(stalled.recv_multipart())
        stalled_got += 1
        if m["topic"] == "state":
            stalled_gaps += last is not None and m["seq"] != last + 1
            last = m["seq"]
    stalled.close(0)
    ctx.term()
    time.sleep(0.2)
    st = c.status()
    sub = keeper.finish()
    tel = st["telemetry"]
    assert replies == [500] * 4  # every request of the flood answered
    assert st["state"] == "running" and st["fault"] is None and st["loop"]["running"]
    assert tel["ticks_dropped"] == tel0["ticks_dropped"]  # the loop never waited for telemetry
    assert sub.lost_ticks == 0 and sub.gaps == 0 and keeper.ticks > 1000  # the keeper lost nothing
    assert stalled_gaps >= 1  # the staller was cut off at its HWM, alone
    assert st["daemon"]["requests"] - st0["daemon"]["requests"] >= 4 * 500 + 3 * 50
    ticks = st["loop"]["ticks"] - st0["loop"]["ticks"]
    misses = st["loop"]["overruns"] - st0["loop"]["overruns"]
    c.stop()
    daemon.wait_state("armed")
    c.disarm()
    daemon.wait_state("idle")
    obs = (
        f"state running, no fault; ticks_dropped +0; a keeping-up subscriber lost 0 of "
        f"{keeper.ticks} ticks; all 2000 flood requests answered ({misses} overruns in "
        f"{ticks} ticks meanwhile, a loaded shared machine: not asserted)"
    )
    record(
        "process",
        "client dies mid-request",
        nodeid(request),
        "3 killed processes with 50 requests in flight each: " + obs,
    )
    record(
        "process",
        "subscriber vanishes or stalls",
        nodeid(request),
        f"one killed while subscribed, one not reading for seconds (cut off at the HWM: a gap "
        f"after {stalled_got} messages when it read again): " + obs,
    )
    record(
        "process",
        "flood of commands",
        nodeid(request),
        "4 clients x 500 pipelined requests (status, ping, get_params, unknown, wrong type, "
        "setpoint): " + obs,
    )
