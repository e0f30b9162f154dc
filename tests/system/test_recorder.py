"""The run archive with real parts: a daemon process on the simulated rig (tests/daemon_harness.py),
the ``ssgmt recorder`` process subscribed to its telemetry, ``ssgmt capture`` and ``ssgmt runs``
as typed. A run is archived whole with its context; a fault injected with ``debug_fault``
leaves a black box; a trigger on error_um fires on an injected load and not on a clean run; a
SIGKILLed recorder leaves a readable file; a read-only or full archive stops the recording with a
warning while the recorder and the daemon go on."""

from __future__ import annotations

import hashlib
import json
import select
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest


from daemon_harness import Running, nodeid, record, sim_config

h5py = pytest.importorskip("h5py")

FLUSH_S = 0.5
SINE = {"kind": "sine", "amplitude_um": 10, "frequency_hz": 3, "offset_um": 40}
SECTION = "archive"


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("archive")
    cfg = sim_config(tmp)
    cfg["archive"] = {"flush_s": FLUSH_S, "blackbox_s": 6, "blackbox_pre_s": 2.5, "blackbox_post_s": 1.0}
    d = Running(tmp, config=cfg)
    yield d
    d.stop()


class Recorder:
    def __init__(self, d: Running, folder: Path):
        self.d, self.folder = d, folder
        self.status_file = Path(d.config["daemon"]["runtime_dir"]) / "recorder.json"
        self.status_file.unlink(missing_ok=True)
        self.log = open(d.tmp / f"recorder-{folder.name}.log", "w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "ssgmt_rt", "recorder", "--config", str(d.cfg_path), "--dir", str(folder)],
            stdout=self.log,
            stderr=subprocess.STDOUT,
            env=d.env,
        )
        wait_for(lambda: self.status().get("connected"), 30, "the recorder to connect")

    def status(self) -> dict:
        try:
            return json.loads(self.status_file.read_text())
        except (OSError, ValueError):
            return {}

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.log.close()
        return self.proc.returncode

    def text(self) -> str:
        return (self.d.tmp / f"recorder-{self.folder.name}.log").read_text()


def wait_for(pred, timeout_s, what):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def to_running(d: Running):
    c = d.client
    st = c.status()
    if st["state"] == "fault":
        wait_for(lambda: not c.status()["debug_faults"]["active"], 10, "the injected fault to end")
        c.reset()
        st = d.wait_state("idle")
    if st["state"] == "running":
        c.stop()
        st = d.wait_state("armed")
    if st["state"] == "idle":
        c.arm()
        d.wait_state("armed")
    time.sleep(0.2)
    c.track(SINE)


def park(d: Running):
    if d.client.status()["state"] == "running":
        d.client.stop()
        d.wait_state("armed")


def files_of(folder: Path, kind: str) -> list[Path]:
    return sorted(folder.glob(f"*-{kind}.h5")) + sorted(folder.glob(f"*-{kind}-*.h5"))


def complete_run(folder: Path, kind: str = "track"):
    def done():
        for p in files_of(folder, kind):
            try:
                with h5py.File(p, "r", locking=False) as f:
                    if f.attrs.get("complete"):
                        return p
            except OSError:
                pass
        return None

    return wait_for(done, 15, f"a complete {kind} run file in {folder}")


