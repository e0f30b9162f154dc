"""The supervisor's check of each tick's sample: which flags and values latch a fault, with the
condition that keeps it latched (``reset`` is refused while a sample still meets it)."""

from __future__ import annotations

import math
from typing import Callable

from drivers.interface import Flag, Sample

#: a fault condition: whether a sample still shows the fault's cause
Condition = Callable[[Sample], bool]

FATAL_FLAGS = {
    Flag.AMP_FAULT: "amplifier fault",
    Flag.IO_ERROR: "rig I/O error",
    Flag.WATCHDOG_TRIPPED: "amplifier watchdog tripped",
}
_LOCKIN_BAD = Flag.LOCKIN_OVERLOAD | Flag.LOCKIN_UNLOCKED


def flag_raised(flag: Flag) -> Condition:
    """The reset condition of a fault latched on ``flag``: whether a sample still raises it."""
    return lambda x: bool(x.flags & flag)


def sample_fault(s: Sample, *, running: bool, experiment: bool) -> tuple[str, Condition] | None:
    """The fault ``s`` raises, as (cause, condition), or None. ``running``/``experiment``: the
    supervisor's state; the lock-in's flags matter only while the sensed displacement is used
    (running, experiment) and a non-finite R only while running."""
    flags = s.flags
    if flags:
        for flag, what in FATAL_FLAGS.items():
            # a tripped watchdog matters with the output on *in this sample* (AMP_DISABLED
            # clear): the sample of the tick that applies `arm` was taken before the output
            # came on (a target still tripped after a host crash is re-armed by that tick's
            # write, the lab rig's REARM)
            if flags & flag and (flag != Flag.WATCHDOG_TRIPPED or not flags & Flag.AMP_DISABLED):
                return what, flag_raised(flag)
        if (running or experiment) and flags & _LOCKIN_BAD:
            return (
                f"lock-in {'overload' if flags & Flag.LOCKIN_OVERLOAD else 'unlocked'}: "
                f"the sensed displacement is not trustworthy",
                lambda x: bool(x.flags & _LOCKIN_BAD),
            )
    if running:
        r = s.lockin_r_v
        if not math.isfinite(r):
            return f"sensor value not finite: lockin_r_v = {r!r}", lambda x: not math.isfinite(x.lockin_r_v)
    return None
