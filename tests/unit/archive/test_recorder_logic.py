"""The recorder's logic on synthetic telemetry (the process with a real daemon is in
tests/system/test_recorder.py): runs cut at their events' ticks whatever order frames and events
arrive in, gaps listed, the black box window around a latch, and a failing archive that stops
recording with a warning while the recorder goes on."""

from __future__ import annotations

import numpy as np
import pytest


from ssgmt_rt.archive import recorder as recorder_mod
from ssgmt_rt.archive.recorder import Recorder
from ssgmt_rt.archive.runfile import ArchiveError, load_run, run_files
from ssgmt_rt.archive.settings import ArchiveConfig
from ssgmt_rt.service.protocol import STATE_COLUMNS

pytest.importorskip("h5py")

ENUMS = {"state": ["idle", "armed", "running", "experiment", "fault", "off"], "mode": ["hybrid"]}
STATUS = {
    "state": "armed",
    "activity": "holding bias",
    "loop": {"rate_hz": 1000.0},
    "daemon": {"version": "0.1.0", "pid": 1, "config": ""},
    "models": {"path": "/m.npz", "sha256": "cd" * 32, "source": "config"},
    "rig": {"name": "sim", "simulated": True},
}


class FakeClient:
    telemetry_endpoint = "inproc://fake"
    reports: list = []  # the report commands sent (class-wide: the recorder makes the client)
    report_error: Exception | None = None

    def call(self, cmd, timeout_s=None, **kw):
        if cmd == "report":
            if FakeClient.report_error is not None:
                raise FakeClient.report_error
            FakeClient.reports.append(kw)
            return {"posted": True}
        return {"status": STATUS, "get_params": {"controller": {"kp": 1.0}}}[cmd]

    def subscribe(self, *a, **k):
        return None

    def close(self):
        pass


class Feed:
    def __init__(self, rec: Recorder):
        self.rec = rec
        self.seq = {"state": 0, "event": 0}
        self.tick = 0

    def frames(self, until: int, n: int = 2, skip: tuple[int, int] | None = None):
        while self.tick < until:
            t = np.arange(self.tick, self.tick + n)
            if skip and skip[0] <= self.tick < skip[1]:
                self.tick += n
                continue
            cols = {name: np.zeros(n, dtype=dt) for name, dt in STATE_COLUMNS}
            cols["tick"], cols["t_s"] = t, t * 1e-3
            cols["error_um"] = t * 1e-3
            self.rec.handle(
                {
                    "topic": "state",
                    "seq": self.seq["state"],
                    "n": n,
                    "tick0": int(t[0]),
                    "cols": cols,
                    "enums": ENUMS,
                    "t_wall": 0.0,
                }
            )
            self.seq["state"] += 1
            self.tick += n

    def event(self, kind, tick, **data):
        self.rec.handle(
            {
                "topic": "event",
                "seq": self.seq["event"],
                "kind": kind,
                "t_s": tick * 1e-3,
                "t_wall": 0.0,
                **data,
            }
        )
        self.seq["event"] += 1


def make(tmp_path, **cfg):
    rec = Recorder(ArchiveConfig(**cfg), tmp_path / "archive", FakeClient, status_file=tmp_path / "st.json")
    assert rec.connect(wait_s=1)
    return rec, Feed(rec)


def test_runs_are_cut_at_their_events_ticks_and_gaps_are_listed(tmp_path):
    rec, feed = make(tmp_path)
    feed.frames(1010)  # the frames of the start come first
    feed.event("command", 1000, cmd="track", by="local (IPC)")
    feed.event("state", 1000, old="armed", new="running", why="track sine")
    feed.event("track", 1000, label="track sine")
    feed.frames(2000, skip=(1500, 1510))  # 10 ticks lost
    feed.event("track", 2000, label="track step")  # replaces the first; no state change
    feed.frames(2500)
    feed.event("state", 3000, old="running", new="armed", why="stopped")  # before its frames
    assert len(run_files(tmp_path / "archive")) == 2 and rec.runs_written == 1
    feed.frames(3100)
    files = run_files(tmp_path / "archive")
    first, second = (load_run(p) for p in files)
    t1, t2 = first["cols"]["tick"], second["cols"]["tick"]
    assert t1[0] == 1000 and t1[-1] == 1999 and t1.size == 990
    assert first["gaps"].tolist() == [[1500, 10]]
    assert first["info"]["outcome"] == "replaced" and first["info"]["started_by"] == "track from local (IPC)"
    assert first["info"]["models_sha256"] == "cd" * 32 and first["info"]["params"] == {
        "controller": {"kp": 1.0}
    }
    assert t2[0] == 2000 and t2[-1] == 2999 and np.all(np.diff(t2) == 1)
    assert second["info"]["kind"] == "track" and second["info"]["label"] == "track step"
    assert second["info"]["outcome"] == "stopped" and second["gaps"].size == 0
    assert rec.status()["lost_ticks"] == 10 and rec.status()["gaps"] == 1


