"""Calibration experiments through the driver interface, on a small stand-in rig (fast), and the
``ssgmt calibrate`` command's argument errors. The simulated rig's bars are in test_calibrate_sim.py."""

import math

import numpy as np
import pytest

from drivers.interface import Capabilities, Rig
from ssgmt_rt.cli import main
from ssgmt_rt.cli.calibrate import _parse_temperatures
from ssgmt_rt.experiments.calibrate.config import CalibrationConfig, RestCfg, tare_rest_cfg
from ssgmt_rt.experiments.calibrate.fits import summary
from ssgmt_rt.experiments.calibrate.runner import rest_and_zero, run_calibration, run_waveform, sim_chamber
from ssgmt_rt.config import ConfigError, load_section
from ssgmt_rt.control.composite import CompositeController
from unit.control.test_control_composite import PERIOD, SINE, StandinPlant, rrms, run, settle


class StandinRig(Rig):
    """The stand-in plant behind the Rig interface; an optional 'chamber' shifts it thermally."""

    def __init__(self, chamber=False):
        self.plant = StandinPlant()
        self.on = False
        self.opened = False
        self.closed = False
        self.ambient_calls = []
        if chamber:
            self.set_ambient_c = self._set_ambient

    def _set_ambient(self, t):
        self.ambient_calls.append(t)
        self.plant.temperature_c = t
        self.plant.offset = -0.5 * (t - 25.0)  # thermal expansion

    def open(self, period_s):
        self.opened = True
        return self.capabilities()

    def capabilities(self):
        return Capabilities(
            name="stand-in",
            period_s=PERIOD,
            simulated=True,
            has_reference_displacement=True,
            has_force=False,
            has_temperature=True,
            has_lockin_phase=True,
            current_limit_a=3.0,
            stroke_m=95e-6,
        )

    def close(self):
        self.closed = True

    def read(self):
        return self.plant.step()

    def write(self, current_a):
        self.plant.current = current_a if self.on else 0.0

    def enable_output(self, on):
        self.on = on

    def safe(self):
        self.plant.current = 0.0


QUICK = {
    "settle_s": 0.2,
    "quasi_static": {
        "current_min_a": -0.5,
        "current_max_a": 2.5,
        "displacement_max_um": None,
        "frequency_hz": 0.5,
        "major_loops": 2,
        "minor_centres": [0.3, 0.6],
        "minor_amplitudes": [0.2],
        "minor_frequency_hz": 1.0,
        "minor_loops": 2,
    },
    "static": {"frequency_hz": 0.5, "periods": 2},
    "frequency_response": {"duration_s": 4.0, "sensing_duration_s": 4.0},
    "validation": {"frequencies_hz": [1.0, 5.0], "min_duration_s": 1.0},
    "max_centres": 500,
}


def quick(**kw):
    return load_section(CalibrationConfig, {**QUICK, **kw}, "calibration")


def test_run_waveform_records_each_tick():
    rig = StandinRig()
    rig.open(PERIOD)
    rig.enable_output(True)
    cmd = np.linspace(0.0, 1.0, 50)
    rec = run_waveform(rig, cmd, period_s=PERIOD)
    assert len(rec) == 50
    # sample n was read before command n was written: it reflects command n - 1
    assert np.allclose(rec.data["current_a"][1:], cmd[:-1])
    assert np.array_equal(rec.applied_a()[1:], cmd[:-1])
    assert np.all(np.isfinite(rec.ref_um))
    with pytest.raises(ConfigError, match="current limit"):
        run_waveform(rig, np.full(5, 4.0), period_s=PERIOD, label="too much")
    with pytest.raises(ValueError, match="finite"):
        run_waveform(rig, np.array([0.0, math.nan]), period_s=PERIOD)


