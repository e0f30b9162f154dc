"""``ssgmt characterize``, ``ssgmt simulate``, ``ssgmt compare`` and ``ssgmt resolution``: the
argument parsing of the offline experiments, over ssgmt_rt.experiments.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from drivers.interface import RigError
from drivers.registry import rig_from_config
from ssgmt_rt.cli import UserError, input_file, output_file
from ssgmt_rt.config import ConfigError, default_config_path, read_yaml, to_mapping
from ssgmt_rt.control.params import load_models
from ssgmt_rt.experiments import characterize, resolution, simulate
from ssgmt_rt.experiments.scenario import MODES, load_scenario


def register(sub, parent) -> None:
    """The four commands, in the order of ``ssgmt --help``."""
    _register_characterize(sub, parent)
    _register_simulate(sub, parent)
    _register_resolution(sub, parent)


# -- characterize -----------------------------------------------------------------------------------


def _register_characterize(subparsers, parent) -> None:
    p = subparsers.add_parser(
        "characterize",
        parents=[parent],
        help="run the paper's rig experiments on the simulated rig",
        description=characterize.__doc__.split("\n\n")[0],
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--plot", metavar="DIR", default=None, help="write PNG figures into DIR")
    p.set_defaults(func=cmd_characterize)


def cmd_characterize(args) -> int:
    res = characterize.characterize(args.config)
    if args.plot:
        for path in characterize.write_plots(res, args.plot):
            characterize.print_progress(f"wrote {path}")
    if args.json:
        out = dict(res)
        for k in ("trace",):
            out["staircase"] = {kk: vv for kk, vv in out["staircase"].items() if kk != k}
        print(json.dumps(characterize.jsonable(out)))
    else:
        print(characterize.format_report(res))
    return 0


# -- simulate, compare ------------------------------------------------------------------------------


def _progress_printer(prefix: str) -> simulate.Progress:
    last = {"label": None, "t": 0.0}

    def progress(label: str, frac: float) -> None:
        now = time.perf_counter()
        if label != last["label"] or frac >= 1.0 or now - last["t"] > 2.0:
            print(f"{prefix}: {label} {100 * frac:5.1f} %", file=sys.stderr, flush=True)
            last.update(label=label, t=now)

    return progress


def cmd_simulate(args: argparse.Namespace) -> int:
    overrides = {}
    if args.mode:
        overrides["mode"] = args.mode
    if args.calibration:
        overrides["calibration"] = str(Path(args.calibration).resolve())
    scenario = load_scenario(args.scenario, overrides)
    progress = None if args.quiet else _progress_printer("simulate")
    t_wall0 = time.time()
    report, rec = simulate.run_scenario(scenario, args.config, progress=progress)
    if args.archive:
        from ssgmt_rt.archive.runfile import archive_simulation

        path = archive_simulation(args.archive, rec, report, args.scenario, args.config, t_wall0)
        print(f"simulate: archived as {path}", file=sys.stderr)
    if args.plot and "form_error" in report:  # a spindle scenario: the cut surface and the polar profile
        from ssgmt_rt.experiments import spindle_scoring

        spindle_scoring.plot(rec, rec.extra or {}, rec.trajectory, report["form_error"], args.plot)
        print(f"simulate: plot written to {args.plot}", file=sys.stderr)
    elif args.plot:
        simulate.plot_recording(rec, report, args.plot)
        print(f"simulate: plot written to {args.plot}", file=sys.stderr)
    if args.json:
        print(json.dumps(report))
    else:
        print(simulate.format_report(report))
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario)
    progress = None if args.quiet else _progress_printer("compare")
    rows = []
    models = None
    for mode in MODES:
        report, _ = simulate.run_scenario(scenario, args.config, mode=mode, models=models, progress=progress)
        if models is None and report["calibration"]["path"]:
            models = load_models(report["calibration"]["path"])
        rows.append(report)
    if args.json:
        print(json.dumps({"scenario": scenario.name, "modes": rows}))
        return 0
    print(
        f"scenario {scenario.name} at {scenario.rig.temperature_c} °C, "
        f"{scenario.trajectory.get('kind')} trajectory (scored after {scenario.score_after_s} s)"
    )
    print(
        f"{'mode':<16} {'RMS µm':>8} {'RRMS %':>8} {'NRMSE_pp %':>11} {'max|e| µm':>10} {'sensed RMS µm':>14} "
        f"{'aligned µm':>11}"
    )
    for r in rows:
        print(
            f"{r['mode']:<16} {r['rms_um']:8.3f} {r['rrms_pct']:8.2f} {r['nrmse_pp_pct']:11.2f} "
            f"{r['max_abs_err_um']:10.3f} {r['sensed_rms_err_um']:14.3f} {r['sensed_rms_err_aligned_um']:11.3f}"
        )
    return 0


def _register_simulate(sub, parent) -> None:
    p = sub.add_parser(
        "simulate",
        parents=[parent],
        help="run a scenario on the simulated rig in simulated time and score it",
    )
    p.add_argument("scenario", help="scenario YAML (see config/scenarios/)")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.add_argument(
        "--plot", metavar="PNG", type=output_file(), help="draw desired vs true vs sensed and the error"
    )
    p.add_argument("--mode", choices=MODES, help="override the scenario's mode")
    p.add_argument(
        "--calibration", metavar="FILE", type=input_file(1 << 30), help="use this parameter file (not auto)"
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    p.add_argument(
        "--archive",
        metavar="DIR",
        default=None,
        help="also write the run to the archive in DIR (a run file, `ssgmt runs`)",
    )
    p.set_defaults(func=cmd_simulate)
    c = sub.add_parser("compare", parents=[parent], help="run a scenario in every mode and print one table")
    c.add_argument("scenario")
    c.add_argument("--json", action="store_true")
    c.add_argument("-q", "--quiet", action="store_true")
    c.set_defaults(func=cmd_compare)


# -- resolution ------------------------------------------------------------------------------------


def _register_resolution(subparsers, parent) -> None:
    p = subparsers.add_parser(
        "resolution",
        parents=[parent],
        help="self-sensing vs laser on a 45 nm open-loop staircase (Fig. 9)",
        description=resolution.__doc__.split("\n\n")[0],
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--plot", metavar="PNG", default=None, help="draw the staircase and the errors")
    p.add_argument("--seed", type=int, default=None, help="simulated rig only: override rig.seed")
    p.add_argument(
        "--time-constant-s",
        type=float,
        default=None,
        help="override resolution.lockin.time_constant_s (settle_s then follows: at "
        "least 10 TC, unless the file sets it)",
    )
    p.add_argument("--order", type=int, default=None, help="override resolution.lockin.order")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=cmd_resolution)


def cmd_resolution(args) -> int:
    path = args.config or default_config_path()
    data = read_yaml(path)
    rig_section = data.get("rig")
    if not isinstance(rig_section, dict):
        raise ConfigError("rig", f"{path}: needs a rig: section")
    rig_section = dict(rig_section)
    if args.seed is not None:
        if rig_section.get("driver") != "sim":
            raise UserError("--seed applies to the simulated rig only")
        rig_section["seed"] = args.seed
    section = data.get("resolution") or {}
    if not isinstance(section, dict):
        raise ConfigError("resolution", f"must be a mapping, got {type(section).__name__}")
    section = dict(section)
    lockin = section.get("lockin") or {}
    if not isinstance(lockin, dict):
        raise ConfigError("resolution.lockin", f"must be a mapping, got {type(lockin).__name__}")
    lockin = dict(lockin)
    if args.time_constant_s is not None:
        lockin["time_constant_s"] = args.time_constant_s
    if args.order is not None:
        lockin["order"] = args.order
    if lockin:
        section["lockin"] = lockin
    if args.time_constant_s is not None and "settle_s" not in section:
        section["settle_s"] = max(resolution.ResolutionConfig().settle_s, 10.0 * args.time_constant_s)
    cfg = resolution.load_config(section)
    progress = (lambda m: None) if args.quiet else resolution.print_progress
    rig = rig_from_config(rig_section, "rig")
    try:
        rig.open(resolution.PERIOD_S)
        rig.enable_output(True)
        res = resolution.run_resolution(rig, cfg, progress)
    except RigError as exc:
        raise UserError(str(exc)) from None
    finally:
        rig.close()
    if args.plot:
        resolution.write_plot(res, args.plot)
        progress(f"wrote {args.plot}")
    if args.json:
        out = {k: v for k, v in res.items() if k != "trace"}
        out["config"] = to_mapping(cfg)
        print(json.dumps(resolution.jsonable(out)))
    else:
        print(resolution.format_report(res))
    return 0
