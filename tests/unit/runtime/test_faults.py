"""FaultMonitor (ssgmt_rt.runtime.fault_detection): each class from synthetic samples, the reset conditions, the
config checks, and silence on a healthy simulated run."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.interface import Capabilities, Flag, Sample
from ssgmt_rt.config import ConfigError, load_section
from ssgmt_rt.runtime.fault_detection import (
    FAULT_CLASSES,
    RESET_CLEARS,
    FaultConfig,
    FaultMonitor,
    fault_class,
    loop_cause,
)

P = 1e-3


def healthy(seq: int, r: float = 0.25, current_a: float = 1.2, **kw) -> Sample:
    s = Sample(
        t_s=seq * P,
        seq=seq,
        lockin_x_v=0.06,
        lockin_y_v=0.24,
        lockin_r_v=r,
        lockin_theta_rad=1.3,
        current_a=current_a,
        amp_voltage_v=27.0,
        temperature_c=22.0,
        force_n=706.0,
        ref_displacement_m=math.nan,
        flags=Flag.NONE,
    )
    for k, v in kw.items():
        setattr(s, k, v)
    return s


class Feed:
    """Feeds a monitor healthy, output-on samples with a moving command and a noisy R."""

    def __init__(self, monitor: FaultMonitor | None = None, **cfg):
        self.m = monitor or FaultMonitor(FaultConfig(**cfg), P)
        self.seq = 0
        self.rng = np.random.default_rng(0)

    def tick(self, command_a: float | None = None, controller=None, **kw):
        self.seq += 1
        cmd = 1.2 + 0.1 * math.sin(2 * math.pi * 5 * self.seq * P) if command_a is None else command_a
        kw.setdefault("r", 0.25 + 1e-4 * self.rng.standard_normal())
        s = healthy(self.seq, **kw)
        return self.m.check(s, cmd, controller), s

    def run(self, n: int, **kw):
        out = None
        for _ in range(n):
            out, s = self.tick(**kw)
            if out is not None:
                return out, s
        return out, s


def test_classes_are_listed_with_descriptions():
    assert len(FAULT_CLASSES) == 14
    assert all(isinstance(v, str) and v for v in FAULT_CLASSES.values())
    assert set(RESET_CLEARS) <= set(FAULT_CLASSES)
    assert fault_class("sensor.stuck: lockin_r_v ...") == "sensor.stuck"
    assert fault_class("something else") == ""


def test_healthy_stream_raises_nothing():
    f = Feed()
    cause, _ = f.run(500)
    assert cause is None
    assert f.m.cleared(healthy(1))


@pytest.mark.parametrize(
    "field", ["lockin_r_v", "lockin_x_v", "current_a", "temperature_c", "force_n", "lockin_theta_rad"]
)
def test_nonfinite_names_the_field_and_holds_while_present(field):
    f = Feed()
    f.run(100)
    cause, s = f.tick(**{field: math.nan})
    assert cause == f"sensor.nonfinite: {field} is nan"
    cond = f.m.condition(cause)
    assert cond(s)
    _, s2 = f.tick()
    assert not cond(s2)
    assert f.m.cleared(s2)


def test_inf_is_nonfinite_too():
    f = Feed()
    cause, _ = f.tick(lockin_y_v=math.inf)
    assert cause == "sensor.nonfinite: lockin_y_v is inf"


def test_fields_the_rig_lacks_are_not_checked():
    caps = Capabilities(
        name="x",
        period_s=P,
        simulated=True,
        has_reference_displacement=False,
        has_force=False,
        has_temperature=False,
        has_lockin_phase=False,
        current_limit_a=3.0,
        stroke_m=1e-4,
    )
    f = Feed(FaultMonitor(FaultConfig(), P, capabilities=caps))
    cause, _ = f.run(200, temperature_c=math.nan, force_n=math.nan, lockin_theta_rad=math.nan)
    assert cause is None


def test_r_range_low_only_after_the_output_settles_high_always():
    cfg = FaultConfig()
    m = FaultMonitor(cfg, P)
    # output off: R is ~0 (no excitation) — not a fault
    for k in range(1, 20):
        assert m.check(healthy(k, r=3e-5, current_a=0.0, flags=Flag.AMP_DISABLED), 0.0) is None
    # output on: R still rising through the lock-in filter — tolerated for lockin_settle_s
    settle = round(cfg.lockin_settle_s / P)
    for k in range(20, 20 + settle):
        assert m.check(healthy(k, r=3e-3), 1.2) is None
    cause = m.check(healthy(20 + settle, r=3e-3), 1.2)
    assert cause.startswith("sensor.range: lockin_r_v = 0.003 V outside [0.02, 0.75]")
    # above the maximum: a fault even with the output off
    m2 = FaultMonitor(cfg, P)
    cause = m2.check(healthy(1, r=1.5, flags=Flag.AMP_DISABLED), 0.0)
    assert cause.startswith("sensor.range: lockin_r_v = 1.5 V")
    assert m2.condition(cause)(healthy(2, r=1.5, flags=Flag.AMP_DISABLED))


def test_thermocouple_out_of_its_range_is_a_sensor_fault():
    f = Feed()
    cause, _ = f.tick(temperature_c=-100.0)
    assert cause.startswith("sensor.range: temperature_c = -100")


def test_stuck_needs_a_frozen_r_and_a_moving_command():
    cfg = FaultConfig()
    f = Feed()
    f.run(100)
    frozen = 0.2471234
    # frozen R but the command does not move: not (yet) a stuck signal
    for _ in range(2 * cfg.stuck_window_ticks):
        cause, _ = f.tick(command_a=1.2, r=frozen)
        assert cause is None
    # now the command moves while R stays frozen
    f2 = Feed()
    f2.run(100)
    for i in range(1, cfg.stuck_window_ticks + 5):
        cause, s = f2.tick(r=frozen)
        if cause:
            break
    assert cause is not None and cause.startswith("sensor.stuck: lockin_r_v stayed within")
    assert i == cfg.stuck_window_ticks
    cond = f2.m.condition(cause)
    assert cond(s)
    _, s = f2.tick(r=frozen + 1e-3)  # alive again
    assert not cond(s)


def test_stuck_zero_window_disables_it():
    f = Feed(stuck_window_ticks=0)
    f.run(60)
    cause, _ = f.run(300, r=0.2471234)
    assert cause is None


@pytest.mark.parametrize(
    "flag,cls",
    [
        (Flag.LOCKIN_OVERLOAD, "lockin.overload"),
        (Flag.LOCKIN_UNLOCKED, "lockin.unlocked"),
        (Flag.AMP_FAULT, "amp.fault"),
        (Flag.IO_ERROR, "rig.io_error"),
    ],
)
def test_flags(flag, cls):
    f = Feed()
    f.run(60)
    cause, s = f.tick(flags=flag)
    assert fault_class(cause) == cls
    assert f.m.condition(cause)(s)
    _, s = f.tick()
    assert not f.m.condition(cause)(s)


def test_flag_ticks_tolerates_a_short_run():
    f = Feed(flag_ticks=3)
    f.run(60)
    assert f.tick(flags=Flag.LOCKIN_OVERLOAD)[0] is None
    assert f.tick(flags=Flag.LOCKIN_OVERLOAD)[0] is None
    assert fault_class(f.tick(flags=Flag.LOCKIN_OVERLOAD)[0]) == "lockin.overload"


def test_amplifier_trip_is_named_before_the_lockin_overload_it_causes():
    f = Feed()
    cause, _ = f.tick(flags=Flag.AMP_FAULT | Flag.AMP_DISABLED | Flag.LOCKIN_OVERLOAD)
    assert fault_class(cause) == "amp.fault"


def test_watchdog_counts_only_with_the_output_on():
    f = Feed()
    assert f.tick(flags=Flag.WATCHDOG_TRIPPED | Flag.AMP_DISABLED, r=1e-4)[0] is None
    cause, _ = f.tick(flags=Flag.WATCHDOG_TRIPPED)
    assert cause == "amp.fault: the amplifier's watchdog zeroed the output with the output on"


def test_stale_runs_and_repeated_seq():
    f = Feed()
    f.run(10)
    assert f.tick(flags=Flag.STALE)[0] is None
    assert f.tick(flags=Flag.STALE)[0] is None
    cause, s = f.tick(flags=Flag.STALE)
    assert cause.startswith("rig.stale: 3 stale samples in a row")
    # a seq that does not advance is stale data too
    m = FaultMonitor(FaultConfig(), P)
    for k in (1, 2, 3):
        assert m.check(healthy(k), 1.2) is None
    for _ in range(2):
        assert m.check(healthy(3), 1.2) is None
    cause = m.check(healthy(3), 1.2)
    assert fault_class(cause) == "rig.stale"
    assert m.condition(cause)(healthy(3))
    m.check(healthy(4), 1.2)
    assert not m.condition(cause)(healthy(4))


def test_over_current_and_its_condition():
    f = Feed()
    cause, s = f.tick(current_a=-2.7)
    assert cause == "amp.over_current: |current_a| = 2.7 A above 2.6 A"
    assert f.m.condition(cause)(s)
    assert not f.m.condition(cause)(healthy(9, current_a=0.0))


def test_over_temperature_with_hysteresis():
    f = Feed()
    cause, _ = f.tick(temperature_c=86.0)
    assert cause == "thermal.over_temperature: temperature_c = 86.0 °C above 85 °C"
    cond = f.m.condition(cause)
    assert cond(healthy(1, temperature_c=84.0))  # within the hysteresis: still present
    assert not cond(healthy(1, temperature_c=79.0))


@pytest.mark.parametrize("force,cls", [(100.0, "force.preload_lost"), (2000.0, "force.overload")])
def test_force_window(force, cls):
    f = Feed()
    cause, s = f.tick(force_n=force)
    assert fault_class(cause) == cls
    assert f.m.condition(cause)(s)
    assert not f.m.condition(cause)(healthy(1))


class Ctrl:
    def __init__(self):
        self.g = np.array([1.0, 0.5])
        self.c = np.array([0.2, 0.1, 0.0])

    def weights_view(self):
        return self.g, self.c


def test_controller_divergence_from_weights_view():
    ctrl = Ctrl()
    f = Feed()
    assert f.run(50, controller=ctrl)[0] is None
    ctrl.c[1] = 2e3
    cause, s = f.tick(controller=ctrl)
    assert cause.startswith("controller.diverged: weights[1] norm 2000")
    assert f.m.condition(cause) is None  # reset restores the controller's state
    ctrl.c[1] = math.nan
    assert fault_class(f.tick(controller=ctrl)[0]) == "controller.diverged"


def test_controller_divergence_from_weights_dict_and_callable():
    f = Feed()
    w = {"g": [1.0, 2.0], "c": [0.5], "g_bias": 0.0}

    class D:
        def weights(self):
            return w

    assert f.tick(controller=D())[0] is None
    w["g_bias"] = math.inf
    assert f.tick(controller=D())[0].startswith("controller.diverged: weights['g_bias']")
    arr = np.ones(4)
    assert f.tick(controller=lambda: arr)[0] is None
    arr[2] = 1e4
    assert fault_class(f.tick(controller=lambda: arr)[0]) == "controller.diverged"


def test_command_beyond_bounds_is_divergence():
    f = Feed()
    assert f.tick(command_a=math.nan)[0].startswith("controller.diverged: the command nan")
    assert fault_class(f.tick(command_a=50.0)[0]) == "controller.diverged"


def test_loop_cause_classes_loop_messages():
    assert loop_cause("rig I/O error: cRIO: no reply") == "rig.io_error: cRIO: no reply"
    msg = "10 consecutive deadline misses (limit 10) at t=1.000 s"
    assert loop_cause(msg) == f"loop.deadline_misses: {msg}"
    assert loop_cause("sensor.stuck: x") == "sensor.stuck: x"


def test_config_section_errors_name_the_key():
    with pytest.raises(ConfigError, match=r"^faults.force_max_n: must be > force_min_n"):
        load_section(FaultConfig, {"force_min_n": 500, "force_max_n": 400}, "faults")
    with pytest.raises(ConfigError, match=r"^faults.lockin_r_max_v: must be > lockin_r_min_v"):
        load_section(FaultConfig, {"lockin_r_min_v": 0.5, "lockin_r_max_v": 0.4}, "faults")
    with pytest.raises(ConfigError, match=r"^faults.max_temperature_c: must be within"):
        load_section(FaultConfig, {"max_temperature_c": 300}, "faults")
    with pytest.raises(ConfigError, match=r"^faults.stuck_windw_ticks: unknown key"):
        load_section(FaultConfig, {"stuck_windw_ticks": 3}, "faults")
    with pytest.raises(ConfigError, match=r"^faults.stale_ticks: must be >= 1"):
        load_section(FaultConfig, {"stale_ticks": 0}, "faults")
    assert load_section(FaultConfig, {"max_current_a": 2.0}, "faults").max_current_a == 2.0


def test_quiet_on_the_simulated_rig_idle_arming_and_moving():
    """No false alarm on the real simulated rig: idle (output off), arming (lock-in settling),
    then a moving command for 0.5 s."""
    from drivers.sim.rig import SimRig

    rig = SimRig.from_file()
    caps = rig.open(P)
    m = FaultMonitor(FaultConfig(), P, capabilities=caps)
    u = 0.0
    for k in range(800):
        if k == 50:
            rig.enable_output(True)
        if k >= 50:
            u = min(1.2, 0.02 * (k - 50)) + (0.1 * math.sin(2 * math.pi * 5 * k * P) if k > 150 else 0.0)
        s = rig.read()
        cause = m.check(s, u)
        assert cause is None, (k, cause)
        rig.write(u)
    rig.close()