def test_a_run_is_archived_whole_with_its_context_and_plots_as_its_recording(
    daemon, tmp_path, monkeypatch, request
):
    d = daemon
    rec = Recorder(d, tmp_path / "runs")
    try:
        to_running(d)
        time.sleep(0.5)
        npz = tmp_path / "rec.npz"
        d.cli("telemetry", "--record", str(npz), "--duration", "1")  # a recording inside the run
        time.sleep(0.3)
        park(d)
        path = complete_run(rec.folder)
    finally:
        assert rec.stop() == 0, rec.text()
    with h5py.File(path, "r") as f:  # any HDF5 reader
        a = dict(f.attrs)
        tick = f["columns/tick"][...]
        assert f["columns/error_um"].attrs["unit"] == "µm" and f["columns/current_a"].attrs["unit"] == "A"
        gaps = f["gaps"][...]
        events = [json.loads(e) for e in f["events"][...]]
    span = int(a["stop_tick"] - a["start_tick"])
    assert tick[0] == a["start_tick"] and tick[-1] < a["stop_tick"]
    assert tick.size + int(gaps[:, 1].sum() if gaps.size else 0) == span  # every tick, or listed
    assert np.all(np.diff(tick) >= 1) and (np.all(np.diff(tick) == 1) or gaps.size)
    assert a["complete"] and a["kind"] == "track" and a["label"] == "track sine" and a["outcome"] == "stopped"
    cfg_bytes = d.cfg_path.read_bytes()
    assert a["config_path"] == str(d.cfg_path) and a["config_sha256"] == hashlib.sha256(cfg_bytes).hexdigest()
    assert a["config_yaml"] == cfg_bytes.decode()
    st = d.client.status()
    assert a["models_source"] == st["models"]["source"] and a["package_version"] == st["daemon"]["version"]
    assert "git_commit" in a and a["rig_name"] == st["rig"]["name"] and "axis" in a
    # the rig's identity as its driver reported it: in the daemon's status and the file's attributes
    seed = d.config["rig"].get("seed", 0)
    assert st["rig"]["identity"]["rig"]["serial"] == f"sim-seed-{seed}"
    assert json.loads(a["rig_json"])["identity"] == st["rig"]["identity"]
    assert a["rig_serials"] == f"rig=sim-seed-{seed}"
    assert a["started_by"] == "track from local (IPC)" and a["start_wall"] < a["stop_wall"]
    figures = json.loads(a["figures_json"])
    assert figures["rows"] == tick.size and figures["error_rms_um"] > 0
    assert {"track", "state"} <= {e["kind"] for e in events}
    # the CLI finds it
    rows = json.loads(d.cli("runs", "list", "--dir", str(rec.folder), "--kind", "track", "--json").stdout)
    assert [r["id"] for r in rows] == [path.stem] and rows[0]["outcome"] == "stopped"
    assert (
        json.loads(d.cli("runs", "list", "--dir", str(rec.folder), "--outcome", "fault", "--json").stdout)
        == []
    )
    shown = d.cli("runs", "show", path.stem[:20], "--dir", str(rec.folder)).stdout
    assert f"id: {path.stem}" in shown and "config_sha256: " in shown

    # `ssgmt runs plot` draws the same data as `ssgmt plot` of the recording, where they overlap
    import matplotlib.figure

    drawn: list[dict] = []

    def capture(fig, *args, **kw):
        drawn.append(
            {
                (i, ln.get_label()): (np.asarray(ln.get_xdata(), float), np.asarray(ln.get_ydata(), float))
                for i, ax in enumerate(fig.axes)
                for ln in ax.get_lines()
            }
        )

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", capture)
    d.cli("plot", str(npz), "--out", str(tmp_path / "rec.png"))
    d.cli("runs", "plot", path.stem, "--dir", str(rec.folder), "--out", str(tmp_path / "run.png"))
    d.cli("plot", str(path), "--out", str(tmp_path / "run2.png"))
    from_rec, from_run, from_plot_h5 = drawn
    assert set(from_rec) == set(from_run) and len(from_rec) >= 3
    for key, (x, y) in from_rec.items():
        rx, ry = from_run[key]
        at = np.searchsorted(rx, x)
        assert x.size > 900 and np.all(at < rx.size) and np.array_equal(rx[at], x), key
        np.testing.assert_array_equal(ry[at], y, err_msg=str(key))
        np.testing.assert_array_equal(from_plot_h5[key][1], ry)
    record(
        SECTION,
        "a run while the recorder subscribes",
        nodeid(request),
        f"{tick.size} rows, "
        f"{len(gaps)} gaps, ticks {tick[0]}..{tick[-1]} of [{a['start_tick']}, {a['stop_tick']})",
        rows=int(tick.size),
        gaps=int(len(gaps)),
    )


