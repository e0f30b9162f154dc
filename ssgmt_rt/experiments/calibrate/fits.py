"""The calibration's fits on one temperature's records, and the summary of a parameter set.

The compensator's H and H⁻¹ and the static hysteresis models (PI fits), the self-sensing GRNN with a
temperature slope (inputs chosen by leave-one-out error), the FIRs and the sensing delay, the
dynamic model's validation. No rig here: the runner calls these while the loop holds the coil.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from ssgmt_rt.config import to_mapping
from ssgmt_rt.control.grnn import GRNN, _sq_dists, loo_rmse, select_sigma
from ssgmt_rt.control.hysteresis import fit_pi, rrms_pct
from ssgmt_rt.control.nlms import fir_group_delay_ticks, fir_response, fit_fir, fractional_delay
from ssgmt_rt.control.params import ControlModels, LevelModels
from ssgmt_rt.experiments.calibrate.config import CalibrationConfig, tare_rest_cfg
from ssgmt_rt.experiments.calibrate.record import LevelRecords, Record

SENSOR_CANDIDATES = (("r",), ("r", "theta"), ("r", "current"), ("r", "theta", "current"))


# ------------------------------------------------------------------------------------------------
# Errors and leave-one-out
# ------------------------------------------------------------------------------------------------


def rrms_and_pp(ref, est) -> dict:
    """RRMS, RMS error relative to the peak-to-peak, RMS and largest error of ``est`` against ``ref``."""
    ref = np.asarray(ref, dtype=float)
    e = ref - np.asarray(est, dtype=float)
    rms = float(np.sqrt(np.mean(e * e)))
    return {
        "rrms_pct": rrms_pct(ref, est),
        "nrmse_pp_pct": float(100 * rms / (ref.max() - ref.min())),
        "rms": rms,
        "max_abs": float(np.max(np.abs(e))),
    }


def fit_summary(f) -> dict:
    """The error figures of a PI fit (JSON-ready)."""
    return {
        "rrms_pct": f.rrms_pct,
        "nrmse_pp_pct": f.nrmse_pp_pct,
        "rms": f.rms,
        "max_abs": f.max_abs,
        "n_samples": f.n_samples,
    }


def _loo_predictions(s: np.ndarray, targets: np.ndarray, sigma: float) -> np.ndarray:
    """Leave-one-out kernel-smoother predictions of each column of ``targets`` (N, k)."""
    d2 = _sq_dists(s)
    logit = d2 * (-0.5 / (sigma * sigma))
    np.fill_diagonal(logit, -np.inf)
    logit -= logit.max(axis=1, keepdims=True)
    np.maximum(logit, -600.0, out=logit)
    w = np.exp(logit)
    return (w @ targets) / w.sum(axis=1, keepdims=True)


def _thin(n: int, max_n: int, rng: np.random.Generator) -> np.ndarray:
    if n <= max_n:
        return np.arange(n)
    edges = np.linspace(0, n, max_n + 1)
    return np.minimum((edges[:-1] + rng.random(max_n) * np.diff(edges)).astype(int), n - 1)


# ------------------------------------------------------------------------------------------------
# The self-sensing GRNN
# ------------------------------------------------------------------------------------------------


def fit_sensor(
    features: np.ndarray,
    ref_um: np.ndarray,
    temp_c: np.ndarray,
    names,
    max_centres: int,
    seed: int = 0,
    min_span_c: float = 1.0,
):
    """GRNN with a local temperature slope: ŷ = GRNN(x) + β (T − T̄).

    β by Robinson's double residual: the LOO kernel smoothers of y and T given x leave residuals
    whose regression gives β (0 if the temperature spans less than ``min_span_c``).
    Returns (net, β, T̄, loo_rmse).
    """
    rng = np.random.default_rng(seed)
    good = np.all(np.isfinite(features), axis=1) & np.isfinite(ref_um) & np.isfinite(temp_c)
    x, y, t = features[good], ref_um[good], temp_c[good]
    idx = _thin(y.size, max_centres, rng)
    x, y, t = x[idx], y[idx], t[idx]
    t_mean = float(t.mean())
    mean, std = x.mean(axis=0), x.std(axis=0)
    std = np.where(std > 0, std, 1.0)
    s = (x - mean) / std
    search = select_sigma(s, y)
    beta = 0.0
    if np.ptp(t) >= min_span_c:
        pred = _loo_predictions(s, np.column_stack((y, t)), search.sigma)
        ry, rt = y - pred[:, 0], t - pred[:, 1]
        den = float(np.dot(rt, rt))
        if den > 1e-9 * t.size:
            beta = float(np.dot(rt, ry) / den)
    y_adj = y - beta * (t - t_mean)
    net = GRNN(x, y_adj, search.sigma, mean=mean, std=std, input_names=tuple(names))
    loo = loo_rmse(_sq_dists(s), y_adj, search.sigma) if beta != 0.0 else search.loo_rmse
    return net, beta, t_mean, float(loo)


def choose_sensor_inputs(rec: Record, max_centres: int, seed: int = 0) -> tuple[tuple[str, ...], dict]:
    """Compare input subsets by their LOO error on ``rec``; keep the smallest within 10 % of the best.

    R alone cannot tell every hysteresis state apart (e.g. where R turns over at low field); θ and
    the drive current add the branch information. The comparison is on the laser truth.
    """
    scores = {}
    ref = rec.ref_um
    for names in SENSOR_CANDIDATES:
        feats = rec.features(names)
        good = np.all(np.isfinite(feats), axis=1) & np.isfinite(ref)
        if good.sum() < 50:
            continue
        _, _, _, loo = fit_sensor(
            feats, ref, rec.temperature_c, names, min(max_centres, 800), seed, min_span_c=np.inf
        )
        scores[names] = loo
    if not scores:
        raise RuntimeError("self-sensing calibration: no usable lock-in samples (all NaN)")
    best = min(scores.values())
    chosen = min((n for n, v in scores.items() if v <= 1.1 * best), key=len)
    return chosen, {"+".join(k): v for k, v in scores.items()}


# ------------------------------------------------------------------------------------------------
# One temperature's models
# ------------------------------------------------------------------------------------------------


class CompensatorFit(NamedTuple):
    forward: Any  # PIFit of H (current → µm)
    inverse: Any  # PIFit of H⁻¹ (µm → current)
    sensor_inputs: tuple[str, ...]
    subset_scores: dict  # LOO error per input subset (empty when the inputs were given)
    sensor: GRNN
    sensor_slope_um_per_c: float
    sensor_temperature_c: float  # the GRNN's temperature reference (its data's mean)
    sensor_loo_rmse_um: float


def fit_compensator_and_sensor(
    recs: LevelRecords, cfg: CalibrationConfig, sensor_inputs: tuple[str, ...] | None
) -> CompensatorFit:
    """H and H⁻¹ on the quasi-static sweeps, and the self-sensing GRNN on the same record (its inputs
    ``sensor_inputs``, else the configured ones, else chosen by leave-one-out error)."""
    rec, cov = recs.quasi_static, recs.temperature_cov
    i_app, y_ref = rec.applied_a(), rec.ref_um
    n_levels = max(1, min(2, len(cfg.temperatures_c)))
    max_centres = max(50, cfg.max_centres // n_levels)
    fwd = fit_pi(i_app, y_ref, m=cfg.pi_m, order=cfg.pi_order, input_unit="a", output_unit="um", cov=cov)
    inv = fit_pi(y_ref, i_app, m=cfg.pi_m, order=cfg.pi_order, input_unit="um", output_unit="a", cov=cov)
    names, scores = sensor_inputs, {}
    if names is None:
        if cfg.sensor_inputs is not None:
            names = tuple(cfg.sensor_inputs)
        else:
            names, scores = choose_sensor_inputs(rec, cfg.max_centres, cfg.seed)
    net, beta, t_mean, loo = fit_sensor(
        rec.features(names),
        y_ref,
        rec.temperature_c,
        names,
        max_centres,
        cfg.seed,
        min_span_c=cfg.min_temperature_span_c,
    )
    return CompensatorFit(fwd, inv, names, scores, net, beta, t_mean, loo)


def fit_static_models(rec: Record, cfg: CalibrationConfig) -> tuple[Any, Any]:
    """The paper's static hysteresis models: forward and inverse PI fits on the 0.1 Hz record."""
    cov = rec.temperature_c if np.ptp(rec.temperature_c) >= cfg.min_temperature_span_c else None
    return (
        fit_pi(rec.applied_a(), rec.ref_um, m=cfg.pi_m, order=cfg.pi_order, cov=cov),
        fit_pi(rec.ref_um, rec.applied_a(), m=cfg.pi_m, order=cfg.pi_order, cov=cov),
    )


