"""The paper's structural design model (section 3), as plain functions.

Every function takes lengths in metres and returns SI; all of them work elementwise on numpy arrays as
well as on floats, so the optimiser evaluates a whole population in one call. Numbers in comments refer
to Table 1's selected design (r_m 5, r_ca2 11, l_ca 105, d_ca 0.4, l_cs 20, t_y 2 mm) under the default
assumptions. Where the printed equation is wrong or ambiguous the function says which way it went; the
list is collected in docs/DESIGN.md.

``evaluate(params, config)`` strings them together into the six objectives of eq. 22 and its
constraints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np
from scipy import special

from ssgmt_rt.design.assumptions import (
    OBJECTIVE_NAMES,
    PARAMETER_NAMES,
    Assumptions,
    DesignConfig,
    ParameterBounds,
    Requirements,
    objective_senses,
)

MU0 = 4e-7 * math.pi  # H/m (the pre-2019 exact value; the difference is 1e-10)


# --------------------------------------------------------------------------------------------------
# The parameter set
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DesignParams:
    """The six optimised parameters, metres (floats or equal-shaped arrays)."""

    r_m_m: float  # GMM rod radius
    r_ca2_m: float  # drive-coil outer radius
    l_ca_m: float  # drive-coil length
    d_ca_m: float  # drive-wire diameter (the paper says "radius"; 3261 turns needs diameter)
    l_cs_m: float  # sensing-coil length
    t_y_m: float  # end-yoke thickness

    @classmethod
    def from_mm(cls, values: Mapping[str, float]) -> "DesignParams":
        """From a mapping ``{"r_m": 5, "r_ca2": 11, ...}`` in millimetres."""
        missing = [n for n in PARAMETER_NAMES if n not in values]
        if missing:
            raise ValueError(f"missing design parameter(s): {', '.join(missing)}")
        return cls(*(np.asarray(values[n], dtype=float) * 1e-3 for n in PARAMETER_NAMES))

    @classmethod
    def from_vector(cls, x) -> "DesignParams":
        """From an array whose last axis is the six parameters in PARAMETER_NAMES order, metres."""
        x = np.asarray(x, dtype=float)
        return cls(*(x[..., i] for i in range(len(PARAMETER_NAMES))))

    def as_mm(self) -> dict[str, float]:
        return {n: getattr(self, f"{n}_m") * 1e3 for n in PARAMETER_NAMES}

    def check_physical(self, gap_m: float = 0.0) -> None:
        """Raise ValueError naming the first parameter that cannot describe a real coil."""
        for n in PARAMETER_NAMES:
            v = np.asarray(getattr(self, f"{n}_m"))
            if not np.all(np.isfinite(v)) or np.any(v <= 0):
                raise ValueError(f"{n} must be a positive finite length, got {v * 1e3} mm")
        if np.any(np.asarray(self.r_ca2_m) <= np.asarray(self.r_m_m) + gap_m):
            raise ValueError(
                f"r_ca2 ({np.asarray(self.r_ca2_m) * 1e3} mm) must exceed the coil "
                f"inner radius r_m + gap ({(np.asarray(self.r_m_m) + gap_m) * 1e3} mm)"
            )


# --------------------------------------------------------------------------------------------------
# Drive coil (eqs. 1-10)
# --------------------------------------------------------------------------------------------------


def coil_turns(l_m, r_in_m, r_out_m, wire_d_m, eta_axial=1.05, eta_radial=1.15):
    """Eq. 1: N = l (r_out - r_in) / (eta1 eta2 d^2), d the wire diameter. Table 1: 3261."""
    return l_m * (r_out_m - r_in_m) / (eta_axial * eta_radial * wire_d_m**2)


def coil_centre_field_per_amp(turns, l_m, r_in_m, r_out_m):
    """Centre field of a thick solenoid per ampere, (A/m)/A, SI:

    H0/I = N / (2 (r2 - r1)) ln[(r2 + sqrt(r2^2 + (l/2)^2)) / (r1 + sqrt(r1^2 + (l/2)^2))].

    Eq. 2-3 print the Fabry form, which is this times 4 pi / 10 (its CGS origin: oersted per
    ampere-turn); see ``coil_centre_field_per_amp_printed``. Table 1: 30.7 kA/m per A.
    """
    h = l_m / 2
    ratio = (r_out_m + np.sqrt(r_out_m**2 + h**2)) / (r_in_m + np.sqrt(r_in_m**2 + h**2))
    return turns / (2 * (r_out_m - r_in_m)) * np.log(ratio)


def coil_centre_field_per_amp_printed(turns, l_m, r_in_m, r_out_m):
    """Eqs. 2-3 exactly as printed, G N I sqrt(pi (a+1) / (l r1 (a-1))), read as SI (for comparison)."""
    alpha = r_out_m / r_in_m
    beta = l_m / (2 * r_in_m)
    g = (
        0.2
        * np.sqrt(2 * np.pi * beta / (alpha**2 - 1))
        * np.log((alpha + np.sqrt(alpha**2 + beta**2)) / (1 + np.sqrt(1 + beta**2)))
    )
    return g * turns * np.sqrt(np.pi * (alpha + 1) / (l_m * r_in_m * (alpha - 1)))


def leakage_inductance(turns, l_m, rod_r_m, r_in_m, r_out_m):
    """Inductance of the coil's flux outside the rod (long-solenoid energy integral), H:

    L = mu0 pi N^2 / l [(r1^2 - r_m^2) + r1^2 (a - 1)(a + 3) / 6],  a = r2 / r1.

    The first term is the gap between rod and winding (full field), the second the winding itself
    (field falling linearly to zero across it). Eq. 4's printed form is garbled; this is the
    derivation it abbreviates. Table 1: 10.4 mH.
    """
    alpha = r_out_m / r_in_m
    return (
        MU0 * np.pi * turns**2 / l_m * ((r_in_m**2 - rod_r_m**2) + r_in_m**2 * (alpha - 1) * (alpha + 3) / 6)
    )


def leakage_energy(inductance_h, current_a):
    """Eq. 5: W_cl = 1/2 L I^2, J (stored and returned each cycle; the paper calls it a loss)."""
    return 0.5 * inductance_h * current_a**2


def wire_length(turns, r_in_m, r_out_m):
    """Eq. 9: l_w = N pi (r1 + r2), m (N turns at the mean radius). Table 1: 164 m."""
    return turns * np.pi * (r_in_m + r_out_m)


def dc_resistance(wire_length_m, wire_d_m, resistivity_ohm_m=1.72e-8):
    """R_dc = rho l_w / (pi d^2 / 4), Ohm. Table 1: 22.4 Ohm.

    Eq. 7, N^2 rho pi (a+1) / (lambda l (a-1)) with lambda = pi/4, is the same expression with the
    winding coefficients dropped: it equals this one only with lambda = pi / (4 eta1 eta2), and gives
    18.6 Ohm instead of 22.4. See ``dc_resistance_printed``.
    """
    return resistivity_ohm_m * wire_length_m / (np.pi * wire_d_m**2 / 4)


def dc_resistance_printed(turns, l_m, r_in_m, r_out_m, resistivity_ohm_m=1.72e-8):
    """Eq. 7 as printed with lambda_c = pi/4 (for comparison). Table 1: 18.6 Ohm."""
    alpha = r_out_m / r_in_m
    return turns**2 * resistivity_ohm_m * np.pi * (alpha + 1) / (np.pi / 4 * l_m * (alpha - 1))


def skin_depth(frequency_hz, resistivity_ohm_m=1.72e-8, relative_permeability=1.0):
    """delta = sqrt(rho / (pi f mu)), m. Copper at 10 Hz: 21 mm; at 950 Hz: 2.1 mm."""
    return np.sqrt(resistivity_ohm_m / (np.pi * frequency_hz * relative_permeability * MU0))


def ac_resistance(r_dc_ohm, wire_d_m, frequency_hz, resistivity_ohm_m=1.72e-8):
    """Skin-effect resistance of a round wire, exact (Bessel) form, Ohm:

    R_ac / R_dc = Re[ (k a / 2) J0(k a) / J1(k a) ],  k = (1 - j) / delta,  a = d / 2.

    It is R_dc at low frequency and tends to eq. 8's l_w sqrt(pi mu0 rho f) / (pi d) once delta << a.
    Eq. 8 alone is only that high-frequency asymptote: for the 0.4 mm wire at 10-950 Hz (delta =
    2-21 mm) it gives 0.1-1 Ohm, *less* than R_dc, which no conductor does. Proximity effect in the
    multilayer winding is not modelled.
    """
    delta = skin_depth(frequency_hz, resistivity_ohm_m)
    ka = (1 - 1j) / delta * (wire_d_m / 2)
    return r_dc_ohm * np.real(ka / 2 * special.jv(0, ka) / special.jv(1, ka))


def ac_resistance_printed(wire_length_m, wire_d_m, frequency_hz, resistivity_ohm_m=1.72e-8):
    """Eq. 8 as printed, l_w sqrt(pi mu0 rho f) / (pi d) (for comparison)."""
    return wire_length_m * np.sqrt(np.pi * MU0 * resistivity_ohm_m * frequency_hz) / (np.pi * wire_d_m)


def heating_power(current_a, r_ac_ohm):
    """Mean Joule heat of a sinusoidal current of peak ``current_a``: 1/2 I^2 R(f), W.

    Eq. 6, I^2 sqrt(R_dc^2 + R_ac^2), adds two resistances of the *same* current in quadrature, which
    is how an impedance (R, X) combines, not two resistances; R(f) already contains R_dc.
    """
    return 0.5 * current_a**2 * r_ac_ohm


def leakage_reactive_power(w_leak_j, frequency_hz):
    """Reactive power of the leakage inductance, Q = 2 pi f W_cl = I_rms^2 omega L, var.

    Makes eq. 10's W_ca = W_cl + W_ch add watts to watts (the paper adds joules to watts).
    """
    return 2 * np.pi * frequency_hz * w_leak_j


# --------------------------------------------------------------------------------------------------
# Magnetic circuit and yoke (eqs. 11-14)
# --------------------------------------------------------------------------------------------------


def end_yoke_reluctance(rod_r_m, outer_r_m, t_y_m, yoke_mu_r):
    """One end yoke, flux entering at the rod (r_m) and spreading radially to r_ca2, 1/H:

    R = ln(r_ca2 / r_m) / (2 pi mu_iron t_y).

    Eq. 11's yoke term 2/(mu_iron t_y) has the same form with the factor ln(r2/r_m)/(2 pi) taken as 1
    (eight times larger at Table 1's geometry); with mu_iron = 5000 mu0 the two yokes add 0.016 % (this
    form) or 0.13 % (printed) to the rod's reluctance, so H_rod hardly depends on t_y either way.
    """
    return np.log(outer_r_m / rod_r_m) / (2 * np.pi * yoke_mu_r * MU0 * t_y_m)


def rod_reluctance(rod_length_m, rod_r_m, rod_mu_r):
    """l_m / (mu_m A_m), 1/H."""
    return rod_length_m / (rod_mu_r * MU0 * np.pi * rod_r_m**2)


def circuit_flux(mmf_a, rod_length_m, rod_r_m, outer_r_m, t_y_m, rod_mu_r, yoke_mu_r):
    """Flux of the series circuit rod + two end yokes driven by ``mmf_a``, Wb (air leakage and the
    return path through the magnets ignored, as the paper does)."""
    total = rod_reluctance(rod_length_m, rod_r_m, rod_mu_r) + 2 * end_yoke_reluctance(
        rod_r_m, outer_r_m, t_y_m, yoke_mu_r
    )
    return mmf_a / total


def rod_field(mmf_a, rod_length_m, rod_r_m, outer_r_m, t_y_m, rod_mu_r, yoke_mu_r):
    """Eq. 11: H_rod = Phi / (mu_m A_m) = MMF / (l_m + 2 mu_m A_m R_yoke), A/m."""
    phi = circuit_flux(mmf_a, rod_length_m, rod_r_m, outer_r_m, t_y_m, rod_mu_r, yoke_mu_r)
    return phi / (rod_mu_r * MU0 * np.pi * rod_r_m**2)


def yoke_eddy_loss(flux_peak_wb, rod_r_m, outer_r_m, t_y_m, frequency_hz, resistivity_ohm_m):
    """Eddy loss of the two end yokes for a sinusoidal flux of peak ``flux_peak_wb``, W.

    The thin-sheet loss per volume pi^2 t^2 B^2 f^2 / (6 rho) (eq. 13 prints f, not f^2, which
    would be joules per cycle), integrated over each yoke with the radial in-plane flux density
    B(r) = Phi / (2 pi r t_y) between r_m and r_ca2:

    W_yl = 2 * pi t_y f^2 Phi^2 ln(r_ca2 / r_m) / (12 rho).

    Eq. 13-14 instead divide the flux by the yoke's face area, i.e. take B normal to the plate, for
    which the thin-sheet formula does not hold. The formula assumes t_y well below the yoke's skin
    depth; at 10 Hz with mu_r 5000 that is 0.7 mm for the printed rho (1.6 mm for real permalloy), so
    for t_y = 1.5-3 mm it overstates the loss. It is kept as the paper's loss index.
    """
    return (
        2
        * np.pi
        * t_y_m
        * frequency_hz**2
        * flux_peak_wb**2
        * np.log(outer_r_m / rod_r_m)
        / (12 * resistivity_ohm_m)
    )


def yoke_peak_flux_density(flux_wb, rod_r_m, t_y_m):
    """Largest flux density in an end yoke: the radial flux at the rod's edge, Phi / (2 pi r_m t_y), T."""
    return flux_wb / (2 * np.pi * rod_r_m * t_y_m)


