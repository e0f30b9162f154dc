"""The fixed-rate loop: scheduling against a clock, self-measurement, faults from misses and I/O."""

import gc
import os
import threading
import time

import pytest


from ssgmt_rt.config import ConfigError, load_section
from ssgmt_rt.runtime.loop import Loop, LoopConfig, LoopStats, RealClock, SimClock, loop_from_config
from ssgmt_rt.runtime.realtime import RealtimeOptions
from standins_loop import FirstOrderRig


def make(tick_fn=None, period_s=1e-3, **kw):
    rig = FirstOrderRig()
    rig.open(period_s)
    clock = SimClock()
    calls = []

    def default_tick(s, t):
        calls.append((s.seq, t, clock.now_s()))
        return 0.5 + 0.001 * s.seq

    loop = Loop(rig, tick_fn or default_tick, clock, period_s, **kw)
    return loop, rig, clock, calls


def test_one_read_tick_write_per_period_in_simulated_time():
    loop, rig, clock, calls = make()
    stats = loop.run(50)
    assert stats.ticks == 50 and rig.reads == 50 and len(rig.writes) == 50
    assert [c[0] for c in calls] == list(range(1, 51))  # one read per tick, in order
    assert [round(c[1], 9) for c in calls] == [round(k * 1e-3, 9) for k in range(50)]
    assert all(abs(c[2] - c[1]) < 1e-12 for c in calls)  # sim clock sits at the deadline
    assert rig.writes == [0.5 + 0.001 * k for k in range(1, 51)]  # tick_fn's output is written
    assert stats.misses == 0 and stats.late_max_s == 0.0


def test_run_in_blocks_equals_one_run():
    a, rig_a, _, calls_a = make()
    a.run(120)
    b, rig_b, _, calls_b = make()
    b.run(40)
    b.run(80)
    assert calls_a == calls_b and rig_a.writes == rig_b.writes
    assert b.tick_index == 120 and b.stats.ticks == 120


def test_stop_event_ends_the_run():
    ev = threading.Event()

    def tick(s, t):
        if s.seq == 7:
            ev.set()
        return 0.0

    loop, rig, _, _ = make(tick)
    loop.run(stop_event=ev)
    assert rig.reads == 7


def test_overruns_are_counted_and_a_run_of_them_is_a_fault():
    faults = []
    holder = {}

    def tick(s, t):
        clock = holder["clock"]
        if 10 <= s.seq < 16:  # six ticks that take 1.5 periods each
            clock.sleep_until(clock.now_s() + 1.5e-3)
        return 0.0

    loop, rig, clock, _ = make(tick, max_consecutive_misses=4, on_fault=faults.append)
    holder["clock"] = clock
    stats = loop.run(40)
    assert stats.ticks == 40 and rig.reads == 40  # nothing skipped
    assert stats.misses >= 6
    assert stats.longest_miss_run >= 6
    assert stats.last_miss_tick >= 14
    assert len(faults) == 1 and "consecutive deadline misses" in faults[0]
    assert stats.late_max_s > 0.4e-3  # the overdue ticks woke late
    s = stats.summary()
    assert s["overruns"] == stats.misses and s["last_miss_t_s"] == pytest.approx(stats.last_miss_tick * 1e-3)


def test_isolated_misses_do_not_fault():
    faults = []
    holder = {}

    def tick(s, t):
        if s.seq % 10 == 0:
            holder["clock"].sleep_until(holder["clock"].now_s() + 1.2e-3)
        return 0.0

    loop, _, clock, _ = make(tick, max_consecutive_misses=3, on_fault=faults.append)
    holder["clock"] = clock
    stats = loop.run(100)
    assert stats.misses >= 10 and faults == []


def test_rig_error_makes_safe_faults_and_keeps_running():
    faults = []
    loop, rig, _, calls = make(on_fault=faults.append)
    rig.fail_reads = 2
    stats = loop.run(10)
    assert stats.ticks == 10 and stats.io_errors == 2
    assert rig.safe_calls == 2 and len(faults) == 2 and "timed out" in faults[0]
    assert len(calls) == 8  # tick_fn not called without a sample


def test_other_exceptions_make_the_rig_safe_and_propagate():
    def tick(s, t):
        if s.seq == 3:
            raise ZeroDivisionError("bug")
        return 1.0

    loop, rig, _, _ = make(tick)
    with pytest.raises(ZeroDivisionError):
        loop.run(10)
    assert rig.safe_calls == 1 and rig.cmd_a == 0.0


