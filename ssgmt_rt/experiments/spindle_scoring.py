"""Spindle scenarios in ``ssgmt simulate``: the spindle's settings, the check of an angle-indexed
trajectory before the run, what the recorder takes each tick (the angle the controller used and the
true one) and the machinist's figures (``form_error`` in the report), with the plots of ``--plot``.

The form error is the *true* tool tip (the simulated plant's, in the controller's coordinate)
against the profile at the *true* spindle angle, per whole revolution and over the scored ones
(those that start ``score_after_s`` after the trajectory does); revolutions for the learning
figures are counted from the end of the lead-in (revolution 0 is the first whole one after it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers.sim.spindle import SpindleParams
from ssgmt_rt.config import ConfigError, bounds, load_section
from ssgmt_rt.control.form_error import form_error, per_revolution

TWO_PI = 2.0 * math.pi


def is_angle_indexed(traj: Any) -> bool:
    return bool(getattr(traj, "angle_indexed", False))


def spindle_params(section: dict, base: SpindleParams) -> SpindleParams:
    """A scenario's ``spindle:`` section over the config's ``rig.spindle`` (switched on)."""
    data = {**base.__dict__, "enabled": True, **section}
    return load_section(SpindleParams, data, "spindle")


def start_speed_hz(scenario: Any) -> float:
    sp = scenario.spindle or {}
    return float(sp.get("speed_rpm", 0.0)) / 60.0


@dataclass(frozen=True)
class SpindleEvent:
    """A change of the spindle's speed during a scenario: from ``at_s`` after the trajectory's
    start, ramp to ``rpm`` over ``ramp_s`` (0 rpm: a stop)."""

    at_s: float = field(metadata=bounds(ge=0, le=3600))
    rpm: float = field(metadata=bounds(ge=-12000, le=12000))
    ramp_s: float = field(default=0.0, metadata=bounds(ge=0, le=3600))


def parse_events(events: list, spindle: dict | None) -> list[SpindleEvent]:
    """A scenario's ``spindle_events``; ConfigError naming ``spindle_events[i].key``."""
    if not spindle:
        raise ConfigError("spindle_events", "needs the scenario's spindle section")
    out = [load_section(SpindleEvent, e, f"spindle_events[{i}]") for i, e in enumerate(events)]
    return sorted(out, key=lambda e: e.at_s)


def event_ticks(scenario: Any, n_move: int, period_s: float) -> list[tuple[int, SpindleEvent]]:
    """The scenario's spindle events as (tick after the recording starts, event)."""
    if not scenario.spindle_events:
        return []
    return [
        (n_move + int(round(e.at_s / period_s)), e)
        for e in parse_events(scenario.spindle_events, scenario.spindle)
    ]


def apply_event(rig: Any, e: SpindleEvent) -> None:
    rig.set_spindle_speed_rpm(e.rpm, e.ramp_s)


def check_trajectory(traj: Any, scenario: Any, sup_cfg: Any, control: dict) -> None:
    """An angle-indexed trajectory checked before the run (and before any calibration) at the
    scenario's starting spindle speed, as the supervisor checks it when the track starts."""
    from ssgmt_rt.control.angle_trajectory import SpindleError
    from ssgmt_rt.control.composite import ControlParams

    if not scenario.spindle:
        raise ConfigError(
            "spindle", f"a {traj.kind} trajectory needs the scenario's spindle section (speed_rpm, ...)"
        )
    ctrl_slew = load_section(ControlParams, control, "control").max_trajectory_slew_um_per_s
    counts = int(scenario.spindle.get("counts_per_rev", 16384))
    try:
        traj.prepare(
            start_speed_hz(scenario),
            counts_per_rev=counts,
            stroke_um=(sup_cfg.stroke_min_um, sup_cfg.stroke_max_um),
            slew_limit_um_per_s=min(sup_cfg.max_slew_um_per_s, ctrl_slew),
            period_s=1.0 / scenario.loop_hz,
        )
    except SpindleError as exc:
        raise ConfigError("trajectory", str(exc)) from None