# --------------------------------------------------------------------------------------------------
# Rod: magnetisation, stroke, stiffness (eq. 16)
# --------------------------------------------------------------------------------------------------


def langevin(x):
    """L(x) = coth x - 1/x, with the series x/3 near 0."""
    x = np.asarray(x, dtype=float)
    small = np.abs(x) < 1e-4
    xs = np.where(small, 1.0, x)
    return np.where(small, x / 3, 1 / np.tanh(xs) - 1 / xs)


def rod_magnetisation(field_am, ms_am, a_am):
    """Anhysteretic M = Ms L(H/a), A/m."""
    return ms_am * langevin(field_am / a_am)


def free_stroke(field_am, rod_length_m, ms_am, a_am, lambda_sat):
    """l_m lambda_sat (M/Ms)^2, m (free rod, no load)."""
    return rod_length_m * lambda_sat * (rod_magnetisation(field_am, ms_am, a_am) / ms_am) ** 2


def rod_stiffness(youngs_pa, rod_r_m, rod_length_m):
    """k_m = E A_m / l_m, N/m. Table 1 at 30 GPa: 23.6 N/um."""
    return youngs_pa * np.pi * rod_r_m**2 / rod_length_m


def natural_frequency(stiffness_n_per_m, mass_kg):
    """Eq. 16: f_m = sqrt(K / m) / (2 pi), Hz."""
    return np.sqrt(stiffness_n_per_m / mass_kg) / (2 * np.pi)