class DynamicsFit(NamedTuple):
    fir_ref: Any  # FIR from v = H(current) to the laser (the Hammerstein model's linear part)
    forward_state: Any  # H's memory at the end of the wide-band record
    sensed_um: np.ndarray  # the GRNN's estimate over the tracking-band record
    fir_sensed: Any  # FIR from the demand to the sensed displacement (Ĝ's start)
    delay_ticks: float  # the sensing delay relative to the sample instant
    sensing_gain: float
    sensed_wide_um: np.ndarray  # the GRNN's estimate over the wide-band record


def _sensed_um(comp: CompensatorFit, rec: Record) -> np.ndarray:
    return comp.sensor.predict(rec.features(comp.sensor_inputs)) + comp.sensor_slope_um_per_c * (
        rec.temperature_c - comp.sensor_temperature_c
    )


def fit_dynamics(recs: LevelRecords, comp: CompensatorFit, cfg: CalibrationConfig) -> DynamicsFit:
    """The FIRs of the frequency-response records and the sensing chain's delay.

    The laser FIR goes from v = H(current) (the forward model, its memory replayed from the start of
    the calibration, with the temperature covariate) to the laser. A light ridge: the band-limited
    input leaves the taps undetermined above the band, and unregularised they grow into huge
    cancelling values that amplify any out-of-band input."""
    fr_cfg, cov = cfg.frequency_response, recs.temperature_cov
    wide, tracking = recs.frequency_response_wide, recs.frequency_response_tracking
    skip = int(round(1.0 / cfg.period_s))
    _, z_f = comp.forward.model.evaluate(
        np.concatenate((recs.quasi_static.applied_a(), recs.static.applied_a()))
    )
    v_wide, z_f = comp.forward.model.evaluate(
        wide.applied_a(), z0=z_f, cov=None if cov is None else wide.temperature_c
    )
    fir_ref = fit_fir(
        v_wide, wide.ref_um, fr_cfg.taps, skip=skip, ridge=fr_cfg.ridge, ridge_growth=fr_cfg.ridge_growth
    )
    sensed = _sensed_um(comp, tracking)
    # what the loop sees: from the demand (the input of H⁻¹) to the sensed displacement
    fir_sensed = fit_fir(
        tracking.data["demand_um"],
        sensed,
        fr_cfg.taps,
        skip=skip,
        ridge=fr_cfg.ridge,
        ridge_growth=fr_cfg.ridge_growth,
    )
    # the sensing chain's delay relative to the laser, measured directly between the two records
    d_ticks, gain = fractional_delay(tracking.ref_um[skip:], sensed[skip:])
    return DynamicsFit(
        fir_ref, z_f, sensed, fir_sensed, d_ticks + cfg.reference_lag_ticks, gain, _sensed_um(comp, wide)
    )


