"""The design model against values computed by hand for Table 1's selected design, and against
independent numerical checks of the formulas that had to be re-derived."""

import dataclasses
import math

import numpy as np
import pytest
from scipy import integrate

from ssgmt_rt.config import ConfigError
from ssgmt_rt.design import model as m
from ssgmt_rt.design.assumptions import (
    TABLE1_OPTIMUM_MM,
    TABLE1_SELECTED_MM,
    Assumptions,
    DesignConfig,
    design_config_from_mapping,
    load_design_config,
)
from ssgmt_rt.design.model import DesignParams, evaluate

# Table 1 selected, metres
R_M, R2, L_CA, D_CA, L_CS, T_Y = 5e-3, 11e-3, 105e-3, 0.4e-3, 20e-3, 2e-3


def selected():
    return evaluate(DesignParams.from_mm(TABLE1_SELECTED_MM))


# ---- hand values for the selected design ------------------------------------------------------


def test_turns_of_the_selected_design_are_3261():
    n = selected().quantities["n_ca"]
    # 0.105 * 0.006 / (1.05 * 1.15 * 0.4e-3^2) = 3260.87
    assert n == pytest.approx(3260.87, abs=0.01)
    assert round(float(n)) == 3261


def test_centre_field_is_30_7_kA_per_m_per_amp():
    q = selected().quantities
    assert q["coil_field_per_amp_am_per_a"] == pytest.approx(30.7e3, rel=2e-3)
    # the printed Fabry form (eqs. 2-3) is the CGS one: exactly 4 pi / 10 larger
    assert q["coil_field_per_amp_eq2_printed_am_per_a"] / q["coil_field_per_amp_am_per_a"] == pytest.approx(
        4 * math.pi / 10, rel=1e-12
    )


def test_thick_solenoid_field_tends_to_n_over_l_for_a_long_thin_coil():
    n, l = 1000.0, 2.0
    h = m.coil_centre_field_per_amp(n, l, 5e-3, 5.01e-3)
    assert h == pytest.approx(n / l, rel=1e-4)


def test_resistance_from_wire_length_is_22_4_ohm_and_eq7_as_printed_misses_eta():
    q = selected().quantities
    assert q["wire_length_m"] == pytest.approx(163.9, abs=0.05)  # 3260.87 pi (5 + 11) mm
    assert q["r_dc_ohm"] == pytest.approx(22.43, abs=0.01)  # 1.72e-8 * 163.9 / (pi 0.2e-3^2)
    assert q["r_dc_eq7_printed_ohm"] == pytest.approx(18.58, abs=0.01)
    assert q["r_dc_ohm"] / q["r_dc_eq7_printed_ohm"] == pytest.approx(1.05 * 1.15, rel=1e-12)


def test_masses_by_hand():
    q = selected().quantities
    assert q["rod_mass_kg"] == pytest.approx(9250 * math.pi * 5e-3**2 * 0.1, rel=1e-12)  # 72.6 g
    # copper = density x wire length x wire cross-section (the /4 of the corrected eq. 19)
    assert q["drive_coil_mass_kg"] == pytest.approx(8960 * 163.909 * math.pi * 0.2e-3**2, rel=1e-5)
    assert q["end_yoke_mass_kg"] == pytest.approx(
        8700 * (math.pi * 11e-3**2 + 4 * 11e-3 * (11e-3 + 3e-3)) * 2e-3, rel=1e-12
    )
    total = q["rod_mass_kg"] + q["drive_coil_mass_kg"] + q["sensing_coil_mass_kg"] + 2 * q["end_yoke_mass_kg"]
    assert q["total_mass_kg"] == pytest.approx(total, rel=1e-12)


def test_sensing_turns_single_layer():
    # 20 mm / (1.05 * 1.15 * 0.1 mm) = 165.63
    assert selected().quantities["n_cs"] == pytest.approx(165.63, abs=0.01)


def test_natural_frequency_for_a_stated_mass_and_stiffness():
    # 24.56 N/um on 0.49 kg: sqrt(24.56e6 / 0.49) / (2 pi) = 1126.77 Hz
    assert m.natural_frequency(24.56e6, 0.49) == pytest.approx(1126.77, abs=0.01)
    # the model's f_m uses k_m + k_disc and eq. 17's mass
    q = selected().quantities
    k = 30e9 * math.pi * R_M**2 / 0.1 + 1e6
    assert q["total_stiffness_n_per_m"] == pytest.approx(k, rel=1e-12)
    assert q["natural_frequency_hz"] == pytest.approx(
        math.sqrt(k / q["total_mass_kg"]) / (2 * math.pi), rel=1e-12
    )


