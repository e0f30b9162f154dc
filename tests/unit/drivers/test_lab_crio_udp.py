"""cRIO UDP transport: the frame layout of docs/CRIO-FRAMES.md and the host's behaviour against the
fake target (a real UDP server in another process)."""

from __future__ import annotations

import math
import socket
import struct
import time

import pytest

from drivers.interface import Flag, RigError
from drivers.lab import crio_udp as fr
from drivers.lab.common import INPUT_FIELDS, load_channels
from drivers.lab.crio_udp import CrioUdp, CrioUdpConfig
from ssgmt_rt.config import ConfigError, load_section, read_yaml

from fakes import LAB_FAKES_CONFIG, start_crio_server

CFG = read_yaml(LAB_FAKES_CONFIG)["rig"]["crio"]
INPUTS = load_channels(CFG["inputs"], "rig.crio.inputs", tuple(INPUT_FIELDS), "slot")
OUTPUTS = load_channels(CFG["outputs"], "rig.crio.outputs", ("drive",), "slot")


def make(port: int, **kw) -> CrioUdp:
    udp = {
        "host": "127.0.0.1",
        "port": port,
        "local_host": "127.0.0.1",
        "timeout_s": 0.2,
        "open_timeout_s": 5.0,
        "watchdog_ms": 5000,
        **kw,
    }
    return CrioUdp(INPUTS, OUTPUTS, load_section(CrioUdpConfig, udp, "rig.crio.udp"))


# --- the frame layout, byte by byte (what the LabVIEW side is built from) -------------------


def test_command_frame_layout():
    data = fr.pack_command(
        fr.CommandFrame(
            seq=0x01020304,
            ack=0x0A0B0C0D,
            flags=fr.CMD_ENABLE | fr.CMD_REARM,
            watchdog_ms=20,
            ao_v=(1.5, -2.0),
        )
    )
    assert len(data) == 36
    assert data[0:4] == b"SSGC"
    assert data[4:6] == b"\x00\x02"  # version 2, big-endian
    assert data[6:8] == b"\x00\x03"  # ENABLE | REARM
    assert data[8:12] == b"\x01\x02\x03\x04"  # seq
    assert data[12:16] == b"\x0a\x0b\x0c\x0d"  # ack
    assert data[16:18] == b"\x00\x14"  # watchdog 20 ms
    assert data[18:20] == b"\x00\x00"
    assert data[20:24] == struct.pack(">f", 1.5) and data[24:28] == struct.pack(">f", -2.0)
    assert data[28:36] == bytes(8)  # unused AO are 0.0
    assert fr.unpack_command(data).seq == 0x01020304


def test_sample_frame_layout():
    ai = tuple(float(i) for i in range(8))
    data = fr.pack_sample(
        fr.SampleFrame(
            status=fr.ST_OUTPUT_LIVE | fr.ST_WATCHDOG_TRIPPED,
            seq=7,
            cmd_seq=9,
            t_us=0x0102030405060708,
            ai_v=ai,
            ao_v=(0.25, 0, 0, 0),
            enc_count=-2,
            enc_index_latch=0x01020304,
            enc_index_count=-1,
            enc_age_us=250,
        )
    )
    assert len(data) == 88
    assert data[0:4] == b"SSGS" and data[4:6] == b"\x00\x02" and data[6:8] == b"\x00\x03"
    assert data[8:12] == b"\x00\x00\x00\x07" and data[12:16] == b"\x00\x00\x00\x09"
    assert data[16:24] == bytes(range(1, 9))  # u64 t_us
    assert data[24 + 4 * 3 : 24 + 4 * 4] == struct.pack(">f", 3.0)
    assert data[56:60] == struct.pack(">f", 0.25)
    assert data[72:76] == b"\xff\xff\xff\xfe"  # i32 encoder count
    assert data[76:80] == b"\x01\x02\x03\x04"  # i32 count at the last index pulse
    assert data[80:84] == b"\xff\xff\xff\xff"  # i32 index count (-1: one reverse pass)
    assert data[84:88] == b"\x00\x00\x00\xfa"  # u32 latch age 250 us
    back = fr.unpack_sample(data)
    assert back.ai_v == ai and back.t_us == 0x0102030405060708
    assert (back.enc_count, back.enc_index_latch, back.enc_index_count, back.enc_age_us) == (
        -2,
        0x01020304,
        -1,
        250,
    )
    with pytest.raises(ValueError, match="88 bytes"):
        fr.unpack_sample(data[:-1])
    with pytest.raises(ValueError, match="bad sample magic"):
        fr.unpack_sample(b"SSGX" + data[4:])