def test_calibration_on_a_standin_rig_gives_a_working_controller():
    rig = StandinRig()
    models, results = run_calibration(rig, quick(temperatures_c=[25.0]), rig_name="stand-in")
    assert rig.closed
    assert models.temperatures_c[0] == pytest.approx(25.0)
    assert models.sensing_delay_ticks == pytest.approx(2.5, abs=0.3)  # 2 ticks + the reference lag
    fit = models.levels[0].fit
    assert fit["static_forward"]["rrms_pct"] < 1.0
    assert fit["static_inverse"]["rrms_pct"] < 1.0
    assert all(v["rrms_pct"] < 1.5 for v in fit["dynamic_model"].values())
    assert models.provenance["rig"] == "stand-in" and "date" in models.provenance
    s = summary(models)
    assert s["levels"][0]["static_forward_rrms_pct"] == fit["static_forward"]["rrms_pct"]
    # the level is tared: its zero is the stand-in's reading at the rest state, stored with the state
    rest = tare_rest_cfg(models)
    assert rest == RestCfg()
    fresh = StandinRig()
    fresh.open(PERIOD)
    fresh.enable_output(True)
    zero = rest_and_zero(fresh, rest, PERIOD)
    assert fit["tare"]["ref_zero_um"] == pytest.approx(zero.ref_zero_um, abs=1e-6)
    assert abs(zero.ref_zero_um) > 1.0  # the stand-in's rest is not at its raw zero
    assert s["levels"][0]["tare_zero_um"] == fit["tare"]["ref_zero_um"]
    assert s["rest"]["current_a"] == rest.current_a
    # the models are in the tared coordinate: a fresh stand-in tracks in it, scored against its
    # displacement less the zero taken the same way
    plant = fresh.plant
    ctrl = CompositeController.from_models(models, PERIOD, mode="hybrid")
    settle(ctrl, plant)
    out = run(ctrl, plant, SINE, 6.0)
    # the stand-in's laser is instantaneous: the 0.5-tick reference lag of the default config
    # makes a small phase error, well inside 1 %
    assert rrms(out - [0.0, zero.ref_zero_um, 0.0, 0.0]) < 1.0
    assert rrms(out) > 5.0  # in the raw coordinate it would be off by the zero


def test_rest_state_is_the_same_whatever_the_magnetic_history():
    """The tare's rest state (descending branch after a major excursion) wipes out the history."""
    zeros = []
    for history in (
        np.zeros(10),
        np.linspace(0.0, 1.7, 400),
        np.linspace(0.0, -0.4, 300),
        1.0 + 0.6 * np.sin(np.linspace(0, 6 * np.pi, 1500)),
    ):
        rig = StandinRig()
        rig.open(PERIOD)
        rig.enable_output(True)
        run_waveform(rig, history, period_s=PERIOD)
        zeros.append(rest_and_zero(rig, RestCfg(), PERIOD, start_a=float(history[-1])).ref_zero_um)
    assert np.ptp(zeros) < 1e-6
    # ... where the readings at the same current without the conditioning cycle differ
    direct = []
    for history in (np.linspace(0.0, 1.7, 400), np.linspace(0.0, -0.4, 300)):
        rig = StandinRig()
        rig.open(PERIOD)
        rig.enable_output(True)
        rec = run_waveform(
            rig,
            np.concatenate((history, np.linspace(history[-1], -0.45, 200), np.full(300, -0.45))),
            period_s=PERIOD,
        )
        direct.append(rec.ref_um[-1])
    assert abs(direct[0] - direct[1]) > 0.1


def test_rest_and_zero_on_the_simulated_rig_with_the_true_displacement_as_a_probe():
    from drivers.sim.rig import SimRig
    from ssgmt_rt.config import default_config_path, read_yaml

    section = dict(read_yaml(default_config_path())["rig"])
    section.pop("driver", None)
    out = []
    for history_a in (0.0, 1.8):
        rig = SimRig.from_config(section, "rig")
        rig.open(PERIOD)
        rig.enable_output(True)
        run_waveform(rig, np.linspace(0.0, history_a, 300), period_s=PERIOD)
        tare = rest_and_zero(
            rig,
            RestCfg(),
            PERIOD,
            start_a=history_a,
            probes={"true": lambda: rig.true_displacement_m() * 1e6},
        )
        out.append(tare)
    a, b = out
    assert abs(a.ref_zero_um - b.ref_zero_um) < 0.05  # reproducible (laser noise 10 nm)
    assert a.probes["true"] == pytest.approx(a.ref_zero_um, abs=0.02)
    assert a.ref_std_um < 0.05 and a.temperature_c == pytest.approx(22.0, abs=0.5)


def test_rest_config_errors_name_the_key():
    with pytest.raises(ConfigError, match="rest.top_a"):
        quick(rest={"top_a": -1.0})


