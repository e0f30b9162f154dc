"""Trajectories: values, vectorised = scalar, validation errors naming the key."""

import math

import numpy as np
import pytest

from ssgmt_rt.config import ConfigError
from ssgmt_rt.control.trajectory import TrajectoryLimits, trajectory_from_config, validate

SPECS = [
    {"kind": "hold", "value_um": 12.0},
    {"kind": "step", "initial_um": 10, "final_um": 20, "at_s": 1.0},
    {"kind": "staircase", "start_um": 10, "step_um": 0.045, "dwell_s": 0.5, "n_steps": 8},
    {"kind": "ramp", "start_um": 0, "end_um": 40, "duration_s": 2, "at_s": 0.5},
    {"kind": "sine", "amplitude_um": 20, "frequency_hz": 3, "offset_um": 40},
    {"kind": "sweep", "amplitude_um": 20, "f0_hz": 0.1, "f1_hz": 5, "offset_um": 40, "duration_s": 10},
    {
        "kind": "sweep",
        "amplitude_um": 20,
        "f0_hz": 0.1,
        "f1_hz": 5,
        "offset_um": 40,
        "duration_s": 10,
        "method": "log",
    },
    {"kind": "triangle", "amplitude_um": 20, "frequency_hz": 2, "offset_um": 40},
    {"kind": "multisine", "amplitudes_um": [5, 3], "frequencies_hz": [1, 7], "offset_um": 40},
    {"kind": "samples", "t_s": [0, 1, 2], "d_um": [10, 20, 15]},
]


@pytest.mark.parametrize("spec", SPECS, ids=[s["kind"] + s.get("method", "") for s in SPECS])
def test_vectorised_equals_scalar(spec):
    tr = trajectory_from_config(spec)
    t = np.linspace(-0.5, 12, 4001)
    assert np.allclose(tr.values_um(t), [tr.value_um(float(v)) for v in t], rtol=0, atol=1e-9)
    validate(tr, TrajectoryLimits())


def test_known_values():
    sine = trajectory_from_config(SPECS[4])
    assert sine.value_um(0.0) == 40.0
    assert sine.value_um(1 / 12) == pytest.approx(60.0)
    assert sine.operating_point_um == 40.0
    tri = trajectory_from_config(SPECS[7])
    assert tri.value_um(0.0) == pytest.approx(40.0)
    assert tri.value_um(0.125) == pytest.approx(60.0)  # quarter period of 2 Hz
    assert tri.value_um(0.375) == pytest.approx(20.0)
    ramp = trajectory_from_config(SPECS[3])
    assert (
        ramp.value_um(0.0) == 0.0 and ramp.value_um(1.5) == pytest.approx(20.0) and ramp.value_um(9) == 40.0
    )
    stairs = trajectory_from_config(SPECS[2])
    assert stairs.value_um(1.2) == pytest.approx(10.09)
    assert stairs.value_um(100) == pytest.approx(10 + 8 * 0.045)
    samples = trajectory_from_config(SPECS[9])
    assert samples.value_um(0.5) == 15.0 and samples.value_um(5) == 15.0


def test_sweep_instantaneous_frequency():
    lin = trajectory_from_config(SPECS[5])
    # zero crossings near t: the local period of a linear chirp is 1 / (f0 + k t)
    t = np.arange(0, 10, 1e-5)
    d = lin.values_um(t) - 40
    zc = t[1:][np.diff(np.sign(d)) != 0]
    mid = zc[(zc > 7) & (zc < 8)]
    f_est = 0.5 / np.mean(np.diff(mid))
    assert f_est == pytest.approx(0.1 + 4.9 * 7.5 / 10, rel=0.02)
    log = trajectory_from_config(SPECS[6])
    ph = lambda t: 2 * np.pi * 0.1 * 10 * (50 ** (t / 10) - 1) / math.log(50)  # noqa: E731
    assert log.value_um(6.0) == pytest.approx(40 + 20 * math.sin(ph(6.0)))
    # continues at f1 after the sweep, phase-continuously
    assert abs(lin.value_um(10.0) - lin.value_um(10.0 + 1e-6)) < 1e-3


