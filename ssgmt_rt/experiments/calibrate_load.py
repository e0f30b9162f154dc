"""The load calibration: self-sensing of the tool force, and of the displacement under load.

At one temperature, after that level's unloaded calibration, a random demand through the level's
H⁻¹ (the working stroke, as the trajectories use it) plays first unloaded, then under known loads:

- on the simulated rig the experiment loads the tool itself (``SimRig.set_load_force_n``): levels
  held for ``level_s`` and changed over ``ramp_s``, some of them zero, and slow ramps;
- on a lab rig a person loads it (the loading screw or dead weights in the preload path, see
  docs/LAB.md) while the demand plays; the schedule is then only a suggestion on stderr.

The reference is the rig's force cell in both cases: ``F = force_n − (f0 + k x)``, where f0 (the
preload) and k (the disc spring) are fitted on the unloaded first part. Fitted
(:class:`ssgmt_rt.control.force.LoadModel`): F̂ and the GRNN's displacement error as polynomials
of the standardised (GRNN inputs, drive current), and the compliance under load
``x_fwd(i) − x = b + (c0 + c1 i) F`` against the level's forward model.

Configuration: ``calibration.load`` (:class:`LoadCalCfg`); ``enabled: false`` skips it. A rig
without a force cell or a loader skips it with a note in the level's fit. ``ssgmt calibrate --load
--merge FILE --out NEW`` runs only this experiment and adds its models to FILE's levels.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from drivers.interface import Rig, Sample
from ssgmt_rt.config import ConfigError, UserError, bounds, load_section
from ssgmt_rt.control.force import LoadModel, delayed, design_matrix, exponents
from ssgmt_rt.control.waveforms import band_limited_noise

__all__ = [
    "LoadCalCfg",
    "sim_loader",
    "load_experiment",
    "fit_load_model",
    "calibrate_load_level",
    "maybe_calibrate_load",
    "run_load_calibration",
]

Progress = Callable[[str, float], None]


@dataclass(frozen=True)
class LoadCalCfg:
    """``calibration.load``: the load experiment and its fit."""

    enabled: bool = True
    unloaded_s: float = field(default=10.0, metadata=bounds(ge=2, le=600))
    loaded_s: float = field(default=50.0, metadata=bounds(ge=5, le=3600))
    max_load_n: float = field(default=350.0, metadata=bounds(gt=0, le=5000))
    level_s: float = field(default=0.35, metadata=bounds(ge=0.05, le=60))
    ramp_s: float = field(default=0.02, metadata=bounds(ge=0, le=10))
    zero_fraction: float = field(default=0.25, metadata=bounds(ge=0, lt=1))
    demand_mid_um: float = 40.0
    demand_span_um: float = field(default=25.0, metadata=bounds(gt=0, le=100))
    demand_noise_um: float = field(default=3.0, metadata=bounds(ge=0, le=20))
    # the demand rises by this much per newton of load, as the loop's own compensation makes it
    # (a prior compliance), so the record covers the currents the loop needs under load
    demand_um_per_n: float = field(default=0.06, metadata=bounds(ge=0, le=1))
    degree: int = field(default=5, metadata=bounds(ge=1, le=8))
    extra_inputs: list[str] = field(default_factory=lambda: ["theta", "current"])
    ridge: float = field(default=1e-9, metadata=bounds(ge=0))
    # read the current input as late as the lock-in shows R and θ (LoadModel.current_delay_ticks):
    # off by default: at 300 N it gained little (1.50 -> 1.49 % RRMS), and between calibrated
    # temperatures it made the unloaded estimate swing (warm-up in the tared coordinate 2.0 % vs 0.5 %)
    current_lag: bool = False
    seed: int = field(default=0, metadata=bounds(ge=0))

    def validate(self) -> None:
        from ssgmt_rt.control.grnn import INPUT_FIELDS

        for k, name in enumerate(self.extra_inputs):
            if name not in INPUT_FIELDS or name == "temperature":
                raise ConfigError(
                    f"extra_inputs[{k}]", f"unknown input {name!r} (one of r, theta, current, x, y)"
                )
        if "current" not in self.extra_inputs:
            raise ConfigError("extra_inputs", f"must include current, got {self.extra_inputs}")


def sim_loader(rig: Rig) -> Callable[[float], None] | None:
    """A hook that loads the tool (the simulated rig's ``set_load_force_n``), else None."""
    return getattr(rig, "set_load_force_n", None)


def load_schedule(cfg: LoadCalCfg, period_s: float, rng: np.random.Generator) -> np.ndarray:
    """Per tick load (N): zero for ``unloaded_s``, then held levels with ramps between them, every
    fourth segment a slow ramp over the whole segment."""
    n0 = int(round(cfg.unloaded_s / period_s))
    n1 = int(round(cfg.loaded_s / period_s))
    seg = max(1, int(round(cfg.level_s / period_s)))
    nr = max(1, int(round(cfg.ramp_s / period_s)))
    out = np.zeros(n0 + n1)
    prev = 0.0
    for s, k0 in enumerate(range(n0, n0 + n1, seg)):
        m = min(seg, n0 + n1 - k0)
        new = 0.0 if rng.random() < cfg.zero_fraction else float(rng.uniform(0.0, cfg.max_load_n))
        r = min(m, nr if s % 4 else seg)
        out[k0 : k0 + m] = new
        out[k0 : k0 + r] = np.linspace(prev, new, r + 1)[1:]
        prev = new
    return np.round(out, 2)


def demand_um(cfg: LoadCalCfg, n: int, period_s: float, rng: np.random.Generator) -> np.ndarray:
    """The demand (tared µm): slow triangles and a sine over the working stroke, plus a band noise."""
    t = np.arange(n) * period_s
    tri = 2.0 * np.abs((t * 0.25) % 1.0 - 0.5) * 2.0 - 1.0
    d = cfg.demand_mid_um + cfg.demand_span_um * (0.6 * tri + 0.4 * np.sin(2 * np.pi * 1.3 * t))
    if cfg.demand_noise_um > 0:
        d = d + band_limited_noise(n, period_s, 0.2, 15.0, cfg.demand_noise_um, rng)
    return d


def load_experiment(
    rig: Rig,
    level,
    cfg: LoadCalCfg,
    period_s: float,
    *,
    loader=None,
    progress: Progress | None = None,
    label: str = "load",
) -> dict[str, np.ndarray]:
    """Play the demand through ``level``'s H⁻¹ with the load schedule; returns the record's columns
    (current, lock-in fields, temperature, force cell, reference µm, commanded load)."""
    from ssgmt_rt.runtime.loop import Loop, SimClock, RealClock

    rng = np.random.default_rng(cfg.seed)
    loads = load_schedule(cfg, period_s, rng)
    n = loads.size
    cmd = np.asarray(
        level.inverse(demand_um(cfg, n, period_s, rng) + cfg.demand_um_per_n * loads), dtype=float
    )
    lim = rig.capabilities().current_limit_a
    cmd = np.clip(cmd, -0.95 * lim, 0.95 * lim)
    n_end = int(round(0.5 / period_s))  # unloaded, back to 0 A at the end
    cmd = np.concatenate((cmd, np.linspace(cmd[-1], 0.0, n_end)))
    loads = np.concatenate((loads, np.zeros(n_end)))
    n = loads.size
    names = (
        "current_a",
        "lockin_r_v",
        "lockin_theta_rad",
        "lockin_x_v",
        "lockin_y_v",
        "temperature_c",
        "force_n",
        "ref_displacement_m",
    )
    data = {k: np.full(n, np.nan) for k in names}
    data["load_cmd_n"] = loads
    faults: list[str] = []
    state = {"k": 0, "held": None}
    step = max(1, n // 10)
    if loader is None:
        print(
            f"{label}: no loader on this rig: keep the tool unloaded for {cfg.unloaded_s:g} s, then "
            f"vary the load up to {cfg.max_load_n:g} N (docs/LAB.md)",
            file=sys.stderr,
        )

    def tick(sample: Sample, t_s: float) -> float:
        k = state["k"]
        state["k"] = k + 1
        if loader is not None and loads[k] != state["held"]:
            loader(float(loads[k]))
            state["held"] = loads[k]
        return float(cmd[k])

    def observe(k_loop, t_s, sample, u, late, compute):
        k = state["k"] - 1
        for name in names:
            data[name][k] = getattr(sample, name)
        if progress is not None and k % step == step - 1:
            progress(label, (k + 1) / n)

    clock = SimClock() if rig.capabilities().simulated else RealClock()
    try:
        Loop(rig, tick, clock, period_s, on_fault=faults.append, observer=observe).run(n)
    finally:
        if loader is not None:
            loader(0.0)
    if faults:
        raise RuntimeError(f"{label}: rig fault during the experiment: {faults[0]}")
    data["command_a"] = cmd
    return data


def fit_load_model(
    data: dict[str, np.ndarray], level, cfg: LoadCalCfg, period_s: float, delay_ticks: float
) -> LoadModel:
    """Fit the level's :class:`LoadModel` to a load experiment's record (see the module docstring).

    Kept as one: the steps share the record's aligned columns and the tare (features, targets, the
    fits, the model), and read as the procedure the module docstring describes.
    """
    tare = (level.fit or {}).get("tare") or {}
    z0 = float(tare.get("ref_zero_um", 0.0))
    t_tare = float(tare.get("temperature_c", level.temperature_c))
    slope = float(tare.get("zero_slope_um_per_c", 0.0))
    temp = data["temperature_c"]
    x = data["ref_displacement_m"] * 1e6 - (z0 + slope * (np.nan_to_num(temp, nan=t_tare) - t_tare))
    # the GRNN's inputs, and θ and the drive current (what the load moves beside the history)
    names = tuple(dict.fromkeys(tuple(level.sensor.input_names) + tuple(cfg.extra_inputs)))
    from ssgmt_rt.control.grnn import INPUT_FIELDS

    # the current as it was when the rod showed what R and θ show (the lock-in's lag, fractional)
    d_cur = max(0.0, float(delay_ticks)) if cfg.current_lag else 0.0
    feats = np.column_stack(
        [
            delayed(data[INPUT_FIELDS[nm]], d_cur) if nm == "current" else data[INPUT_FIELDS[nm]]
            for nm in names
        ]
    )
    gcols = [names.index(nm) for nm in level.sensor.input_names]
    n = x.size
    n0 = int(round(cfg.unloaded_s / period_s))
    # the force cell's unloaded share: f = f0 + k x on the unloaded part (after a short settling)
    skip = min(n0 // 5, int(round(1.0 / period_s)))
    fu, xu = data["force_n"][skip:n0], x[skip:n0]
    ok = np.isfinite(fu) & np.isfinite(xu)
    if ok.sum() < 100:
        raise RuntimeError("load calibration: the force cell gave too few readings in the unloaded part")
    k_s, f0 = np.polyfit(xu[ok], fu[ok], 1)
    f_ref = data["force_n"] - (f0 + k_s * x)
    d = max(0, int(round(delay_ticks)))
    # features of sample k against the truth d ticks earlier (the lock-in's lag)
    fk, xk, ff = feats[d:], x[: n - d], f_ref[: n - d]
    ok = np.all(np.isfinite(fk), axis=1) & np.isfinite(xk) & np.isfinite(ff)
    ok[:skip] = False
    fk, xk, ff = fk[ok], xk[ok], ff[ok]
    if fk.shape[0] < 1000:
        raise RuntimeError(f"load calibration: only {fk.shape[0]} usable samples")
    mean, std = fk.mean(axis=0), fk.std(axis=0)
    std = np.where(std > 0, std, 1.0)
    exps = exponents(len(names), cfg.degree)
    a = design_matrix((fk - mean) / std, exps)
    y_grnn = level.sensor.predict(fk[:, gcols])
    targets = np.column_stack((ff, xk - y_grnn))
    # ridge on unit-norm columns (the monomials' scales differ by orders of magnitude)
    scale = np.sqrt(np.mean(a * a, axis=0))
    an = a / scale
    ata = an.T @ an
    coef = (
        np.linalg.solve(ata + cfg.ridge * a.shape[0] * np.eye(ata.shape[0]), an.T @ targets) / scale[:, None]
    )
    pred = a @ coef
    # compliance: the forward model's unloaded displacement less the true one, against F and F·i
    i_applied = np.concatenate(([data["command_a"][0]], data["command_a"][:-1]))
    x_fwd = np.asarray(level.forward(i_applied), dtype=float)[: n - d][ok]
    cur = fk[:, names.index("current")]
    m = np.column_stack((np.ones_like(ff), ff, ff * cur))
    b, c0, c1 = np.linalg.lstsq(m, x_fwd - xk, rcond=None)[0]
    e_f = pred[:, 0] - ff
    loaded = ff > 5.0
    fit = {
        "force_rms_err_n": float(np.sqrt(np.mean(e_f**2))),
        "force_rms_err_unloaded_n": float(np.sqrt(np.mean(e_f[~loaded] ** 2))) if np.any(~loaded) else None,
        "disp_rms_err_um": float(np.sqrt(np.mean((y_grnn + pred[:, 1] - xk) ** 2))),
        "grnn_rms_err_loaded_um": float(np.sqrt(np.mean((y_grnn - xk)[loaded] ** 2)))
        if np.any(loaded)
        else None,
        "compliance_offset_um": float(b),
        "samples": int(fk.shape[0]),
        "delay_ticks": d,
        "force_zero_fit": {"f0_n": float(f0), "k_n_per_um": float(k_s)},
    }
    return LoadModel(
        input_names=names,
        mean=tuple(map(float, mean)),
        std=tuple(map(float, std)),
        degree=cfg.degree,
        force_coef=tuple(map(float, coef[:, 0])),
        disp_coef=tuple(map(float, coef[:, 1])),
        compliance_um_per_n=(float(c0), float(c1)),
        force_zero=(float(f0), float(k_s)),
        force_range_n=(float(np.min(ff)), float(np.max(ff))),
        current_delay_ticks=d_cur,
        fit=fit,
    )


def calibrate_load_level(
    rig: Rig,
    level,
    cfg: LoadCalCfg,
    period_s: float,
    delay_ticks: float,
    *,
    progress: Progress | None = None,
    label: str = "load",
):
    """Run the load experiment at the present temperature and return ``level`` with its load model."""
    data = load_experiment(rig, level, cfg, period_s, loader=sim_loader(rig), progress=progress, label=label)
    return replace(level, load=fit_load_model(data, level, cfg, period_s, delay_ticks))


def maybe_calibrate_load(rig: Rig, cal_cfg, res, progress: Progress | None = None):
    """The hook of :func:`ssgmt_rt.experiments.calibrate.runner.run_calibration`: ``res`` (a LevelResult)
    with the load model added, when ``calibration.load`` is enabled and the rig has a force cell."""
    cfg = load_section(LoadCalCfg, dict(cal_cfg.load or {}), "calibration.load")
    if not cfg.enabled:
        return res
    caps = rig.capabilities()
    if not caps.has_force:
        res.level.fit["load"] = "skipped: the rig has no force cell"
        return res
    if sim_loader(rig) is None:
        res.level.fit["load"] = (
            "skipped: run ssgmt calibrate --load --merge FILE with a person loading the tool"
        )
        return res
    level = calibrate_load_level(
        rig,
        res.level,
        cfg,
        cal_cfg.period_s,
        res.delay_ticks,
        progress=progress,
        label=f"{res.level.temperature_c:.0f} °C: load",
    )
    return replace(res, level=level)


def run_load_calibration(
    rig: Rig, base, rest_cfg, cfg: LoadCalCfg, *, chamber=None, progress: Progress | None = None
) -> list[tuple[float, LoadModel]]:
    """The load experiment at each of ``base``'s temperatures the rig can set (without a chamber:
    the level nearest the present temperature), after a rest and tare; returns (°C, model) pairs.
    The rig is made safe and closed at the end, also on failure."""
    # runner imports this module at its top (the hook above), so its rest state comes in here
    from ssgmt_rt.experiments.calibrate.runner import rest_and_zero

    caps = rig.open(base.period_s)
    loads = []
    try:
        if not caps.has_force:
            raise UserError("--load: this rig has no force cell (the reference of the load calibration)")
        rig.enable_output(True)
        targets = list(base.levels) if chamber is not None else [None]
        for lv in targets:
            if lv is not None:
                chamber(lv.ambient_c if lv.ambient_c is not None else lv.temperature_c)
            t_now = rig.read().temperature_c
            level = lv if lv is not None else min(base.levels, key=lambda v: abs(v.temperature_c - t_now))
            rest_and_zero(rig, rest_cfg, base.period_s, label="load: rest")
            done = calibrate_load_level(
                rig,
                level,
                cfg,
                base.period_s,
                base.sensing_delay_ticks,
                progress=progress,
                label=f"{level.temperature_c:.0f} °C: load",
            )
            loads.append((level.temperature_c, done.load))
    finally:
        rig.safe()
        rig.close()
    return loads
