"""The rest-position (tare) model: the zero between two tares and across a parameter set's levels,
and the rest state read back from a parameter set."""

from types import SimpleNamespace as NS

import pytest

from ssgmt_rt.control.rest import Tare, reference_zero_um, tare_rest_mapping, zero_line


def test_zero_line_and_the_reference_zero_between_levels():
    assert zero_line(7.0, 22.0, 5.8, 24.0, 0.3) == (pytest.approx(-0.6), 22.0)
    assert zero_line(7.0, 22.0, 6.9, 22.1, 0.3) == (0.0, 22.0)  # too close: no slope

    def level(t0, z0, t1, z1):
        slope = (z1 - z0) / (t1 - t0)
        return NS(
            fit={
                "tare": {
                    "temperature_c": t0,
                    "ref_zero_um": z0,
                    "zero_slope_um_per_c": slope,
                    "end": {"temperature_c": t1, "ref_zero_um": z1},
                }
            }
        )

    models = NS(levels=(level(22.0, 7.0, 24.0, 5.8), level(40.0, -4.0, 42.0, -5.2)))
    assert reference_zero_um(models, 22.0) == pytest.approx(7.0)
    assert reference_zero_um(models, 23.0) == pytest.approx(6.4)  # within a level
    assert reference_zero_um(models, 32.0) == pytest.approx(5.8 + (-4.0 - 5.8) * 8 / 16)  # between
    assert reference_zero_um(models, 20.0) == pytest.approx(7.0 + 1.2)  # the first level's slope
    assert reference_zero_um(models, 44.0) == pytest.approx(-5.2 - 1.2)
    assert reference_zero_um(NS(levels=(NS(fit={}),)), 30.0) == 0.0  # not tared: raw coordinate


def test_unknown_temperature_reads_the_first_zero_and_unknown_tares_give_no_slope():
    assert zero_line(7.0, float("nan"), 5.0, 30.0, 0.3) == (0.0, pytest.approx(float("nan"), nan_ok=True))
    models = NS(
        levels=(
            NS(fit={"tare": {"temperature_c": 30.0, "ref_zero_um": 3.0}}),
            NS(fit={"tare": {"temperature_c": float("nan"), "ref_zero_um": 9.0}}),
        )
    )  # skipped
    assert reference_zero_um(models, float("nan")) == 3.0
    assert reference_zero_um(models, 50.0) == 3.0  # no slope stored: flat beyond the level


def test_rest_state_round_trips_through_the_tare_record():
    tare = Tare(7.0, 0.01, 22.1, {"top_a": 2.4, "current_a": -0.45}, {"true": 6.9})
    stored = tare.to_dict()
    assert stored == {
        "ref_zero_um": 7.0,
        "ref_std_um": 0.01,
        "temperature_c": 22.1,
        "rest": {"top_a": 2.4, "current_a": -0.45},
        "probes": {"true": 6.9},
    }
    models = NS(levels=(NS(fit={}), NS(fit={"tare": stored})))
    assert tare_rest_mapping(models) == {"top_a": 2.4, "current_a": -0.45}
    assert tare_rest_mapping(NS(levels=(NS(fit={}),))) is None  # a file from before the tare
