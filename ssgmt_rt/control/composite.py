"""The composite controller of the paper, per tick: self-sensing → error → adaptation → H⁻¹ → limits.

:class:`CompositeController` is what the loop, the daemon and ``ssgmt simulate`` step
(``current_a = ctrl.step(sample, t_s)``); between ticks it takes modes, trajectories and
parameters. Self-sensing only: the reference displacement is never read. The per-tick law, the
displacement coordinate, load compensation and the limits: docs/CONTROL.md, "The composite
controller"; spec control.md.
"""

from __future__ import annotations

import dataclasses
import math
import operator
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from drivers.interface import Flag, Sample
from ssgmt_rt.config import ConfigError, bounds, load_section, to_mapping

from .grnn import INPUT_FIELDS, TemperatureTable
from .hysteresis import pack_levels, pi_step_levels
from .nlms import (
    NLMS,
    FxNLMSController,
    GHatIdentifier,
    _ghat_update,
    delayed_inverse_fir,
    hybrid_step,
    unit_impulse_inverse,
)
from .params import ControlModels, load_models
from .thermal import ThermalCoordinate
from .trajectory import Hold, Trajectory, TrajectoryLimits, trajectory_from_config, validate

__all__ = ["MODES", "ControlParams", "CompositeController", "SensorError"]

MODES = ("open_loop", "feedforward", "hybrid", "hybrid_feedback")
COORDINATES = ("tared", "absolute")
_BAD_FLAGS = Flag.LOCKIN_OVERLOAD | Flag.LOCKIN_UNLOCKED | Flag.IO_ERROR
#: the load measurement's line enhancer: taps, decorrelation delay (ticks; the fast estimate's
#: noise is coloured over ~2 ticks by force_filter_s), regularisation (N²)
ALE_TAPS, ALE_DELAY, ALE_TAU_N2 = 32, 3, 100.0
_BAD_FLAGS_INT = int(_BAD_FLAGS)  # the per-tick test in plain ints (enum operators cost ~0.6 µs)


class SensorError(RuntimeError):
    """Too many invalid samples in a row for the self-sensing estimate; the message names the field."""