def test_several_temperatures_need_a_chamber():
    with pytest.raises(ConfigError, match="chamber"):
        run_calibration(StandinRig(), quick(temperatures_c=[22.0, 40.0]))


def test_chamber_hook_sets_each_temperature():
    rig = StandinRig(chamber=True)
    chamber = sim_chamber(rig)
    assert chamber is not None and sim_chamber(StandinRig()) is None
    models, _ = run_calibration(
        rig, quick(temperatures_c=[22.0, 40.0], sensor_inputs=["r"], max_centres=300), chamber=chamber
    )
    assert rig.ambient_calls == [22.0, 40.0]
    assert models.temperatures_c == (22.0, 40.0)
    assert [lv.ambient_c for lv in models.levels] == [22.0, 40.0]


def test_parse_temperatures():
    assert _parse_temperatures("70, 22,40") == [22.0, 40.0, 70.0]
    for bad, words in (
        ("22,x", "not a number"),
        ("22,22", "repeated"),
        ("", "no temperature"),
        ("500", "outside"),
    ):
        with pytest.raises(ConfigError, match=words):
            _parse_temperatures(bad)


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert main(["calibrate", "--out", str(tmp_path / "x.npz"), "--temperatures", "22,abc"]) == 2
    err = capsys.readouterr().err
    assert "--temperatures" in err and "abc" in err and "Traceback" not in err
    assert main(["calibrate", "--out", str(tmp_path / "x.npz"), "--merge", str(tmp_path / "none.npz")]) == 2
    assert "cannot read parameter file" in capsys.readouterr().err
    cfg = tmp_path / "c.yaml"
    cfg.write_text("rig: {driver: sim}\ncalibration: {pi_order: 0}\n")
    assert main(["calibrate", "--config", str(cfg), "--out", str(tmp_path / "x.npz")]) == 2
    assert "calibration.pi_order" in capsys.readouterr().err


class RealTimeStandin(StandinRig):
    """The stand-in posing as a real rig (its time runs by itself: the loop uses a real clock)."""

    def __init__(self):
        super().__init__()
        self.writes = []

    def capabilities(self):
        import dataclasses

        return dataclasses.replace(super().capabilities(), simulated=False)

    def write(self, current_a):
        self.writes.append(current_a)
        super().write(current_a)


def test_fits_on_a_real_rig_run_while_the_loop_holds_the_output():
    import time

    from ssgmt_rt.experiments.calibrate.runner import while_holding

    rig = RealTimeStandin()
    rig.open(PERIOD)
    rig.enable_output(True)

    def slow_fit():
        time.sleep(0.15)
        return 42

    assert while_holding(rig, PERIOD, 0.8, slow_fit) == 42
    # the output was commanded every period meanwhile (the amplifier's watchdog stays fed)
    assert len(rig.writes) >= 100 and set(rig.writes) == {0.8}

    def broken():
        raise ValueError("fit diverged")

    with pytest.raises(ValueError, match="diverged"):
        while_holding(rig, PERIOD, 0.8, broken)
    # on the simulated stand-in the fit just runs (simulated time stands still)
    sim = StandinRig()
    sim.open(PERIOD)
    reads = sim.plant.seq
    assert while_holding(sim, PERIOD, 0.8, lambda: 7) == 7 and sim.plant.seq == reads


def test_a_record_with_a_tripped_watchdog_is_refused_not_fitted():
    """A record during which the plant did not get its command (watchdog, output off, fault, I/O
    error) is refused with the flag named; a clean one passes."""
    import numpy as np
    import pytest

    from drivers.interface import Flag
    from ssgmt_rt.experiments.calibrate.record import Record, check_record

    n = 50
    data = {"ref_displacement_m": np.full(n, 40e-6), "temperature_c": np.full(n, 22.0)}
    clean = Record(1e-3, np.zeros(n), dict(data), np.zeros(n, dtype=np.int64))
    check_record(clean, "clean")
    flags = np.zeros(n, dtype=np.int64)
    flags[30:] = int(Flag.WATCHDOG_TRIPPED)
    tripped = Record(1e-3, np.zeros(n), dict(data), flags)
    with pytest.raises(RuntimeError, match="WATCHDOG_TRIPPED.*sample 30"):
        check_record(tripped, "frequency response")