def frequency_response_summary(recs: LevelRecords, dyn: DynamicsFit, cfg: CalibrationConfig) -> dict:
    """The FIRs' fit errors, gains and delays, and the sensed-vs-laser errors (JSON-ready)."""
    fr_cfg, per = cfg.frequency_response, cfg.period_s
    skip = int(round(1.0 / per))
    fir_ref, fir_sensed = dyn.fir_ref, dyn.fir_sensed
    f = np.geomspace(max(fr_cfg.band_min_hz, 0.1), fr_cfg.band_max_hz, 50)
    mag = np.abs(fir_response(fir_ref.weights, f, per)) / abs(fir_ref.dc_gain())
    tracking_ref, wide_ref = recs.frequency_response_tracking.ref_um, recs.frequency_response_wide.ref_um
    return {
        "fir_ref_rrms_pct": fir_ref.rrms_pct,
        "fir_sensed_rrms_pct": fir_sensed.rrms_pct,
        "dc_gain_ref": fir_ref.dc_gain(),
        "dc_gain_sensed": fir_sensed.dc_gain(),
        "sensing_delay_ticks": dyn.delay_ticks,
        "sensing_gain": dyn.sensing_gain,
        "ref_group_delay_ticks": fir_group_delay_ticks(fir_ref.weights),
        "sensed_group_delay_ticks": fir_group_delay_ticks(fir_sensed.weights),
        "ref_gain_db_min": float(20 * np.log10(mag.min())),
        "ref_gain_db_max": float(20 * np.log10(mag.max())),
        "band_hz": [fr_cfg.band_min_hz, fr_cfg.band_max_hz],
        "sensing_band_hz": [fr_cfg.band_min_hz, fr_cfg.sensing_band_max_hz],
        "sensed_vs_ref_rms_um": float(np.sqrt(np.nanmean((dyn.sensed_um - tracking_ref)[skip:] ** 2))),
        "sensed_vs_ref_rms_um_wide_band": float(
            np.sqrt(np.nanmean((dyn.sensed_wide_um - wide_ref)[skip:] ** 2))
        ),
    }


