"""The keys of the angle-indexed trajectory kinds (``profile``, ``profile_table``, ``surface``):
their dataclasses, kept apart from :mod:`ssgmt_rt.control.angle_trajectory` so that
:mod:`ssgmt_rt.control.trajectory` lists them with the other kinds without a circular import.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ssgmt_rt.config import bounds
from ssgmt_rt.control.repetitive import RepetitiveParams

ANGLE_KINDS = ("profile", "profile_table", "surface")


@dataclass(frozen=True)
class _AngleCommon:
    offset_um: float | None = field(default=None, metadata=bounds(doc="depth of the profile's middle"))
    file: str | None = field(default=None, metadata=bounds(doc="a YAML file with the kind's keys"))
    lead_in_revs: float = field(default=2.0, metadata=bounds(ge=0.5, le=100, doc="revolutions of fade-in"))
    speed_margin: float = field(
        default=0.1, metadata=bounds(ge=0, le=1, doc="speed above the spindle's now the check allows for")
    )
    min_speed_hz: float = field(default=0.5, metadata=bounds(ge=0, doc="slower is a stopped spindle"))
    direction: int = field(default=1, metadata=bounds(choices=(1, -1), doc="expected sense of rotation"))
    learning: RepetitiveParams | None = field(
        default=None,
        metadata=bounds(doc="the repetitive feedforward's keys (control/repetitive.py); null: off"),
    )


@dataclass(frozen=True)
class _ProfileCfg(_AngleCommon):
    harmonics: list[list[float]] | None = field(
        default=None, metadata=bounds(doc="[[order, amplitude_um, phase_rad], ...]")
    )
    lobes: int | None = field(default=None, metadata=bounds(ge=1, le=1000, doc="lobes per revolution"))
    pv_um: float | None = field(default=None, metadata=bounds(ge=0, doc="peak-to-valley of the lobes"))
    phase_rad: float = 0.0


@dataclass(frozen=True)
class _TableCfg(_AngleCommon):
    angles_deg: list[float] | None = field(default=None, metadata=bounds(doc="in [0, 360), increasing"))
    depths_um: list[float] | None = None


@dataclass(frozen=True)
class _SurfaceCfg(_AngleCommon):
    angles_deg: list[float] | None = field(default=None, metadata=bounds(doc="in [0, 360), increasing"))
    z_mm: list[float] | None = field(default=None, metadata=bounds(doc="carriage positions of the rows"))
    depths_um: list[list[float]] | None = field(default=None, metadata=bounds(doc="one row per z"))
    feed_um_per_rev: float = field(default=0.0, metadata=bounds(ge=0, le=10000))
    z0_mm: float | None = None


ANGLE_KIND_CONFIGS = {"profile": _ProfileCfg, "profile_table": _TableCfg, "surface": _SurfaceCfg}
