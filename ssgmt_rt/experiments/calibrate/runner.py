"""Running the calibration on a rig: waveforms through the loop, the tare, one temperature's
experiments and fits (:func:`calibrate_level`), and every temperature (:func:`run_calibration`).

The experiments drive any rig through the driver interface with the daemon's loop (a SimClock when
the rig says it is simulated, a RealClock otherwise). Changing the ambient temperature is an
optional *chamber* hook (:func:`sim_chamber` for the simulated rig); on a real rig a person sets the
chamber, one temperature is calibrated per run and the files are merged.
"""

from __future__ import annotations

import datetime as _dt
import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np
from scipy.ndimage import uniform_filter1d

from drivers.interface import Rig, Sample
from ssgmt_rt import __version__
from ssgmt_rt.config import ConfigError, to_mapping
from ssgmt_rt.control.hysteresis import PIModel, fit_pi
from ssgmt_rt.control.params import ControlModels, LevelModels
from ssgmt_rt.control.rest import Tare, zero_line
from ssgmt_rt.control.waveforms import band_limited_noise, quasi_static_waveform, ramp_to, static_waveform
from ssgmt_rt.experiments.calibrate import fits
from ssgmt_rt.experiments.calibrate.config import CalibrationConfig, QuasiStaticCfg, RestCfg
from ssgmt_rt.experiments.calibrate.record import SAMPLE_FIELDS, LevelRecords, Record, check_record
from ssgmt_rt.experiments.calibrate_load import maybe_calibrate_load
from ssgmt_rt.runtime.loop import Loop, RealClock, SimClock

Progress = Callable[[str, float], None]
Chamber = Callable[[float], None]


# ------------------------------------------------------------------------------------------------
# Running a waveform through the loop
# ------------------------------------------------------------------------------------------------


def _clock_for(rig: Rig):
    return SimClock() if rig.capabilities().simulated else RealClock()