def test_observer_sees_every_tick():
    seen = []
    loop, rig, _, _ = make(observer=lambda k, t, s, u, late, comp: seen.append((k, s.seq, u)))
    loop.run(5)
    assert seen == [(k, k + 1, 0.5 + 0.001 * (k + 1)) for k in range(5)]


def test_manual_gc_is_disabled_in_the_hot_loop_and_restored():
    states = []
    loop, _, _, _ = make(
        lambda s, t: states.append(gc.isenabled()) or 0.0,
        realtime=RealtimeOptions(gc_mode="manual", gc_every_ticks=3),
    )
    assert gc.isenabled()
    loop.run(7)
    assert states == [False] * 7 and gc.isenabled()
    gc.unfreeze()


def test_rate_outside_the_accepted_range_is_refused():
    rig = FirstOrderRig()
    with pytest.raises(ValueError, match="100-10000 Hz"):
        Loop(rig, lambda s, t: 0.0, SimClock(), 1 / 50)
    with pytest.raises(ValueError, match="100-10000 Hz"):
        Loop(rig, lambda s, t: 0.0, SimClock(), 1 / 20000)


def test_stats_percentiles_on_known_values():
    st = LoopStats(1e-3)
    for i in range(1, 101):  # lateness 1..100 µs (in the middle of bins)
        st.record((i - 0.5) * 1e-6, 10.5e-6, False, 0.0)
    s = st.summary()
    assert s["ticks"] == 100 and s["overruns"] == 0
    assert s["late_us"]["p50"] == pytest.approx(50.0)
    assert s["late_us"]["p99"] == pytest.approx(99.0)
    assert s["late_us"]["max"] == pytest.approx(99.5)
    assert s["compute_us"]["p50"] == pytest.approx(10.5)  # capped at the exact max
    edges, counts = st.late_histogram_us()
    assert sum(counts) == 100 and len(edges) == 100
    st.record(1.0, 1.0, True, 2.5)  # beyond the histogram: overflow bin
    assert st.summary()["late_us"]["max"] == pytest.approx(1e6)
    assert st.last_miss_t_s == 2.5 and st.misses == 1


def test_block_wise_percentiles_equal_a_plain_cumulative_search():
    """LoopStats._percentiles (sums of 100-bin blocks, then one block) finds the same bin as a
    cumulative sum over the whole histogram, for sparse and dense histograms, block edges, the
    overflow bin and q = 0 / 1."""
    import numpy as np

    rng = np.random.default_rng(7)
    n = 20_001
    cases = [np.zeros(n, np.int64)]
    for k in range(40):
        h = np.zeros(n, np.int64)
        idx = rng.integers(0, n if k % 3 else 400, size=int(rng.integers(1, 5000)))
        np.add.at(h, idx, 1)
        if k % 5 == 0:
            h[99] += 7
            h[100] += 3
            h[-1] += 2  # both sides of a block edge, overflow
        cases.append(h)
    qs = (0.0, 0.1, 0.5, 0.9, 0.99, 0.999, 1.0)
    for h in cases:
        got = LoopStats._percentiles(h, qs, 1e-6, 1.0)
        cum = np.cumsum(h)
        if cum[-1] == 0:
            assert got == [0.0] * len(qs)
            continue
        want = [min((int(np.searchsorted(cum, q * cum[-1], side="left")) + 1) * 1e-6, 1.0) for q in qs]
        assert got == want


def test_the_loop_keeps_block_sums_equal_to_its_histogram():
    """LoopStats.record counts each tick into its bin and into that bin's block, so the summary's
    percentile search (from the kept blocks, without summing all bins) reports what a search of
    the whole histogram does, the overflow bin included."""
    import numpy as np

    rng = np.random.default_rng(3)
    st = LoopStats(2e-4)
    for late, comp in zip(rng.exponential(30e-6, 5000), rng.normal(60e-6, 20e-6, 5000)):
        st.record(float(late), abs(float(comp)), False, 0.0)
    st.record(1.0, 0.5, True, 0.0)  # both beyond 20 ms: the overflow bins
    for kind in ("late", "compute"):
        hist, blocks = st._live(kind)
        assert blocks.tolist() == np.add.reduceat(hist, np.arange(0, len(hist), st._BLOCK)).tolist()
        mx = st.late_max_s if kind == "late" else st.compute_max_s
        qs = (0.0, 0.5, 0.9, 0.99, 1.0)
        assert st._percentiles(hist, qs, st.bin_s, mx, blocks) == st._percentiles(
            hist.copy(), qs, st.bin_s, mx
        )
    s = st.summary()
    assert s["ticks"] == 5001 and s["late_us"]["max"] == 1e6


