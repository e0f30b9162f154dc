"""``ssgmt calibrate``: run the calibration on the configured rig and write the parameter file
(atomically, with a checksum). Progress goes to stderr, the summary to stdout (``--json``: one
JSON object)."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

from drivers.registry import rig_from_config
from ssgmt_rt.cli import UserError
from ssgmt_rt.config import ConfigError, default_config_path, load_section, read_yaml
from ssgmt_rt.control.params import attach_load_models, load_models, merge_models, save_models
from ssgmt_rt.experiments.calibrate.config import CalibrationConfig
from ssgmt_rt.experiments.calibrate.fits import summary
from ssgmt_rt.experiments.calibrate.runner import Progress, run_calibration, sim_chamber
from ssgmt_rt.experiments.calibrate_load import LoadCalCfg, run_load_calibration


def _parse_temperatures(text: str) -> list[float]:
    out = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            v = float(part)
        except ValueError:
            raise ConfigError("--temperatures", f"not a number: {part!r} (expected e.g. 22,40,70)") from None
        if not math.isfinite(v) or not -20 <= v <= 150:
            raise ConfigError("--temperatures", f"{v:g} °C is outside -20..150 °C")
        out.append(v)
    if not out:
        raise ConfigError("--temperatures", "no temperature given")
    if len(set(out)) != len(out):
        raise ConfigError("--temperatures", f"repeated temperature in {text!r}")
    return sorted(out)


def _stderr_progress() -> Progress:
    last = {"label": None, "frac": -1.0, "t": 0.0}

    def progress(label: str, frac: float) -> None:
        now = time.perf_counter()
        if label != last["label"] or frac >= 1.0 or now - last["t"] > 2.0:
            print(f"calibrate: {label} {100 * frac:5.1f} %", file=sys.stderr, flush=True)
            last.update(label=label, frac=frac, t=now)

    return progress


def _print_summary(s: dict, out) -> None:
    print(
        f"calibrated at {', '.join(f'{t:.1f}' for t in s['temperatures_c'])} °C (rod, measured); "
        f"self-sensing inputs {'+'.join(s['sensor_inputs'])}; sensing delay "
        f"{s['sensing_delay_ticks']:.2f} ticks; Ĝ {s['taps']} taps",
        file=out,
    )
    rest = s.get("rest")
    if rest:
        print(
            f"displacement coordinate: µm above the rest position at the rod's present temperature (tare: "
            f"{rest['top_a']:g} A then {rest['current_a']:g} A, reference averaged {rest['average_s']:g} s, "
            f"at the start and end of each temperature); 'zero' is the raw reference reading at the start, "
            f"'µm/°C' the rest position's slope",
            file=out,
        )
    hdr = (
        f"{'T °C':>6} {'zero µm':>8} {'µm/°C':>6} {'static fwd':>10} {'static inv':>10} {'comp fwd':>9} {'comp inv':>9} "
        f"{'sense LOO':>10} {'dyn RRMS % (0.5/1/5/10 Hz)':>28} {'gain dB':>14}"
    )
    print(hdr, file=out)
    for lv in s["levels"]:
        dyn = "/".join(f"{v:.2f}" for v in lv["dynamic_model_rrms_pct"].values())
        g = lv["bandwidth_gain_db"]
        gtxt = f"{g[0]:+.2f}..{g[1]:+.2f}" if None not in g else "-"
        z, zs = lv.get("tare_zero_um"), lv.get("tare_slope_um_per_c")
        ztxt = (f"{z:8.2f}" if z is not None else f"{'-':>8}") + (
            f" {zs:6.2f}" if zs is not None else f" {'-':>6}"
        )
        print(
            f"{lv['temperature_c']:6.1f} {ztxt} {lv['static_forward_rrms_pct']:9.3f}% {lv['static_inverse_rrms_pct']:9.3f}% "
            f"{lv['compensator_forward_rrms_pct']:8.3f}% {lv['compensator_inverse_rrms_pct']:8.3f}% "
            f"{lv['sensor_loo_rmse_um'] * 1e3:7.1f} nm {dyn:>28} {gtxt:>14}",
            file=out,
        )


def cmd_calibrate_load(args: argparse.Namespace) -> int:
    """``ssgmt calibrate --load --merge FILE --out NEW``: the load experiment at each of FILE's
    temperatures the rig can set (a lab rig: the present one), merged into FILE's levels."""
    if not args.merge:
        raise UserError("--load needs --merge FILE: the parameter file whose levels get the load models")
    path = args.config or default_config_path()
    cfg_all = read_yaml(path)
    if "rig" not in cfg_all:
        raise ConfigError(f"{path}: rig", "is required (the rig to calibrate)")
    cal = load_section(CalibrationConfig, dict(cfg_all.get("calibration") or {}), "calibration")
    lcfg = load_section(LoadCalCfg, dict(cal.load or {}), "calibration.load")
    base = load_models(args.merge)
    rig = rig_from_config(cfg_all["rig"], "rig")
    progress = None if args.quiet else _stderr_progress()
    loads = run_load_calibration(rig, base, cal.rest, lcfg, chamber=sim_chamber(rig), progress=progress)
    try:
        models = attach_load_models(base, loads)
    except ValueError as exc:
        raise UserError(f"--merge {args.merge}: {exc}") from None
    save_models(models, args.out)
    out = {"out": str(args.out), "levels": [{"temperature_c": t, **m.fit} for t, m in loads]}
    print(
        json.dumps(out)
        if args.json
        else "\n".join(
            f"{t:5.1f} °C: force RMS error {m.fit['force_rms_err_n']:.2f} N, displacement under load "
            f"{m.fit['disp_rms_err_um']:.3f} µm RMS, compliance {m.compliance_um_per_n[0]:.4f} + "
            f"{m.compliance_um_per_n[1]:.4f}·i µm/N"
            for t, m in loads
        )
        + f"\nwrote {args.out}"
    )
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    if args.load:
        return cmd_calibrate_load(args)
    path = args.config or default_config_path()
    cfg_all = read_yaml(path)
    if "rig" not in cfg_all:
        raise ConfigError(f"{path}: rig", "is required (the rig to calibrate)")
    section = dict(cfg_all.get("calibration") or {})
    if args.temperatures is not None:
        section["temperatures_c"] = _parse_temperatures(args.temperatures)
    base = load_models(args.merge) if args.merge else None
    if base is not None and section.get("sensor_inputs") is None:
        # levels merged into one file must share the self-sensing inputs: take the file's
        section["sensor_inputs"] = list(base.sensor_inputs)
    cal = load_section(CalibrationConfig, section, "calibration")
    rig = rig_from_config(cfg_all["rig"], "rig")
    chamber = sim_chamber(rig)
    if len(cal.temperatures_c) > 1 and chamber is None:
        raise UserError(
            "this rig cannot set the chamber temperature: calibrate one temperature per run "
            "(--temperatures T) and merge the files (--merge FILE)"
        )
    progress = None if args.quiet else _stderr_progress()
    t0 = time.perf_counter()
    models, _ = run_calibration(
        rig, cal, chamber=chamber, progress=progress, rig_name=str(cfg_all["rig"].get("driver", ""))
    )
    if base is not None:
        try:
            models = merge_models(base, models)
        except ValueError as exc:
            raise UserError(f"--merge {args.merge}: {exc}") from None
    save_models(models, args.out)
    s = summary(models)
    s["out"] = str(args.out)
    s["wall_s"] = round(time.perf_counter() - t0, 1)
    if args.json:
        print(json.dumps(s))
    else:
        _print_summary(s, sys.stdout)
        print(f"wrote {args.out} ({s['wall_s']} s)", file=sys.stdout)
    return 0


def register(subparsers, parent) -> None:
    p = subparsers.add_parser(
        "calibrate",
        parents=[parent],
        help="identify the hysteresis, dynamics and self-sensing models and write a parameter file",
        description="Run the identification and calibration experiments (quasi-static sweeps and minor "
        "loops, the paper's static hysteresis test, the 0.1-100 Hz frequency response, "
        "dynamic-model validation) at each temperature and write the parameter file. On the "
        "simulated rig this runs in simulated time and sets the simulated chamber; on a real "
        "rig calibrate one temperature per run and combine them with --merge.",
    )
    p.add_argument("--out", required=True, metavar="PATH", help="parameter file to write (.npz)")
    p.add_argument(
        "--temperatures",
        metavar="LIST",
        default=None,
        help="ambient temperatures in °C, comma separated (default 22,40,70)",
    )
    p.add_argument(
        "--merge",
        metavar="FILE",
        default=None,
        help="an existing parameter file whose other temperatures are kept",
    )
    p.add_argument(
        "--load",
        action="store_true",
        help="only the load calibration (force and displacement under load), added to "
        "the levels of --merge FILE",
    )
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=cmd_calibrate)