def validate_dynamic_model(
    recs: LevelRecords, comp: CompensatorFit, dyn: DynamicsFit, period_s: float
) -> dict:
    """The Hammerstein model (forward H then the laser FIR) against each validation run, after its
    first period: RRMS and errors per frequency."""
    cov = recs.temperature_cov
    out = {}
    _, z_fwd = comp.forward.model.evaluate(recs.frequency_response_tracking.applied_a(), z0=dyn.forward_state)
    for fv, n_lead, vrec in recs.validation:
        v_pred, z_fwd = comp.forward.model.evaluate(
            vrec.applied_a(), z0=z_fwd, cov=None if cov is None else vrec.temperature_c
        )
        y_pred = dyn.fir_ref.predict(v_pred)
        start = n_lead + int(round(1.0 / fv / period_s))  # after the first period
        out[f"{fv:g}"] = rrms_and_pp(vrec.ref_um[start:], y_pred[start:])
    return out


def level_models(
    comp: CompensatorFit, temperature_c: float, ambient_c: float | None, fit: dict
) -> LevelModels:
    """The level's models, with the GRNN's temperature reference moved to the level's temperature
    (the composite reads ŷ = GRNN + β (T − level.temperature_c))."""
    net, beta, t_mean = comp.sensor, comp.sensor_slope_um_per_c, comp.sensor_temperature_c
    if abs(t_mean - temperature_c) > 1e-9 and beta != 0.0:
        shift = beta * (temperature_c - t_mean)
        net = type(net)(
            net.centres,
            net.targets + shift,
            net.sigma,
            mean=net.mean,
            std=net.std,
            input_names=net.input_names,
        )
    return LevelModels(
        temperature_c=temperature_c,
        forward=comp.forward.model,
        inverse=comp.inverse.model,
        sensor=net,
        sensor_temp_slope_um_per_c=beta,
        ambient_c=ambient_c,
        fit=fit,
    )


def open_loop_line(level: LevelModels) -> tuple[float, float]:
    """displacement ≈ a + b·current: the chord of the forward model over its range at its reference
    temperature (no hysteresis: the open-loop mode's whole model)."""
    fwd = level.forward
    lo, hi = fwd.in_lo, fwd.in_lo + fwd.in_span
    i = np.concatenate((np.linspace(lo, hi, 400), np.linspace(hi, lo, 400)))
    y = fwd(i)
    b, a = np.polyfit(i, y, 1)
    return float(a), float(b)


# ------------------------------------------------------------------------------------------------
# A parameter set's summary
# ------------------------------------------------------------------------------------------------


def summary(models: ControlModels) -> dict:
    """The fit errors that matter, per temperature (JSON-ready)."""
    out = {
        "temperatures_c": list(models.temperatures_c),
        "sensor_inputs": list(models.sensor_inputs),
        "sensing_delay_ticks": models.sensing_delay_ticks,
        "taps": models.taps,
        "levels": [],
    }
    rest = tare_rest_cfg(models)
    out["rest"] = to_mapping(rest) if rest is not None else None
    out["displacement_coordinate"] = (
        "µm above the rest position at the present temperature (tared per level)"
        if rest is not None
        else "as the reference sensor reads (not tared)"
    )
    for lv in models.levels:
        f = lv.fit
        out["levels"].append(
            {
                "temperature_c": lv.temperature_c,
                "ambient_c": lv.ambient_c,
                "tare_zero_um": (f.get("tare") or {}).get("ref_zero_um"),
                "tare_slope_um_per_c": (f.get("tare") or {}).get("zero_slope_um_per_c"),
                "tare_drift_um": (f.get("tare") or {}).get("drift_um"),
                "static_forward_rrms_pct": f.get("static_forward", {}).get("rrms_pct"),
                "static_inverse_rrms_pct": f.get("static_inverse", {}).get("rrms_pct"),
                "compensator_forward_rrms_pct": f.get("compensator_forward", {}).get("rrms_pct"),
                "compensator_inverse_rrms_pct": f.get("compensator_inverse", {}).get("rrms_pct"),
                "sensor_loo_rmse_um": f.get("sensor", {}).get("loo_rmse_um"),
                "sensor_temp_slope_um_per_c": lv.sensor_temp_slope_um_per_c,
                "dynamic_model_rrms_pct": {k: v["rrms_pct"] for k, v in f.get("dynamic_model", {}).items()},
                "bandwidth_gain_db": [
                    f.get("frequency_response", {}).get("ref_gain_db_min"),
                    f.get("frequency_response", {}).get("ref_gain_db_max"),
                ],
            }
        )
    return out