# --------------------------------------------------------------------------------------------------
# Sensing coil (eq. 15) and masses (eqs. 17-21)
# --------------------------------------------------------------------------------------------------


def sensing_turns(l_cs_m, wire_d_m, eta_axial=1.05, eta_radial=1.15):
    """Eq. 15 with one layer (r_cs2 - r_cs1 = d_cs): N_cs = l_cs / (eta1 eta2 d_cs). 20 mm, 0.1 mm: 166."""
    return coil_turns(l_cs_m, 0.0, wire_d_m, wire_d_m, eta_axial, eta_radial)


def coil_mass(turns, wire_d_m, r_in_m, r_out_m, density_kg_m3):
    """Copper mass rho N pi^2 d^2 (r1 + r2) / 4 = rho l_w pi d^2 / 4, kg.

    Eqs. 19-20 print /2, twice the copper of the wire length l_w they use for the resistance.
    Table 1: 0.184 kg.
    """
    return density_kg_m3 * turns * np.pi**2 * wire_d_m**2 * (r_in_m + r_out_m) / 4


def rod_mass(rod_r_m, rod_length_m, density_kg_m3):
    """Eq. 18: rho_m pi r_m^2 l_m, kg. Table 1: 0.073 kg."""
    return density_kg_m3 * np.pi * rod_r_m**2 * rod_length_m


