"""The supervisor's limits: its config section (:class:`SupervisorConfig`) and the windows that
apply at run time, the config intersected with the controller's stroke and slew limits and with
the rig's current limit. Pure: the supervisor calls these with its config and controller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from ssgmt_rt.config import ConfigError, bounds
from ssgmt_rt.runtime.controller import suggest_bias_current_a
from ssgmt_rt.runtime.plans import BadArgument, OutOfRange


@dataclass(frozen=True)
class SupervisorConfig:
    """The ``supervisor:`` section. Displacements in µm as the controller senses them."""

    stroke_min_um: float = field(default=0.0, metadata=bounds(ge=-1000, le=1000))
    stroke_max_um: float = field(default=90.0, metadata=bounds(ge=-1000, le=1000))
    move_speed_um_per_s: float = field(
        default=200.0, metadata=bounds(gt=0, le=1e6, doc="peak speed of setpoint moves and transitions")
    )
    max_slew_um_per_s: float = field(
        default=20000.0, metadata=bounds(gt=0, le=1e7, doc="steepest trajectory accepted")
    )
    # the armed state's current; None: the controller's suggestion (bias_current_a(), e.g. from its
    # model at the middle of its stroke), else the middle of the current window
    bias_current_a: float | None = field(default=None, metadata=bounds(ge=-20, le=20))
    current_min_a: float = field(default=-2.5, metadata=bounds(ge=-20, le=20))
    current_max_a: float = field(default=2.5, metadata=bounds(ge=-20, le=20))
    current_slew_a_per_s: float = field(
        default=20.0, metadata=bounds(gt=0, le=1e6, doc="arm/disarm/stop/shutdown current ramps")
    )
    fault_slew_a_per_s: float = field(
        default=2000.0, metadata=bounds(gt=0, le=1e7, doc="ramp to safe on a fault (the coil cannot jump)")
    )
    rest_um: float | None = None  # where `stop` returns; None: where running began
    validate_horizon_s: float = field(
        default=120.0, metadata=bounds(gt=0, le=86400, doc="how far an endless trajectory is checked")
    )
    experiment_max_s: float = field(
        default=120.0,
        metadata=bounds(
            gt=0,
            le=3600,
            doc="longest identify/calibrate run accepted (its programme "
            "and record are built before it starts: 80 B a tick)",
        ),
    )

    def validate(self) -> None:
        if self.stroke_max_um <= self.stroke_min_um:
            raise ConfigError(
                "stroke_max_um", f"must be > stroke_min_um ({self.stroke_min_um}), got {self.stroke_max_um}"
            )
        if self.current_max_a <= self.current_min_a:
            raise ConfigError(
                "current_max_a", f"must be > current_min_a ({self.current_min_a}), got {self.current_max_a}"
            )
        if self.bias_current_a is not None and not (
            self.current_min_a <= self.bias_current_a <= self.current_max_a
        ):
            raise ConfigError(
                "bias_current_a",
                f"must be within [current_min_a, current_max_a] = "
                f"[{self.current_min_a}, {self.current_max_a}], got {self.bias_current_a}",
            )
        if self.rest_um is not None and not (self.stroke_min_um <= self.rest_um <= self.stroke_max_um):
            raise ConfigError(
                "rest_um",
                f"must be within the stroke [{self.stroke_min_um}, "
                f"{self.stroke_max_um}] um, got {self.rest_um}",
            )


def stroke_and_slew(cfg: SupervisorConfig, controller: Any) -> tuple[float, float, float]:
    """(stroke min, stroke max, slew) in µm, µm/s: ``cfg`` intersected with the controller's own
    limits where it has them (so the controller never refuses a checked plan)."""
    lo, hi, slew = cfg.stroke_min_um, cfg.stroke_max_um, cfg.max_slew_um_per_s
    lim = getattr(controller, "limits", None)
    if lim is not None:
        lo = max(lo, float(getattr(lim, "min_um", lo)))
        hi = min(hi, float(getattr(lim, "max_um", hi)))
        slew = min(slew, float(getattr(lim, "max_slew_um_per_s", slew)))
    return lo, hi, slew


def slew_key(cfg: SupervisorConfig, controller: Any) -> str:
    """Where the slew limit that applies comes from (the smaller of ``cfg``'s and the controller's)."""
    lim = getattr(controller, "limits", None)
    ctrl = getattr(lim, "max_slew_um_per_s", None)
    if ctrl is not None and float(ctrl) < cfg.max_slew_um_per_s:
        return getattr(lim, "slew_key", "") or "the controller's slew limit"
    return "supervisor.max_slew_um_per_s"


def current_window(
    cfg: SupervisorConfig, safe_current_a: float, current_limit_a: float
) -> tuple[float, float]:
    """(lo, hi) A: ``cfg``'s current window within the rig's limit, widened to hold the safe
    current (the safe current always wins over the configured window)."""
    lo = max(cfg.current_min_a, -current_limit_a)
    hi = min(cfg.current_max_a, current_limit_a)
    if not (lo <= safe_current_a <= hi):
        lo = min(lo, safe_current_a)
        hi = max(hi, safe_current_a)
    return lo, hi


def bias_point_a(cfg: SupervisorConfig, controller: Any, window_a: tuple[float, float]) -> float:
    """The armed state's current: ``cfg.bias_current_a``, else the controller's suggestion, else
    the middle of the window; held within the window."""
    lo, hi = window_a
    bias = cfg.bias_current_a
    if bias is None:
        bias = suggest_bias_current_a(controller)
        if bias is None:
            bias = 0.5 * (lo + hi)
    return min(max(bias, lo), hi)


def check_um(um: Any, what: str, limits: tuple[float, float, float]) -> float:
    """``um`` as a float within the stroke of ``limits``, else BadArgument / OutOfRange naming ``what``."""
    if isinstance(um, bool) or not isinstance(um, (int, float)):
        raise BadArgument(f"{what} must be a number (um), got {type(um).__name__} {um!r}")
    um = float(um)
    if not math.isfinite(um):
        raise BadArgument(f"{what} must be finite, got {um!r}")
    lo, hi, _ = limits
    if not (lo <= um <= hi):
        raise OutOfRange(f"{what} {um:g} um is beyond the stroke [{lo:g}, {hi:g}] um")
    return um


def sensed_um(cfg: SupervisorConfig, controller: Any, sample: Any) -> float:
    """Where the tool is: the controller's estimate from ``sample`` (or its last one), else
    ``cfg.rest_um``, else the middle of the configured stroke."""
    sense = getattr(controller, "sense_um", None)
    if sense is not None and sample is not None:
        try:
            v = float(sense(sample))
            if math.isfinite(v):
                return v
        except Exception:
            pass
    v = getattr(controller, "last_sensed_um", math.nan)
    if isinstance(v, (int, float)) and math.isfinite(v):
        return float(v)
    if cfg.rest_um is not None:
        return cfg.rest_um
    return 0.5 * (cfg.stroke_min_um + cfg.stroke_max_um)


def check_start_um(start_um: float, limits: tuple[float, float, float], bias_current_a: float) -> float:
    """``start_um``, refused (clearly) if a move cannot start there: outside the stroke of ``limits``."""
    lo, hi, _ = limits
    if not (lo - 1e-6 <= start_um <= hi + 1e-6):
        raise OutOfRange(
            f"the tool is at {start_um:.4g} um, outside the stroke [{lo:.4g}, {hi:.4g}] "
            f"um the controller allows: a move cannot start there (bias point "
            f"{bias_current_a:.3g} A; check supervisor.bias_current_a and the "
            f"calibrated range)"
        )
    return start_um