@dataclass(frozen=True)
class ControlParams:
    """Tunable parameters of the composite controller (the ``control:`` section of a config)."""

    mode: str = field(default="hybrid", metadata=bounds(choices=MODES))
    # preview Δ (ticks) of the planned trajectory fed to C; and of the feedforward/open-loop modes
    preview_ticks: int = field(default=2, metadata=bounds(ge=0, le=50))
    ff_preview_ticks: int = field(default=1, metadata=bounds(ge=0, le=50))
    # NLMS step sizes (2μ convention) and regularisations (µm²)
    mu_g: float = field(default=0.02, metadata=bounds(ge=0, lt=1))
    mu_c: float = field(default=0.01, metadata=bounds(ge=0, lt=1))
    tau_g_um2: float = field(default=1.0, metadata=bounds(gt=0))
    tau_c_um2: float = field(default=1.0, metadata=bounds(gt=0))
    adapt_g: bool = True
    adapt_c: bool = True
    bias_tap: bool = True  # C and Ĝ learn a constant (operating-point handling)
    bias_value_um: float = field(default=10.0, metadata=bounds(gt=0))
    c_init: str = field(default="inverse", metadata=bounds(choices=("inverse", "impulse")))
    # feedback term of hybrid_feedback (µm of H⁻¹ input per µm of error; per second)
    kp: float = field(default=0.1, metadata=bounds(ge=0, le=5))
    ki_per_s: float = field(default=5.0, metadata=bounds(ge=0, le=1000))
    integral_limit_um: float = field(default=10.0, metadata=bounds(ge=0))
    # limits (None: from the calibration / rig)
    current_min_a: float | None = None
    current_max_a: float | None = None
    slew_a_per_s: float = field(default=500.0, metadata=bounds(gt=0))
    stroke_min_um: float | None = None
    stroke_max_um: float | None = None
    max_trajectory_slew_um_per_s: float = field(default=5000.0, metadata=bounds(gt=0))
    manual_current_a: float | None = None  # open_loop: command this current
    sensing_delay_ticks: float | None = field(default=None, metadata=bounds(ge=0, le=50))
    max_bad_samples: int = field(default=5, metadata=bounds(ge=1))
    # displacement coordinate: "tared" (above the rest position at the present temperature) or
    # "absolute" (the tool tip relative to the holder, zero at the rest position at
    # reference_temperature_c; control/thermal.py)
    coordinate: str = field(default="tared", metadata=bounds(choices=COORDINATES))
    reference_temperature_c: float = field(default=22.0, metadata=bounds(ge=-20, le=150))
    thermal_extrapolate_c: float = field(default=5.0, metadata=bounds(ge=0, le=30))
    thermal_fault_c: float = field(default=15.0, metadata=bounds(ge=0, le=60))
    # the load (control/force.py, where the parameter file has a load model): its estimate
    # corrects the sensed displacement and goes forward through the calibrated compliance
    load_compensation: bool = True
    force_in_loop: bool = False  # a lab dynamometer's force (sample.force_n) instead
    load_gate_n: float = field(default=10.0, metadata=bounds(gt=0, le=1000))
    force_filter_s: float = field(default=0.002, metadata=bounds(ge=0, le=1))
    # the load fed forward through the compliance: force_filter_s's estimate filtered once more,
    # steps (jumps beyond force_step_n) followed at once
    force_ff_filter_s: float = field(default=0.01, metadata=bounds(ge=0, le=1))
    # the load as a measurement (last_force_n, telemetry, scoring): the control path's estimate
    # low-passed once more (the lock-in's noise through the load model; 0.04 s: ~4 Hz), plus an
    # adaptive line enhancer's prediction of the rest (a periodic load passes, the noise not)
    force_estimate_filter_s: float = field(default=0.04, metadata=bounds(ge=0, le=1))
    mu_ale: float = field(default=0.005, metadata=bounds(ge=0, lt=1))  # its line enhancer's step
    # the load's fast part (F̂ above force_hp_hz) into an FxNLMS filter of its own (K taps, as C) on
    # the tracking error: it learns the gain and the lead a periodic load needs past the loop's delays
    force_cancel: bool = True
    mu_f: float = field(default=0.02, metadata=bounds(ge=0, lt=1))
    tau_f_n2: float = field(default=100.0, metadata=bounds(gt=0))
    force_hp_hz: float = field(default=1.0, metadata=bounds(gt=0, le=100))
    # ...adapting only while |e| is below this: a step's transient is not a periodic load's error
    force_cancel_max_err_um: float = field(default=3.0, metadata=bounds(gt=0))
    # a jump of F̂ larger than this is a step: the feedforward follows it at once, and the
    # canceller's slow part jumps with it (a step goes forward through the compliance alone)
    # ...and its output bound: beyond it the canceller is fitting something that is not a load (an
    # estimate that moves with the loop's own current, between calibrated temperatures): it starts
    # again from zero
    force_cancel_limit_um: float = field(default=3.0, metadata=bounds(gt=0, le=50))
    force_step_n: float = field(default=15.0, metadata=bounds(gt=0))
    # ...for this long after it: the feedforward on the fast estimate, the canceller not learning
    force_step_hold_s: float = field(default=0.03, metadata=bounds(ge=0, le=1))

    def validate(self) -> None:
        if (
            self.current_min_a is not None
            and self.current_max_a is not None
            and not self.current_max_a > self.current_min_a
        ):
            raise ConfigError(
                "current_max_a", f"must be > current_min_a ({self.current_min_a}), got {self.current_max_a}"
            )
        if (
            self.stroke_min_um is not None
            and self.stroke_max_um is not None
            and not self.stroke_max_um > self.stroke_min_um
        ):
            raise ConfigError(
                "stroke_max_um", f"must be > stroke_min_um ({self.stroke_min_um}), got {self.stroke_max_um}"
            )
        if self.thermal_fault_c < self.thermal_extrapolate_c:
            raise ConfigError(
                "thermal_fault_c",
                f"must be >= thermal_extrapolate_c "
                f"({self.thermal_extrapolate_c}), got {self.thermal_fault_c}",
            )