def test_loop_config_errors_name_the_key():
    with pytest.raises(ConfigError, match=r"loop\.rate_hz: must be >= 100"):
        load_section(LoopConfig, {"rate_hz": 50}, "loop")
    with pytest.raises(ConfigError, match=r"loop\.wait_policy: must be 'sleep' at real-time"):
        load_section(LoopConfig, {"priority": 50, "wait_policy": "sleep_spin"}, "loop")
    with pytest.raises(ConfigError, match=r"loop\.wait_policy: must be 'sleep' at real-time.*'spin'"):
        load_section(LoopConfig, {"priority": 1, "wait_policy": "spin"}, "loop")
    with pytest.raises(ConfigError, match=r"loop\.wait_policy: must be one of"):
        load_section(LoopConfig, {"wait_policy": "busy"}, "loop")
    cfg = load_section(LoopConfig, {"rate_hz": 5000, "wait_policy": "sleep"}, "loop")
    assert cfg.period_s == pytest.approx(2e-4)


@pytest.mark.parametrize("policy", ["sleep", "sleep_spin", "spin"])
def test_real_clock_holds_the_rate(policy):
    """The loop never runs ahead of its deadlines (a lower bound; timing figures are in bench/)."""
    cfg = load_section(LoopConfig, {"rate_hz": 1000, "wait_policy": policy}, "loop")
    rig = FirstOrderRig()
    rig.open(cfg.period_s)
    stamps = []
    loop = loop_from_config(cfg, rig, lambda s, t: stamps.append(time.monotonic()) or 0.0)
    t0 = time.monotonic()
    stats = loop.run(100)
    assert stats.ticks == 100
    assert stamps[-1] - t0 >= 99 * 1e-3 - 1e-6
    assert all(b - t0 >= k * 1e-3 - 1e-6 for k, b in enumerate(stamps))
    assert sum(stats.late_hist) == 100 and stats.late_max_s >= 0


@pytest.mark.parametrize("policy", ["sleep_spin", "spin"])
def test_spinning_at_realtime_priority_is_refused(policy):
    rig = FirstOrderRig()
    loop = Loop(rig, lambda s, t: 0.0, RealClock(policy), 1e-3, realtime=RealtimeOptions(priority=1))
    with pytest.raises(ValueError, match=f"'{policy}' at real-time priority could starve"):
        loop.run(1)
    assert rig.reads == 0


def test_an_unpinned_spinning_loop_is_warned_about():
    if len(os.sched_getaffinity(0)) < max(2, os.cpu_count() or 0):
        pytest.skip("needs two CPUs, and a test process free to run on every CPU")
    cpu = min(os.sched_getaffinity(0))
    for cpus, warned in (((), True), ((cpu,), False)):
        loop = Loop(
            FirstOrderRig(), lambda s, t: 0.0, RealClock("spin"), 1e-3, realtime=RealtimeOptions(cpus=cpus)
        )
        th = threading.Thread(target=loop.run, args=(3,))  # affinity is per thread: not this one
        th.start()
        th.join()
        assert any("'spin' keeps a core busy" in w and "loop.cpus" in w for w in loop.warnings) == warned
    loop = Loop(FirstOrderRig(), lambda s, t: 0.0, RealClock("sleep"), 1e-3)
    th = threading.Thread(target=loop.run, args=(3,))
    th.start()
    th.join()
    assert not any("keeps a core busy" in w for w in loop.warnings)


def test_the_spin_policy_waits_without_any_timer(monkeypatch):
    """'spin' polls the clock for the whole wait: no clock_nanosleep and no time.sleep, so no timer
    interrupt is needed to wake it (the reason it exists: a VM that delivers them late)."""
    import ssgmt_rt.runtime.loop as loop_mod

    def no_timer(*a):
        raise AssertionError("the spin policy slept")

    monkeypatch.setattr(loop_mod, "_clock_nanosleep", no_timer)
    monkeypatch.setattr(loop_mod.time, "sleep", no_timer)
    monkeypatch.setattr(loop_mod, "_wait", None)  # the Python waits (the C ones: below)
    clock = RealClock("spin")
    assert clock.spins and clock.spin_s == 0.0
    t0 = time.monotonic()
    for k in range(1, 6):
        clock.sleep_until(t0 + k * 2e-3)
        assert time.monotonic() >= t0 + k * 2e-3
    assert time.monotonic() - t0 < 1.0
    with pytest.raises(AssertionError, match="slept"):  # the patch is live for the other policies
        RealClock("sleep").sleep_until(time.monotonic() + 1e-3)