def end_yoke_mass(outer_r_m, magnet_thickness_m, t_y_m, density_kg_m3):
    """Eq. 21, one end yoke: rho_y [pi r_ca2^2 + 4 r_ca2 (r_ca2 + h_p)] t_y, kg. Table 1: 17 g."""
    return density_kg_m3 * (np.pi * outer_r_m**2 + 4 * outer_r_m * (outer_r_m + magnet_thickness_m)) * t_y_m


# --------------------------------------------------------------------------------------------------
# The whole model
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Constraint:
    """One requirement: ``value`` must be >= ``limit`` (kind "min") or <= it (kind "max")."""

    name: str
    value: object
    limit: object
    kind: str  # "min" or "max"
    unit: str
    doc: str

    @property
    def violation(self):
        """How far past the limit, relative to it (<= 0 where satisfied): the optimiser's g(x)."""
        v, lim = np.asarray(self.value, dtype=float), np.asarray(self.limit, dtype=float)
        scale = np.where(lim != 0, np.abs(lim), 1.0)
        return (lim - v) / scale if self.kind == "min" else (v - lim) / scale

    @property
    def satisfied(self):
        return self.violation <= 1e-12


@dataclass(frozen=True)
class Evaluation:
    params: DesignParams
    quantities: dict  # name -> value (SI, unit in the name)
    objectives: dict  # the six of eq. 22, OBJECTIVE_NAMES
    senses: dict  # objective -> "maximize" / "minimize"
    constraints: tuple  # of Constraint

    @property
    def feasible(self):
        ok = np.ones(np.shape(self.params.r_m_m), dtype=bool)
        for c in self.constraints:
            ok = ok & c.satisfied
        return ok