def test_a_latched_fault_leaves_a_black_box_with_its_cause(daemon, tmp_path, request):
    d = daemon
    rec = Recorder(d, tmp_path / "bb")
    try:
        to_running(d)
        time.sleep(3.0)  # the ring holds more than the pre window
        res = d.client.call("debug_fault", fault={"kind": "over_temperature", "duration_s": 0.5})
        box = wait_for(lambda: files_of(rec.folder, "blackbox"), 15, "a black box")[0]
        run = complete_run(rec.folder)  # the run it ended, outcome fault
        status = wait_for(
            lambda: (lambda s: s if s.get("blackboxes_written") else None)(rec.status()),
            5,
            "the status to count the black box",
        )
    finally:
        assert rec.stop() == 0, rec.text()
    with h5py.File(box, "r") as f:
        a = dict(f.attrs)
        tick = f["columns/tick"][...]
        gaps = f["gaps"][...]
        events = [json.loads(e) for e in f["events"][...]]
    fault_tick = int(a["fault_tick"])
    assert fault_tick >= res["starts_at_tick"]
    before, after = (fault_tick - tick[0]) / 1000, (tick[-1] - fault_tick) / 1000
    assert before >= 2.0 and after >= 0.5, (before, after)
    assert tick.size + int(gaps[:, 1].sum() if gaps.size else 0) == tick[-1] - tick[0] + 1
    assert a["cause"].startswith("thermal.over_temperature:") and a["kind"] == "blackbox"
    assert a["run_id"] == run.stem
    assert any(e["kind"] == "fault" and e["cause"] == a["cause"] for e in events)
    assert any(e.get("starts_at_tick") == res["starts_at_tick"] for e in events)  # the injection
    with h5py.File(run, "r") as f:
        assert f.attrs["outcome"] == "fault" and f.attrs["cause"] == a["cause"]
    faults = json.loads(d.cli("runs", "list", "--dir", str(rec.folder), "--faults", "--json").stdout)
    assert {r["id"] for r in faults} == {box.stem, run.stem}
    assert status["blackboxes_written"] == 1
    record(
        SECTION,
        "fault latched (debug_fault over_temperature)",
        nodeid(request),
        f"black box {before:.2f} s before / {after:.2f} s after the latch, cause in its attributes",
        before_s=before,
        after_s=after,
    )


def _capture(d: Running, folder: Path, timeout_s: float) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ssgmt_rt",
            "capture",
            "--config",
            str(d.cfg_path),
            "--dir",
            str(folder),
            "--trigger",
            "abs(error_um) > 10 and state == 'running'",
            "--pre",
            "0.2",
            "--post",
            "0.5",
            "--timeout",
            str(timeout_s),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=d.env,
    )


def _wait_line(stream, needle: str, timeout_s: float) -> str:
    end = time.monotonic() + timeout_s
    seen = ""
    while time.monotonic() < end:
        if select.select([stream], [], [], 0.1)[0]:
            line = stream.readline()
            seen += line
            if needle in line:
                return line
    raise AssertionError(f"no {needle!r} within {timeout_s} s: {seen!r}")


def test_a_trigger_on_error_fires_on_an_injected_load_and_not_on_a_clean_run(daemon, tmp_path, request):
    d = daemon
    folder = tmp_path / "cap"
    to_running(d)
    time.sleep(1.0)  # past the move to the sine's start
    clean = _capture(d, folder, 3)
    out, err = clean.communicate(timeout=60)
    assert clean.returncode == 1 and "no trigger within 3 s" in err and out == "", err
    assert not list(folder.glob("*.h5"))
    loaded = _capture(d, folder, 30)
    try:
        _wait_line(loaded.stderr, "capture: waiting", 30)
        time.sleep(0.3)
        res = d.client.call("debug_fault", fault={"kind": "force_overload", "load_n": 300, "duration_s": 0.3})
        out, err = loaded.communicate(timeout=60)
    finally:
        if loaded.poll() is None:
            loaded.kill()
    assert loaded.returncode == 0, err
    path = Path(out.strip())
    assert path.parent == folder and path.name.endswith("-capture.h5")
    with h5py.File(path, "r") as f:
        a = dict(f.attrs)
        tick = f["columns/tick"][...]
        e = np.abs(f["columns/error_um"][...])
    trig = int(a["trigger_tick"])
    assert trig >= res["starts_at_tick"] and a["trigger"] == "abs(error_um) > 10 and state == 'running'"
    assert e[tick == trig][0] > 10 and np.all(e[tick < trig] <= 10)  # the tick it became true
    assert trig - tick[0] == 200 and tick[-1] - trig == 500
    assert d.client.status()["state"] == "running"  # a load, not a fault
    record(
        SECTION,
        "trigger abs(error_um) > 10 on a 300 N load step",
        nodeid(request),
        f"fired {(trig - res['starts_at_tick'])} ticks after the load; none in 3 s of clean tracking",
        delay_ticks=trig - res["starts_at_tick"],
    )