def test_channel_map_must_fit_the_frame():
    bad = load_channels({"lockin_r": {"slot": 8}}, "rig.crio.inputs", tuple(INPUT_FIELDS), "slot")
    with pytest.raises(ConfigError, match=r"rig.crio.inputs.lockin_r.slot: must be < 8"):
        CrioUdp(bad, OUTPUTS, CrioUdpConfig())
    with pytest.raises(
        ConfigError, match=r"rig.crio.inputs.force.slot: slot 0 is already used by 'lockin_r'"
    ):
        load_channels(
            {"lockin_r": {"slot": 0}, "force": {"slot": 0}}, "rig.crio.inputs", tuple(INPUT_FIELDS), "slot"
        )


# --- against the fake target --------------------------------------------------------------


def test_exchange_scales_and_counts():
    with start_crio_server() as port:
        io = make(port)
        io.open()
        io.set_enabled(True)
        for _ in range(20):
            io.send({"drive": 1.0})
            values, flags, seq, t_s = io.receive()
        assert flags == Flag.NONE
        # linear stand-in: first-order lag of 2 ms on 1 A, 40 um/A; through AO/AI scaling and float32
        assert values["current"] == pytest.approx(1.0 - math.exp(-20 / 2), rel=1e-5)
        assert values["ref_displacement"] == pytest.approx(40e-6 * values["current"], rel=1e-5)
        assert seq == 21 and t_s == pytest.approx(21e-3)
        # receive without send: the heartbeat re-sends the last command, one fresh sample
        _, _, seq2, _ = io.receive()
        assert seq2 == seq + 1
        assert io.counters["sent"] == io.counters["received"] == 22
        io.close()


def test_target_absent_is_a_fast_clear_error():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    io = make(port, open_timeout_s=2.0)
    t0 = time.monotonic()
    with pytest.raises(RigError, match=r"cRIO UDP 127.0.0.1:\d+: (connection refused|no reply)"):
        io.open()
    assert time.monotonic() - t0 < 2.5


def test_wrong_identity_of_the_server():
    with start_crio_server(LAB_FAKES_CONFIG, "--bad-magic") as port:
        with pytest.raises(RigError, match="bad sample magic.*not an SSGMT cRIO I/O server"):
            make(port).open()


def test_lost_frames_are_flagged_then_fatal():
    with start_crio_server(LAB_FAKES_CONFIG, "--drop-every", "3") as port:
        io = make(port, timeout_s=0.05, max_lost=1)
        io.open()
        flags = []
        for _ in range(6):
            io.send({"drive": 0.5})
            flags.append(io.receive()[1])
        lost = [f for f in flags if f & Flag.STALE and f & Flag.IO_ERROR]
        assert len(lost) == 2 and io.counters["lost"] == 2
        io.close()
    with start_crio_server(LAB_FAKES_CONFIG, "--silent-after", "4") as port:
        io = make(port, timeout_s=0.05, max_lost=2)
        io.open()
        with pytest.raises(RigError, match="3 consecutive frames lost"):
            for _ in range(10):
                io.send({"drive": 0.5})
                io.receive()
        io.close()


def test_stale_data_is_flagged_then_fatal():
    with start_crio_server(LAB_FAKES_CONFIG, "--stale-after", "3") as port:
        io = make(port, max_stale=2)
        io.open()
        got = []
        with pytest.raises(
            RigError, match=r"stale data: the target's sample counter stayed at 3 for 3 frames"
        ):
            for _ in range(10):
                io.send({"drive": 0.0})
                got.append(io.receive())
        assert got[0][1] == Flag.NONE and got[-1][1] & Flag.STALE
        io.close()


def test_out_of_range_readback_is_nan_with_a_flag():
    with start_crio_server(LAB_FAKES_CONFIG, "--overrange-slot", "1") as port:
        io = make(port)
        io.open()
        values, flags, _, _ = io.receive()
        assert math.isnan(values["ref_displacement"]) and flags & Flag.IO_ERROR
        assert not math.isnan(values["force"])
        io.close()
    with start_crio_server(LAB_FAKES_CONFIG, "--overrange-slot", "0") as port:
        io = make(port)
        io.open()
        values, flags, _, _ = io.receive()
        assert math.isnan(values["lockin_r"]) and flags & Flag.LOCKIN_OVERLOAD
        io.close()


