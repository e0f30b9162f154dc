"""``ssgmt simulate SCENARIO.yaml`` and ``ssgmt compare SCENARIO.yaml``: a scenario in simulated time.

The scenario runs through exactly the code the daemon runs: the rig from the registry (the simulated
rig of ``--config``), the composite controller, the :class:`~ssgmt_rt.runtime.supervisor.Supervisor` state
machine and the :class:`~ssgmt_rt.runtime.loop.Loop`, here against a :class:`~ssgmt_rt.runtime.loop.SimClock`.
The loop closes on self-sensing only; the rig's *true* displacement (``SimRig.true_displacement_m``,
free of the excitation's vibration and of any filter delay) is recorded for scoring alone.

The displacement coordinate is the calibration's: the tool's extension above its rest position at
the present temperature (each calibrated temperature is tared at a rest state, see
:func:`ssgmt_rt.experiments.calibrate.runner.rest_and_zero`). Before arming, the same rest procedure runs on the
scenario's rig, at the scenario's temperature, through the rig interface and the loop; the true
displacement there (the reference laser's on a rig without one) is the truth's zero.

Calibration: ``calibration: auto`` runs ``ssgmt calibrate``'s experiments on a fresh unit of the same
rig (the scenario's seed and spread, or ``calibration_rig``) and caches the parameter file under
``$SSGMT_CACHE_DIR`` (default ``~/.cache/ssgmt-rt``), keyed by the rig configuration, the
calibration settings and the source of the code that produces it; a path loads a saved file.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from drivers.injection import FaultInjectingRig, inject_controller_faults, parse_faults
from drivers.registry import rig_from_config
from drivers.sim import lockin
from drivers.sim.process_config import split_process_section
from drivers.sim.rig import SimRig, SimRigConfig
from ssgmt_rt.control.rest import zero_line
from ssgmt_rt.experiments.calibrate.config import CalibrationConfig, tare_rest_cfg
from ssgmt_rt.experiments.calibrate.runner import rest_and_zero, run_calibration, sim_chamber
from ssgmt_rt.config import ConfigError, default_config_path, load_section, read_yaml, to_mapping
from ssgmt_rt.control.composite import CompositeController
from ssgmt_rt.control.params import ParamFileError, load_models, save_models
from ssgmt_rt.control.trajectory import TrajectoryLimits, validate
from ssgmt_rt.experiments import spindle_scoring
from ssgmt_rt.experiments.metrics import tracking_metrics
from ssgmt_rt.experiments.scenario import Scenario, scenario_trajectory
from ssgmt_rt.runtime.fault_detection import FaultConfig
from ssgmt_rt.runtime.loop import SimClock
from ssgmt_rt.runtime.pipeline import build_pipeline
from ssgmt_rt.runtime.supervisor import BadArgument, OutOfRange, SupervisorConfig
from ssgmt_rt.extras import require

Progress = Callable[[str, float], None]


# ------------------------------------------------------------------------------------ calibration
def _source_digest() -> str:
    """A digest of the code that produces a calibration (sim rig + experiments + control core):
    its Python and C sources, and whether the C accelerators are built (the lock-in's product sums
    in another order there: equal to rounding, not bit for bit)."""
    root = Path(__file__).resolve().parents[2]
    # where the rig runs (in a process of its own or not): never the calibration's business
    hosting = {root / "drivers/sim/process.py", root / "drivers/sim/process_config.py"}
    h = hashlib.sha256()
    for sub in (
        "drivers/sim",
        "ssgmt_rt/control",
        "ssgmt_rt/experiments/calibrate",
        "ssgmt_rt/experiments/calibrate_load.py",
        "ssgmt_rt/runtime/loop.py",
    ):
        p = root / sub
        files = sorted([*p.rglob("*.py"), *p.rglob("*.c")]) if p.is_dir() else [p]
        for f in files:
            if f.exists() and f not in hosting:
                h.update(f.name.encode())
                h.update(f.read_bytes())
    h.update(b"accelerated" if lockin._fast is not None else b"python")
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    return Path(os.environ.get("SSGMT_CACHE_DIR") or Path.home() / ".cache" / "ssgmt-rt")


def _is_sim(config: dict) -> bool:
    return (config.get("rig") or {}).get("driver", "sim") == "sim"


def _sim_rig_config(config: dict, config_path: Path, **overrides: Any):
    section, _ = split_process_section(config.get("rig"), "rig")  # hosting, not physics
    section.pop("driver", None)
    cfg = load_section(SimRigConfig, section, "rig")
    return replace(cfg, **overrides)


def build_rig(
    config: dict,
    config_path: Path,
    *,
    seed: int,
    variation: float,
    ambient_c: float | None = None,
    time_compression: float = 1.0,
    spindle: dict | None = None,
):
    """The rig of ``config``. The scenario's ``rig:`` entries (seed, spread, chamber temperature)
    shape the simulated rig; any other rig (the lab rig, on fakes or real) is built as configured.
    ``time_compression`` divides the rod's heat capacity and the thermocouple's lag (thermal time
    runs that much faster than the loop's)."""
    if _is_sim(config):
        extra = {} if ambient_c is None else {"ambient_c": ambient_c}
        cfg = _sim_rig_config(config, config_path, seed=seed, variation=variation, **extra)
        if spindle:  # a spindle scenario's speed and encoder (drivers/sim/spindle.py)
            cfg = replace(cfg, spindle=spindle_scoring.spindle_params(spindle, cfg.spindle))
        if time_compression != 1.0:
            th, se = cfg.plant.thermal, cfg.sensors
            cfg = replace(
                cfg,
                plant=replace(
                    cfg.plant, thermal=replace(th, c_th_j_per_k=th.c_th_j_per_k / time_compression)
                ),
                sensors=replace(se, thermocouple_tau_s=se.thermocouple_tau_s / time_compression),
            )
        return SimRig(cfg)
    return rig_from_config(config["rig"], "rig")


def auto_calibration(
    config: dict, config_path: Path, *, seed: int, variation: float, progress: Progress | None = None
) -> tuple[Any, Path, bool]:
    """The parameter set for this unit: from the cache, or calibrated now (then cached).
    Returns (models, path, from_cache). A rig without a chamber is calibrated at one temperature."""
    rig = build_rig(config, config_path, seed=seed, variation=variation)
    chamber = sim_chamber(rig)
    cal_section = dict(config.get("calibration") or {})
    if chamber is None:
        cal_section.setdefault("temperatures_c", [float(getattr(rig, "ambient_c", 22.0))])
        cal_section["temperatures_c"] = cal_section["temperatures_c"][:1]
    cal_cfg = load_section(CalibrationConfig, cal_section, "calibration")
    rig_doc = to_mapping(rig.config) if hasattr(rig, "config") else config.get("rig")
    key_doc = json.dumps(
        {
            "rig": rig_doc,
            "seed": seed,
            "variation": variation,
            "cal": to_mapping(cal_cfg),
            "code": _source_digest(),
        },
        sort_keys=True,
        default=str,
    )
    key = hashlib.sha256(key_doc.encode()).hexdigest()[:20]
    path = cache_dir() / f"cal-{key}.npz"
    if path.exists():
        try:
            return load_models(path), path, True
        except ParamFileError as exc:  # a corrupt cache entry is recalibrated, not trusted
            print(f"simulate: ignoring cached calibration: {exc}", file=sys.stderr)
    models, _ = run_calibration(
        rig,
        cal_cfg,
        chamber=chamber,
        progress=progress,
        rig_name=str((config.get("rig") or {}).get("driver", "sim")),
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    save_models(models, path)
    return models, path, False


# --------------------------------------------------------------------------------------- the run
@dataclass
class Recording:
    """Per-tick record of a scenario (loop time, desired/true/sensed µm, current A)."""

    t_s: np.ndarray
    desired_um: np.ndarray
    true_um: np.ndarray
    sensed_um: np.ndarray
    current_a: np.ndarray
    track_start_s: float
    score_from_s: float
    load_n: np.ndarray | None = None  # applied load (the simulated rig's), N
    force_est_n: np.ndarray | None = None  # the controller's self-sensed load, N
    rod_c: np.ndarray | None = None  # the rod's temperature, °C
    true_abs_um: np.ndarray | None = None  # true tool tip, absolute coordinate (µm)
    extra: dict | None = None  # the recorder's probes (spindle angles), name → per-tick array
    trajectory: Any = None  # the trajectory tracked (a spindle scenario's plots need it)


def check_scenario_trajectory(scenario: Scenario, sup_cfg: Any, control: dict | None = None) -> Any:
    """The scenario's trajectory, refused (ConfigError naming ``trajectory``) beyond the
    supervisor's stroke or slew limit over the scenario's duration (an angle-indexed one at the
    scenario's spindle speed, against the controller's slew limit too)."""
    traj = scenario_trajectory(scenario)
    if spindle_scoring.is_angle_indexed(traj):
        spindle_scoring.check_trajectory(traj, scenario, sup_cfg, control or {})
    limits = TrajectoryLimits(sup_cfg.stroke_min_um, sup_cfg.stroke_max_um, sup_cfg.max_slew_um_per_s)
    validate(traj, limits, horizon_s=scenario.duration_s, key="trajectory")
    return traj


def run_scenario(
    scenario: Scenario,
    config_path: Path | None = None,
    *,
    mode: str | None = None,
    models: Any = None,
    progress: Progress | None = None,
) -> tuple[dict, Recording]:
    """Run one scenario; returns (report, recording). ``models`` skips the calibration step.

    The steps: the trajectory checked against the supervisor's limits, the models (calibrated,
    cached or loaded), the scenario's rig opened and tared at its rest state, the pipeline
    (build_pipeline) armed and run through the settle, the move and the trajectory, the end tare,
    then the recording scored against the truth (:func:`scenario_report`)."""
    config_path = Path(config_path) if config_path else default_config_path("sim.yaml")
    config = read_yaml(config_path)
    mode = mode or scenario.mode
    period_s = 1.0 / scenario.loop_hz
    sup_cfg = load_section(SupervisorConfig, config.get("supervisor") or {}, "supervisor")
    control_section = {**(config.get("control") or {}), **(scenario.control or {})}
    traj = check_scenario_trajectory(scenario, sup_cfg, control_section)  # before minutes of calibration
    wall0 = time.perf_counter()
    models, cal_path, cal_cached = scenario_models(scenario, config, config_path, models, progress)
    wall_cal = time.perf_counter() - wall0

    clock = SimClock()
    thermal = scenario.thermal
    rig: Any = build_rig(
        config,
        config_path,
        seed=scenario.rig.seed,
        variation=scenario.rig.variation,
        ambient_c=scenario.rig.temperature_c,
        time_compression=thermal.time_compression,
        spindle=scenario.spindle,
    )
    truth = Truth.of(rig)
    rest_cfg = tare_rest_cfg(models)
    rest_from = "calibration"
    if rest_cfg is None:  # a parameter file from before the tare: the configured rest state
        rest_cfg = load_section(CalibrationConfig, config.get("calibration") or {}, "calibration").rest
        rest_from = "config (the parameter file has no tare)"
    fault_cfg = load_section(FaultConfig, config.get("faults") or {}, "faults")
    ctrl: Any = CompositeController.from_config(models, control_section, period_s)
    ctrl.set_mode(mode)
    n_settle = int(round(scenario.settle_s / period_s))
    n_run = int(round(scenario.duration_s / period_s))
    # Recording buffers, sized for the move to the trajectory's start plus the trajectory itself.
    recorder = _Recorder(n_run + n_settle + int(round(5.0 / period_s)), ctrl, truth)
    recorder.load_of = getattr(rig, "applied_load_n", None)

    caps, tare0 = _open_and_tare(rig, rest_cfg, period_s, truth)
    base_rig = rig
    if scenario.cutting is not None:
        # the cut starts with the loop (after the unloaded tare), its times in loop time
        if not hasattr(base_rig, "start_cutting"):
            raise ConfigError("cutting", "needs the simulated rig (rig.driver: sim)")
        base_rig.start_cutting(scenario.cutting)
    if scenario.faults:
        specs = parse_faults(scenario.faults)
        # a scripted stall or timeout passes in simulated time, not in real time
        rig = FaultInjectingRig(rig, specs, sleep=lambda s: clock.sleep_until(clock.now_s() + s))
        ctrl = inject_controller_faults(ctrl, specs)
        recorder.ctrl = ctrl
    pipe = build_pipeline(
        rig,
        ctrl,
        caps,
        period_s=period_s,
        supervisor_config=sup_cfg,
        fault_config=fault_cfg,
        clock=clock,
        observer=recorder.observer,
    )
    sup, loop = pipe.supervisor, pipe.loop
    wall_run0 = time.perf_counter()
    tare1 = None
    try:
        track_start_s, total = _track(
            scenario, mode, pipe, traj, recorder, n_settle, n_run, period_s, progress, base_rig
        )
        wall_run = time.perf_counter() - wall_run0  # sim_speed_x: the scenario's loop alone
        end_state = sup.state
        if scenario.cutting is not None:
            base_rig.start_cutting(None)  # out of the cut for the end tare
        if end_state == "running":
            tare1 = rest_and_zero(
                base_rig,
                rest_cfg,
                period_s,
                start_a=float(sup.u_a),
                end_a=caps.safe_current_a,
                probes=truth.probes,
                label="simulate: rest (end)",
            )
            sup.stop()
    finally:
        rig.safe()
        rig.close()

    r, zero = _recording(recorder, truth, tare0, tare1, rest_cfg, track_start_s, scenario, ctrl, base_rig)
    report = scenario_report(
        scenario,
        mode,
        config,
        r,
        ctrl,
        models,
        truth,
        zero,
        tare0,
        rest_cfg,
        rest_from,
        end_state,
        loop,
        cal_path,
        cal_cached,
        wall_cal,
        (n_settle + total) * period_s,
        wall_run,
    )
    if spindle_scoring.is_angle_indexed(traj) and r.extra:
        report["form_error"] = spindle_scoring.report(r, r.extra, traj, scenario, base_rig.config.spindle)
    if end_state == "fault":
        report["fault"] = sup.status().get("fault")
    return report, r


def _open_and_tare(rig: Any, rest_cfg: Any, period_s: float, truth: "Truth") -> tuple[Any, Any]:
    """Open the rig and tare it as the calibration does: the rest state, and there the truth's zero
    (before any fault injection; again after the run, for the rest position's drift as the rod
    warms). Returns (capabilities, the tare)."""
    caps = rig.open(period_s)
    if hasattr(rig, "settle_thermal"):
        rig.settle_thermal()
    rig.enable_output(True)
    tare0 = rest_and_zero(
        rig,
        rest_cfg,
        period_s,
        start_a=caps.safe_current_a,
        end_a=caps.safe_current_a,
        probes=truth.probes,
        label="simulate: rest",
    )
    rig.enable_output(False)
    z0_um, _ = truth.zero_of(tare0)
    if not math.isfinite(z0_um):
        raise ConfigError(
            "rig",
            "the rig has neither a true displacement nor a reference reading at the "
            "rest state: cannot score the scenario",
        )
    return caps, tare0


def scenario_models(
    scenario: Scenario, config: dict, config_path: Path, models: Any, progress: Progress | None
) -> tuple[Any, Path | None, bool]:
    """The scenario's models: ``models`` if given, else calibrated (``auto``, cached) or loaded
    from the scenario's file. Returns (models, path or None, from the cache)."""
    if models is not None:
        return models, None, False
    if scenario.calibration == "auto":
        cr = scenario.calibration_rig
        seed = cr.seed if cr else scenario.rig.seed
        variation = cr.variation if cr else scenario.rig.variation
        return auto_calibration(config, config_path, seed=seed, variation=variation, progress=progress)
    cal_path = Path(scenario.calibration)
    return load_models(cal_path), cal_path, False


@dataclass
class Truth:
    """What a scenario is scored against: the plant's true displacement where the rig has one
    (``true_displacement_m``), else the reference laser; the rod's temperature (the plant's own
    where the rig has one, else the sample's) for the truth's zero line."""

    true_m: Callable[[], float] | None
    rod_c: Callable[[], float] | None

    @classmethod
    def of(cls, rig: Any) -> "Truth":
        rod_c = getattr(rig, "temperature_c", None)
        return cls(getattr(rig, "true_displacement_m", None), rod_c if callable(rod_c) else None)

    @property
    def probes(self) -> dict[str, Callable[[], float]]:
        """What the tares read at the rest state besides the sample."""
        probes: dict[str, Callable[[], float]] = {}
        truth = self.true_m
        if truth is not None:
            probes["true_um"] = lambda: truth() * 1e6
        if self.rod_c is not None:
            probes["rod_c"] = self.rod_c
        return probes

    def zero_of(self, tare: Any) -> tuple[float, float]:
        """A tare's zero of the truth (µm) and the rod's temperature there."""
        z = tare.probes["true_um"] if self.true_m is not None else tare.ref_zero_um
        return z, tare.probes.get("rod_c", tare.temperature_c)


class _Recorder:
    """The loop's observer while ``on``: loop time, desired, true, sensed, current, the rod's
    temperature, the applied load and the controller's load estimate of each tick into
    preallocated buffers of ``cap`` ticks."""

    def __init__(self, cap: int, ctrl: Any, truth: Truth):
        self.cap, self.ctrl, self.truth = cap, ctrl, truth
        self.rec = {k: np.full(cap, np.nan) for k in ("t", "d", "x", "y", "u", "temp", "load", "fest")}
        self.i = 0
        self.on = False
        self.load_of = None  # the applied load (the simulated rig's ``applied_load_n``), if any
        self.probes: dict[str, Callable[[float, Any], float]] = {}

    def add_probe(self, name: str, fn: Callable[[float, Any], float]) -> None:
        """Record ``fn(t_s, sample)`` each tick as well (under ``name`` in Recording.extra)."""
        self.probes[name] = fn
        self.rec[name] = np.full(self.cap, np.nan)

    def observer(self, k: int, t_s: float, sample: Any, u: float, late_s: float, compute_s: float) -> None:
        if self.on and self.i < self.cap:
            i, rec, ctrl = self.i, self.rec, self.ctrl
            truth, rod_c = self.truth.true_m, self.truth.rod_c
            rec["t"][i] = t_s
            rec["d"][i] = ctrl.last_desired_um
            rec["x"][i] = (truth() if truth is not None else sample.ref_displacement_m) * 1e6
            rec["temp"][i] = rod_c() if rod_c is not None else sample.temperature_c
            rec["y"][i] = ctrl.last_sensed_um
            rec["u"][i] = u
            rec["load"][i] = self.load_of() if self.load_of is not None else math.nan
            rec["fest"][i] = getattr(ctrl, "last_force_n", math.nan)
            for name, fn in self.probes.items():
                rec[name][i] = fn(t_s, sample)
            self.i = i + 1


def _track(
    scenario: Scenario,
    mode: str,
    pipe: Any,
    traj: Any,
    recorder: _Recorder,
    n_settle: int,
    n_run: int,
    period_s: float,
    progress: Progress | None,
    base_rig: Any,
) -> tuple[float, int]:
    """Arm, settle, track ``traj``: the move to its first value, then the scenario's duration,
    recorded, with the scenario's ambient profile set on ``base_rig`` (the rig before any fault
    injection). Returns (loop time the trajectory began, ticks run after the settle)."""
    sup, loop = pipe.supervisor, pipe.loop
    sup.arm()
    loop.run(n_settle)
    try:
        sup.track(traj)
    except (OutOfRange, BadArgument) as exc:  # the controller's own limits, narrower
        raise ConfigError("trajectory", str(exc)) from None
    if spindle_scoring.is_angle_indexed(traj):
        spindle_scoring.attach(recorder, traj, base_rig)
    plan = sup.controller.trajectory
    track_start_s = float(getattr(plan, "t1_s", loop_time(loop, period_s)))
    # run the move to the trajectory's first value, then the scenario's duration
    n_move = max(0, int(math.ceil((track_start_s - loop_time(loop, period_s)) / period_s)))
    recorder.on = True
    # an ambient profile is followed every 0.1 s (of loop time), else the loop runs in 1 s chunks
    ambient = scenario.thermal.ambient and hasattr(base_rig, "set_ambient_c")
    step = max(1, int(round((0.1 if scenario.thermal.ambient else 1.0) / period_s)))
    total = n_move + n_run
    done = 0
    # the spindle's speed changes, at their ticks after the trajectory's start (spindle_scoring)
    events = spindle_scoring.event_ticks(scenario, n_move, period_s)
    while done < total:
        n = min(step, total - done)
        if events and events[0][0] < done + n:
            n = max(0, events[0][0] - done)
            if n == 0:
                spindle_scoring.apply_event(base_rig, events.pop(0)[1])
                continue
        if ambient:
            base_rig.set_ambient_c(scenario.thermal.ambient_c(loop_time(loop, period_s)))
        loop.run(n)
        done += n
        if progress:
            progress(f"{scenario.name or 'scenario'} ({mode})", done / total)
    recorder.on = False
    return track_start_s, total


def _recording(
    recorder: _Recorder,
    truth: Truth,
    tare0: Any,
    tare1: Any,
    rest_cfg: Any,
    track_start_s: float,
    scenario: Scenario,
    ctrl: Any,
    base_rig: Any,
) -> tuple[Recording, dict]:
    """The recording with the truth in the controller's coordinate: tared, its zero is the rest
    position at the rod's temperature, linear between the two tares; absolute, the rest position at
    the reference temperature. Returns it and that zero line (with the coordinate)."""
    n, rec = recorder.i, recorder.rec
    z0_um, t0_c = truth.zero_of(tare0)
    z1_um, t1_c = truth.zero_of(tare1) if tare1 is not None else (z0_um, t0_c)
    slope, _ = zero_line(z0_um, t0_c, z1_um, t1_c, 0.02 if truth.rod_c is not None else rest_cfg.min_span_c)
    temp = rec["temp"][:n]
    zero_um = z0_um + (slope * (temp - t0_c) if slope != 0.0 else 0.0)
    # the absolute coordinate's zero: the true rest position at the reference temperature (the
    # start's tare, moved along the two tares' line, or the plant's own thermal growth without an
    # end tare, if the start was not at the reference)
    ref_c = float(getattr(ctrl, "p", None).reference_temperature_c) if hasattr(ctrl, "p") else 22.0
    z_ref_um = z0_um + (slope * (ref_c - t0_c) if slope != 0.0 else _growth_um(base_rig, ref_c - t0_c))
    coordinate = getattr(getattr(ctrl, "p", None), "coordinate", "tared")
    r = Recording(
        t_s=rec["t"][:n],
        desired_um=rec["d"][:n],
        true_um=(rec["x"][:n] - zero_um) if coordinate == "tared" else rec["x"][:n] - z_ref_um,
        sensed_um=rec["y"][:n],
        current_a=rec["u"][:n],
        track_start_s=track_start_s,
        score_from_s=track_start_s + scenario.score_after_s,
        load_n=rec["load"][:n],
        force_est_n=rec["fest"][:n],
        rod_c=temp,
        true_abs_um=rec["x"][:n] - z_ref_um,
        extra={k: rec[k][:n] for k in recorder.probes},
        trajectory=getattr(recorder, "trajectory", None),
    )
    return r, {
        "z0_um": z0_um,
        "t0_c": t0_c,
        "z1_um": z1_um,
        "t1_c": t1_c,
        "slope": slope,
        "coordinate": coordinate,
        "reference_c": ref_c,
    }


def scenario_report(
    scenario: Scenario,
    mode: str,
    config: dict,
    r: Recording,
    ctrl: Any,
    models: Any,
    truth: Truth,
    zero: dict,
    tare0: Any,
    rest_cfg: Any,
    rest_from: str,
    end_state: str,
    loop: Any,
    cal_path: Path | None,
    cal_cached: bool,
    wall_cal: float,
    sim_s: float,
    wall_run: float,
) -> dict:
    """The scenario's report: tracking (desired vs the truth) and self-sensing (sensed vs the
    truth, also with the truth delayed by the calibrated sensing delay) in the scored window, and
    the machinist's figures (:func:`machining_figures`)."""
    period_s = 1.0 / scenario.loop_hz
    track_start_s = r.track_start_s
    win = (r.t_s >= r.score_from_s) & (r.t_s < track_start_s + scenario.duration_s)
    if not np.any(win):
        raise ConfigError("score_after_s", "leaves no samples to score")
    m = tracking_metrics(r.desired_um[win], r.true_um[win])
    sensed = tracking_metrics(r.true_um[win], r.sensed_um[win])
    # the same, with the truth delayed by the calibrated sensing delay (what the controller compares
    # the sensed value with): the self-sensing's error apart from its lag
    delay_ticks = (
        float(ctrl.params()["effective"]["sensing_delay_ticks"])
        if hasattr(ctrl, "params")
        else float(models.sensing_delay_ticks)
    )
    true_lagged = np.interp(r.t_s - delay_ticks * period_s, r.t_s, r.true_um)
    win_a = win & (r.t_s - delay_ticks * period_s >= r.t_s[0])
    sensed_aligned = tracking_metrics(true_lagged[win_a], r.sensed_um[win_a])
    z0_um, t0_c, z1_um, t1_c, slope = (zero[k] for k in ("z0_um", "t0_c", "z1_um", "t1_c", "slope"))
    report = {
        "scenario": scenario.name,
        "mode": mode,
        "temperature_c": scenario.rig.temperature_c,
        "seed": scenario.rig.seed,
        "variation": scenario.rig.variation,
        "trajectory": dict(scenario.trajectory),
        "loop_hz": scenario.loop_hz,
        "duration_s": scenario.duration_s,
        "score_after_s": scenario.score_after_s,
        **m,
        "sensed_rms_err_um": sensed["rms_um"],
        "sensed_max_abs_err_um": sensed["max_abs_err_um"],
        "sensed_rms_err_aligned_um": sensed_aligned["rms_um"],
        "sensed_max_abs_err_aligned_um": sensed_aligned["max_abs_err_um"],
        "sensing_delay_ticks": delay_ticks,
        "current_range_a": [float(np.min(r.current_a[win])), float(np.max(r.current_a[win]))],
        "scored_against": "true displacement" if truth.true_m is not None else "reference laser",
        "displacement_coordinate": "µm above the rest position at the scenario temperature",
        "tare": {
            "zero_um": z0_um,
            "rod_temperature_c": t0_c,
            "end_zero_um": z1_um,
            "end_rod_temperature_c": t1_c,
            "zero_slope_um_per_c": slope,
            "reference_zero_um": tare0.ref_zero_um,
            "rest": to_mapping(rest_cfg),
            "rest_from": rest_from,
        },
        "rig": str((config.get("rig") or {}).get("driver", "sim")),
        "state_at_end": end_state,
        "loop": loop.stats.summary(),
        "calibration": {
            "path": str(cal_path) if cal_path else None,
            "cached": cal_cached,
            "wall_s": round(wall_cal, 2),
        },
        "sim_speed_x": sim_s / wall_run if wall_run > 0 else math.inf,
    }
    coordinate, ref_c, thermal = zero["coordinate"], zero["reference_c"], scenario.thermal
    report.update(
        machining_figures(r, win, delay_ticks * period_s, dict(scenario.trajectory), coordinate, ref_c)
    )
    report["displacement_coordinate"] = (
        "µm above the rest position at the scenario temperature"
        if coordinate == "tared"
        else f"absolute: the tool tip, zero at the rest position at {ref_c:g} °C"
    )
    if thermal.time_compression != 1.0 or thermal.ambient:
        report["thermal_time_compression"] = thermal.time_compression
        report["ambient_profile"] = [list(p) for p in thermal.ambient]
    if hasattr(ctrl, "thermal_warnings"):
        report["thermal_warning_ticks"] = int(ctrl.thermal_warnings)
    return report


def _growth_um(rig: Any, delta_c: float) -> float:
    """The simulated stack's thermal growth over ``delta_c`` (µm; 0 for a rig without a plant)."""
    plant = getattr(rig, "plant", None)
    if plant is None or delta_c == 0.0:
        return 0.0
    return float(plant.params.thermal.expansion_m_per_k) * delta_c * 1e6


def machining_figures(
    r: Recording, win: np.ndarray, delay_s: float, trajectory: dict, coordinate: str, reference_c: float
) -> dict:
    """What a machinist reads: the true tool tip in the absolute coordinate (error, drift), the load
    applied and the self-sensed load's error, and the recovery after a load step."""
    t = r.t_s
    out: dict[str, Any] = {}
    e_abs = r.true_abs_um[win] - r.desired_um[win]
    if coordinate == "tared":  # the tared demand, read as a tool-tip position at the reference
        e_abs = e_abs + 0.0
    m_abs = tracking_metrics(r.desired_um[win], r.true_abs_um[win])
    out["absolute"] = {
        "rms_um": m_abs["rms_um"],
        "rrms_pct": m_abs["rrms_pct"],
        "max_abs_err_um": m_abs["max_abs_err_um"],
        "reference_temperature_c": reference_c,
    }
    # drift: the spread of the error's mean over each trajectory period (1 s without a period)
    f = trajectory.get("frequency_hz")
    per = 1.0 / float(f) if isinstance(f, (int, float)) and f > 0 else 1.0
    tw = t[win]
    k = np.floor((tw - tw[0]) / per).astype(int)
    full = k < k.max() if k.max() > 0 else np.ones_like(k, dtype=bool)
    means = np.array([e_abs[k == j].mean() for j in np.unique(k[full])])
    out["tool_tip_drift_um"] = float(np.ptp(means)) if means.size else 0.0
    out["tool_tip_offset_um"] = [float(means[0]), float(means[-1])] if means.size else [0.0, 0.0]
    rc = r.rod_c[win]
    out["rod_temperature_c"] = [float(np.nanmin(rc)), float(np.nanmax(rc))]
    load = r.load_n
    if load is not None and np.any(np.isfinite(load[win])):
        lw = load[win]
        out["load_n"] = {
            "min": float(np.min(lw)),
            "max": float(np.max(lw)),
            "rms": float(np.sqrt(np.mean(lw * lw))),
            "mean": float(np.mean(lw)),
        }
        if np.max(np.abs(lw)) > 0.5:
            # the self-sensed load against the applied one delayed by the sensing delay
            lag = np.interp(t - delay_s, t, load)
            fe = r.force_est_n - lag
            on = win & (lag > 0.5)
            start = t[on][0] if np.any(on) else t[win][0]
            settled = on & (t >= start + 0.1)
            rms_load = out["load_n"]["rms"]
            if np.any(settled):
                out["force_estimate"] = {
                    "rms_err_n": float(np.sqrt(np.mean(fe[settled] ** 2))),
                    "mean_err_n": float(np.mean(fe[settled])),
                    "rms_err_pct_of_load_rms": float(100 * np.sqrt(np.mean(fe[settled] ** 2)) / rms_load),
                    "from_s": float(start + 0.1 - r.track_start_s),
                }
            # a step: the largest tick-to-tick rise of the held load inside the window
            d = np.diff(load)
            j = int(np.argmax(d))
            if d[j] > 20.0 and win[j + 1]:
                # recovery: the first time after which the error stays within 0.5 µm for 100 ms
                e = np.abs(r.desired_um - r.true_um)
                n_hold = max(1, int(round(0.1 / (t[1] - t[0]))))
                rec_ms = math.nan
                for q in range(j + 1, min(t.size - n_hold, j + 1 + 10 * n_hold)):
                    if np.all(e[q : q + n_hold] <= 0.5):
                        rec_ms = float((t[q] - t[j]) * 1e3)
                        break
                after = (t > t[j]) & (t <= t[j] + 0.5)
                late = (t > t[j] + 0.02) & (t <= t[j] + 0.12)
                out["step"] = {
                    "at_s": float(t[j + 1] - r.track_start_s),
                    "size_n": float(load[min(j + 10, t.size - 1)] - load[j]),
                    "recovery_ms": rec_ms,
                    "max_err_um": float(np.max(e[after])),
                    "max_err_20_120ms_um": float(np.max(e[late])) if np.any(late) else math.nan,
                }
    return out


def loop_time(loop: Any, period_s: float) -> float:
    return loop.stats.ticks * period_s


# ------------------------------------------------------------------------------------------ output
def plot_recording(r: Recording, report: dict, path: str | Path) -> None:
    plt = require("matplotlib.pyplot", "plot", "simulate --plot")  # the [plot] extra

    fig, (ax1, ax2, ax3) = plt.subplots(
        3, 1, figsize=(10, 8.5), sharex=True, gridspec_kw={"height_ratios": [2, 1, 1]}
    )
    t = r.t_s - r.track_start_s
    ax1.plot(t, r.desired_um, "k-", lw=1.2, label="desired")
    ax1.plot(t, r.true_um, "C0-", lw=0.9, label="true (simulated plant)")
    ax1.plot(t, r.sensed_um, "C1--", lw=0.8, label="sensed (lock-in → GRNN)")
    ax1.set_ylabel("displacement (µm)")
    ax1.legend(loc="upper right", fontsize=8)
    ax1.set_title(
        f"{report['scenario']}: {report['mode']} at {report['temperature_c']} °C — "
        f"RMS {report['rms_um']:.3f} µm, RRMS {report['rrms_pct']:.2f} %, "
        f"NRMSE_pp {report['nrmse_pp_pct']:.2f} %",
        fontsize=9,
    )
    ax2.plot(t, r.desired_um - r.true_um, "C3-", lw=0.8, label="desired − true")
    ax2.plot(t, r.sensed_um - r.true_um, "C2-", lw=0.6, alpha=0.7, label="sensed − true")
    ax2.axvspan(t[0], r.score_from_s - r.track_start_s, color="0.9", label="not scored")
    ax2.set_ylabel("error (µm)")
    ax2.legend(loc="upper right", fontsize=8)
    if r.load_n is not None:
        ax3.plot(t, r.load_n, "C4-", lw=0.8, label="load applied")
    if r.force_est_n is not None:
        ax3.plot(t, r.force_est_n, "C5-", lw=0.6, alpha=0.8, label="load self-sensed")
    ax3.set_ylabel("load (N)")
    ax3.legend(loc="upper left", fontsize=8)
    if r.rod_c is not None:
        ax4 = ax3.twinx()
        ax4.plot(t, r.rod_c, "C3:", lw=1.0, label="rod temperature")
        ax4.set_ylabel("rod (°C)")
        ax4.legend(loc="upper right", fontsize=8)
    ax3.set_xlabel("time since tracking began (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def format_report(rep: dict) -> str:
    lines = [
        f"scenario {rep['scenario']}: {rep['mode']} at {rep['temperature_c']} °C, "
        f"{rep['trajectory'].get('kind')} trajectory, {rep['duration_s']} s "
        f"(scored after {rep['score_after_s']} s)",
        f"  tracking (desired vs {rep.get('scored_against', 'true')}): RMS {rep['rms_um']:.3f} µm   RRMS {rep['rrms_pct']:.2f} %   "
        f"NRMSE_pp {rep['nrmse_pp_pct']:.2f} %   max |e| {rep['max_abs_err_um']:.3f} µm",
        f"  self-sensing (sensed vs {rep.get('scored_against', 'true displacement')}): RMS {rep['sensed_rms_err_um']:.3f} µm   "
        f"max {rep['sensed_max_abs_err_um']:.3f} µm;   aligned (true delayed "
        f"{rep['sensing_delay_ticks']:.2f} ticks): RMS {rep['sensed_rms_err_aligned_um']:.3f} µm   "
        f"max {rep['sensed_max_abs_err_aligned_um']:.3f} µm",
        f"  displacement: µm above the rest position at the rod's temperature (zero: "
        f"{rep['tare']['zero_um']:.3f} µm of the {rep.get('scored_against', 'true')} at "
        f"{rep['tare']['rest']['current_a']:g} A after {rep['tare']['rest']['top_a']:g} A, "
        f"{rep['tare']['rod_temperature_c']:.2f} °C; {rep['tare']['end_zero_um']:.3f} µm at "
        f"{rep['tare']['end_rod_temperature_c']:.2f} °C after the run)",
        f"  drive current {rep['current_range_a'][0]:.3f} .. {rep['current_range_a'][1]:.3f} A while scored",
        f"  tool tip (absolute, zero at the rest position at {rep['absolute']['reference_temperature_c']:g} °C): "
        f"RMS {rep['absolute']['rms_um']:.3f} µm   RRMS {rep['absolute']['rrms_pct']:.2f} %   drift "
        f"{rep['tool_tip_drift_um']:.3f} µm   rod {rep['rod_temperature_c'][0]:.1f} .. {rep['rod_temperature_c'][1]:.1f} °C",
        f"  simulated {rep['sim_speed_x']:.1f}x faster than real time; state at end: {rep['state_at_end']}"
        + (f" ({rep['fault']})" if rep.get("fault") else ""),
    ]
    if "form_error" in rep:
        lines.append(spindle_scoring.format_line(rep["form_error"]))
    if "load_n" in rep:
        ld = rep["load_n"]
        lines.append(f"  load applied: {ld['min']:.1f} .. {ld['max']:.1f} N, RMS {ld['rms']:.1f} N")
    if "force_estimate" in rep:
        fe = rep["force_estimate"]
        lines.append(
            f"  self-sensed load: RMS error {fe['rms_err_n']:.2f} N ({fe['rms_err_pct_of_load_rms']:.1f} % of "
            f"the load's RMS), mean {fe['mean_err_n']:+.2f} N"
        )
    if "step" in rep:
        st = rep["step"]
        lines.append(
            f"  load step {st['size_n']:.0f} N at {st['at_s']:.2f} s: within 0.5 µm (for 100 ms) after "
            f"{st['recovery_ms']:.0f} ms; max error {st['max_err_um']:.2f} µm, "
            f"{st['max_err_20_120ms_um']:.2f} µm from 20 to 120 ms"
        )
    if rep.get("thermal_time_compression", 1.0) != 1.0:
        lines.append(
            f"  thermal time compressed {rep['thermal_time_compression']:g}x (heat capacity and "
            f"thermocouple lag)"
        )
    cal = rep["calibration"]
    if cal["path"]:
        how = "cached" if cal["cached"] else f"made in {cal['wall_s']} s"
        lines.append(f"  calibration: {cal['path']} ({how})")
    return "\n".join(lines)
