"""The daemon's tick allocates no net memory, logs nothing and imports nothing.

The loop thread's objects as the daemon builds them (Daemon.from_config on config/sim.yaml at
5 kHz, the composite controller on a stand-in parameter file, the telemetry capture and its
encoder, the observer), wired by runtime.pipeline.build_pipeline and driven against a SimClock,
tracking a 3 Hz sine; full telemetry batches are handed back between chunks of ticks as the
publisher does.

What is measured: tracemalloc's traced memory, a snapshot before and after three windows of ticks
in a row: the bytes of the blocks allocated in them and still alive at the end, less those freed
that were alive at the start. A leak of an object per tick (9000 ticks) or per telemetry batch
(900 batches) exceeds the bound; what is replaced in place (a noise buffer refilled, a batch's
start time, the pending stats summary) does not grow with the ticks and stays under it.
"""

from __future__ import annotations

import gc
import logging
import sys
import tracemalloc
from pathlib import Path

import pytest

from ssgmt_rt.config import default_config_path, read_yaml

RATE_HZ = 5000.0
WINDOW_TICKS = 3000
#: below a per-tick leak (9000 ticks x a 24-byte float: 216 kB) or a per-batch one (900 batches x
#: 24 B: 21.6 kB), above what the replaced objects vary by (the noise buffers' floats: ~8 kB)
NET_BOUND_B = 16384


def _daemon(tmp: Path):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # tests/: the stand-in models
    from standins_models import tiny_models

    from ssgmt_rt.control.params import save_models
    from ssgmt_rt.runtime.loop import SimClock
    from ssgmt_rt.runtime.pipeline import build_pipeline
    from ssgmt_rt.service.daemon import Daemon
    from ssgmt_rt.service.telemetry import Publisher

    period = 1.0 / RATE_HZ
    save_models(tiny_models(period), tmp / "tiny.npz")
    cfg = read_yaml(default_config_path("sim.yaml"))
    cfg["loop"] = {
        **(cfg.get("loop") or {}),
        "rate_hz": RATE_HZ,
        "wait_policy": "sleep",
        "priority": 0,
        "cpus": [],
        "cpu_latency_us": -1,
        "lock_memory": False,
        "max_consecutive_misses": 1_000_000,
    }
    rig = dict(cfg["rig"])
    rig["lockin"] = {**(rig.get("lockin") or {}), "rate_hz": RATE_HZ}
    cfg["rig"] = rig
    cfg["supervisor"] = {
        "stroke_min_um": 0,
        "stroke_max_um": 90,
        "bias_current_a": 1.2,
        "move_speed_um_per_s": 400,
    }
    cfg["daemon"] = {
        **(cfg.get("daemon") or {}),
        "runtime_dir": str(tmp / "run"),
        "state_dir": str(tmp / "state"),
        "models": str(tmp / "tiny.npz"),
    }
    d = Daemon.from_config(cfg)
    caps = d.rig.open(period)
    d.controller = d.controller_factory(period, caps)
    d.mode_names = tuple(d.controller.MODES)
    d.capture = d._make_capture(period)
    d.publisher = Publisher(d, d.telemetry_endpoint)  # not started: what it would send is dropped
    pipe = build_pipeline(
        d.rig,
        d.controller,
        caps,
        period_s=period,
        supervisor_config=d.sup_cfg,
        fault_config=d.fault_cfg,
        loop_config=d.loop_cfg,
        clock=SimClock(),
        on_event=d.publisher.post_event,
        on_experiment_done=d._experiment_done,
    )
    d.sup, d.monitor, d.loop = pipe.supervisor, pipe.monitor, pipe.loop
    d.loop.observer = d._make_observer()
    return d


def _run(d, n: int) -> None:
    cap, pub = d.capture, d.publisher
    for _ in range(n // 500):
        d.loop.run(500)
        while cap.ready:
            cap.release(cap.ready.popleft())
        pub.events.clear()
        pub.frames.clear()


@pytest.fixture(scope="module")
def tracking(tmp_path_factory):
    from ssgmt_rt.control.trajectory import trajectory_from_config

    d = _daemon(tmp_path_factory.mktemp("alloc"))
    d.sup.submit("mode", name="hybrid")
    d.sup.submit("arm")
    _run(d, 2500)
    sine = {"kind": "sine", "amplitude_um": 20.0, "frequency_hz": 3.0, "offset_um": 40.0}
    d.sup.submit("track", trajectory=trajectory_from_config(sine, "trajectory"), label="sine")
    _run(d, 5000)  # the blend onto the sine, caches warmed
    assert d.sup.state == "running", d.sup.fault_cause
    return d


@pytest.mark.slow
def test_the_tick_allocates_no_net_memory(tracking):
    d = tracking
    ignore = [tracemalloc.Filter(False, tracemalloc.__file__)]
    tracemalloc.start(1)
    try:
        _run(d, WINDOW_TICKS)  # tracemalloc's own first allocations
        gc.collect()
        before = tracemalloc.take_snapshot().filter_traces(ignore)
        _run(d, 3 * WINDOW_TICKS)
        gc.collect()
        after = tracemalloc.take_snapshot().filter_traces(ignore)
    finally:
        tracemalloc.stop()
    assert d.sup.state == "running", d.sup.fault_cause
    diff = after.compare_to(before, "lineno")
    net = sum(x.size_diff for x in diff)
    top = "\n".join(str(x) for x in diff[:5])
    assert net <= NET_BOUND_B, f"{net} bytes held after {3 * WINDOW_TICKS} ticks:\n{top}"


@pytest.mark.slow
def test_the_tick_logs_and_imports_nothing(tracking):
    d = tracking
    records: list[logging.LogRecord] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(record)

    imported: list[str] = []

    class Watch:
        def find_spec(self, name, path=None, target=None):
            imported.append(name)
            return None

    root = logging.getLogger()
    handler, level = Keep(logging.DEBUG), root.level
    root.addHandler(handler)
    root.setLevel(logging.DEBUG)
    loggers = [lg for lg in logging.Logger.manager.loggerDict.values() if isinstance(lg, logging.Logger)]
    disabled = [(lg, lg.disabled, lg.level) for lg in loggers]
    for lg in loggers:
        lg.disabled, lg.level = False, logging.NOTSET
    modules = set(sys.modules)
    sys.meta_path.insert(0, Watch())
    try:
        _run(d, WINDOW_TICKS)
    finally:
        sys.meta_path.pop(0)
        root.removeHandler(handler)
        root.setLevel(level)
        for lg, was, lvl in disabled:
            lg.disabled, lg.level = was, lvl
    assert d.sup.state == "running", d.sup.fault_cause
    assert not records, [r.getMessage() for r in records]
    assert not imported and set(sys.modules) == modules, imported
