"""The run file: columns with units, gaps, events, context attributes, what a reader sees after a
flush while the writer still has it open, the end trimmed, windows written whole or not at all."""

from __future__ import annotations

import errno
import json

import numpy as np
import pytest


from ssgmt_rt.archive.runfile import (
    ArchiveError,
    RunWriter,
    column_unit,
    compute_figures,
    load_run,
    run_files,
    run_info,
    write_window,
)
from ssgmt_rt.service.protocol import STATE_COLUMNS

h5py = pytest.importorskip("h5py")

ENUMS = {"state": ["idle", "armed", "running"], "mode": ["open_loop", "hybrid"]}


def block(lo, hi):
    t = np.arange(lo, hi)
    cols = {name: np.zeros(t.size, dtype=dt) for name, dt in STATE_COLUMNS}
    cols["tick"] = t
    cols["t_s"] = t * 1e-3
    cols["desired_um"] = 40 + np.sin(t * 1e-3)
    cols["reference_um"] = cols["desired_um"] - 0.1
    cols["error_um"] = np.full(t.size, 0.1)
    cols["late_us"] = np.full(t.size, 50, dtype="<f4")
    cols["compute_us"] = np.full(t.size, 100, dtype="<f4")
    cols["state"] = np.full(t.size, 2, dtype="u1")
    return cols


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_a_run_file_holds_columns_with_units_gaps_events_and_context(tmp_path):
    clock = Clock()
    path = tmp_path / "r.h5"
    w = RunWriter(
        path,
        STATE_COLUMNS,
        {
            "id": "r",
            "kind": "track",
            "config": {"loop": {"rate_hz": 1000}},
            "models_sha256": "ab" * 32,
            "axis": None,
        },
        flush_s=1.0,
        enums=ENUMS,
        period_s=1e-3,
        clock=clock,
    )
    w.append(block(100, 600))
    w.add_gap(600, 5)
    w.append(block(605, 1200))
    w.add_event({"kind": "track", "label": "track sine", "t_s": 0.1})
    w.close(end_tick=1100, outcome="stopped", stop_tick=1100)
    run = load_run(path)
    info, cols = run["info"], run["cols"]
    assert info["format"] == "ssgmt-run" and info["complete"] is True and info["outcome"] == "stopped"
    assert info["config"] == {"loop": {"rate_hz": 1000}} and info["models_sha256"] == "ab" * 32
    assert info["axis"] == ""  # None: not known
    # rows from tick 1100 on (appended before the end was known) are gone; the gap is listed
    assert cols["tick"][0] == 100 and cols["tick"][-1] == 1099 and info["rows"] == 995
    assert run["gaps"].tolist() == [[600, 5]] and info["gap_count"] == 1 and info["gap_ticks"] == 5
    assert run["events"] == [{"kind": "track", "label": "track sine", "t_s": 0.1}]
    assert run["enums"]["state"] == ENUMS["state"]
    fig = info["figures"]
    assert fig["rows"] == 995 and fig["error_rms_um"] == pytest.approx(0.1)
    assert fig["tracking_rms_um"] == pytest.approx(0.1) and fig["overruns"] == 0
    with h5py.File(path, "r") as f:  # what any HDF5 reader sees
        assert f["columns/error_um"].attrs["unit"] == "µm" and f["columns/error_um"].attrs["to_si"] == 1e-6
        assert f["columns/current_a"].attrs["unit"] == "A" and f["columns/late_us"].dtype == np.float32
        assert f["columns/tick"].chunks is not None and f["columns/tick"].maxshape == (None,)
        assert json.loads(f["columns/state"].attrs["enum_json"]) == ENUMS["state"]


def test_rows_reach_the_file_at_each_flush_and_a_reader_sees_them_while_it_is_open(tmp_path):
    clock = Clock()
    path = tmp_path / "r.h5"
    w = RunWriter(path, STATE_COLUMNS, {"id": "r", "kind": "track"}, flush_s=1.0, clock=clock)
    w.append(block(0, 500))
    assert not w.maybe_flush()  # not yet due: only in memory
    assert run_info(path)["rows"] == 0
    clock.t = 1.0
    assert w.maybe_flush()
    w.append(block(500, 800))  # after the flush: not in the file
    info = run_info(path)
    assert info["rows"] == 500 and info["complete"] is False
    assert load_run(path)["cols"]["tick"].tolist() == list(range(500))
    w.close()
    assert run_info(path)["rows"] == 800


def test_a_window_appears_whole_or_not_at_all(tmp_path):
    p = write_window(
        tmp_path,
        "blackbox",
        STATE_COLUMNS,
        block(0, 3000),
        {"cause": "amp.fault: x"},
        enums=ENUMS,
        events=[{"kind": "fault", "cause": "amp.fault: x"}],
        t_wall=1.7e9,
    )
    assert p.parent == tmp_path and run_files(tmp_path) == [p] and not list(tmp_path.glob("*.part"))
    info = run_info(p)
    assert info["kind"] == "blackbox" and info["cause"] == "amp.fault: x" and info["rows"] == 3000
    # a second window of the same millisecond gets its own name
    q = write_window(tmp_path, "blackbox", STATE_COLUMNS, block(0, 10), {}, t_wall=1.7e9)
    assert q != p and len(run_files(tmp_path)) == 2


def test_a_write_failure_is_an_archive_error_naming_the_file(tmp_path, monkeypatch):
    w = RunWriter(tmp_path / "r.h5", STATE_COLUMNS, {"id": "r"}, flush_s=0.0)
    w.append(block(0, 100))

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(h5py.Dataset, "resize", full)
    with pytest.raises(ArchiveError, match=r"r\.h5: cannot write: No space left on device"):
        w.flush()
    monkeypatch.undo()
    w._abandon()
    with pytest.raises(ArchiveError, match="cannot create"):
        RunWriter(tmp_path / "missing" / "r.h5", STATE_COLUMNS, {})
    with pytest.raises(ArchiveError, match="not a run file"):
        with h5py.File(tmp_path / "other.h5", "w") as f:
            f["x"] = 1
        run_info(tmp_path / "other.h5")


def test_units_follow_the_names_suffix_and_figures_skip_nan():
    assert column_unit("sensed_um") == ("µm", 1e-6) and column_unit("force_n") == ("N", 1.0)
    assert column_unit("tick") == ("", 1.0) and column_unit("temperature_c")[0] == "°C"
    fig = compute_figures(
        {"tick": np.arange(3), "t_s": np.arange(3) * 1e-3, "error_um": np.array([np.nan, 3.0, -4.0])}
    )
    assert fig["error_max_abs_um"] == 4.0 and fig["error_rms_um"] == pytest.approx(np.sqrt(12.5))