def attach(recorder: Any, traj: Any, base_rig: Any) -> None:
    """The recorder takes, each tick, the angle the controller used (revolutions) and the true one."""
    recorder.trajectory = traj
    recorder.add_probe("rev_used", lambda t, s: traj.last_revs)
    recorder.add_probe("rev_true", lambda t, s: base_rig.true_spindle_revolutions(s.t_s))


def report(r: Any, extra: dict, traj: Any, scenario: Any, rig_spindle: SpindleParams) -> dict:
    """The ``form_error`` figures of a spindle scenario's recording ``r``."""
    rev_true, rev_used = extra["rev_true"], extra["rev_used"]
    ref = traj.reference_um(rev_true)
    win = r.t_s >= r.score_from_s
    end_rev = traj.rev0 + traj.lead_in_revs
    rel = rev_true - end_rev
    scored = [int(k) for k in np.unique(np.floor(rel[win])) if k >= 0]
    whole = {x.rev for x in per_revolution(rel, r.true_um * 1e-6, ref * 1e-6)}
    scored = [k for k in scored if k in whole]
    fe = form_error(rel, r.true_um * 1e-6, ref * 1e-6, score_revs=scored or None)
    ang = (rev_used - rev_true) * 360.0
    ok = win & np.isfinite(ang)
    fe["angle_error_deg"] = {
        "rms": float(np.sqrt(np.mean(ang[ok] ** 2))) if ok.any() else math.nan,
        "max_abs": float(np.max(np.abs(ang[ok]))) if ok.any() else math.nan,
        "note": "the angle the controller used (latency-compensated prediction) against the true angle",
    }
    by_rev = {x["rev"]: x for x in fe["per_revolution"]}
    learn: dict = {"enabled": bool(traj.learning.enabled)}
    for k in (2, 20):
        if k in by_rev:
            learn[f"rev{k}_pv_um"] = by_rev[k]["pv_um"]
            learn[f"rev{k}_rms_um"] = by_rev[k]["rms_um"]
    if "rev2_pv_um" in learn and "rev20_pv_um" in learn and learn["rev2_pv_um"] > 0:
        learn["rev20_over_rev2_pv"] = learn["rev20_pv_um"] / learn["rev2_pv_um"]
    fe["learning"] = learn
    fe["spindle"] = {
        "speed_rpm": rig_spindle.speed_rpm,
        "ramp_to_rpm": rig_spindle.ramp_to_rpm,
        "wobble_fraction": rig_spindle.wobble_fraction,
        "counts_per_rev": rig_spindle.counts_per_rev,
        "latency_s": rig_spindle.latency_s,
    }
    fe["scored_against"] = "true tool tip at the true spindle angle"
    fe["retract"] = retract(r)
    return fe


def retract(r: Any) -> dict | None:
    """After a fault (the command held at the safe current to the end): how far the true tool tip
    went back and how fast — from its position at the fault, to where it settled (the mean of the
    last 20 ms), the time to 90 % of that and the peak speed. None if the run did not end in one."""
    u = r.current_a
    if u.size < 50 or not np.isfinite(u[-1]):
        return None
    safe = u[-1]
    moving = np.flatnonzero(np.abs(u - safe) > 1e-12)
    if moving.size == 0 or moving[-1] >= u.size - 30:
        return None
    k = int(moving[-1])  # the last tick before the output sat at the safe current
    k0 = k  # back over the fast ramp's steps (each far above a tick's change while tracking)
    step = abs(u[k + 1] - u[k])
    while k0 > 0 and abs(u[k0] - u[k0 - 1]) >= 0.5 * step:
        k0 -= 1
    x = r.true_um
    x0, x_end = float(x[k0]), float(np.mean(x[-20:]))
    dist = x0 - x_end
    t = r.t_s - r.t_s[k0]
    after = np.flatnonzero(np.abs(x[k0:] - x_end) <= 0.1 * abs(dist))
    v = np.abs(np.diff(x[k0:])) / np.diff(r.t_s[k0:])
    return {
        "fault_t_s": float(r.t_s[k0] - r.track_start_s),
        "ramp_ticks": int(k - k0 + 1),
        "from_um": x0,
        "to_um": x_end,
        "distance_um": dist,
        "t90_s": float(t[k0 + after[0]]) if after.size else math.nan,
        "peak_speed_um_per_s": float(v.max()) if v.size else math.nan,
    }