def test_payload_mass_lowers_the_natural_frequency():
    cfg = DesignConfig(assumptions=Assumptions(payload_mass_kg=0.2))
    f0 = selected().quantities["natural_frequency_hz"]
    f1 = evaluate(DesignParams.from_mm(TABLE1_SELECTED_MM), cfg).quantities["natural_frequency_hz"]
    m0 = selected().quantities["total_mass_kg"]
    assert f1 / f0 == pytest.approx(math.sqrt(m0 / (m0 + 0.2)), rel=1e-12)


# ---- re-derived formulas against numerical integrals --------------------------------------------


def test_leakage_inductance_equals_the_field_energy_outside_the_rod():
    n, l, r_m, r1, r2 = 3000.0, 0.1, 4e-3, 4.5e-3, 10e-3
    h0 = n / l  # per ampere

    def h(r):
        return h0 if r < r1 else h0 * (r2 - r) / (r2 - r1)

    energy = (
        0.5
        * m.MU0
        * l
        * (
            integrate.quad(lambda r: h(r) ** 2 * 2 * math.pi * r, r_m, r1)[0]
            + integrate.quad(lambda r: h(r) ** 2 * 2 * math.pi * r, r1, r2)[0]
        )
    )
    assert m.leakage_inductance(n, l, r_m, r1, r2) == pytest.approx(2 * energy, rel=1e-9)


def test_yoke_eddy_loss_equals_the_thin_sheet_loss_integrated_over_both_yokes():
    phi, r_m, r2, t, f, rho = 5e-5, 5e-3, 11e-3, 2e-3, 10.0, 1e-7

    def density(r):
        b = phi / (2 * math.pi * r * t)
        return math.pi**2 * t**2 * b**2 * f**2 / (6 * rho) * 2 * math.pi * r * t

    expected = 2 * integrate.quad(density, r_m, r2)[0]
    assert m.yoke_eddy_loss(phi, r_m, r2, t, f, rho) == pytest.approx(expected, rel=1e-9)


def test_ac_resistance_is_dc_at_low_frequency_and_tends_to_eq8_when_skin_is_thin():
    r_dc, d = 10.0, 0.4e-3
    assert m.ac_resistance(r_dc, d, 10.0) == pytest.approx(r_dc, rel=1e-9)
    freqs = np.logspace(0, 8, 40)
    r = m.ac_resistance(r_dc, d, freqs)
    assert np.all(r >= r_dc * (1 - 1e-12)) and np.all(np.diff(r) >= 0)
    # delta = a / 50: R_ac / R_dc -> a / (2 delta) + 1/4, and eq. 8 is the a / (2 delta) part
    a = d / 2
    f = 1.72e-8 / (math.pi * m.MU0 * (a / 50) ** 2)
    length = r_dc * math.pi * a**2 / 1.72e-8
    printed = m.ac_resistance_printed(length, d, f)
    assert printed == pytest.approx(25 * r_dc, rel=1e-9)
    assert m.ac_resistance(r_dc, d, f) == pytest.approx(25.25 * r_dc, rel=2e-3)


def test_rod_field_is_mmf_over_rod_length_with_an_ideal_yoke_and_less_with_a_real_one():
    ideal = m.rod_field(10_000.0, 0.1, R_M, R2, T_Y, 8.0, 1e12)
    assert ideal == pytest.approx(100e3, rel=1e-9)
    assert m.rod_field(10_000.0, 0.1, R_M, R2, T_Y, 8.0, 50.0) < ideal


def test_free_stroke_at_100_kA_per_m():
    # 0.1 m * 1390e-6 * L(100/17)^2 = 95.8 um (the paper measures 95.6 um)
    x = 1 / math.tanh(100 / 17) - 17 / 100
    assert m.free_stroke(100e3, 0.1, 7.65e5, 17e3, 1390e-6) == pytest.approx(0.1 * 1390e-6 * x**2, rel=1e-12)
    assert m.free_stroke(100e3, 0.1, 7.65e5, 17e3, 1390e-6) == pytest.approx(95.8e-6, abs=0.1e-6)
    assert m.langevin(1e-6) == pytest.approx(1e-6 / 3)


def test_array_evaluation_matches_one_by_one():
    pts = [TABLE1_SELECTED_MM, TABLE1_OPTIMUM_MM, dict(TABLE1_SELECTED_MM, d_ca=0.45)]
    x = np.array([[p[n] * 1e-3 for n in ("r_m", "r_ca2", "l_ca", "d_ca", "l_cs", "t_y")] for p in pts])
    batch = evaluate(DesignParams.from_vector(x))
    for i, p in enumerate(pts):
        one = evaluate(DesignParams.from_mm(p))
        for k, v in one.objectives.items():
            assert batch.objectives[k][i] == pytest.approx(float(v), rel=1e-12)
        assert bool(batch.feasible[i]) == bool(one.feasible)


# ---- constraints ---------------------------------------------------------------------------------


