"""The tool tip in absolute coordinates: the tared coordinate plus the stack's thermal expansion
(pure: no I/O, no clock).

The calibration tares each temperature at a rest state (``fit["tare"]``: the reference's zero
``ref_zero_um`` at the level's temperature and its slope ``zero_slope_um_per_c``, the rest
position's thermal drift measured between the level's two tares). The rest position's height
in the reference's frame, z(T), is interpolated linearly between the levels' zeros (and along each
level's slope outside them). The *absolute* coordinate is the tool tip relative to the holder,
zero at the rest position at ``reference_c``::

    x_abs = x_tared + offset(T),     offset(T) = z(T) − z(reference_c)

The magnetic self-sensing cannot see the expansion; the thermocouple and the calibrated slope
compensate it. :meth:`ThermalCoordinate.offset_um` extrapolates up to ``extrapolate_c`` beyond the
calibrated range (state ``extrapolating``); farther it holds the edge's value and says
``warning``; past ``fault_c`` beyond the range it says ``fault`` (the controller then stops).
"""

from __future__ import annotations

import math

__all__ = ["ThermalCoordinate", "STATES"]

STATES = ("ok", "extrapolating", "warning", "fault")


class ThermalCoordinate:
    """``ThermalCoordinate(points, reference_c, extrapolate_c, fault_c)``: ``points`` are
    ``(temperature_c, zero_um, slope_um_per_c)`` of the calibrated levels."""

    def __init__(self, points, reference_c: float = 22.0, extrapolate_c: float = 5.0, fault_c: float = 15.0):
        pts = sorted((float(t), float(z), float(s)) for t, z, s in points)
        if not pts:
            raise ValueError("thermal coordinate: no calibrated rest position")
        for t, z, s in pts:
            if not (math.isfinite(t) and math.isfinite(z) and math.isfinite(s)):
                raise ValueError(f"thermal coordinate: non-finite rest position ({t}, {z}, {s})")
        if not (0 <= extrapolate_c <= fault_c):
            raise ValueError(
                f"thermal coordinate: need 0 <= extrapolate_c ({extrapolate_c}) <= fault_c ({fault_c})"
            )
        self.points = tuple(pts)
        self.t_lo, self.t_hi = pts[0][0], pts[-1][0]
        self.extrapolate_c = float(extrapolate_c)
        self.fault_c = float(fault_c)
        if not (self.t_lo - extrapolate_c <= reference_c <= self.t_hi + extrapolate_c):
            raise ValueError(
                f"reference_temperature_c {reference_c} is outside the calibrated range "
                f"{self.t_lo:.1f}..{self.t_hi:.1f} °C (± {extrapolate_c:g} °C)"
            )
        self.reference_c = float(reference_c)
        self._z_ref = self.zero_um(self.reference_c)

    @classmethod
    def from_models(cls, models, **kw) -> "ThermalCoordinate | None":
        """From a parameter file's tares; None if a level has no tare (a file from before it)."""
        pts = []
        for lv in models.levels:
            tare = (lv.fit or {}).get("tare") or {}
            if "ref_zero_um" not in tare:
                return None
            pts.append(
                (
                    tare.get("temperature_c", lv.temperature_c),
                    tare["ref_zero_um"],
                    tare.get("zero_slope_um_per_c", 0.0),
                )
            )
        return cls(pts, **kw)

    @property
    def range_c(self) -> tuple[float, float]:
        return self.t_lo, self.t_hi

    def state(self, temperature_c: float) -> str:
        """``ok`` inside the calibrated range, ``extrapolating`` within extrapolate_c of it,
        ``warning`` beyond, ``fault`` past fault_c (or no reading)."""
        t = temperature_c
        if t != t:
            return "fault"
        beyond = max(self.t_lo - t, t - self.t_hi, 0.0)
        if beyond == 0.0:
            return "ok"
        if beyond <= self.extrapolate_c:
            return "extrapolating"
        return "warning" if beyond <= self.fault_c else "fault"

    def zero_um(self, temperature_c: float) -> float:
        """z(T): the rest position in the reference frame (extrapolation limited to extrapolate_c)."""
        pts = self.points
        t = min(max(temperature_c, self.t_lo - self.extrapolate_c), self.t_hi + self.extrapolate_c)
        if t <= pts[0][0]:
            return pts[0][1] + pts[0][2] * (t - pts[0][0])
        if t >= pts[-1][0]:
            return pts[-1][1] + pts[-1][2] * (t - pts[-1][0])
        for (t0, z0, _), (t1, z1, _) in zip(pts, pts[1:]):
            if t <= t1:
                return z0 + (z1 - z0) * (t - t0) / (t1 - t0)
        return pts[-1][1]  # not reached

    def offset_um(self, temperature_c: float) -> float:
        """x_abs − x_tared at this temperature."""
        return self.zero_um(temperature_c) - self._z_ref
