"""Everything the paper's design model (section 3) leaves open, in one place.

The paper gives the equations and Table 1 but not the operating current, the magnet, the permeabilities,
the densities, the sensing wire, the disc spring, nor how the six objectives were combined. Each of those
is a field below with its unit in the name, a default and a one-line reason (``doc``); config/design.yaml
carries the same values, commented. ``load_design_config`` reads that file's ``design:`` section.

Physical assumptions are SI. Geometry the user types (bounds, Table 1) is in millimetres and says so in
its name (``_mm``); it is converted to metres on the way in.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from ssgmt_rt.config import ConfigError, bounds, default_config_path, load_section, read_yaml

# The six optimised parameters, in the order the optimiser sees them (and Table 1 lists them).
PARAMETER_NAMES = ("r_m", "r_ca2", "l_ca", "d_ca", "l_cs", "t_y")

# Table 1 of the paper, in mm: bounds, the optimiser's result and the value the prototype was built with.
TABLE1_BOUNDS_MM = {
    "r_m": (4.0, 8.0),
    "r_ca2": (8.0, 15.0),
    "l_ca": (100.0, 110.0),
    "d_ca": (0.25, 0.5),
    "l_cs": (18.0, 25.0),
    "t_y": (1.5, 3.0),
}
TABLE1_OPTIMUM_MM = {"r_m": 4.6, "r_ca2": 10.7, "l_ca": 104.6, "d_ca": 0.38, "l_cs": 20.3, "t_y": 2.2}
TABLE1_SELECTED_MM = {"r_m": 5.0, "r_ca2": 11.0, "l_ca": 105.0, "d_ca": 0.4, "l_cs": 20.0, "t_y": 2.0}

# The six objectives of eq. 22 and the sense the paper gives them.
OBJECTIVE_NAMES = ("h_rod_am", "n_cs", "f_m_hz", "w_ca_w", "w_yl_w", "m_kg")
PAPER_SENSE = {
    "h_rod_am": "maximize",
    "n_cs": "maximize",
    "f_m_hz": "maximize",
    "w_ca_w": "minimize",
    "w_yl_w": "minimize",
    "m_kg": "minimize",
}


@dataclass(frozen=True)
class Assumptions:
    """Physical values the paper does not give (or gives and we keep), SI."""

    rod_length_m: float = field(default=0.100, metadata=bounds(gt=0, doc="l_m, fixed at 100 mm by the paper"))
    winding_axial_factor: float = field(
        default=1.05, metadata=bounds(ge=1, doc="eta_c1, axial winding coefficient (paper: usually 1.05)")
    )
    winding_radial_factor: float = field(
        default=1.15, metadata=bounds(ge=1, doc="eta_c2, radial winding coefficient (paper: usually 1.15)")
    )
    coil_gap_m: float = field(
        default=0.0,
        metadata=bounds(
            ge=0, doc="r_ca1 = r_m + gap; the paper takes r_ca1 ~ r_m (0 reproduces its 3261 turns)"
        ),
    )
    copper_resistivity_ohm_m: float = field(default=1.72e-8, metadata=bounds(gt=0, doc="rho_cw, as printed"))
    copper_density_kg_m3: float = field(default=8960.0, metadata=bounds(gt=0, doc="rho_c"))
    rod_density_kg_m3: float = field(default=9250.0, metadata=bounds(gt=0, doc="rho_m, Terfenol-D"))
    yoke_density_kg_m3: float = field(default=8700.0, metadata=bounds(gt=0, doc="rho_y, permalloy"))
    operating_current_a: float = field(
        default=2.0,
        metadata=bounds(
            gt=0,
            doc="I_c, peak of the sinusoidal drive current the losses and H_rod are evaluated at "
            "(the paper's large-signal tests go to 2 A)",
        ),
    )
    operating_frequency_hz: float = field(
        default=10.0,
        metadata=bounds(gt=0, doc="f_c of that current (the paper's hysteresis tests run 0.5-10 Hz)"),
    )
    peak_current_a: float = field(
        default=3.3,
        metadata=bounds(
            gt=0,
            doc="short-time current for the 100 kA/m coil-field requirement (3.3 A is the least "
            "with which the built design meets it)",
        ),
    )
    max_current_density_a_per_mm2: float = field(
        default=30.0,
        metadata=bounds(
            gt=0,
            doc="short-time current density of the drive wire at peak_current_a: the paper's "
            "'d_ca is limited by the maximum drive current' (20-30 A/mm^2 is a usual figure)",
        ),
    )
    rod_relative_permeability: float = field(
        default=8.0,
        metadata=bounds(ge=1, doc="mu_m / mu0 of Terfenol-D in the magnetic circuit (5-10 in data sheets)"),
    )
    yoke_relative_permeability: float = field(
        default=5000.0, metadata=bounds(ge=1, doc="mu_iron / mu0 of the permalloy end yokes")
    )
    yoke_saturation_t: float = field(
        default=1.5,
        metadata=bounds(
            gt=0,
            doc="flux density the end yokes may carry (50 % Ni permalloy saturates near 1.5 T); "
            "added constraint, not in the paper",
        ),
    )
    yoke_resistivity_ohm_m: float = field(
        default=0.1e-6,
        metadata=bounds(gt=0, doc="rho_iron as printed (0.1 uOhm m; real permalloy is nearer 0.45-0.6)"),
    )
    magnet_field_a_per_m: float = field(
        default=21.0e3,
        metadata=bounds(
            ge=0,
            doc="H_p: effective magnetising force of the magnets in the paper's circuit, whose "
            "MMF is H_p l_p with l_p = l_ca (magnets span the coil); chosen so the built "
            "design has ~22 kA/m of bias (the paper runs at 25 kA/m with a small static "
            "current). Not the NdFeB coercivity: the circuit ignores the magnets' own reluctance",
        ),
    )
    magnet_thickness_m: float = field(
        default=3.0e-3, metadata=bounds(ge=0, doc="h_p (t_p in eq. 20), widens the end-yoke outline")
    )
    rod_saturation_magnetisation_a_per_m: float = field(
        default=7.65e5,
        metadata=bounds(gt=0, doc="Ms of Terfenol-D, for the stroke and the yoke flux at peak field"),
    )
    rod_anhysteretic_a_per_m: float = field(
        default=17.0e3, metadata=bounds(gt=0, doc="a of the Langevin anhysteretic M = Ms L(H/a)")
    )
    rod_saturation_strain: float = field(
        default=1390e-6,
        metadata=bounds(gt=0, doc="lambda_sat; strain = lambda_sat (M/Ms)^2 (gives 95.8 um at 100 kA/m)"),
    )
    rod_youngs_modulus_pa: float = field(
        default=30.0e9,
        metadata=bounds(gt=0, doc="E^H of Terfenol-D for k_m = E A_m / l_m (18-55 GPa in data sheets)"),
    )
    disc_spring_stiffness_n_per_m: float = field(default=1.0e6, metadata=bounds(ge=0, doc="k_disc (1 N/um)"))
    payload_mass_kg: float = field(
        default=0.0,
        metadata=bounds(
            ge=0,
            doc="mass added to eq. 17's m in the natural frequency (output part, tool); the "
            "paper uses m of eq. 17 alone, so 0",
        ),
    )
    sensing_wire_diameter_m: float = field(
        default=0.1e-3, metadata=bounds(gt=0, doc="d_cs; the sensing coil is one layer, r_cs2 = r_m + d_cs")
    )


@dataclass(frozen=True)
class Requirements:
    """The constraints of eq. 22 (section 3.2), as limits."""

    min_coil_field_a_per_m: float = field(
        default=100.0e3,
        metadata=bounds(ge=0, doc="short-time coil field at peak_current_a (paper: 100 kA/m)"),
    )
    min_bias_field_a_per_m: float = field(
        default=20.0e3, metadata=bounds(ge=0, doc="field of the magnets alone on the rod (paper: > 20 kA/m)")
    )
    min_stroke_m: float = field(
        default=100.0e-6, metadata=bounds(ge=0, doc="output stroke at peak field (paper: > 100 um)")
    )


@dataclass(frozen=True)
class ParameterBounds:
    """Search box of the six parameters, mm (default: Table 1)."""

    r_m_mm: tuple[float, ...] = TABLE1_BOUNDS_MM["r_m"]
    r_ca2_mm: tuple[float, ...] = TABLE1_BOUNDS_MM["r_ca2"]
    l_ca_mm: tuple[float, ...] = TABLE1_BOUNDS_MM["l_ca"]
    d_ca_mm: tuple[float, ...] = TABLE1_BOUNDS_MM["d_ca"]
    l_cs_mm: tuple[float, ...] = TABLE1_BOUNDS_MM["l_cs"]
    t_y_mm: tuple[float, ...] = TABLE1_BOUNDS_MM["t_y"]

    def validate(self) -> None:
        for name in PARAMETER_NAMES:
            key = f"{name}_mm"
            pair = getattr(self, key)
            if len(pair) != 2:
                raise ConfigError(key, f"must be [low, high], got {list(pair)}")
            lo, hi = pair
            if not 0 < lo < hi:
                raise ConfigError(key, f"must satisfy 0 < low < high, got [{lo}, {hi}]")

    def lower_m(self) -> tuple[float, ...]:
        return tuple(getattr(self, f"{n}_mm")[0] * 1e-3 for n in PARAMETER_NAMES)

    def upper_m(self) -> tuple[float, ...]:
        return tuple(getattr(self, f"{n}_mm")[1] * 1e-3 for n in PARAMETER_NAMES)


@dataclass(frozen=True)
class Weights:
    """Weights of the weighted sum; each objective enters as its relative change from the reference
    design, sign * (f / f_ref - 1), sign -1 for a maximised one."""

    h_rod_am: float = field(default=1.0, metadata=bounds(ge=0))
    n_cs: float = field(default=1.0, metadata=bounds(ge=0))
    f_m_hz: float = field(default=1.0, metadata=bounds(ge=0))
    w_ca_w: float = field(default=1.0, metadata=bounds(ge=0))
    w_yl_w: float = field(default=1.0, metadata=bounds(ge=0))
    m_kg: float = field(default=1.0, metadata=bounds(ge=0))

    def validate(self) -> None:
        if sum(getattr(self, n) for n in OBJECTIVE_NAMES) <= 0:
            raise ConfigError("h_rod_am", "at least one weight must be > 0")


@dataclass(frozen=True)
class Objectives:
    """How the six objectives are turned into something an optimiser can use."""

    sensing_turns: str = field(
        default="maximize",
        metadata=bounds(
            choices=("maximize", "minimize"),
            doc="eq. 22 maximises N_cs; the text says keep it as small as the index allows",
        ),
    )
    weights: Weights = field(default_factory=Weights)


@dataclass(frozen=True)
class OptimizerSettings:
    """Defaults of `ssgmt design optimize` (each overridable on the command line)."""

    seed: int = 1
    pareto_population: int = field(default=126, metadata=bounds(ge=8))
    pareto_generations: int = field(default=200, metadata=bounds(ge=1))
    pso_swarm: int = field(default=40, metadata=bounds(ge=4))
    pso_iterations: int = field(default=200, metadata=bounds(ge=1))


@dataclass(frozen=True)
class DesignConfig:
    assumptions: Assumptions = field(default_factory=Assumptions)
    requirements: Requirements = field(default_factory=Requirements)
    bounds: ParameterBounds = field(default_factory=ParameterBounds)
    objectives: Objectives = field(default_factory=Objectives)
    optimizer: OptimizerSettings = field(default_factory=OptimizerSettings)


def objective_senses(objectives: Objectives) -> dict[str, str]:
    """Sense of each objective under ``objectives`` (only N_cs can differ from the paper)."""
    senses = dict(PAPER_SENSE)
    senses["n_cs"] = objectives.sensing_turns
    return senses


def design_config_from_mapping(data: Mapping[str, Any] | None, prefix: str = "design") -> DesignConfig:
    return load_section(DesignConfig, data, prefix)


def load_design_config(path: str | Path | None = None) -> DesignConfig:
    """Read the ``design:`` section of ``path`` (default config/design.yaml)."""
    path = Path(path) if path is not None else default_config_path("design.yaml")
    data = read_yaml(path)
    if "design" not in data:
        raise ConfigError("design", f"missing section in {path}")
    return design_config_from_mapping(data["design"], "design")
