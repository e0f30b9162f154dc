"""Scenario files: what `ssgmt simulate` and `ssgmt compare` run.

A scenario is a YAML mapping (rig, loop rate, mode, calibration, trajectory, duration, scoring,
optional faults, cutting, thermal profile and control overrides). The keys: docs/SIM-RIG.md,
"Scenario files".
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers.sim.cutting import CuttingConfig
from ssgmt_rt.config import ConfigError, bounds, load_section, read_yaml
from ssgmt_rt.control.trajectory import trajectory_from_config

MODES = ("open_loop", "feedforward", "hybrid", "hybrid_feedback")


@dataclass(frozen=True)
class ScenarioRig:
    temperature_c: float = field(default=22.0, metadata=bounds(ge=-20, le=120))
    seed: int = field(default=1, metadata=bounds(ge=0))
    variation: float = field(default=0.0, metadata=bounds(ge=0, lt=0.5))


@dataclass(frozen=True)
class CalibrationRig:
    seed: int = field(default=1, metadata=bounds(ge=0))
    variation: float = field(default=0.0, metadata=bounds(ge=0, lt=0.5))


@dataclass(frozen=True)
class ThermalProfile:
    """``thermal:``: the ambient over loop time (``[[t_s, ambient_c], ...]``, linear between the
    points, held after the last) and how much faster than real time the rod's heat capacity and
    the thermocouple's lag run in the simulation (``time_compression``: 60 makes a 20-minute
    warm-up take 20 s; the coil's own heating is compressed with it)."""

    ambient: list = field(default_factory=list)
    time_compression: float = field(default=1.0, metadata=bounds(ge=1, le=1000))

    def validate(self) -> None:
        if not isinstance(self.ambient, list):
            raise ConfigError("ambient", f"must be a list of [t_s, ambient_c] pairs, got {self.ambient!r}")
        last = -1.0
        for k, pt in enumerate(self.ambient):
            if not (
                isinstance(pt, (list, tuple))
                and len(pt) == 2
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in pt)
            ):
                raise ConfigError(f"ambient[{k}]", f"must be a pair [t_s, ambient_c], got {pt!r}")
            t, c = float(pt[0]), float(pt[1])
            if not (0 <= t <= 36000):
                raise ConfigError(f"ambient[{k}][0]", f"t_s must be in [0, 36000] s, got {pt[0]!r}")
            if not t > last:
                raise ConfigError(f"ambient[{k}][0]", f"times must increase, got {t:g} after {last:g}")
            if not (-20 <= c <= 120):
                raise ConfigError(f"ambient[{k}][1]", f"ambient_c must be in [-20, 120] °C, got {pt[1]!r}")
            last = t

    def ambient_c(self, t_s: float) -> float | None:
        pts = self.ambient
        if not pts:
            return None
        if t_s <= pts[0][0]:
            return float(pts[0][1])
        for (t0, c0), (t1, c1) in zip(pts, pts[1:]):
            if t_s <= t1:
                return float(c0 + (c1 - c0) * (t_s - t0) / (t1 - t0))
        return float(pts[-1][1])


@dataclass(frozen=True)
class Scenario:
    trajectory: dict
    rig: ScenarioRig = field(default_factory=ScenarioRig)
    loop_hz: float = field(default=1000.0, metadata=bounds(ge=100, le=10000))
    mode: str = field(default="hybrid", metadata=bounds(choices=MODES))
    calibration: str = "auto"
    calibration_rig: CalibrationRig | None = None
    duration_s: float = field(default=10.0, metadata=bounds(gt=0, le=3600))
    score_after_s: float = field(default=3.0, metadata=bounds(ge=0))
    settle_s: float = field(default=0.5, metadata=bounds(ge=0, le=60))
    faults: list = field(default_factory=list)
    cutting: dict | None = None
    thermal: ThermalProfile = field(default_factory=ThermalProfile)  # (not Optional: errors keep their key)
    control: dict = field(default_factory=dict)  # control: entries over the config's (coordinate, ...)
    spindle: dict | None = None  # rig.spindle entries (drivers/sim/spindle.py): speed, ramp, encoder
    # speed changes in loop time from the trajectory's start: [{at_s, rpm, ramp_s}, ...]
    spindle_events: list = field(default_factory=list)
    name: str = ""

    def validate(self) -> None:
        if self.score_after_s >= self.duration_s:
            raise ConfigError(
                "score_after_s", f"must be < duration_s ({self.duration_s}), got {self.score_after_s}"
            )
        if "kind" not in self.trajectory:
            raise ConfigError("trajectory.kind", "is required")


def load_scenario(path: str | Path, overrides: dict[str, Any] | None = None) -> Scenario:
    """Read and validate a scenario file; a relative calibration path is taken from the file's folder."""
    path = Path(path)
    data = read_yaml(path)
    data.update(overrides or {})
    data.setdefault("name", path.stem)
    scenario = load_section(Scenario, data, "")
    if scenario.cutting is not None:  # checked now: a bad entry names its key before any run
        load_section(CuttingConfig, scenario.cutting, "cutting")
    if scenario.spindle is not None:
        from drivers.sim.spindle import SpindleParams

        load_section(SpindleParams, {**scenario.spindle, "enabled": True}, "spindle")
    if scenario.spindle_events:
        from ssgmt_rt.experiments.spindle_scoring import parse_events

        parse_events(scenario.spindle_events, scenario.spindle)
    if scenario.control:
        from ssgmt_rt.control.composite import ControlParams

        load_section(ControlParams, scenario.control, "control")
    if scenario.calibration != "auto":
        cal = Path(scenario.calibration)
        if not cal.is_absolute():
            cal = (path.parent / cal).resolve()
        scenario = Scenario(**{**scenario.__dict__, "calibration": str(cal)})
    traj = dict(scenario.trajectory)
    if traj.get("kind") in ("samples", "profile", "profile_table", "surface") and isinstance(
        traj.get("file"), str
    ):
        f = Path(traj["file"]).expanduser()  # as the calibration: from the scenario's folder
        traj["file"] = str(f if f.is_absolute() else (path.parent / f).resolve())
    scenario = Scenario(**{**scenario.__dict__, "trajectory": traj})
    scenario_trajectory(scenario)  # a bad trajectory is refused here, before any run
    return scenario


def scenario_trajectory(scenario: Scenario):
    """The scenario's trajectory (a sweep without its own ``duration_s`` sweeps over the
    scenario's); ConfigError naming ``trajectory.<key>``."""
    return trajectory_from_config(
        dict(scenario.trajectory), "trajectory", default_duration_s=scenario.duration_s
    )