def test_sigkill_of_the_recorder_leaves_a_readable_file_up_to_the_last_flush(daemon, tmp_path, request):
    d = daemon
    park(d)
    rec = Recorder(d, tmp_path / "kill")
    to_running(d)
    time.sleep(2.7)
    tick_at_kill = d.client.status()["loop"]["ticks"]
    rec.proc.send_signal(signal.SIGKILL)
    rec.proc.wait(10)
    rec.log.close()
    park(d)
    (path,) = files_of(rec.folder, "track")
    with h5py.File(path, "r") as f:
        assert f.attrs["complete"] == False  # noqa: E712  (numpy bool)
        tick = f["columns/tick"][...]
        start = int(f.attrs["start_tick"])
        gaps = f["gaps"][...]
        for name in f["columns"]:
            assert f["columns"][name].shape == tick.shape
    assert tick[0] == start and tick.size + int(gaps[:, 1].sum() if gaps.size else 0) == tick[-1] - start + 1
    behind = tick_at_kill - int(tick[-1])
    # at most one flush interval (500 ticks) plus the recorder's lag and the status round trip
    assert 0 <= behind <= FLUSH_S * 1000 + 250, behind
    record(
        SECTION,
        "SIGKILL of the recorder mid-run",
        nodeid(request),
        f"the file opens; it ends {behind} ticks before the kill (flush every {FLUSH_S:g} s)",
        behind_ticks=behind,
    )


@contextmanager
def tmpfs(path: Path, options: str):
    path.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True, text=True
    )
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


@pytest.mark.parametrize(
    "case, options, needle",
    [
        ("read-only", "ro,size=1m", "Read-only file system"),
        ("full", "size=1200k", "No space left on device"),  # room for ~2 s of rows
    ],
)
def test_a_read_only_or_full_archive_stops_recording_with_a_warning_and_nothing_stops(
    daemon, tmp_path, request, case, options, needle
):
    d = daemon
    events = d.client.subscribe(["event"])  # the operator's view: the daemon's event log
    with tmpfs(tmp_path / case, options) as folder:
        rec = Recorder(d, folder)
        try:
            ticks0 = d.client.status()["loop"]["ticks"]
            to_running(d)
            st = wait_for(
                lambda: (lambda s: s if s.get("recording") is False else None)(rec.status()),
                20,
                f"the recorder to report the {case} archive",
            )
            assert needle in st["warning"] and "recording stopped" in st["warning"], st["warning"]
            seen: list[dict] = []

            def warned():
                while (m := events.next(0.05)) is not None:
                    seen.append(m)
                return [m for m in seen if m.get("kind") == "warning" and m.get("source") == "archive"]

            (ev,) = wait_for(warned, 10, "the daemon's warning event")[:1]
            assert ev["message"].startswith("archive: recording stopped") and needle in ev["message"]
            assert ev["axis"] == d.client.status()["axis"]
            time.sleep(1.2)
            frames = rec.status()["frames"]
            assert rec.proc.poll() is None and frames > 0  # it goes on receiving
            daemon_st = d.client.status()
            assert daemon_st["state"] == "running" and daemon_st["loop"]["ticks"] > ticks0 + 1000
            park(d)
        finally:
            code = rec.stop()
            events.close()
        assert code == 0, rec.text()
        assert "Traceback" not in rec.text() and needle in rec.text()
        assert "archive reports: recording stopped" in d.log()
        if case == "full":  # what fitted is readable, up to the last flush
            (path,) = folder.glob("*-track.h5")
            with h5py.File(path, "r") as f:
                tick = f["columns/tick"][...]
                assert tick.size > 500 and np.all(np.diff(tick) >= 1) and not f.attrs["complete"]
    record(
        SECTION,
        f"{case} archive directory",
        nodeid(request),
        f"recording stopped with a warning ({needle}) in the recorder's status and as a `warning` "
        f"event in the daemon's event log; the recorder and the loop go on",
    )