def format_line(fe: dict) -> str:
    """The form error as a line of ``ssgmt simulate``'s text report."""
    learn = fe.get("learning", {})
    ratio = learn.get("rev20_over_rev2_pv")
    return (
        f"  form error (true tool tip, {len(fe['scored_revs'])} revolutions): PV {fe['pv_um']:.3f} µm   "
        f"RMS {fe['rms_um']:.3f} µm   worst revolution PV {fe['worst_rev_pv_um']:.3f} µm;   angle used "
        f"vs true: max {fe['angle_error_deg']['max_abs']:.4f}°"
        + (f";   revolution 20 / 2 PV {ratio:.2f}" if ratio is not None else "")
    )


def plot(r: Any, extra: dict, traj: Any, fe: dict, path: str | Path) -> None:
    """The cut surface unrolled (θ × revolution, form error as colour) and the polar profile
    (reference and true tool tip over the last scored revolution, the error magnified) as a PNG."""
    from ssgmt_rt.extras import require

    plt = require("matplotlib.pyplot", "plot", "simulate --plot")  # the [plot] extra

    rev_true = extra["rev_true"]
    ref = traj.reference_um(rev_true)
    err = r.true_um - ref
    rel = rev_true - (traj.rev0 + traj.lead_in_revs)
    ok = np.isfinite(err) & np.isfinite(rel) & (rel >= 0)
    fig = plt.figure(figsize=(11, 4.5))
    ax1 = fig.add_subplot(1, 2, 1)
    th = np.degrees(np.mod(rev_true[ok], 1.0) * TWO_PI)
    z = rel[ok]
    if getattr(traj.profile, "feed_per_rev_m", 0.0):
        z = traj.profile.z_m(rel[ok] + traj.lead_in_revs) * 1e3
        ax1.set_ylabel("z (mm)")
    else:
        ax1.set_ylabel("revolution after the lead-in")
    e = err[ok] - np.nanmean(err[ok])
    lim = float(np.nanpercentile(np.abs(e), 99.5)) if e.size else 1.0
    sc = ax1.scatter(th, z, c=e, s=2, cmap="coolwarm", vmin=-lim, vmax=lim, rasterized=True)
    fig.colorbar(sc, ax=ax1, label="form error (µm)")
    ax1.set_xlabel("spindle angle (°)")
    ax1.set_title(f"unrolled surface: PV {fe['pv_um']:.3g} µm, RMS {fe['rms_um']:.3g} µm")
    ax2 = fig.add_subplot(1, 2, 2, projection="polar")
    revs = fe.get("scored_revs") or []
    if revs:
        last = (np.floor(rel) == revs[-1]) & ok
        ang = np.mod(rev_true[last], 1.0) * TWO_PI
        order = np.argsort(ang)
        low = float(np.min(ref[last]))
        base = 2.0 * float(np.ptp(ref[last])) + 1.0  # radii kept positive: the profile on a circle
        gain = 10.0
        ax2.plot(ang[order], (ref[last] - low + base)[order], "k-", lw=1.0, label="profile")
        ax2.plot(
            ang[order],
            (ref[last] - low + base + gain * err[last])[order],
            "C3-",
            lw=0.8,
            label=f"true tool tip (error ×{gain:g})",
        )
        ax2.set_yticklabels([])
        ax2.set_title(f"polar profile, revolution {revs[-1]} (radius: depth + {base - low:.3g} µm)")
        ax2.legend(loc="lower left", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
