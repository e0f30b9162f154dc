"""The checks of a command's arguments that need no state: ``Supervisor.submit`` runs them in the
caller's thread before the command is queued (the slow one, validating a trajectory, off the
loop), turning a trajectory's mapping into the control core's object."""

from __future__ import annotations

import math
from typing import Any, Callable, Mapping

from drivers.interface import Sample
from ssgmt_rt.config import ConfigError
from ssgmt_rt.control.trajectory import trajectory_from_config
from ssgmt_rt.runtime import spindle_track
from ssgmt_rt.runtime.plans import BadArgument


def prepare_track(
    trajectory: Any,
    label: str,
    start_s: float | None,
    *,
    check: Callable[[Any], dict],
    limits: tuple[float, float, float],
    slew_key: str,
    period_s: float,
    counts_per_rev: int,
    sample: Sample | None,
) -> dict:
    """The arguments of ``track``: ``trajectory`` built from its mapping, an angle-indexed kind
    checked at the spindle's speed, any kind by ``check`` (against the stroke and slew
    ``limits``), ``start_s`` a finite loop time or None."""
    if isinstance(trajectory, Mapping):
        try:
            trajectory = trajectory_from_config(trajectory, "trajectory")
        except ConfigError as exc:
            raise BadArgument(str(exc)) from None
        if label == "trajectory":
            label = f"track {trajectory.kind}"
    if spindle_track.is_angle_indexed(trajectory):
        spindle_track.prepare(
            trajectory,
            counts_per_rev=counts_per_rev,
            sample=sample,
            limits=limits,
            period_s=period_s,
            slew_key=slew_key,
        )
    checked = check(trajectory)
    if start_s is not None and not (isinstance(start_s, (int, float)) and math.isfinite(start_s)):
        raise BadArgument(f"track: start_s must be a finite loop time, got {start_s!r}")
    return {"trajectory": trajectory, "label": label, "checked": checked, "start_s": start_s}


def prepare_mode(controller: Any, name: Any) -> dict:
    """The argument of ``mode``: one of the controller's modes (``MODES`` or ``modes``, if it lists them)."""
    modes = getattr(controller, "MODES", None) or getattr(controller, "modes", None)
    if not isinstance(name, str):
        raise BadArgument(f"mode must be a string, got {type(name).__name__} {name!r}")
    if modes and name not in modes:
        raise BadArgument(f"unknown mode {name!r} (modes: {', '.join(modes)})")
    return {"name": name}