def run_waveform(
    rig: Rig,
    command_a,
    *,
    period_s: float,
    progress: Progress | None = None,
    label: str = "",
    clock=None,
    ref_zero_um: float = 0.0,
    probes: Mapping[str, Callable[[], float]] | None = None,
) -> Record:
    """Play ``command_a`` (one value per tick) through ``rig`` with the loop; record every sample.

    ``ref_zero_um`` is subtracted from the reference reading (the level's tare: the record's
    ``ref_displacement_m`` is then in the tared coordinate). ``probes`` are extra values read after
    each sample (name → callable), recorded as columns of the same name (e.g. a simulated rig's
    true displacement, for scoring).

    The rig must be open with its output enabled. A rig fault (RigError) during the run stops the
    experiment with a RuntimeError naming it.
    """
    cmd = np.asarray(command_a, dtype=float)
    if cmd.ndim != 1 or cmd.size == 0:
        raise ValueError("command waveform must be a non-empty 1-D array")
    if not np.all(np.isfinite(cmd)):
        raise ValueError("command waveform must be finite")
    lim = rig.capabilities().current_limit_a
    if np.max(np.abs(cmd)) > lim:
        raise ConfigError(
            "calibration",
            f"{label}: waveform needs {np.max(np.abs(cmd)):.3f} A, above the rig's current limit {lim:g} A",
        )
    n = cmd.size
    data = {k: np.full(n, np.nan) for k in SAMPLE_FIELDS}
    flags = np.zeros(n, dtype=np.int64)
    cols = [(data[k], k) for k in SAMPLE_FIELDS]
    probe_cols = []
    for name, fn in (probes or {}).items():
        if name in data:
            raise ValueError(f"probe name {name!r} clashes with a sample field")
        data[name] = np.full(n, np.nan)
        probe_cols.append((data[name], fn))
    faults: list[str] = []
    step = max(1, n // 10)
    cmd_list = cmd.tolist()
    state = {"k": 0}

    def tick(sample: Sample, t_s: float) -> float:
        k = state["k"]
        state["k"] = k + 1
        return cmd_list[k]

    def observe(k_loop, t_s, sample, u, late, compute):
        k = state["k"] - 1
        for arr, name in cols:
            arr[k] = getattr(sample, name)
        for arr, fn in probe_cols:
            arr[k] = fn()
        flags[k] = int(sample.flags)
        if progress is not None and k % step == step - 1:
            progress(label, (k + 1) / n)

    loop = Loop(
        rig,
        tick,
        clock if clock is not None else _clock_for(rig),
        period_s,
        on_fault=faults.append,
        observer=observe,
    )
    loop.run(n)
    if faults:
        raise RuntimeError(f"{label}: rig fault during the experiment: {faults[0]}")
    if ref_zero_um:
        data["ref_displacement_m"] -= ref_zero_um * 1e-6
    return Record(period_s, cmd, data, flags)


def rest_and_zero(
    rig: Rig,
    rest: RestCfg,
    period_s: float,
    *,
    start_a: float = 0.0,
    end_a: float = 0.0,
    probes: Mapping[str, Callable[[], float]] | None = None,
    label: str = "rest",
) -> Tare:
    """Bring the rod to the rest state and take the reference reading there as the zero.

    From ``start_a`` (the present command), ramp to ``rest.top_a``, hold, ramp down to
    ``rest.current_a`` (the descending branch after a major excursion: the same state whatever the
    magnetic history), hold ``settle_s``, average the reference (and each of ``probes``, e.g. a
    simulated rig's true displacement) over ``average_s``, then ramp to ``end_a``.
    The calibration calls it at each temperature with the chamber settled; ``ssgmt simulate`` calls
    it before scoring, so that both use the same coordinate. The rig must be open, output enabled.
    """
    per = period_s

    def n_of(sec: float) -> int:
        return max(1, int(round(sec / per)))

    cond = np.concatenate(
        (
            np.linspace(start_a, rest.top_a, max(2, n_of(rest.ramp_s))),
            np.full(n_of(rest.hold_top_s) if rest.hold_top_s > 0 else 0, rest.top_a),
            np.linspace(rest.top_a, rest.current_a, max(2, n_of(rest.ramp_s))),
            np.full(n_of(rest.settle_s) if rest.settle_s > 0 else 0, rest.current_a),
        )
    )
    run_waveform(rig, cond, period_s=per, label=f"{label}: conditioning cycle")
    rec = run_waveform(
        rig,
        np.full(n_of(rest.average_s), rest.current_a),
        period_s=per,
        label=f"{label}: zero",
        probes=probes,
    )
    run_waveform(
        rig,
        np.linspace(rest.current_a, end_a, max(2, n_of(0.5 * rest.ramp_s))),
        period_s=per,
        label=f"{label} ramp",
    )
    ref = rec.ref_um
    good = np.isfinite(ref)
    zero = float(np.mean(ref[good])) if good.any() else math.nan
    std = float(np.std(ref[good])) if good.any() else math.nan
    temp = rec.temperature_c
    t_mean = float(np.mean(temp[np.isfinite(temp)])) if np.isfinite(temp).any() else math.nan
    return Tare(zero, std, t_mean, rest, {k: float(np.nanmean(rec.data[k])) for k in (probes or {})})


def sim_chamber(rig: Rig) -> Chamber | None:
    """A chamber hook for a rig with ``set_ambient_c`` (and optionally ``settle_thermal``), else None.

    The hook sets the ambient and, where the rig can, jumps the rod's thermal state to equilibrium
    with it (``settle_thermal``: the minutes a real chamber takes, in no time). It is called with the
    coil at rest (0 A), as a person would start a calibration after the chamber has settled.
    """
    set_ambient = getattr(rig, "set_ambient_c", None)
    if set_ambient is None:
        return None
    settle = getattr(rig, "settle_thermal", None)

    def chamber(temperature_c: float) -> None:
        set_ambient(float(temperature_c))
        if settle is not None:
            settle()

    return chamber


def while_holding(rig: Rig, period_s: float, current_a: float, fn: Callable[[], Any]) -> Any:
    """Run ``fn()`` (a fit) while the loop keeps commanding ``current_a``, and return its result.

    On a real rig time runs by itself: seconds of fitting without commands would trip the
    amplifier's watchdog and let the magnetic state wander, so the loop holds the output in this
    thread while ``fn`` runs in another. A simulated rig's time stands still between reads: ``fn``
    simply runs.
    """
    if rig.capabilities().simulated:
        return fn()
    box: dict[str, Any] = {}
    done = threading.Event()

    def work() -> None:
        try:
            box["value"] = fn()
        except BaseException as exc:  # re-raised in the caller's thread
            box["error"] = exc
        finally:
            done.set()

    worker = threading.Thread(target=work, name="calibrate-fit", daemon=True)
    worker.start()
    faults: list[str] = []
    Loop(rig, lambda sample, t_s: current_a, RealClock(), period_s, on_fault=faults.append).run(
        None, stop_event=done
    )
    worker.join()
    if "error" in box:
        raise box["error"]
    if faults:
        raise RuntimeError(f"rig fault while holding {current_a:g} A during a fit: {faults[0]}")
    return box["value"]


def _settle(rig: Rig, current_a: float, cfg: CalibrationConfig, label: str) -> None:
    """Hold ``current_a`` for ``settle_s`` (magnetic and mechanical transients die out)."""
    n = max(2, int(round(cfg.settle_s / cfg.period_s)))
    run_waveform(rig, np.full(n, current_a), period_s=cfg.period_s, label=f"{label} settle")


def probe_current_for(
    rig: Rig, q: QuasiStaticCfg, period_s: float, tag: str, ref_zero_um: float = 0.0
) -> float:
    """Ramp up from ``current_min_a`` at ``probe_rate_a_per_s`` until the reference (less
    ``ref_zero_um``) reads ``displacement_max_um``, or ``current_max_a``, or the amplifier's current
    stops following the command (its voltage compliance); returns that current, then ramps back."""
    lo, cap = q.current_min_a, q.current_max_a
    run_waveform(rig, ramp_to(0.0, lo, period_s), period_s=period_s, label=f"{tag} ramp")
    n = max(2, int(round((cap - lo) / q.probe_rate_a_per_s / period_s)))
    ramp = np.linspace(lo, cap, n)
    rec = run_waveform(
        rig, ramp, period_s=period_s, label=f"{tag}: probing the current range", ref_zero_um=ref_zero_um
    )
    ref = rec.ref_um
    hit = np.flatnonzero(np.isfinite(ref) & (ref >= q.displacement_max_um))
    hi = float(rec.applied_a()[hit[0]]) if hit.size else cap
    # where the monitor departs from the command by more than 1 % (+10 mA), the amplifier is at its
    # compliance: a model fitted against the command would be wrong there; stay 0.05 A below
    meas, app = rec.data["current_a"], rec.applied_a()
    lag = np.flatnonzero(np.isfinite(meas) & (np.abs(meas - app) > 0.01 + 0.01 * np.abs(app)))
    lag = lag[lag > 1]
    if lag.size:
        hi = min(hi, float(app[lag[0]]) - 0.05)
    back = np.flatnonzero(ramp >= hi)
    top = ramp[back[0]] if back.size else ramp[-1]
    run_waveform(rig, ramp_to(float(top), lo, period_s, 1.0), period_s=period_s, label=f"{tag} ramp")
    # the probe stopped at the first crossing; the descending branch lies higher, so this is enough
    return min(hi, cap)


# ------------------------------------------------------------------------------------------------
# One temperature: the experiments
# ------------------------------------------------------------------------------------------------


@dataclass
class LevelResult:
    level: LevelModels
    g_sensed: np.ndarray
    g_ref: np.ndarray
    delay_ticks: float
    sensor_scores: dict
    records: dict


class _LevelExperiments:
    """Plays one temperature's experiments in order, each record in the start tare's coordinate;
    ``last_a`` is the command the previous one ended on (the next one ramps from there)."""

    def __init__(self, rig: Rig, cfg: CalibrationConfig, tag: str, zero_um: float, progress: Progress | None):
        self.rig, self.cfg, self.tag, self.zero_um, self.progress = rig, cfg, tag, zero_um, progress
        self.period_s = cfg.period_s
        self.last_a = 0.0

    def play(self, command_a: np.ndarray, label: str, what: str, *, show: bool = True) -> Record:
        """Ramp from the last command to this one's start, play it, check the record."""
        per = self.period_s
        run_waveform(
            self.rig, ramp_to(self.last_a, command_a[0], per), period_s=per, label=f"{self.tag} ramp"
        )
        rec = run_waveform(
            self.rig,
            command_a,
            period_s=per,
            progress=self.progress if show else None,
            label=f"{self.tag}: {label}",
            ref_zero_um=self.zero_um,
        )
        check_record(rec, what)
        self.last_a = command_a[-1]
        return rec

    def quasi_static(self, fit: dict) -> tuple[Record, float]:
        """Quasi-static sweeps and minor loops over the working range (after a probe for the top of
        the range, if asked); returns the record and that top."""
        sweep_cfg, per = self.cfg.quasi_static, self.period_s
        current_max_a = sweep_cfg.current_max_a
        if sweep_cfg.displacement_max_um is not None:
            current_max_a = probe_current_for(self.rig, sweep_cfg, per, self.tag, ref_zero_um=self.zero_um)
            fit["probe_current_max_a"] = current_max_a
        wave = quasi_static_waveform(sweep_cfg, per, current_max_a)
        mid = 0.5 * (sweep_cfg.current_min_a + current_max_a)
        _settle(self.rig, mid, self.cfg, self.tag)
        self.last_a = mid
        return self.play(wave, "quasi-static sweeps", "quasi-static sweeps"), current_max_a

    def provisional_inverse(self, sweeps: Record, temperature_cov: np.ndarray | None) -> PIModel:
        """The H⁻¹ that drives the random-demand experiments (refitted on the tared records later)."""
        cfg = self.cfg
        return while_holding(
            self.rig,
            self.period_s,
            float(self.last_a),
            lambda: fit_pi(
                sweeps.ref_um,
                sweeps.applied_a(),
                m=cfg.pi_m,
                order=cfg.pi_order,
                input_unit="um",
                output_unit="a",
                cov=temperature_cov,
            ),
        ).model

    def static(self) -> Record:
        """The paper's static hysteresis experiment (0.1 Hz sine between two currents)."""
        return self.play(
            static_waveform(self.cfg.static, self.period_s), "static hysteresis 0.1 Hz", "static hysteresis"
        )

    def frequency_response(
        self,
        inverse: PIModel,
        inverse_state,
        temperature_c: float,
        temperature_cov: np.ndarray | None,
        current_max_a: float,
        rng: np.random.Generator,
    ) -> tuple[Record, Record, Any]:
        """Random demand through H⁻¹ around the operating point, in the paper's band then in the
        tracking band; returns both records and H⁻¹'s memory after them."""
        fr_cfg, sweep_cfg, per = self.cfg.frequency_response, self.cfg.quasi_static, self.period_s
        lim = self.rig.capabilities().current_limit_a
        runs = []
        for f_hi, dur in (
            (fr_cfg.band_max_hz, fr_cfg.duration_s),
            (fr_cfg.sensing_band_max_hz, fr_cfg.sensing_duration_s),
        ):
            n = int(round(dur / per))
            demand = fr_cfg.operating_um + band_limited_noise(
                n, per, fr_cfg.band_min_hz, f_hi, fr_cfg.rms_um, rng
            )
            current, inverse_state = inverse.evaluate(
                demand, z0=inverse_state, cov=None if temperature_cov is None else np.full(n, temperature_c)
            )
            current = np.clip(
                current, max(sweep_cfg.current_min_a - 0.2, -lim), min(current_max_a + 0.2, lim)
            )
            rec = self.play(current, f"frequency response 0.1-{f_hi:g} Hz", "frequency response")
            rec.data["demand_um"] = demand
            runs.append(rec)
        return runs[0], runs[1], inverse_state

    def validation(self, centre_a: float) -> list[tuple[float, int, Record]]:
        """Current sines around ``centre_a`` at each validation frequency (lead-in ramp included)."""
        val_cfg, per = self.cfg.validation, self.period_s
        runs = []
        for fv in val_cfg.frequencies_hz:
            dur = max(val_cfg.periods / fv, val_cfg.min_duration_s)
            t = np.arange(int(round(dur / per))) * per
            sine = centre_a + val_cfg.amplitude_a * np.sin(2 * np.pi * fv * t)
            lead = ramp_to(self.last_a, sine[0], per)
            rec = run_waveform(
                self.rig,
                np.concatenate((lead, sine)),
                period_s=per,
                progress=None,
                label=f"{self.tag}: validation {fv:g} Hz",
                ref_zero_um=self.zero_um,
            )
            check_record(rec, f"validation {fv:g} Hz")
            self.last_a = sine[-1]
            runs.append((fv, lead.size, rec))
            if self.progress is not None:
                self.progress(f"{self.tag}: validation", 1.0)
        return runs


def _run_experiments(
    rig: Rig, cfg: CalibrationConfig, tag: str, zero_um: float, fit: dict, progress: Progress | None
) -> LevelRecords:
    """The four experiments, the random-demand ones through a provisional H⁻¹ fitted on the sweeps."""
    exp = _LevelExperiments(rig, cfg, tag, zero_um, progress)
    sweeps, current_max_a = exp.quasi_static(fit)
    temp = sweeps.temperature_c
    temperature_cov = temp if np.ptp(temp) >= cfg.min_temperature_span_c else None
    inverse = exp.provisional_inverse(sweeps, temperature_cov)
    static = exp.static()
    # H⁻¹'s memory: replay the displacement history since the quasi-static record began
    _, inverse_state = inverse.evaluate(np.concatenate((sweeps.ref_um, static.ref_um)))
    wide, tracking, inverse_state = exp.frequency_response(
        inverse,
        inverse_state,
        float(np.nanmean(temp)),
        temperature_cov,
        current_max_a,
        np.random.default_rng(cfg.seed),
    )
    amp = cfg.validation.amplitude_a
    centre_a = float(
        np.clip(
            inverse.evaluate(np.array([cfg.frequency_response.operating_um]), z0=inverse_state)[0][0],
            cfg.quasi_static.current_min_a + amp,
            current_max_a - amp,
        )
    )
    validation = exp.validation(centre_a)
    return LevelRecords(
        sweeps, static, wide, tracking, validation, temperature_cov, current_max_a, float(exp.last_a)
    )


# ------------------------------------------------------------------------------------------------
# One temperature: tares and fits
# ------------------------------------------------------------------------------------------------


def _tare_at_start(rig: Rig, cfg: CalibrationConfig, tag: str, progress: Progress | None) -> Tare:
    tare = rest_and_zero(rig, cfg.rest, cfg.period_s, label=f"{tag}: rest")
    if not math.isfinite(tare.ref_zero_um):
        raise RuntimeError(
            f"{tag}: the reference sensor gave no reading at the rest state "
            f"({cfg.rest.current_a:g} A after {cfg.rest.top_a:g} A): cannot tare"
        )
    if progress is not None:
        progress(f"{tag}: tare (zero {tare.ref_zero_um:.3f} µm)", 1.0)
    return tare


def _retare(
    recs: LevelRecords, start: Tare, end: Tare, cfg: CalibrationConfig, tag: str, progress: Progress | None
) -> dict:
    """Every record into the final coordinate, zero(T) = z0 + slope (T − T0) from the two tares;
    returns the level's ``fit["tare"]``."""
    drift_um = end.ref_zero_um - start.ref_zero_um
    slope, t0 = zero_line(0.0, start.temperature_c, drift_um, end.temperature_c, cfg.rest.min_span_c)
    if slope != 0.0:
        for r in recs.by_name().values():
            shift_um = slope * (_smoothed(r.temperature_c, cfg.period_s) - t0)
            r.data["ref_displacement_m"] = r.data["ref_displacement_m"] - shift_um * 1e-6
            if "demand_um" in r.data:  # the same current is the final H⁻¹ of demand − shift
                r.data["demand_um"] = r.data["demand_um"] - shift_um
    if progress is not None:
        progress(f"{tag}: tare at the end (drift {drift_um:+.3f} µm, {slope:+.3f} µm/°C)", 1.0)
    return {
        **start.to_dict(),
        "end": end.to_dict(),
        "drift_um": drift_um,
        "zero_slope_um_per_c": slope,
        "coordinate": "µm above the rest position at the rod's present temperature: reference "
        "− (ref_zero_um + zero_slope_um_per_c · (T − temperature_c))",
    }


def _fit_level(
    rig: Rig,
    cfg: CalibrationConfig,
    recs: LevelRecords,
    fit: dict,
    ambient_c: float | None,
    sensor_inputs: tuple[str, ...] | None,
) -> tuple[LevelModels, fits.CompensatorFit, fits.DynamicsFit]:
    """Every fit of the level on the tared records (on a real rig while the loop holds 0 A)."""
    per = cfg.period_s
    comp = while_holding(rig, per, 0.0, lambda: fits.fit_compensator_and_sensor(recs, cfg, sensor_inputs))
    fit["compensator_forward"] = fits.fit_summary(comp.forward)
    fit["compensator_inverse"] = fits.fit_summary(comp.inverse)
    fit["sensor"] = {
        "inputs": list(comp.sensor_inputs),
        "centres": comp.sensor.n_centres,
        "sigma": comp.sensor.sigma,
        "loo_rmse_um": comp.sensor_loo_rmse_um,
        "temp_slope_um_per_c": comp.sensor_slope_um_per_c,
        "subset_loo_rmse_um": comp.subset_scores,
    }
    static_fwd, static_inv = while_holding(rig, per, 0.0, lambda: fits.fit_static_models(recs.static, cfg))
    fit["static_forward"] = fits.fit_summary(static_fwd)
    fit["static_inverse"] = fits.fit_summary(static_inv)
    dyn = while_holding(rig, per, 0.0, lambda: fits.fit_dynamics(recs, comp, cfg))
    fit["frequency_response"] = fits.frequency_response_summary(recs, dyn, cfg)
    fit["dynamic_model"] = fits.validate_dynamic_model(recs, comp, dyn, per)
    temp = recs.quasi_static.temperature_c
    fit["temperature_c_mean"] = float(np.nanmean(temp))
    fit["temperature_c_span"] = [float(np.nanmin(temp)), float(np.nanmax(temp))]
    return fits.level_models(comp, float(np.nanmean(temp)), ambient_c, fit), comp, dyn


def calibrate_level(
    rig: Rig,
    cfg: CalibrationConfig,
    *,
    ambient_c: float | None = None,
    sensor_inputs: tuple[str, ...] | None = None,
    progress: Progress | None = None,
    keep_records: bool = False,
) -> LevelResult:
    """Tare, run the four experiments at the present temperature, tare again, and fit that level's
    models, all in the tared coordinate (the coil is expected at 0 A on entry, and left there).

    0. the tare (:func:`rest_and_zero`): a conditioning cycle up to ``rest.top_a`` and down to
       ``rest.current_a`` puts the rod on the descending branch after a major excursion, a state
       the same whatever the magnetic history; the reference averaged there is the level's zero;
    1. quasi-static sweeps and minor loops (laser as truth): the compensator's H and H⁻¹, with the
       rod temperature as a linear covariate, and the self-sensing GRNN with a temperature slope;
    2. the paper's static hysteresis experiment: a 0.1 Hz sine between 0.4 and 2 A, PI fits;
    3. frequency response: a random demand through H⁻¹ (0.1–100 Hz, then the tracking band), FIRs
       from the demand to the sensed and to the laser displacement, and the sensing delay;
    4. validation of the Hammerstein model (forward H then the laser FIR) on current sines.

    The coordinate is the tool's extension above its rest position at the rod's present
    temperature. The rod warms during the experiments (i²R) and its rest position moves with it
    (thermal expansion, which the self-sensing cannot see): the tare is repeated at the end, and
    every sample is tared with the zero interpolated linearly at its (smoothed thermocouple)
    temperature (:func:`ssgmt_rt.control.rest.zero_line`). The experiments run first, the
    random-demand ones through a provisional H⁻¹ tared at the start only; the fits run last."""
    tag = f"{ambient_c:g} °C" if ambient_c is not None else "present temperature"
    fit: dict[str, Any] = {}
    start = _tare_at_start(rig, cfg, tag, progress)
    recs = _run_experiments(rig, cfg, tag, start.ref_zero_um, fit, progress)
    end = rest_and_zero(
        rig, cfg.rest, cfg.period_s, start_a=recs.end_a, end_a=0.0, label=f"{tag}: rest (end)"
    )
    fit["tare"] = _retare(recs, start, end, cfg, tag, progress)
    level, comp, dyn = _fit_level(rig, cfg, recs, fit, ambient_c, sensor_inputs)
    return LevelResult(
        level,
        dyn.fir_sensed.weights,
        dyn.fir_ref.weights,
        dyn.delay_ticks,
        comp.subset_scores,
        recs.by_name() if keep_records else {},
    )


def _smoothed(temp_c: np.ndarray, period_s: float, window_s: float = 3.0) -> np.ndarray:
    """A thermocouple record smoothed over ``window_s`` (its 0.1 °C steps would otherwise step the
    tared reference); NaN-free records only (see check_record)."""
    n = int(round(window_s / period_s))
    if n < 2 or temp_c.size < 2:
        return temp_c
    return uniform_filter1d(np.asarray(temp_c, dtype=float), size=min(n, temp_c.size), mode="nearest")


# ------------------------------------------------------------------------------------------------
# All temperatures
# ------------------------------------------------------------------------------------------------


def run_calibration(
    rig: Rig,
    cfg: CalibrationConfig,
    *,
    chamber: Chamber | None = None,
    progress: Progress | None = None,
    rig_name: str = "",
    keep_records: bool = False,
) -> tuple[ControlModels, list[LevelResult]]:
    """Open the rig, calibrate at each of ``cfg.temperatures_c`` and return the parameter set.

    With more than one temperature a ``chamber`` hook is required (see :func:`sim_chamber`).
    The rig is made safe and closed at the end, also on failure.
    """
    temps = list(cfg.temperatures_c)
    if len(temps) > 1 and chamber is None:
        raise ConfigError(
            "calibration.temperatures_c",
            f"{len(temps)} temperatures need a temperature chamber this rig cannot set: "
            "calibrate one temperature per run (--temperatures T) and merge the files (--merge)",
        )
    t_wall = time.perf_counter()
    caps = rig.open(cfg.period_s)
    results: list[LevelResult] = []
    inputs = tuple(cfg.sensor_inputs) if cfg.sensor_inputs is not None else None
    try:
        rig.enable_output(True)
        for temp in temps:
            if chamber is not None:
                # coil at rest, then the chamber (the rod settles to the new ambient)
                run_waveform(
                    rig, np.zeros(max(2, int(round(0.2 / cfg.period_s)))), period_s=cfg.period_s, label="rest"
                )
                chamber(temp)
            res = calibrate_level(
                rig,
                cfg,
                ambient_c=temp if chamber is not None else None,
                sensor_inputs=inputs,
                progress=progress,
                keep_records=keep_records,
            )
            inputs = res.level.sensor.input_names
            res = maybe_calibrate_load(rig, cfg, res, progress)  # the load experiment, if enabled
            results.append(res)
    finally:
        rig.safe()
        rig.close()
    first = min(results, key=lambda r: r.level.temperature_c)
    a, b = fits.open_loop_line(first.level)
    # the union of the levels' ranges (at a given temperature the current limits bound the motion)
    d_lo = min(r.level.inverse.in_lo for r in results)
    d_hi = max(r.level.inverse.in_lo + r.level.inverse.in_span for r in results)
    provenance = {
        "rig": rig_name or caps.name,
        "simulated": caps.simulated,
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "software": str(__version__),
        "temperatures_c": [r.level.temperature_c for r in results],
        "ambient_c": [r.level.ambient_c for r in results],
        "experiments": to_mapping(cfg),
        "wall_s": round(time.perf_counter() - t_wall, 1),
        "fit": {f"{r.level.temperature_c:.1f}": r.level.fit for r in results},
        "rig_extras": {k: v for k, v in caps.extras.items() if isinstance(v, (int, float, str, bool))},
    }
    models = ControlModels(
        levels=tuple(r.level for r in results),
        g_fir=first.g_sensed,
        period_s=cfg.period_s,
        sensing_delay_ticks=float(np.mean([r.delay_ticks for r in results])),
        g_fir_ref=first.g_ref,
        open_loop=(a, b),
        current_range_a=(
            min(r.level.forward.in_lo for r in results),
            max(r.level.forward.in_lo + r.level.forward.in_span for r in results),
        ),
        displacement_range_um=(d_lo, d_hi),
        provenance=provenance,
    )
    return models, results