def test_applied_output_that_differs_from_the_command_is_flagged():
    with start_crio_server(LAB_FAKES_CONFIG, "--ao-offset-v", "0.1") as port:
        io = make(port)
        io.open()
        io.set_enabled(True)
        io.send({"drive": 0.3})
        assert io.receive()[1] & Flag.IO_ERROR and io.counters["ao_mismatch"] == 1
        io.close()


def send_frames(io, drive: float, n: int = 30):
    """``n`` command frames with the drive at ``drive``; the last sample's (values, flags)."""
    for _ in range(n):
        io.send({"drive": drive})
        values, flags, _, _ = io.receive()
    return values, flags


def test_watchdog_trips_to_safe_output_and_needs_a_rearm():
    with start_crio_server() as port:
        io = make(port, watchdog_ms=50)
        io.open()
        io.set_enabled(True)
        values, flags = send_frames(io, 1.0)
        assert values["current"] > 0.99 and not flags & Flag.WATCHDOG_TRIPPED
        time.sleep(0.2)  # the host stops sending: the target goes safe
        values, flags = send_frames(io, 1.0)
        assert flags & Flag.WATCHDOG_TRIPPED and values["current"] < 1e-3
        io.set_enabled(False)  # an explicit re-enable sends REARM
        io.set_enabled(True)
        values, flags = send_frames(io, 1.0)
        assert not flags & Flag.WATCHDOG_TRIPPED and values["current"] > 0.99
        io.close()


#: how late the fake's timer may trip after the watchdog time: its receive loop wakes 0.2 ms after
#: the deadline; the rest is the scheduler of a shared machine (the fake runs at the tests' nice)
TRIP_TOLERANCE_MS = 20.0


def read_trips(path) -> list[dict]:
    import json

    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def test_the_fake_target_trips_on_its_own_timer_without_a_frame(tmp_path):
    """docs/CRIO-FRAMES.md rule 2: no frame for watchdog_ms → the target goes safe on its own clock,
    without waiting for a frame. The fake logs the trip (--trip-log): by its timer, between
    watchdog_ms and watchdog_ms + TRIP_TOLERANCE_MS after the last frame, drive AO 1 V → 0 V."""
    log = tmp_path / "trips.jsonl"
    with start_crio_server(LAB_FAKES_CONFIG, "--trip-log", str(log)) as port:
        io = make(port, watchdog_ms=50)
        io.open()
        io.set_enabled(True)
        values, flags = send_frames(io, 1.0)
        t_last_reply = time.monotonic()  # the target received the last frame before this
        assert values["current"] > 0.99 and not flags & Flag.WATCHDOG_TRIPPED
        assert read_trips(log) == []
        time.sleep(0.3)  # no frame at all: nothing for the target to react to
        trips = read_trips(log)
        assert len(trips) == 1, trips
        t = trips[0]
        assert t["by"] == "timer" and t["watchdog_ms"] == 50
        assert 50.0 < t["gap_ms"] <= 50.0 + TRIP_TOLERANCE_MS, t
        assert t["t_last_frame_s"] <= t_last_reply < t["t_trip_s"]
        assert abs(t["t_trip_s"] - t["t_last_frame_s"] - t["gap_ms"] / 1e3) < 1e-6
        assert t["ao_before_v"][0] == pytest.approx(1.0) and t["ao_after_v"][0] == 0.0
        io.send({"drive": 1.0})  # the next frame finds it tripped, latched
        _, flags, _, _ = io.receive()
        assert flags & Flag.WATCHDOG_TRIPPED
        assert len(read_trips(log)) == 1
        io.close()


def test_disabled_outputs_stay_at_safe_values():
    with start_crio_server() as port:
        io = make(port)
        io.open()
        for _ in range(20):
            io.send({"drive": 2.0})
            values, flags, _, _ = io.receive()
        assert values["current"] == 0.0
        io.close()


def test_non_finite_command_is_refused():
    with start_crio_server() as port:
        io = make(port)
        io.open()
        with pytest.raises(ValueError, match="output 'drive' must be finite"):
            io.send({"drive": math.nan})
        with pytest.raises(ValueError, match="unknown output channel 'dirve'"):
            io.send({"dirve": 1.0})
        io.close()