class CompositeController:
    """See the module docstring. Construct with calibrated :class:`ControlModels`."""

    MODES = MODES

    def __init__(
        self,
        models: ControlModels,
        params: ControlParams | None = None,
        period_s: float = 1e-3,
        *,
        rig_current_limit_a: float | None = None,
        rig_stroke_um: float | None = None,
    ):
        if not (period_s > 0 and math.isfinite(period_s)):
            raise ValueError(f"period_s must be > 0, got {period_s}")
        if abs(models.period_s - period_s) > 1e-9:
            raise ConfigError(
                "period_s",
                f"the models were calibrated at a {models.period_s * 1e3:g} ms "
                f"period, the loop runs at {period_s * 1e3:g} ms: re-calibrate",
            )
        self.models = models
        self.period_s = float(period_s)
        self._rig_current_limit_a = rig_current_limit_a
        self._rig_stroke_um = rig_stroke_um
        self._table = TemperatureTable(models.temperatures_c)
        self._levels = models.levels
        self._sensors = [lv.sensor for lv in models.levels]
        # Within-level temperature slopes (GRNN β, H⁻¹ covariate) are used only with a single level:
        # with several, the blend between levels *is* the temperature model (mixing both would count
        # the slope twice, badly where one level's slope could not be estimated).
        single = len(models.levels) == 1
        self._slopes = [lv.sensor_temp_slope_um_per_c if single else 0.0 for lv in models.levels]
        self._temps = [lv.temperature_c for lv in models.levels]
        self._inverse = [lv.inverse for lv in models.levels]
        # every level's H⁻¹ in one kernel call (hysteresis.pi_step_levels): row k of these arrays is
        # level k's play state, packed parameters (padded) and temperature covariate (weight,
        # reference; the first covariate, if any)
        n_lv = len(self._inverse)
        self._inv_z, self._inv_packed = pack_levels(self._inverse)
        self._inv_cov = np.array(
            [
                (m.cov_weights[0], m.cov_ref[0]) if (m.n_covariates and single) else (0.0, 0.0)
                for m in self._inverse
            ],
            dtype=float,
        ).reshape(n_lv, 2)
        #: each level's play state (views of the rows above, as PIModel.initial_state gives them)
        self._inv_state = [self._inv_z[k, : m.n_operators] for k, m in enumerate(self._inverse)]
        self._inv_out = np.zeros(n_lv)
        self._alpha = 0.0
        self._bracket = (0, 0)
        self._fields = tuple(INPUT_FIELDS[n] for n in models.sensor_inputs)
        # the network's inputs of a sample as a tuple of floats, in one call (GRNN.step indexes it)
        get = operator.attrgetter(*self._fields)
        self._inputs = get if len(self._fields) > 1 else (lambda sample: (get(sample),))
        self._traj: Trajectory | None = None
        self._traj_t0: float | None = None
        self._d_op = 0.0
        self._fresh = False
        self._o = 0.0  # absolute − tared coordinate at the last temperature
        self._loads = [lv.load for lv in models.levels]
        self._has_load = (
            all(m is not None for m in self._loads) and len({m.input_names for m in self._loads}) == 1
        )
        if self._has_load:  # the load model's inputs of a sample, in one call
            names = self._loads[0].input_names
            lget = operator.attrgetter(*(INPUT_FIELDS[n] for n in names))
            self._load_inputs = lget if len(names) > 1 else (lambda s: (lget(s),))
            # the current input, current_delay_ticks late (force.delayed): a newest-first ring
            self._cur_k = names.index("current") if "current" in names else -1
            dly = self._loads[0].current_delay_ticks if self._cur_k >= 0 else 0.0
            self._cur_n0 = int(math.floor(dly))
            self._cur_frac = dly - self._cur_n0
            self._cur_ring = [math.nan] * (self._cur_n0 + 2)
        self._thermal: ThermalCoordinate | None = None
        self._apply_params(params or ControlParams())
        self.reset_state()

    # ------------------------------------------------------------------ construction helpers
    @classmethod
    def from_models(
        cls,
        models: ControlModels,
        period_s: float = 1e-3,
        *,
        rig_current_limit_a: float | None = None,
        rig_stroke_um: float | None = None,
        **params: Any,
    ) -> "CompositeController":
        p = load_section(ControlParams, params, "control")
        return cls(models, p, period_s, rig_current_limit_a=rig_current_limit_a, rig_stroke_um=rig_stroke_um)

    @classmethod
    def from_file(cls, path, period_s: float = 1e-3, **kw: Any) -> "CompositeController":
        return cls.from_models(load_models(path), period_s, **kw)

    @classmethod
    def from_config(
        cls,
        models: ControlModels,
        mapping: Mapping[str, Any] | None,
        period_s: float = 1e-3,
        prefix: str = "control",
        **kw: Any,
    ) -> "CompositeController":
        """From a ``control:`` configuration section (ConfigError naming ``prefix.key``)."""
        return cls(models, load_section(ControlParams, mapping, prefix), period_s, **kw)

    # ------------------------------------------------------------------ parameters
    def _apply_params(self, p: ControlParams) -> None:
        m = self.models
        lo, hi = m.current_range_a
        span = hi - lo
        cmin = p.current_min_a if p.current_min_a is not None else lo - 0.1 * span
        cmax = p.current_max_a if p.current_max_a is not None else hi + 0.1 * span
        if self._rig_current_limit_a is not None:
            lim = abs(self._rig_current_limit_a)
            cmin, cmax = max(cmin, -lim), min(cmax, lim)
        if not cmax > cmin:
            raise ConfigError("control.current_max_a", f"the current window is empty ({cmin}..{cmax} A)")
        dlo, dhi = m.displacement_range_um
        smin = p.stroke_min_um if p.stroke_min_um is not None else dlo
        smax = p.stroke_max_um if p.stroke_max_um is not None else dhi
        if self._rig_stroke_um is not None:
            smax = min(smax, self._rig_stroke_um)
        if not smax > smin:
            raise ConfigError("control.stroke_max_um", f"the stroke window is empty ({smin}..{smax} µm)")
        thermal: ThermalCoordinate | None = None
        if p.coordinate == "absolute":
            try:
                thermal = ThermalCoordinate.from_models(
                    m,
                    reference_c=p.reference_temperature_c,
                    extrapolate_c=p.thermal_extrapolate_c,
                    fault_c=p.thermal_fault_c,
                )
            except ValueError as exc:
                raise ConfigError("control.reference_temperature_c", str(exc)) from None
            if thermal is None:
                raise ConfigError(
                    "control.coordinate",
                    "absolute needs a parameter file with the rest positions (tares): re-run ssgmt calibrate",
                )
        if p.force_in_loop and not self._has_load:
            raise ConfigError(
                "control.force_in_loop",
                "needs a parameter file with a load calibration (ssgmt calibrate --load --merge FILE)",
            )
        self._thermal = thermal
        if thermal is None:
            self._o = 0.0
        self.p = p
        self.mode = p.mode
        self._load_on = self._has_load and p.load_compensation
        if self._has_load:
            sig = [
                float((m.fit or {}).get("force_rms_err_unloaded_n") or p.load_gate_n / 3.0)
                for m in self._loads
            ]
            self._gate_lo = [2.0 * s_ for s_ in sig]
            self._gate_hi = [max(p.load_gate_n, 4.0 * s_) for s_ in sig]
        self._load_w = 0.0
        self._f_k = 1.0 if p.force_filter_s <= 0 else self.period_s / (p.force_filter_s + self.period_s)
        fq = p.force_ff_filter_s
        self._f_ff_k = 1.0 if fq <= 0 else self.period_s / (fq + self.period_s)
        self._f_step = p.force_step_n
        self._f_hold_n = int(round(p.force_step_hold_s / self.period_s))
        self._f_var_k = self.period_s / (0.2 + self.period_s)  # over ~0.2 s
        fm = p.force_estimate_filter_s
        self._f_meas_k = 1.0 if fm <= 0 else self.period_s / (fm + self.period_s)
        self._f_hp_k = 1.0 - math.exp(-2.0 * math.pi * p.force_hp_hz * self.period_s)
        self._fc_on = self._load_on and p.force_cancel
        self._cmin, self._cmax = float(cmin), float(cmax)
        self._smin, self._smax = float(smin), float(smax)
        self._dslew = p.slew_a_per_s * self.period_s
        self._delay = float(m.sensing_delay_ticks if p.sensing_delay_ticks is None else p.sensing_delay_ticks)
        self._delay_s = self._delay * self.period_s
        self._preview_s = p.preview_ticks * self.period_s
        self._ff_preview_s = p.ff_preview_ticks * self.period_s
        self._ki_dt = p.ki_per_s * self.period_s
        self.limits = TrajectoryLimits(
            self._smin + self._o,
            self._smax + self._o,
            p.max_trajectory_slew_um_per_s,
            slew_key="control.max_trajectory_slew_um_per_s",
        )

    def params(self) -> dict:
        out = to_mapping(self.p)
        out["effective"] = {
            "current_min_a": self._cmin,
            "current_max_a": self._cmax,
            "stroke_min_um": self._smin,
            "stroke_max_um": self._smax,
            "sensing_delay_ticks": self._delay,
            "load_model": self._has_load,
            "coordinate_offset_um": self._o,
        }
        if self._thermal is not None:
            out["effective"]["thermal_range_c"] = list(self._thermal.range_c)
        return out

    def set_params(self, **kw: Any) -> dict:
        """Change parameters (validated together; on error nothing changes). Returns ``params()``."""
        merged = to_mapping(self.p)
        merged.update(kw)
        new = load_section(ControlParams, merged, "control")
        old = self.p
        self._apply_params(new)
        if self._traj is not None and not isinstance(self._traj, Hold):
            try:
                validate(self._traj, self.limits)
            except ConfigError:
                self._apply_params(old)
                raise
        g, c = self.g_hat.nlms, self.c.nlms
        g.set_step(new.mu_g, new.tau_g_um2)
        c.set_step(new.mu_c, new.tau_c_um2)
        self.fc.nlms.set_step(new.mu_f, new.tau_f_n2)
        # C's and Ĝ's start depends on these: begin again from the calibrated filters
        if (new.bias_tap, new.bias_value_um, new.c_init, new.preview_ticks, new.sensing_delay_ticks) != (
            old.bias_tap,
            old.bias_value_um,
            old.c_init,
            old.preview_ticks,
            old.sensing_delay_ticks,
        ):
            self.reset_state()
        return self.params()

    def set_mode(self, name: str) -> None:
        if name not in MODES:
            raise ConfigError("control.mode", f"must be one of {', '.join(MODES)}, got {name!r}")
        if name == self.mode:
            return
        self.p = dataclasses.replace(self.p, mode=name)
        self.mode = name
        self._integ = 0.0

    # ------------------------------------------------------------------ trajectory
    def set_trajectory(
        self,
        traj: Trajectory | Mapping[str, Any] | None,
        start_s: float | None = None,
        *,
        default_duration_s: float | None = None,
    ) -> None:
        """Validate and start ``traj`` (a Trajectory or a mapping); ``None`` holds the sensed position."""
        if traj is None:
            self._traj = None
            return
        if not isinstance(traj, Trajectory):
            traj = trajectory_from_config(traj, "trajectory", default_duration_s=default_duration_s)
        if self._thermal is not None and self.last_temperature_c == self.last_temperature_c:
            self._update_offset(self.last_temperature_c)
        validate(traj, self.limits)
        self._start(traj, start_s)

    def _start(self, traj: Trajectory, start_s: float | None) -> None:
        old_op = self._d_op
        new_op = float(traj.operating_point_um)
        # re-base the adaptive filters' stored deviations on the new operating point
        self.g_hat.shift_inputs(old_op - new_op)
        self.c.shift_inputs(old_op - new_op)
        self._d_op = new_op
        self._traj = traj
        self._traj_t0 = start_s
        self._fresh = True  # the first step fills C's past previews (it knows the time then)

    def _fill_previews(self, tt: float) -> None:
        """C's regressor as if the trajectory had been running (a smooth start at trajectory time tt)."""
        d = self.c._d_taps
        traj, op = self._traj, self._d_op
        for k in range(d.size):
            d[k] = self._clamp_d(traj.value_um(tt + self._preview_s - (k + 1) * self.period_s)) - op
        self._fresh = False

    @property
    def trajectory(self) -> Trajectory | None:
        return self._traj

    # ------------------------------------------------------------------ state
    def reset_state(self) -> None:
        """Adaptive filters back to their calibrated start; integrator and output history cleared."""
        p, m = self.p, self.models
        k = m.taps
        self.g_hat = GHatIdentifier(m.g_fir, p.mu_g, p.tau_g_um2, bias=p.bias_tap, bias_value=p.bias_value_um)
        dc = float(m.g_fir.sum())
        if p.c_init == "inverse":
            w0 = delayed_inverse_fir(
                m.g_fir,
                k,
                p.preview_ticks + self._delay,
                period_s=self.period_s,
                band_hz=min(100.0, 0.2 / self.period_s),
            )
        else:
            w0 = unit_impulse_inverse(k, dc if abs(dc) > 1e-6 else 1.0)
        self.c = FxNLMSController(w0, p.mu_c, p.tau_c_um2, bias=p.bias_tap, bias_value=p.bias_value_um)
        # the load canceller (ControlParams.force_taps): starts at zero, learns in the loop
        self.fc = FxNLMSController(np.zeros(k), p.mu_f, p.tau_f_n2)
        self._f_slow = math.nan  # F̂'s slow part (the canceller's regressor is F̂ less it)
        self.last_force_cancel_um = 0.0
        self.cancel_resets = 0  # times the canceller's output passed force_cancel_limit_um
        self.g_hat.shift_inputs(0.0)
        self._integ = 0.0
        self._last_i = math.nan
        self.last_sensed_um = math.nan
        self.last_desired_um = math.nan
        self.last_target_um = math.nan
        self.last_error_um = math.nan
        self.last_ff_um = math.nan
        self.last_current_a = math.nan
        self.last_temperature_c = math.nan
        self.last_saturated = False
        self.last_force_n = 0.0  # self-sensed load, the measurement (N; force_estimate_filter_s)
        self._f_fast = 0.0  # the load the control path uses (force_filter_s)
        self._f_ff = 0.0  # ...and its feedforward through the compliance (force_ff_filter_s)
        self._f_hold = 0  # ticks left of a step's hold (force_step_hold_s)
        self._f_var = 0.0  # running mean square of the fast estimate less the feedforward's (N²)
        self._f_meas_lp = 0.0  # the measurement's slow part (N)
        self._ale = NLMS(np.zeros(ALE_TAPS), self.p.mu_ale, ALE_TAU_N2)
        self._ale_x = np.zeros(ALE_TAPS)  # its regressor: the fast part ALE_DELAY ticks ago and before
        self._ale_q = [0.0] * ALE_DELAY
        self.last_force_used_n = 0.0  # the load fed forward (the dynamometer's with force_in_loop)
        self.last_thermal_state = "ok"
        self.thermal_warnings = 0  # ticks in the "warning" band
        self.bad_samples = 0
        self.ticks = 0
        if self._has_load:
            self._cur_ring = [math.nan] * (self._cur_n0 + 2)
        if self._traj is not None:
            traj, t0 = self._traj, self._traj_t0
            self._d_op = 0.0
            self._start(traj, t0)

    def weights(self) -> dict:
        return {
            "g": self.g_hat.weights.tolist(),
            "c": self.c.weights.tolist(),
            "g_bias": self.g_hat.bias_weight,
            "c_bias": self.c.bias_weight,
        }

    def weights_view(self) -> tuple[np.ndarray, np.ndarray]:
        """(Ĝ taps, C taps): live arrays, not copies (for telemetry that copies them itself)."""
        return self.g_hat.taps_view, self.c.taps_view

    def _dynamometer_n(self, sample: Sample, y_tared_um: float, fallback_n: float) -> float:
        """force_in_loop: the force cell's reading less its unloaded share (preload, disc spring)."""
        f0, k = self._loads[self._bracket[0]].force_zero
        fn = sample.force_n
        if not (fn == fn and f0 == f0):
            return fallback_n
        return fn - (f0 + k * y_tared_um)

    # ------------------------------------------------------------------ per tick
    def _clamp_d(self, d: float) -> float:
        o = self._o
        if d < self._smin + o:
            return self._smin + o
        if d > self._smax + o:
            return self._smax + o
        return d

    def sense_um(self, sample: Sample) -> float:
        """The self-sensing displacement estimate (µm, in the controller's coordinate) for
        ``sample`` (NaN if a used field is bad)."""
        y = self._sense(self._inputs(sample), sample.temperature_c)
        if self._thermal is not None:
            self._update_offset(self.last_temperature_c)
        return y + self._o

    def _update_offset(self, t: float) -> None:
        """The absolute coordinate's offset at thermocouple reading ``t`` (and its limits)."""
        th = self._thermal
        state = th.state(t)
        self.last_thermal_state = state
        if state == "fault":
            lo, hi = th.range_c
            raise SensorError(
                f"controller: rod temperature {t:.1f} °C is more than thermal_fault_c "
                f"{th.fault_c:g} °C outside the calibrated {lo:.1f}..{hi:.1f} °C: the "
                f"absolute coordinate cannot be extrapolated that far"
            )
        if state == "warning":
            self.thermal_warnings += 1
        o = th.offset_um(t)
        if o != self._o:
            self._o = o
            self.limits = TrajectoryLimits(
                self._smin + o, self._smax + o, self.p.max_trajectory_slew_um_per_s
            )

    def _load_step(self, sample: Sample, y: float) -> float:
        """The load estimate of this tick (filtered: _f_fast for the control path, last_force_n
        the measurement); returns the corrected y."""
        xl = self._load_inputs(sample)
        k = self._cur_k
        if k >= 0 and (self._cur_n0 or self._cur_frac):
            ring = self._cur_ring
            ring.pop()
            c = xl[k]
            ring.insert(0, c)
            if ring[-1] != ring[-1]:  # the first ticks: as if the current had been held
                ring[:] = [c if v != v else v for v in ring]
            n0 = self._cur_n0
            c = ring[n0] + self._cur_frac * (ring[n0 + 1] - ring[n0])
            xl = xl[:k] + (c,) + xl[k + 1 :]
        if not math.isfinite(sum(xl)):  # a bad input: the last estimate holds
            return y
        i, j = self._bracket
        a = self._alpha
        f, dx = self._loads[i].step(xl)
        if a != 0.0:
            fj, dxj = self._loads[j].step(xl)
            f += a * (fj - f)
            dx += a * (dxj - dx)
        ff = self._f_fast + self._f_k * (f - self._f_fast)
        self._f_fast = ff
        # the gate: nothing below 2 σ of the level's unloaded estimate, all above 4 σ (or load_gate_n)
        lo = self._gate_lo[i] + a * (self._gate_lo[j] - self._gate_lo[i])
        hi = self._gate_hi[i] + a * (self._gate_hi[j] - self._gate_hi[i])
        w = (abs(ff) - lo) / (hi - lo)
        w = 0.0 if w < 0.0 else (1.0 if w > 1.0 else w)
        # a step is looked for only with the gate open (now or the tick before): below it, the
        # estimate's own noise (8.6 N at 70 °C) would make false steps
        gated = w >= 1.0 or self._load_w >= 1.0
        self._load_w = w
        # the compliance's feedforward: slower still (the estimate's noise would go straight to the
        # tool), but a jump beyond force_step_n is a step and is followed at once
        fs = self._f_ff
        # a step: the filtered estimate off the feedforward's by more than force_step_n and 4 x the
        # running RMS of that difference (a periodic load's own swing), or this tick's by 3 x that
        v = ff - fs
        var = self._f_var
        self._f_var = var + self._f_var_k * (v * v - var)
        st = 4.0 * math.sqrt(var)
        st = self._f_step if st < self._f_step else st
        if gated and (v > st or -v > st or f - fs > 3.0 * st or fs - f > 3.0 * st):
            self._f_hold = self._f_hold_n  # a step: followed at once, and for force_step_hold_s
        if self._f_hold > 0:
            self._f_hold -= 1
            self._f_ff = ff
        else:
            self._f_ff = fs + self._f_ff_k * (ff - fs)
        # the measurement: a slow part (followed at once on a step) plus what a line enhancer
        # predicts of the rest from its past (a periodic load's part; the noise is not predictable)
        m = self._f_meas_lp
        m = ff if self._f_hold > 0 else m + self._f_meas_k * (ff - m)
        self._f_meas_lp = m
        r = ff - m
        ale, buf = self._ale, self._ale_x
        r_hat = _ghat_update(ale.w, buf, r, ale.mu, ale.tau, True)[0]  # predict, then NLMS
        buf[1:] = buf[:-1]  # the delay line: r of this tick enters ALE_DELAY ticks from now
        self._ale_q.append(r)
        buf[0] = self._ale_q.pop(0)
        self.last_force_n = m + r_hat
        return y + w * dx

    def _sense(self, x: tuple, t: float) -> float:
        """:meth:`sense_um` of the network inputs ``x`` at thermocouple reading ``t``."""
        if t != t:  # no thermocouple reading: the first level
            t = (
                self._temps[0]
                if self.last_temperature_c != self.last_temperature_c
                else self.last_temperature_c
            )
        self.last_temperature_c = t
        i, j, a = self._table.bracket(t)
        y = self._sensors[i].step(x) + self._slopes[i] * (t - self._temps[i])
        if a != 0.0:
            yj = self._sensors[j].step(x) + self._slopes[j] * (t - self._temps[j])
            y += a * (yj - y)
        self._alpha = a
        self._bracket = (i, j)
        return y

    def _invalid(self, sample: Sample, x: tuple) -> str | None:
        """Why ``sample`` (whose network inputs are ``x``) cannot be used, or None."""
        bad = int(sample.flags) & _BAD_FLAGS_INT
        if bad:
            return f"sample flags {Flag(bad)!r}"
        for name, v in zip(self._fields, x):
            if not math.isfinite(v):
                return f"sample.{name} is {v!r}"
        return None

    def step(self, sample: Sample, t_s: float) -> float:
        """One tick: returns the drive-current command (A) for the next period."""
        self.ticks += 1
        x = self._inputs(sample)
        why = None
        if int(sample.flags) & _BAD_FLAGS_INT or not math.isfinite(sum(x)):  # (a finite sum
            why = self._invalid(sample, x)  # may still overflow: _invalid decides)
        if why is not None:
            self.bad_samples += 1
            if self.bad_samples >= self.p.max_bad_samples:
                raise SensorError(f"controller: {self.bad_samples} invalid samples in a row ({why})")
            i_hold = self._last_i
            if i_hold != i_hold:  # nothing commanded yet: what the amplifier gives
                i_hold = sample.current_a if math.isfinite(sample.current_a) else 0.0
                i_hold = min(max(i_hold, self._cmin), self._cmax)
            self.last_current_a = i_hold
            return i_hold
        self.bad_samples = 0
        y = self._sense(x, sample.temperature_c)
        if self._load_on:
            y = self._load_step(sample, y)
        if self._thermal is not None:
            self._update_offset(self.last_temperature_c)
            y += self._o
        self.last_sensed_um = y

        # trajectory time
        if self._traj is None:
            self._start(Hold(self._clamp_d(y)), t_s)
        if self._traj_t0 is None:
            self._traj_t0 = t_s
        tt = t_s - self._traj_t0
        traj = self._traj
        if self._fresh:
            self._fill_previews(tt)
        o = self._o
        smin, smax = self._smin + o, self._smax + o  # _clamp_d, inlined
        d = traj.value_um(tt)
        d_now = smin if d < smin else (smax if d > smax else d)
        d = traj.value_um(tt - self._delay_s)
        target = smin if d < smin else (smax if d > smax else d)
        e = target - y
        self.last_desired_um = d_now
        self.last_target_um = target
        self.last_error_um = e
        d_op = self._d_op
        mode = self.mode
        adapt_ok = not self.last_saturated

        if mode == "hybrid" or mode == "hybrid_feedback":
            # Ĝ update, C adaptation and C output in one kernel call (nlms.hybrid_step; the
            # trajectory, a pure function of time, is read first)
            d = traj.value_um(tt + self._preview_s)
            p = self.p
            if self._f_hold > 0:  # a load step's transient: neither Ĝ nor C is to learn it
                adapt_ok = False
            u_ff = d_op + hybrid_step(
                self.g_hat,
                self.c,
                y - d_op,
                p.adapt_g and adapt_ok,
                e,
                p.adapt_c and adapt_ok,
                (smin if d < smin else (smax if d > smax else d)) - d_op,
            )
            if self._fc_on:  # the load canceller: F̂'s fast part, its own FxNLMS on e
                fw = self._f_fast * self._load_w
                sl = self._f_slow
                # after a step its slow part follows (adapt_ok is off then: nothing is learnt)
                sl = fw if (sl != sl or self._f_hold > 0) else sl + self._f_hp_k * (fw - sl)
                self._f_slow = sl
                fc = self.fc
                lim = p.force_cancel_max_err_um
                fc.adapt(e, self.g_hat.taps_view, p.adapt_c and adapt_ok and -lim < e < lim)
                uf = fc.output(fw - sl)
                if not -p.force_cancel_limit_um <= uf <= p.force_cancel_limit_um:
                    fc.nlms.w.fill(0.0)
                    self.cancel_resets += 1
                    uf = 0.0
                self.last_force_cancel_um = uf
                u_ff += uf
            if mode == "hybrid_feedback":
                if adapt_ok:
                    integ = self._integ + self._ki_dt * e
                    lim = self.p.integral_limit_um
                    self._integ = lim if integ > lim else (-lim if integ < -lim else integ)
                u_ff += self.p.kp * e + self._integ
        else:
            u_ff = self._clamp_d(traj.value_um(tt + self._ff_preview_s))

        sat = False
        if u_ff < smin:
            u_ff, sat = smin, True
        elif u_ff > smax:
            u_ff, sat = smax, True
        self.last_ff_um = u_ff

        # H⁻¹ of every level (memory kept consistent), blended in temperature, in one kernel call;
        # its input in the tared coordinate, plus the load's yield through the calibrated compliance
        inv_in = (u_ff if mode != "open_loop" else self._clamp_d(y)) - o
        if self._load_on and mode != "open_loop":
            f_use = self._f_ff * self._load_w  # below the gate, noise more than load
            if self.p.force_in_loop:
                f_use = self._dynamometer_n(sample, y - o, f_use)
            self.last_force_used_n = f_use
            i_prev = self._last_i if self._last_i == self._last_i else sample.current_a
            lm = self._loads[self._bracket[0]]
            inv_in += lm.compliance(i_prev if i_prev == i_prev else 0.0) * f_use
        bi, bj = self._bracket
        i_cmd = pi_step_levels(
            inv_in,
            self.last_temperature_c,
            self._inv_z,
            self._inv_packed,
            self._inv_cov,
            self._inv_out,
            bi,
            bj,
            self._alpha,
        )
        if mode == "open_loop":
            if self.p.manual_current_a is not None:
                i_cmd = self.p.manual_current_a
            else:
                a0, b0 = self.models.open_loop
                i_cmd = (u_ff - o - a0) / b0

        # current and slew limits
        if i_cmd < self._cmin:
            i_cmd, sat = self._cmin, True
        elif i_cmd > self._cmax:
            i_cmd, sat = self._cmax, True
        last = self._last_i
        if last != last:  # first tick: slew from what the amplifier gives now
            last = sample.current_a
        if last == last:
            dmax = self._dslew
            if i_cmd > last + dmax:
                i_cmd, sat = last + dmax, True
            elif i_cmd < last - dmax:
                i_cmd, sat = last - dmax, True
        self.last_saturated = sat
        self._last_i = i_cmd
        self.last_current_a = i_cmd
        if mode == "hybrid" or mode == "hybrid_feedback":
            self.g_hat.push(u_ff - d_op)
        else:
            # keep Ĝ's regressor meaningful for a later switch to a hybrid mode
            self.g_hat.push(u_ff - d_op)
            self.c.output(self._clamp_d(traj.value_um(tt + self._preview_s)) - d_op)
        return i_cmd