def _native_wait():
    import ssgmt_rt.runtime.loop as loop_mod

    if loop_mod._wait is None:
        pytest.fail("ssgmt_rt.runtime._wait is not built (python setup.py build_ext --inplace)")
    return loop_mod._wait


@pytest.mark.parametrize("policy", ["sleep", "sleep_spin", "spin"])
def test_the_c_wait_returns_at_or_after_the_deadline(policy):
    _native_wait()
    clock = RealClock(policy)
    assert clock.native
    t0 = time.monotonic()
    for k in range(1, 21):
        deadline = t0 + k * 1e-3
        clock.sleep_until(deadline)
        assert time.monotonic() >= deadline
    past = time.monotonic() - 1.0
    clock.sleep_until(past)  # a deadline already past returns at once
    assert time.monotonic() - t0 < 5.0


@pytest.mark.parametrize("policy", ["sleep_spin", "spin"])
def test_other_threads_progress_while_the_c_wait_spins(policy):
    """The spinning wait releases the GIL: a Python thread counting meanwhile gets to count while
    the loop's thread waits 0.2 s. With the Python busy-wait, which holds the GIL (the switch
    interval raised to 1 s here, so that only a release hands it over), it does not."""
    import sys

    _native_wait()
    counter = [0]
    stop = threading.Event()

    def count():
        while not stop.is_set():
            counter[0] += 1

    def progress(clock):
        counter[0] = 0
        stop.clear()
        th = threading.Thread(target=count)
        old = sys.getswitchinterval()
        sys.setswitchinterval(1.0)  # the GIL changes hands only when its holder lets it go
        try:
            th.start()
            time.sleep(0.01)  # the counter is running
            start = counter[0]
            t0 = time.monotonic()
            clock.sleep_until(t0 + 0.2)
            during = counter[0] - start
        finally:
            sys.setswitchinterval(old)
            stop.set()
            th.join()
        return during

    import ssgmt_rt.runtime.loop as loop_mod

    assert progress(RealClock(policy)) > 10_000
    if policy == "spin":  # (the Python sleep_spin releases the GIL in its sleep as well)
        py = RealClock(policy)
        py._wait = py._sleep_until_py  # the Python busy-wait, which holds the GIL
        assert loop_mod._wait is not None and progress(py) < 10_000


def test_realtime_priority_applies_or_warns_and_is_restored():
    """SCHED_FIFO in the loop's thread where permitted, else a clear warning; never silent."""
    seen = []
    rig = FirstOrderRig()
    loop = Loop(
        rig,
        lambda s, t: seen.append(os.sched_getscheduler(0)) or 0.0,
        RealClock("sleep"),
        1e-3,
        realtime=RealtimeOptions(priority=1, cpus=(0,)),
    )
    th = threading.Thread(target=loop.run, args=(5,))
    th.start()
    th.join(5)
    assert len(seen) == 5
    if seen[0] == os.SCHED_FIFO:
        assert not any("SCHED_FIFO" in w for w in loop.warnings)
    else:
        assert any("not permitted" in w for w in loop.warnings)