def test_consecutive_setpoints_are_one_run(tmp_path):
    rec, feed = make(tmp_path)
    feed.frames(100)
    feed.event("state", 100, old="armed", new="running", why="setpoint 30 um")
    feed.event("setpoint", 100, label="setpoint 30 um", um=30)
    feed.frames(300)
    feed.event("setpoint", 300, label="setpoint 35 um", um=35)
    feed.frames(500)
    feed.event("state", 500, old="running", new="idle", why="disarm")
    feed.frames(520)
    (only,) = run_files(tmp_path / "archive")
    info = load_run(only)["info"]
    assert info["kind"] == "setpoint" and info["labels"] == ["setpoint 35 um"] and info["rows"] == 400


def test_a_fault_writes_the_black_box_window_with_its_cause(tmp_path):
    rec, feed = make(tmp_path, blackbox_s=5, blackbox_pre_s=2.5, blackbox_post_s=0.5)
    feed.frames(4000)
    feed.event("state", 4000, old="running", new="fault", why="amp.fault: tripped")
    feed.event("fault", 4000, cause="amp.fault: tripped")
    feed.frames(4400)
    assert rec.blackboxes_written == 0  # the post window is not complete yet
    feed.frames(4600)
    (box,) = run_files(tmp_path / "archive")
    run = load_run(box)
    t = run["cols"]["tick"]
    assert t[0] == 1500 and t[-1] == 4500 and np.all(np.diff(t) == 1)
    assert run["info"]["cause"] == "amp.fault: tripped" and run["info"]["pre_s"] == pytest.approx(2.5)
    assert run["info"]["post_s"] == pytest.approx(0.5) and run["info"]["kind"] == "blackbox"
    assert [e["kind"] for e in run["events"]][-2:] == ["state", "fault"]


def test_a_failing_archive_stops_recording_with_a_warning_and_the_recorder_goes_on(tmp_path, monkeypatch):
    rec, feed = make(tmp_path, flush_s=0.05)
    feed.frames(100)
    feed.event("state", 100, old="armed", new="running", why="track sine")

    def full(self):
        raise ArchiveError(f"{self.path}: cannot write: No space left on device")

    monkeypatch.setattr(recorder_mod.RunWriter, "flush", full)
    feed.frames(200)
    rec.clock = lambda: 1e9  # the flush is due
    rec.tick_housekeeping()
    st = rec.status()
    assert st["recording"] is False and "recording stopped" in st["warning"]
    assert "No space left on device" in st["warning"] and st["run"] is None
    feed.frames(400)  # goes on receiving: the ring fills
    assert rec.status()["ticks"] == 400 and rec.ring.last_tick == 399
    monkeypatch.undo()
    feed.event("state", 400, old="running", new="armed", why="stopped")
    feed.event("state", 450, old="armed", new="running", why="track sine")  # the disk has room again
    feed.frames(600)
    feed.event("state", 600, old="running", new="armed", why="stopped")
    feed.frames(620)
    st = rec.status()
    assert st["recording"] is True and st["runs_written"] == 1 and st["files_failed"] == 1
    assert any("No space left" in w for w in st["warnings"])


def test_an_archive_that_cannot_be_made_is_a_warning_at_start(tmp_path):
    (tmp_path / "archive").write_text("a file where the directory should be")
    rec, feed = make(tmp_path)
    assert rec.status()["recording"] is False and "cannot create" in rec.status()["warning"]
    feed.frames(100)
    feed.event("state", 50, old="armed", new="running", why="track sine")
    feed.event("fault", 80, cause="amp.fault: x")
    feed.frames(2000)
    assert rec.status()["ticks"] == 2000 and rec.runs_written == 0 and rec.blackboxes_written == 0
    assert "black box" in rec.status()["warning"]


def test_a_failing_archive_is_reported_to_the_daemon_once_and_again_when_it_records(tmp_path, monkeypatch):
    from ssgmt_rt.service.client import DaemonError, DaemonUnavailable

    FakeClient.reports = []
    rec, feed = make(tmp_path, flush_s=0.05)
    feed.frames(100)
    feed.event("state", 100, old="armed", new="running", why="track sine")
    monkeypatch.setattr(
        recorder_mod.RunWriter,
        "flush",
        lambda self: (_ for _ in ()).throw(ArchiveError("No space left on device")),
    )
    feed.frames(200)
    rec.clock = lambda: 1e9
    FakeClient.report_error = DaemonUnavailable("no daemon")  # kept until the daemon answers
    rec.tick_housekeeping()
    assert FakeClient.reports == [] and len(rec.outbox) == 1
    FakeClient.report_error = None
    rec.tick_housekeeping()
    rec.tick_housekeeping()  # told once, not at every housekeeping
    assert len(FakeClient.reports) == 1 and rec.status()["reported"] == 1
    (r,) = FakeClient.reports
    assert r["source"] == "archive" and r["message"].startswith("recording stopped")
    assert "No space left on device" in r["message"]
    monkeypatch.undo()
    feed.event("state", 300, old="running", new="armed", why="stopped")
    feed.event("state", 350, old="armed", new="running", why="track sine")
    rec.tick_housekeeping()
    assert FakeClient.reports[-1]["message"].startswith("recording again into")
    # a daemon that refuses (an observer key): logged, dropped, shown in the status; the recorder goes on
    FakeClient.report_error = DaemonError("forbidden", "report: needs the operator role")
    rec._warn("archive: recording stopped: disk gone")
    rec.tick_housekeeping()
    FakeClient.report_error = None
    st = rec.status()
    assert not rec.outbox and st["report_refused"].startswith("forbidden") and st["reported"] == 2