def evaluate(params: DesignParams, config: DesignConfig | None = None) -> Evaluation:
    """All intermediate quantities, the six objectives and every constraint of one design (or of an
    array of designs: every field of ``params`` an equal-shaped array).
    Kept as one function: the paper's design equations in the paper's order."""
    config = config or DesignConfig()
    a: Assumptions = config.assumptions
    req: Requirements = config.requirements
    box: ParameterBounds = config.bounds
    p = params
    r_m, r2, l_ca, d_ca, l_cs, t_y = p.r_m_m, p.r_ca2_m, p.l_ca_m, p.d_ca_m, p.l_cs_m, p.t_y_m
    r1 = r_m + a.coil_gap_m
    eta1, eta2, rho_cu = a.winding_axial_factor, a.winding_radial_factor, a.copper_resistivity_ohm_m
    i_c, f_c, i_pk = a.operating_current_a, a.operating_frequency_hz, a.peak_current_a
    l_m = a.rod_length_m
    q: dict = {}

    # drive coil
    n_ca = coil_turns(l_ca, r1, r2, d_ca, eta1, eta2)
    h_per_a = coil_centre_field_per_amp(n_ca, l_ca, r1, r2)
    l_leak = leakage_inductance(n_ca, l_ca, r_m, r1, r2)
    w_cl = leakage_energy(l_leak, i_c)
    l_w = wire_length(n_ca, r1, r2)
    r_dc = dc_resistance(l_w, d_ca, rho_cu)
    r_ac = ac_resistance(r_dc, d_ca, f_c, rho_cu)
    p_ch = heating_power(i_c, r_ac)
    q_cl = leakage_reactive_power(w_cl, f_c)
    w_ca = p_ch + q_cl
    q.update(
        n_ca=n_ca,
        coil_field_per_amp_am_per_a=h_per_a,
        coil_field_per_amp_eq2_printed_am_per_a=coil_centre_field_per_amp_printed(n_ca, l_ca, r1, r2),
        coil_peak_field_am=h_per_a * i_pk,
        leakage_inductance_h=l_leak,
        leakage_energy_j=w_cl,
        leakage_reactive_power_var=q_cl,
        wire_length_m=l_w,
        r_dc_ohm=r_dc,
        r_dc_eq7_printed_ohm=dc_resistance_printed(n_ca, l_ca, r1, r2, rho_cu),
        skin_depth_m=skin_depth(f_c, rho_cu),
        r_ac_ohm=r_ac,
        r_ac_eq8_printed_ohm=ac_resistance_printed(l_w, d_ca, f_c, rho_cu),
        heating_power_w=p_ch,
        wire_current_density_a_per_mm2=i_pk / (np.pi * d_ca**2 / 4) * 1e-6,
        coil_voltage_at_peak_current_v=i_pk * r_dc,
    )

    # magnetic circuit: operating point, magnets alone, short-time peak
    circuit = dict(
        rod_length_m=l_m,
        rod_r_m=r_m,
        outer_r_m=r2,
        t_y_m=t_y,
        rod_mu_r=a.rod_relative_permeability,
        yoke_mu_r=a.yoke_relative_permeability,
    )
    mmf_magnet = a.magnet_field_a_per_m * l_ca
    h_bias = rod_field(mmf_magnet, **circuit)
    h_rod = rod_field(n_ca * i_c + mmf_magnet, **circuit)
    h_peak = rod_field(n_ca * i_pk + mmf_magnet, **circuit)
    # yoke flux at peak: the rod's own (saturating) B, not the linear circuit's, for the saturation check
    m_peak = rod_magnetisation(h_peak, a.rod_saturation_magnetisation_a_per_m, a.rod_anhysteretic_a_per_m)
    phi_peak = MU0 * (h_peak + m_peak) * np.pi * r_m**2
    b_yoke = yoke_peak_flux_density(phi_peak, r_m, t_y)
    phi_ac = circuit_flux(n_ca * i_c, **circuit)
    w_yl = yoke_eddy_loss(phi_ac, r_m, r2, t_y, f_c, a.yoke_resistivity_ohm_m)
    q.update(
        bias_field_am=h_bias,
        rod_field_am=h_rod,
        rod_peak_field_am=h_peak,
        yoke_peak_flux_density_t=b_yoke,
        yoke_ac_flux_wb=phi_ac,
        yoke_eddy_loss_w=w_yl,
    )

    # rod: stroke and stiffness
    k_m = rod_stiffness(a.rod_youngs_modulus_pa, r_m, l_m)
    k_total = k_m + a.disc_spring_stiffness_n_per_m
    stroke = (
        free_stroke(
            h_peak,
            l_m,
            a.rod_saturation_magnetisation_a_per_m,
            a.rod_anhysteretic_a_per_m,
            a.rod_saturation_strain,
        )
        * k_m
        / k_total
    )
    q.update(rod_stiffness_n_per_m=k_m, total_stiffness_n_per_m=k_total, stroke_m=stroke)

    # sensing coil and masses
    d_cs = a.sensing_wire_diameter_m
    n_cs = sensing_turns(l_cs, d_cs, eta1, eta2)
    m_m = rod_mass(r_m, l_m, a.rod_density_kg_m3)
    m_ca = coil_mass(n_ca, d_ca, r1, r2, a.copper_density_kg_m3)
    m_cs = coil_mass(n_cs, d_cs, r_m, r_m + d_cs, a.copper_density_kg_m3)
    m_y = end_yoke_mass(r2, a.magnet_thickness_m, t_y, a.yoke_density_kg_m3)
    m_total = m_m + m_ca + m_cs + 2 * m_y
    f_m = natural_frequency(k_total, m_total + a.payload_mass_kg)
    q.update(
        n_cs=n_cs,
        sensing_area_m2=np.pi * r_m**2,
        rod_mass_kg=m_m,
        drive_coil_mass_kg=m_ca,
        sensing_coil_mass_kg=m_cs,
        end_yoke_mass_kg=m_y,
        total_mass_kg=m_total,
        natural_frequency_hz=f_m,
    )

    objectives = {
        "h_rod_am": h_rod,
        "n_cs": n_cs,
        "f_m_hz": f_m,
        "w_ca_w": w_ca,
        "w_yl_w": w_yl,
        "m_kg": m_total,
    }
    assert tuple(objectives) == OBJECTIVE_NAMES

    lo, hi = box.lower_m(), box.upper_m()
    constraints = []
    for i, name in enumerate(PARAMETER_NAMES):
        v = getattr(p, f"{name}_m")
        constraints.append(Constraint(f"{name}_min", v, lo[i], "min", "m", f"{name} within its bounds"))
        constraints.append(Constraint(f"{name}_max", v, hi[i], "max", "m", f"{name} within its bounds"))
    constraints += [
        Constraint("coil_longer_than_rod", l_ca, l_m, "min", "m", "l_ca >= l_m (field uniformity)"),
        Constraint(
            "coil_peak_field",
            h_per_a * i_pk,
            req.min_coil_field_a_per_m,
            "min",
            "A/m",
            "short-time coil centre field at peak_current_a",
        ),
        Constraint(
            "bias_field",
            h_bias,
            req.min_bias_field_a_per_m,
            "min",
            "A/m",
            "field of the magnets alone on the rod",
        ),
        Constraint("stroke", stroke, req.min_stroke_m, "min", "m", "output stroke at peak field"),
        Constraint(
            "wire_current_density",
            q["wire_current_density_a_per_mm2"],
            a.max_current_density_a_per_mm2,
            "max",
            "A/mm^2",
            "drive wire at peak_current_a",
        ),
        Constraint(
            "yoke_saturation", b_yoke, a.yoke_saturation_t, "max", "T", "end-yoke flux density at peak field"
        ),
    ]
    return Evaluation(
        params=p,
        quantities=q,
        objectives=objectives,
        senses=objective_senses(config.objectives),
        constraints=tuple(constraints),
    )
