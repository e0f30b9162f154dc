"""The absolute tool-tip coordinate (control/thermal.py) and the controller in it: the offset from
the calibrated rest positions, the stated extrapolation range, the warning beyond it, the fault
past the limit, and the stroke limits that follow."""

from dataclasses import replace

import pytest

from ssgmt_rt.config import ConfigError
from ssgmt_rt.control.composite import CompositeController, SensorError
from ssgmt_rt.control.thermal import ThermalCoordinate

from .test_control_composite import PERIOD, StandinPlant, identify

# rest positions of three levels (°C, zero µm, slope µm/°C): ≈ −0.6 µm/K as the sim rig's stack
POINTS = [(22.0, 7.0, -0.61), (40.0, -4.1, -0.58), (70.0, -21.9, -0.57)]


def test_offset_interpolates_the_rest_positions_and_is_zero_at_the_reference():
    th = ThermalCoordinate(POINTS, reference_c=22.0, extrapolate_c=5.0, fault_c=15.0)
    assert th.offset_um(22.0) == 0.0
    assert th.offset_um(40.0) == pytest.approx(-11.1)
    assert th.offset_um(31.0) == pytest.approx(-5.55)
    assert th.offset_um(55.0) == pytest.approx(-4.1 + (-21.9 + 4.1) / 2 - 7.0)
    # below the range: along the first level's slope, up to extrapolate_c, then held
    assert th.offset_um(19.0) == pytest.approx(-0.61 * -3.0)
    assert th.offset_um(12.0) == th.offset_um(17.0) == pytest.approx(-0.61 * -5.0)


@pytest.mark.parametrize(
    "t, state",
    [
        (22.0, "ok"),
        (55.0, "ok"),
        (70.0, "ok"),
        (74.9, "extrapolating"),
        (18.0, "extrapolating"),
        (76.0, "warning"),
        (10.0, "warning"),
        (85.5, "fault"),
        (6.0, "fault"),
        (float("nan"), "fault"),
    ],
)
def test_states_around_the_calibrated_range(t, state):
    th = ThermalCoordinate(POINTS, reference_c=22.0, extrapolate_c=5.0, fault_c=15.0)
    assert th.state(t) == state


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="reference_temperature_c 90"):
        ThermalCoordinate(POINTS, reference_c=90.0)
    with pytest.raises(ValueError, match="extrapolate_c"):
        ThermalCoordinate(POINTS, extrapolate_c=10.0, fault_c=5.0)


@pytest.fixture(scope="module")
def models():
    m = identify()
    lv = m.levels[0]
    tare = {"ref_zero_um": 0.0, "temperature_c": 25.0, "zero_slope_um_per_c": -0.6}
    return replace(m, levels=(replace(lv, fit={"tare": tare}),))


def run_hold(ctrl, plant, seconds, temperature_c):
    plant.temperature_c = temperature_c
    for _ in range(int(seconds / PERIOD)):
        plant.current = ctrl.step(plant.step(), plant.t)


def test_absolute_coordinate_moves_the_tared_demand_and_the_stroke(models):
    tared = CompositeController.from_models(models, PERIOD, mode="hybrid")
    ctrl = CompositeController.from_models(
        models, PERIOD, mode="hybrid", coordinate="absolute", reference_temperature_c=25.0
    )
    lo, hi = ctrl.limits.min_um, ctrl.limits.max_um
    # the stand-in's thermocouple reads 28 °C: 3 K above the reference, the stack 1.8 µm shorter
    plant = StandinPlant(temperature_c=28.0)
    ctrl.set_trajectory({"kind": "hold", "value_um": 40.0})
    run_hold(ctrl, plant, 2.0, 28.0)
    assert ctrl.params()["effective"]["coordinate_offset_um"] == pytest.approx(-1.8)
    # the tared position held is 1.8 µm higher (the rod shrank), the sensed value is absolute
    assert plant.y == pytest.approx(41.8, abs=0.3)
    assert ctrl.last_sensed_um == pytest.approx(40.0, abs=0.3)
    assert (ctrl.limits.min_um, ctrl.limits.max_um) == pytest.approx((lo - 1.8, hi - 1.8))
    assert tared.limits.min_um == pytest.approx(lo)


def test_extrapolation_warns_then_faults_past_the_limit(models):
    ctrl = CompositeController.from_models(
        models,
        PERIOD,
        mode="hybrid",
        coordinate="absolute",
        reference_temperature_c=25.0,
        thermal_extrapolate_c=3.0,
        thermal_fault_c=8.0,
    )
    plant = StandinPlant(temperature_c=27.0)
    ctrl.set_trajectory({"kind": "hold", "value_um": 40.0})
    run_hold(ctrl, plant, 0.2, 27.0)
    assert ctrl.last_thermal_state == "extrapolating" and ctrl.thermal_warnings == 0
    run_hold(ctrl, plant, 0.2, 30.0)
    assert ctrl.last_thermal_state == "warning" and ctrl.thermal_warnings > 0
    # held at the edge of the extrapolation range, not extrapolated further
    assert ctrl.params()["effective"]["coordinate_offset_um"] == pytest.approx(-0.6 * 3.0)
    with pytest.raises(SensorError, match=r"thermal_fault_c 8 °C outside the calibrated 25.0..25.0 °C"):
        run_hold(ctrl, plant, 0.01, 33.5)


def test_absolute_coordinate_needs_the_tares_and_a_valid_reference(models):
    with pytest.raises(ConfigError) as exc:
        CompositeController.from_models(identify(), PERIOD, coordinate="absolute")
    assert exc.value.key == "control.coordinate"
    with pytest.raises(ConfigError) as exc:
        CompositeController.from_models(models, PERIOD, coordinate="absolute", reference_temperature_c=60.0)
    assert exc.value.key == "control.reference_temperature_c"
    with pytest.raises(ConfigError) as exc:
        CompositeController.from_models(models, PERIOD, thermal_extrapolate_c=9.0, thermal_fault_c=4.0)
    assert exc.value.key == "control.thermal_fault_c"
