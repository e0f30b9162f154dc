"""The ``resolution:`` section of a configuration: the lock-in's filter for the experiment, the
operating point and its search, the calibration triangle, the staircase and its scoring."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from ssgmt_rt.config import ConfigError, bounds, load_section

INPUT_CHOICES = ("auto", "xy", "r")


@dataclass(frozen=True)
class StaticLockInCfg:
    """The lock-in filter for the static measurement (frequency, rate, range and excitation stay
    as the rig has them)."""

    time_constant_s: float = field(
        default=0.1, metadata=bounds(gt=0, le=10.0, doc="demodulator filter time constant")
    )
    order: int = field(default=4, metadata=bounds(ge=1, le=8, doc="filter order"))


@dataclass(frozen=True)
class ResolutionConfig:
    """The staircase experiment (config section ``resolution``)."""

    lockin: StaticLockInCfg = field(default_factory=StaticLockInCfg)
    h_a_am: float = field(
        default=20e3, metadata=bounds(gt=0, le=200e3, doc="applied field at the operating point")
    )
    operating_current_a: float | None = field(
        default=None,
        metadata=bounds(
            doc="drive current at the operating point; null: found from the laser (zero-field search)"
        ),
    )
    coil_field_per_a_am: float = field(
        default=0.95 * 30.7e3,
        metadata=bounds(gt=0, doc="field on the rod per coil ampere, eta_H * H0/I (physics.md §1)"),
    )
    search_current_a: float = field(
        default=-1.6,
        metadata=bounds(doc="low end of the zero-field search triangle (must take H_a well below 0)"),
    )
    search_rate_a_per_s: float = field(default=0.4, metadata=bounds(gt=0, le=10))
    search_window_a: float = field(
        default=0.1,
        metadata=bounds(gt=0, doc="half-width of the parabola fitted through each branch's laser minimum"),
    )
    approach_a: float = field(
        default=0.15, metadata=bounds(gt=0, doc="the operating point is approached from this far below")
    )
    ramp_rate_a_per_s: float = field(default=0.5, metadata=bounds(gt=0, le=10))
    probe_step_a: float = field(
        default=2e-3, metadata=bounds(gt=0, le=0.1, doc="current step of the gain probe")
    )
    step_nm: float = field(default=45.0, metadata=bounds(gt=0, le=10e3))
    steps: int = field(default=10, metadata=bounds(ge=1, le=100))
    settle_s: float = field(default=1.0, metadata=bounds(ge=0, doc="wait after each step"))
    thermal_wait_s: float = field(
        default=300.0,
        metadata=bounds(
            ge=0,
            doc="hold at the operating point for the coil's heat to settle (rigs without "
            "settle_thermal; a simulated rig jumps to equilibrium instead)",
        ),
    )
    average_s: float = field(default=15.0, metadata=bounds(gt=0, doc="scored part of each level"))
    batches: int = field(default=5, metadata=bounds(ge=2, le=100, doc="batch means for the standard errors"))
    calibration_cycles: int = field(default=6, metadata=bounds(ge=1, le=100))
    calibration_period_s: float = field(default=10.0, metadata=bounds(gt=0))
    calibration_margin_nm: float = field(
        default=100.0,
        metadata=bounds(ge=0, doc="the triangle spans the staircase range plus this either side"),
    )
    inputs: str = field(
        default="auto",
        metadata=bounds(
            choices=INPUT_CHOICES, doc="map inputs: xy (X, Y), r (R alone), auto (xy if the rig has phase)"
        ),
    )
    degree: int = field(default=2, metadata=bounds(ge=1, le=2, doc="polynomial degree of the map"))
    resolve_snr: float = field(
        default=3.0, metadata=bounds(gt=0, doc="a step must be this many times the self-sensed trace noise")
    )
    max_error_nm: float = field(default=10.0, metadata=bounds(gt=0, doc="the bar (targets.md)"))

    def validate(self) -> None:
        if self.settle_s < 5.0 * self.lockin.time_constant_s:
            raise ConfigError(
                "settle_s",
                f"must be >= 5 lock-in time constants "
                f"({5.0 * self.lockin.time_constant_s:g} s), got {self.settle_s!r}",
            )
        if self.operating_current_a is not None and not math.isfinite(self.operating_current_a):
            raise ConfigError("operating_current_a", f"must be finite, got {self.operating_current_a!r}")


def load_config(data: dict | None, prefix: str = "resolution") -> ResolutionConfig:
    return load_section(ResolutionConfig, data, prefix)