@pytest.mark.parametrize(
    "spec, key, words",
    [
        ({"kind": "sine", "amplitude_um": 20, "frequency_hz": -3}, "trajectory.frequency_hz", "> 0"),
        ({"kind": "sine", "amplitude": 20, "frequency_hz": 3}, "trajectory.amplitude", "unknown key"),
        ({"kind": "sine", "frequency_hz": 3}, "trajectory.amplitude_um", "required"),
        ({"kind": "spiral"}, "trajectory.kind", "unknown kind"),
        ({"amplitude_um": 3}, "trajectory.kind", "required"),
        ({"kind": "sweep", "amplitude_um": 1, "f0_hz": 1, "f1_hz": 2}, "trajectory.duration_s", "required"),
        (
            {"kind": "sweep", "amplitude_um": 1, "f0_hz": 1, "f1_hz": 2, "duration_s": 5, "method": "cubic"},
            "trajectory.method",
            "one of",
        ),
        (
            {"kind": "multisine", "amplitudes_um": [1], "frequencies_hz": [1, 2]},
            "trajectory.frequencies_hz",
            "entries",
        ),
        ({"kind": "samples", "t_s": [0, 1, 1], "d_um": [1, 2, 3]}, "trajectory.t_s", "increase"),
        ({"kind": "samples", "t_s": [0, 1, 2], "d_um": [1, float("nan"), 3]}, "trajectory.d_um", "finite"),
        ({"kind": "samples", "t_s": [0, 1], "d_um": [1, 2, 3]}, "trajectory.t_s", "2 times but 3"),
        ({"kind": "samples", "t_s": [0, 1]}, "trajectory.d_um", "required"),
        (
            {"kind": "staircase", "start_um": 1, "step_um": 1, "dwell_s": 0, "n_steps": 3},
            "trajectory.dwell_s",
            "> 0",
        ),
    ],
)
def test_config_errors_name_the_key(spec, key, words):
    with pytest.raises(ConfigError) as exc:
        trajectory_from_config(spec)
    assert exc.value.key == key
    assert words in str(exc.value)


def test_sweep_takes_scenario_duration():
    tr = trajectory_from_config(
        {"kind": "sweep", "amplitude_um": 20, "f0_hz": 0.1, "f1_hz": 5, "offset_um": 40},
        default_duration_s=12.0,
    )
    assert tr.duration_s == 12.0


def test_validation_stroke_and_slew():
    lim = TrajectoryLimits(min_um=0, max_um=95, max_slew_um_per_s=1000)
    with pytest.raises(ConfigError, match="outside the stroke"):
        validate(
            trajectory_from_config({"kind": "sine", "amplitude_um": 60, "frequency_hz": 1, "offset_um": 40}),
            lim,
        )
    with pytest.raises(ConfigError, match="slew"):
        validate(
            trajectory_from_config({"kind": "sine", "amplitude_um": 20, "frequency_hz": 10, "offset_um": 40}),
            lim,
        )
    samples = trajectory_from_config({"kind": "samples", "t_s": [0, 0.001, 1], "d_um": [10, 12, 12]})
    with pytest.raises(ConfigError, match="2000.0 µm/s"):
        validate(samples, lim)
    # a step is a jump by intent: stroke is checked, slew is the controller's job
    validate(trajectory_from_config({"kind": "step", "initial_um": 10, "final_um": 50}), lim)
    with pytest.raises(ConfigError, match="stroke"):
        validate(trajectory_from_config({"kind": "step", "initial_um": 10, "final_um": 99}), lim)


def test_samples_from_files(tmp_path):
    csv = tmp_path / "traj.csv"
    csv.write_text("# t_s, d_um\n0, 10\n0.5, 12\n1.0, 11\n")
    tr = trajectory_from_config({"kind": "samples", "file": "traj.csv"}, base_dir=tmp_path)
    assert tr.value_um(0.25) == pytest.approx(11.0)
    npy = tmp_path / "traj.npy"
    np.save(npy, np.array([[0.0, 1.0], [1.0, 3.0]]))
    assert trajectory_from_config({"kind": "samples", "file": str(npy)}).value_um(0.5) == pytest.approx(2.0)
    bad = tmp_path / "bad.csv"
    bad.write_text("0, 10\n0.5, 12\n0.4, 11\n")
    with pytest.raises(ConfigError, match="increase") as exc:
        trajectory_from_config({"kind": "samples", "file": str(bad)})
    assert exc.value.key == "trajectory.file"
    with pytest.raises(ConfigError, match="no such file"):
        trajectory_from_config({"kind": "samples", "file": str(tmp_path / "missing.csv")})
    three = tmp_path / "three.csv"
    three.write_text("0, 1, 2\n1, 2, 3\n")
    with pytest.raises(ConfigError, match="two columns"):
        trajectory_from_config({"kind": "samples", "file": str(three)})