@pytest.mark.slow  # its first run calibrates the simulated rig (minutes)
def test_ssgmt_simulate_archive_writes_a_run_file_with_its_scenario_and_report(tmp_path):
    from daemon_harness import run_cli

    scen = tmp_path / "short.yaml"
    # the rig of config/scenarios/sine3hz_22c.yaml: its calibration is cached by the other tests
    scen.write_text(
        "rig: {temperature_c: 22, seed: 1, variation: 0.0}\nloop_hz: 1000\nmode: hybrid\n"
        "calibration: auto\n"
        "trajectory: {kind: sine, amplitude_um: 20, frequency_hz: 3, offset_um: 40}\n"
        "duration_s: 2\nscore_after_s: 1\n"
    )
    folder = tmp_path / "sim-archive"
    r = run_cli("simulate", str(scen), "--archive", str(folder), "--json", "-q")
    report = json.loads(r.stdout)
    (path,) = files_of(folder, "simulate")
    assert f"archived as {path}" in r.stderr
    with h5py.File(path, "r") as f:
        a = dict(f.attrs)
        n = f["columns/t_s"].shape[0]
        assert f["columns/true_um"].attrs["unit"] == "µm" and np.all(np.diff(f["columns/tick"][...]) == 1)
    assert a["kind"] == "simulate" and a["outcome"] == "done" and a["scenario"] == "short"
    assert a["scenario_sha256"] == hashlib.sha256(scen.read_bytes()).hexdigest()
    assert json.loads(a["report_json"])["rms_um"] == pytest.approx(report["rms_um"])
    assert a["models_path"] == report["calibration"]["path"] and len(a["models_sha256"]) == 64
    assert n > 2000 and a["started_by"].startswith("ssgmt simulate by ")
    rows = json.loads(run_cli("runs", "list", "--dir", str(folder), "--kind", "simulate", "--json").stdout)
    assert [x["id"] for x in rows] == [path.stem]
    out = tmp_path / "sim.npz"
    run_cli("runs", "export", path.stem, "--dir", str(folder), "--npz", str(out))
    with np.load(out) as z:
        assert z["true_um"].shape == (n,)
    assert run_cli("plot", str(path), "--out", str(tmp_path / "sim.png")).returncode == 0


@pytest.mark.soak
def test_a_ten_minute_run_at_1khz_is_archived_every_tick_present_or_listed(daemon, tmp_path, request):
    d = daemon
    park(d)
    rec = Recorder(d, tmp_path / "long")
    try:
        to_running(d)
        time.sleep(600)
        park(d)
        path = complete_run(rec.folder)
        st = rec.status()
    finally:
        assert rec.stop() == 0, rec.text()
    with h5py.File(path, "r") as f:
        tick = f["columns/tick"][...]
        gaps = f["gaps"][...]
        a = dict(f.attrs)
    lost = int(gaps[:, 1].sum()) if gaps.size else 0
    assert tick.size + lost == a["stop_tick"] - a["start_tick"] and tick.size >= 600_000 - lost
    assert lost == st["lost_ticks"] or st["lost_ticks"] >= lost
    record(
        SECTION,
        "a 10-minute run at 1 kHz",
        nodeid(request),
        f"{tick.size} rows, {len(gaps)} gaps ({lost} ticks), {path.stat().st_size / 1e6:.0f} MB",
        rows=int(tick.size),
        gaps=int(len(gaps)),
        lost_ticks=lost,
    )
