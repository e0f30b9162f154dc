"""Against the real lab rig. Deselected by default (marker ``hardware``); see docs/LAB.md:

    SSGMT_LAB_CONFIG=config/my-lab.yaml python -m pytest -m hardware tests/system/test_lab_hardware.py -v -s

Everything runs with the amplifier output OFF, except ``test_small_current_steps``, which also needs
``SSGMT_LAB_ALLOW_OUTPUT=1`` (a person at the bench, tool clear of the work).
"""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest

from drivers.interface import Flag
from drivers.registry import rig_from_config
from ssgmt_rt.config import read_yaml

CONFIG = os.environ.get("SSGMT_LAB_CONFIG")

# Never against the placeholder addresses of config/lab.yaml: the lab's own file must be named.
pytestmark = [
    pytest.mark.hardware,
    pytest.mark.skipif(not CONFIG, reason="set SSGMT_LAB_CONFIG to your lab's configuration"),
]
ALLOW_OUTPUT = os.environ.get("SSGMT_LAB_ALLOW_OUTPUT") == "1"


@pytest.fixture
def lab():
    rig = rig_from_config(read_yaml(CONFIG)["rig"])
    yield rig
    rig.close()


def test_mfli_identity_settings_polled_path_and_sweep(lab):
    if lab.lockin is None:
        pytest.skip("no rig.lockin in the configuration")
    ident = lab.lockin.connect()
    print("MFLI:", ident)
    applied = lab.lockin.configure(lab.config.lockin.demod.settings())
    print("applied:", applied)
    x, y, overload = lab.lockin.poll()
    print(f"R = {math.hypot(x, y) * 1e3:.2f} mV, overload {overload}")
    rec = lab.lockin.record(0.2)
    assert len(rec["t_s"]) > 0
    sweep = lab.lockin.sweep(750.0, 1250.0, 26)
    print(
        f"sweep 750-1250 Hz: peak at {sweep.peak_hz:.0f} Hz, R {sweep.r_v.min() * 1e3:.1f}-{sweep.r_v.max() * 1e3:.1f} mV"
    )
    lab.lockin.configure(lab.config.lockin.demod.settings())


def test_bp4610_identity_and_configuration_with_output_off(lab):
    print("BP4610:", lab.amplifier.open())
    a = lab.config.amplifier
    lab.amplifier.configure(
        gain_a_per_v=a.gain_a_per_v, current_limit_a=a.current_limit_a, voltage_limit_v=a.voltage_limit_v
    )
    assert lab.amplifier._read_output() is False
    assert lab.amplifier.faults() == []


def test_crio_exchange_and_watchdog_with_output_disabled(lab):
    io = lab.aio
    io.open()
    times = []
    for _ in range(2000):
        t0 = time.perf_counter()
        io.send({"drive": 0.0})
        values, flags, seq, t_s = io.receive()
        times.append(time.perf_counter() - t0)
        time.sleep(max(0.0, lab.config.crio.period_s - times[-1]))
    print("inputs:", values, "flags:", flags, "counters:", io.status())
    print(
        f"round trip p50 {np.percentile(times, 50) * 1e6:.0f} us, p99 {np.percentile(times, 99) * 1e6:.0f} us"
    )
    assert io.counters["lost"] < 5
    wd = getattr(lab.config.crio.udp, "watchdog_ms", 20) if lab.config.crio.transport == "udp" else 20
    time.sleep(3 * wd / 1000)  # stop sending: the target must trip to the safe output
    io.send({"drive": 0.0})
    _, flags, _, _ = io.receive()
    assert flags & Flag.WATCHDOG_TRIPPED, "the target did not report a watchdog trip"


def test_rig_opens_with_output_off_and_closes(lab):
    caps = lab.open(lab.config.crio.period_s)
    print(caps)
    s = lab.read()
    assert s.flags & Flag.AMP_DISABLED
    assert lab.amplifier._read_output() is False


@pytest.mark.skipif(not ALLOW_OUTPUT, reason="set SSGMT_LAB_ALLOW_OUTPUT=1 to drive current")
def test_small_current_steps(lab):
    lab.open(lab.config.crio.period_s)
    lab.enable_output(True)
    try:
        for i_a in (0.0, 0.1, 0.2, 0.1, 0.0):
            for _ in range(500):
                lab.write(i_a)
                s = lab.read()
                time.sleep(lab.config.crio.period_s)
            print(
                f"{i_a:.1f} A: monitor {s.current_a:.3f} A, R {s.lockin_r_v * 1e3:.2f} mV, "
                f"laser {s.ref_displacement_m * 1e6:.2f} um, flags {s.flags!r}"
            )
            if "current" in lab.inputs:
                assert s.current_a == pytest.approx(i_a, abs=0.02)
    finally:
        lab.safe()
    assert lab.check() == []