def test_cpu_latency_request_is_written_held_while_the_loop_runs_and_released(tmp_path, monkeypatch):
    """loop.cpu_latency_us: the PM QoS request (a binary int32 written to the device) is held by an
    open file descriptor exactly while ``run`` runs; a device that cannot be opened is a warning."""
    import struct

    import ssgmt_rt.runtime.realtime as realtime_mod

    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    monkeypatch.setattr(realtime_mod, "CPU_LATENCY_DEVICE", str(dev))
    monkeypatch.setattr(realtime_mod, "_pinned_cpus", lambda: set())  # as if free to run on every CPU
    held = []

    def tick(s, t):
        held.append([os.path.realpath(f"/proc/self/fd/{fd}") for fd in os.listdir("/proc/self/fd")])
        return 0.0

    loop = Loop(FirstOrderRig(), tick, SimClock(), 1e-3, realtime=RealtimeOptions(cpu_latency_us=0))
    loop.run(3)
    assert struct.unpack("i", dev.read_bytes()) == (0,)
    assert len(held) == 3 and all(str(dev) in fds for fds in held)  # open on every tick
    now = [os.path.realpath(f"/proc/self/fd/{fd}") for fd in os.listdir("/proc/self/fd")]
    assert str(dev) not in now  # released after run
    assert not loop.warnings

    missing = tmp_path / "no-such-device"
    monkeypatch.setattr(realtime_mod, "CPU_LATENCY_DEVICE", str(missing))
    loop2 = Loop(
        FirstOrderRig(), lambda s, t: 0.0, SimClock(), 1e-3, realtime=RealtimeOptions(cpu_latency_us=10)
    )
    loop2.run(2)
    assert any("cpu latency 10 µs" in w and "not writable" in w for w in loop2.warnings)
    with pytest.raises(ValueError, match="integer >= 0"):
        realtime_mod.hold_cpu_latency(-5)


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs to pin the loop to one")
def test_a_pinned_loop_limits_only_its_own_cpus_and_restores_them(tmp_path, monkeypatch):
    """With the loop pinned to fewer CPUs than the machine has, the PM QoS request goes to those
    CPUs' pm_qos_resume_latency_us ("n/a" for 0 µs: poll, never halt), not to the global device
    (which would keep every CPU polling); the previous values come back after ``run``; a value
    already ours (a killed run) is reported and reset to no constraint; an unwritable one warns."""
    import ssgmt_rt.runtime.realtime as realtime_mod

    cpu = sorted(os.sched_getaffinity(0))[-1]
    other = sorted(os.sched_getaffinity(0))[0]
    for c in (cpu, other):
        (tmp_path / f"cpu{c}").write_text("0\n")
    monkeypatch.setattr(realtime_mod, "CPU_RESUME_LATENCY_PATH", str(tmp_path / "cpu{cpu}"))
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    monkeypatch.setattr(realtime_mod, "CPU_LATENCY_DEVICE", str(dev))
    seen = []

    def tick(s, t):
        seen.append(
            (
                (tmp_path / f"cpu{cpu}").read_text(),
                (tmp_path / f"cpu{other}").read_text(),
                os.sched_getaffinity(0),
            )
        )
        return 0.0

    before = os.sched_getaffinity(0)
    loop = Loop(
        FirstOrderRig(), tick, SimClock(), 1e-3, realtime=RealtimeOptions(cpus=(cpu,), cpu_latency_us=0)
    )
    loop.run(2)
    assert seen == [("n/a", "0\n", {cpu})] * 2  # only the loop's CPU, while it runs
    assert dev.read_bytes() == b""  # the global request was not made
    assert (tmp_path / f"cpu{cpu}").read_text() == "0"  # restored
    assert os.sched_getaffinity(0) == before and not loop.warnings

    (tmp_path / f"cpu{cpu}").write_text("25")  # a value left by a killed run at 25 µs
    seen.clear()
    loop = Loop(
        FirstOrderRig(), tick, SimClock(), 1e-3, realtime=RealtimeOptions(cpus=(cpu,), cpu_latency_us=25)
    )
    loop.run(1)
    assert seen[0][0] == "25" and (tmp_path / f"cpu{cpu}").read_text() == "0"
    assert any(f"cpu {cpu}" in w and "already '25'" in w for w in loop.warnings)

    monkeypatch.setattr(realtime_mod, "CPU_RESUME_LATENCY_PATH", str(tmp_path / "nodir" / "cpu{cpu}"))
    loop = Loop(
        FirstOrderRig(),
        lambda s, t: 0.0,
        SimClock(),
        1e-3,
        realtime=RealtimeOptions(cpus=(cpu,), cpu_latency_us=0),
    )
    loop.run(1)
    assert any(f"cpu latency 0 µs on cpu {cpu}" in w and "not writable" in w for w in loop.warnings)


def test_loop_config_cpu_latency_is_bounded_and_passed_on():
    cfg = load_section(LoopConfig, {"cpu_latency_us": 0}, "loop")
    assert cfg.realtime().cpu_latency_us == 0
    assert load_section(LoopConfig, {}, "loop").realtime().cpu_latency_us == -1
    with pytest.raises(ConfigError, match="loop.cpu_latency_us"):
        load_section(LoopConfig, {"cpu_latency_us": -2}, "loop")