def violated(ev):
    return {c.name for c in ev.constraints if not bool(c.satisfied)}


def test_both_table1_designs_are_feasible_under_the_default_assumptions():
    assert bool(selected().feasible)
    assert bool(evaluate(DesignParams.from_mm(TABLE1_OPTIMUM_MM)).feasible)


@pytest.mark.parametrize(
    "name, value, constraint",
    [
        ("r_m", 3.9, "r_m_min"),
        ("r_ca2", 15.5, "r_ca2_max"),
        ("l_ca", 99.0, "l_ca_min"),
        ("d_ca", 0.55, "d_ca_max"),
        ("l_cs", 26.0, "l_cs_max"),
        ("t_y", 1.4, "t_y_min"),
    ],
)
def test_a_design_outside_the_bounds_is_rejected(name, value, constraint):
    ev = evaluate(DesignParams.from_mm(dict(TABLE1_SELECTED_MM, **{name: value})))
    assert constraint in violated(ev)
    assert not bool(ev.feasible)


def test_a_design_below_100_kA_per_m_is_rejected():
    ev = evaluate(DesignParams.from_mm(dict(TABLE1_SELECTED_MM, d_ca=0.45)))  # fewer turns
    assert ev.quantities["coil_peak_field_am"] < 100e3
    assert "coil_peak_field" in violated(ev)
    assert not bool(ev.feasible)
    # and the same design with enough short-time current passes that constraint
    cfg = DesignConfig(assumptions=Assumptions(peak_current_a=4.5))
    assert "coil_peak_field" not in violated(
        evaluate(DesignParams.from_mm(dict(TABLE1_SELECTED_MM, d_ca=0.45)), cfg)
    )


def test_thin_wire_exceeds_current_density_and_thin_yoke_saturates():
    assert "wire_current_density" in violated(
        evaluate(DesignParams.from_mm(dict(TABLE1_SELECTED_MM, d_ca=0.3)))
    )
    cfg = DesignConfig(assumptions=Assumptions(yoke_saturation_t=1.0))
    assert "yoke_saturation" in violated(evaluate(DesignParams.from_mm(TABLE1_SELECTED_MM), cfg))


def test_weak_magnets_violate_the_bias_requirement():
    cfg = DesignConfig(assumptions=Assumptions(magnet_field_a_per_m=15e3))
    ev = evaluate(DesignParams.from_mm(TABLE1_SELECTED_MM), cfg)
    assert ev.quantities["bias_field_am"] < 20e3 and "bias_field" in violated(ev)


def test_unphysical_parameters_are_refused_with_the_name():
    with pytest.raises(ValueError, match="r_ca2"):
        DesignParams.from_mm(dict(TABLE1_SELECTED_MM, r_ca2=4.0)).check_physical()
    with pytest.raises(ValueError, match="t_y"):
        DesignParams.from_mm(dict(TABLE1_SELECTED_MM, t_y=-1.0)).check_physical()
    with pytest.raises(ValueError, match="l_cs"):
        DesignParams.from_mm({k: v for k, v in TABLE1_SELECTED_MM.items() if k != "l_cs"})


# ---- the assumptions file ------------------------------------------------------------------------


def test_shipped_design_yaml_states_exactly_the_documented_defaults():
    assert load_design_config() == DesignConfig()


def test_every_assumption_is_documented_in_code_and_in_the_yaml():
    from ssgmt_rt.config import default_config_path

    text = default_config_path("design.yaml").read_text()
    for f in dataclasses.fields(Assumptions):
        assert f.metadata.get("doc"), f"{f.name} has no doc"
        line = next((ln for ln in text.splitlines() if ln.strip().startswith(f"{f.name}:")), None)
        assert line is not None and "#" in line, f"{f.name} missing or uncommented in design.yaml"


def test_config_errors_name_the_key():
    with pytest.raises(ConfigError, match=r"design\.assumptions\.peak_curent_a"):
        design_config_from_mapping({"assumptions": {"peak_curent_a": 3}})
    with pytest.raises(ConfigError, match=r"design\.assumptions\.peak_current_a: must be > 0"):
        design_config_from_mapping({"assumptions": {"peak_current_a": 0}})
    with pytest.raises(ConfigError, match=r"design\.bounds\.r_m_mm"):
        design_config_from_mapping({"bounds": {"r_m_mm": [8, 4]}})
    with pytest.raises(ConfigError, match=r"design\.objectives\.sensing_turns"):
        design_config_from_mapping({"objectives": {"sensing_turns": "more"}})
    with pytest.raises(ConfigError, match=r"design\.objectives\.weights"):
        design_config_from_mapping(
            {
                "objectives": {
                    "weights": {k: 0 for k in ("h_rod_am", "n_cs", "f_m_hz", "w_ca_w", "w_yl_w", "m_kg")}
                }
            }
        )
