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

Here: the run (the rig prepared, the pipeline run, the end tare). The rig and the calibration are in
:mod:`.sim_calibration`, the recording in :mod:`.sim_recording`, the report in :mod:`.sim_report`;
their public names are importable from here as well.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivers.injection import FaultInjectingRig, inject_controller_faults, parse_faults
from ssgmt_rt.config import ConfigError, default_config_path, load_section, read_yaml
from ssgmt_rt.control.composite import CompositeController
from ssgmt_rt.control.params import load_models
from ssgmt_rt.control.trajectory import TrajectoryLimits, validate
from ssgmt_rt.experiments import spindle_scoring
from ssgmt_rt.experiments.calibrate.config import CalibrationConfig, tare_rest_cfg
from ssgmt_rt.experiments.calibrate.runner import rest_and_zero
from ssgmt_rt.experiments.scenario import Scenario, scenario_trajectory
from ssgmt_rt.experiments.sim_calibration import (
    Progress,
    _sim_rig_config,
    auto_calibration,
    build_rig,
    cache_dir,
)
from ssgmt_rt.experiments.sim_recording import Recording, Truth, _Recorder, _recording
from ssgmt_rt.experiments.sim_report import (
    format_report,
    machining_figures,
    plot_recording,
    scenario_report,
)
from ssgmt_rt.runtime.fault_detection import FaultConfig
from ssgmt_rt.runtime.loop import SimClock
from ssgmt_rt.runtime.pipeline import build_pipeline
from ssgmt_rt.runtime.supervisor import BadArgument, OutOfRange, SupervisorConfig

#: what other modules import from here (the parts now live in sim_calibration, sim_recording and
#: sim_report)
__all__ = [
    "Progress",
    "Recording",
    "Truth",
    "_sim_rig_config",
    "auto_calibration",
    "build_rig",
    "cache_dir",
    "check_scenario_trajectory",
    "format_report",
    "loop_time",
    "machining_figures",
    "plot_recording",
    "run_scenario",
    "scenario_models",
    "scenario_report",
]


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
    cached or loaded), the scenario's rig opened and tared at its rest state (:func:`_prepare`),
    the pipeline (build_pipeline) armed and run through the settle, the move and the trajectory,
    the end tare (:func:`_run_and_tare`), then the recording scored against the truth
    (:func:`scenario_report`)."""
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

    run = _prepare(scenario, config, config_path, models, control_section, mode, period_s)
    pipe = build_pipeline(
        run.rig,
        run.ctrl,
        run.caps,
        period_s=period_s,
        supervisor_config=sup_cfg,
        fault_config=run.fault_cfg,
        clock=run.clock,
        observer=run.recorder.observer,
    )
    track_start_s, total, end_state, tare1, wall_run = _run_and_tare(
        scenario, mode, run, pipe, traj, period_s, progress
    )

    base_rig = run.base_rig
    r, zero = _recording(
        run.recorder, run.truth, run.tare0, tare1, run.rest_cfg, track_start_s, scenario, run.ctrl, base_rig
    )
    report = scenario_report(
        scenario,
        mode,
        config,
        r,
        run.ctrl,
        models,
        run.truth,
        zero,
        run.tare0,
        run.rest_cfg,
        run.rest_from,
        end_state,
        pipe.loop,
        cal_path,
        cal_cached,
        wall_cal,
        (run.n_settle + total) * period_s,
        wall_run,
    )
    if spindle_scoring.is_angle_indexed(traj) and r.extra:
        report["form_error"] = spindle_scoring.report(r, r.extra, traj, scenario, base_rig.config.spindle)
    if end_state == "fault":
        report["fault"] = pipe.supervisor.status().get("fault")
    return report, r


@dataclass
class _Run:
    """A scenario's parts before the pipeline: the rig the pipeline drives (fault-injecting if the
    scenario scripts faults) and the rig under it, the controller, the tare and the recorder."""

    rig: Any
    base_rig: Any
    caps: Any
    tare0: Any
    rest_cfg: Any
    rest_from: str
    fault_cfg: FaultConfig
    ctrl: Any
    truth: Truth
    recorder: _Recorder
    clock: SimClock
    n_settle: int
    n_run: int


def _rest_state(models: Any, config: dict) -> tuple[Any, str]:
    """The rest state of the tares: the calibration's, or (a parameter file from before the tare)
    the configured one. Returns it and where it came from."""
    rest_cfg = tare_rest_cfg(models)
    if rest_cfg is not None:
        return rest_cfg, "calibration"
    rest_cfg = load_section(CalibrationConfig, config.get("calibration") or {}, "calibration").rest
    return rest_cfg, "config (the parameter file has no tare)"


def _prepare(
    scenario: Scenario,
    config: dict,
    config_path: Path,
    models: Any,
    control_section: dict,
    mode: str,
    period_s: float,
) -> _Run:
    """The scenario's rig built, opened and tared at its rest state, the controller in ``mode``,
    the recorder, then the scenario's cut started and its faults injected."""
    clock = SimClock()
    rig: Any = build_rig(
        config,
        config_path,
        seed=scenario.rig.seed,
        variation=scenario.rig.variation,
        ambient_c=scenario.rig.temperature_c,
        time_compression=scenario.thermal.time_compression,
        spindle=scenario.spindle,
    )
    truth = Truth.of(rig)
    rest_cfg, rest_from = _rest_state(models, config)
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
    return _Run(
        rig,
        base_rig,
        caps,
        tare0,
        rest_cfg,
        rest_from,
        fault_cfg,
        ctrl,
        truth,
        recorder,
        clock,
        n_settle,
        n_run,
    )


def _run_and_tare(
    scenario: Scenario,
    mode: str,
    run: _Run,
    pipe: Any,
    traj: Any,
    period_s: float,
    progress: Progress | None,
) -> tuple[float, int, str, Any, float]:
    """Track the scenario (:func:`_track`), then, still running, out of the cut and tared again at
    the rest state; the rig made safe and closed whatever happens. Returns (loop time the
    trajectory began, ticks run after the settle, the state at the end, the end tare or None, the
    wall time of the loop alone)."""
    sup, base_rig = pipe.supervisor, run.base_rig
    wall_run0 = time.perf_counter()
    tare1 = None
    try:
        track_start_s, total = _track(
            scenario, mode, pipe, traj, run.recorder, run.n_settle, run.n_run, period_s, progress, base_rig
        )
        wall_run = time.perf_counter() - wall_run0  # sim_speed_x: the scenario's loop alone
        end_state = sup.state
        if scenario.cutting is not None:
            base_rig.start_cutting(None)  # out of the cut for the end tare
        if end_state == "running":
            tare1 = rest_and_zero(
                base_rig,
                run.rest_cfg,
                period_s,
                start_a=float(sup.u_a),
                end_a=run.caps.safe_current_a,
                probes=run.truth.probes,
                label="simulate: rest (end)",
            )
            sup.stop()
    finally:
        run.rig.safe()
        run.rig.close()
    return track_start_s, total, end_state, tare1, wall_run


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


def loop_time(loop: Any, period_s: float) -> float:
    return loop.stats.ticks * period_s
