"""The supervisor's side of an angle-indexed trajectory (ssgmt_rt.control.angle_trajectory): its
check before motion at the spindle's speed, its binding to loop time, and, each running tick, the
encoder reading fed to it before its value is taken and the self-sensed position it learns from.
"""

from __future__ import annotations

import math
from typing import Any

from drivers.interface import Sample
from ssgmt_rt.control.angle_trajectory import SpindleError, spindle_not_running
from ssgmt_rt.runtime.plans import BadArgument, OutOfRange
from ssgmt_rt.runtime.sample_checks import Condition


def is_angle_indexed(traj: Any) -> bool:
    return bool(getattr(traj, "angle_indexed", False))


def prepare(
    traj: Any,
    *,
    counts_per_rev: int,
    sample: Sample | None,
    limits: tuple[float, float, float],
    period_s: float,
    slew_key: str,
) -> None:
    """Refuse ``traj`` without a spindle (``counts_per_rev`` 0), else check it at the spindle's
    speed now (``sample``'s, the latest) against the stroke and slew ``limits``, before motion."""
    if counts_per_rev <= 0:
        raise BadArgument(
            f"track {traj.kind}: the rig has no spindle (Capabilities.has_spindle is false): "
            f"angle-indexed trajectories need one"
        )
    speed = float(sample.spindle_speed_hz) if sample is not None else math.nan
    lo, hi, slew = limits
    try:
        traj.prepare(
            speed,
            counts_per_rev=counts_per_rev,
            stroke_um=(lo, hi),
            slew_limit_um_per_s=slew,
            period_s=period_s,
        )
    except SpindleError as exc:
        key = f" ({slew_key})" if "slew limit" in str(exc) else ""
        raise OutOfRange(f"track {exc}{key}") from None


def bind(traj: Any, controller: Any, origin_s: float, period_s: float) -> None:
    """Put ``traj``'s time 0 at loop time ``origin_s``, its angle read ahead by the controller's
    sensing delay (its ``sensing_delay_ticks``, if it reports one)."""
    delay = 0.0
    params = getattr(controller, "params", None)
    if callable(params):
        eff = (params() or {}).get("effective") or {}
        delay = float(eff.get("sensing_delay_ticks", 0.0) or 0.0) * period_s
    traj.bind(origin_s, delay)


def feed(traj: Any, t_s: float, sample: Sample) -> tuple[str, Condition] | None:
    """This tick's encoder reading, before the plan takes ``traj``'s value of it: the fault of a
    spindle that cannot be followed, as (cause, condition), or None."""
    why = traj.feed(t_s, sample)
    if why is None:
        return None
    p = traj.estimator.p
    return why, lambda x: spindle_not_running(x, p.min_speed_hz, p.direction)


def learn(traj: Any, t_s: float, controller: Any) -> None:
    """Spindle-synchronous learning from the controller's self-sensed position of this tick."""
    traj.learn(t_s, float(getattr(controller, "last_sensed_um", math.nan)))
