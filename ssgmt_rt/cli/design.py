"""``ssgmt design evaluate`` and ``ssgmt design optimize``: the paper's design model from the shell.

    ssgmt design evaluate                         # Table 1's selected design, as a table
    ssgmt design evaluate --preset optimum --json
    ssgmt design evaluate --r-m-mm 4.5 --d-ca-mm 0.35
    ssgmt design optimize --seed 1 --plot front.png

The assumptions come from config/design.yaml (or ``--config FILE``, a file with a ``design:`` section).
Progress of the optimisers goes to stderr, results to stdout.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from ssgmt_rt.extras import require
from ssgmt_rt.config import ConfigError, default_config_path
from ssgmt_rt.design.assumptions import (
    OBJECTIVE_NAMES,
    PARAMETER_NAMES,
    TABLE1_OPTIMUM_MM,
    TABLE1_SELECTED_MM,
    DesignConfig,
    load_design_config,
)
from ssgmt_rt.design.model import DesignParams, Evaluation, evaluate

PRESETS = {"selected": TABLE1_SELECTED_MM, "optimum": TABLE1_OPTIMUM_MM}

# How each objective and quantity is shown: key -> (label, unit, factor, format)
OBJECTIVE_DISPLAY = {
    "h_rod_am": ("H_rod, field on the rod at I_c (eq. 11)", "kA/m", 1e-3, ".2f"),
    "n_cs": ("N_cs, sensing-coil turns (eq. 15)", "", 1.0, ".1f"),
    "f_m_hz": ("f_m, natural frequency (eq. 16)", "Hz", 1.0, ".0f"),
    "w_ca_w": ("W_ca, coil heating + leakage reactive power", "W", 1.0, ".2f"),
    "w_yl_w": ("W_yl, end-yoke eddy loss at f_c", "mW", 1e3, ".4f"),
    "m_kg": ("m, rod + coils + 2 yokes (eq. 17)", "g", 1e3, ".1f"),
}
QUANTITY_DISPLAY = {
    "n_ca": ("N_ca, drive-coil turns (eq. 1)", "", 1.0, ".0f"),
    "coil_field_per_amp_am_per_a": ("coil centre field per ampere, SI", "kA/m/A", 1e-3, ".3f"),
    "coil_field_per_amp_eq2_printed_am_per_a": (
        "  same, eqs. 2-3 as printed (CGS form)",
        "kA/m/A",
        1e-3,
        ".3f",
    ),
    "coil_peak_field_am": ("coil centre field at peak current", "kA/m", 1e-3, ".2f"),
    "leakage_inductance_h": ("L_leak, leakage inductance", "mH", 1e3, ".3f"),
    "leakage_energy_j": ("W_cl, leakage energy at I_c (eq. 5)", "mJ", 1e3, ".3f"),
    "leakage_reactive_power_var": ("  its reactive power 2 pi f_c W_cl", "var", 1.0, ".3f"),
    "wire_length_m": ("l_w, drive-wire length (eq. 9)", "m", 1.0, ".1f"),
    "r_dc_ohm": ("R_dc from the wire length", "Ohm", 1.0, ".2f"),
    "r_dc_eq7_printed_ohm": ("  R_dc, eq. 7 as printed", "Ohm", 1.0, ".2f"),
    "skin_depth_m": ("skin depth in copper at f_c", "mm", 1e3, ".2f"),
    "r_ac_ohm": ("R(f_c), round-wire skin effect (Bessel)", "Ohm", 1.0, ".3f"),
    "r_ac_eq8_printed_ohm": ("  R_ac, eq. 8 as printed", "Ohm", 1.0, ".3f"),
    "heating_power_w": ("W_ch, mean Joule heat at I_c", "W", 1.0, ".2f"),
    "wire_current_density_a_per_mm2": ("wire current density at peak current", "A/mm^2", 1.0, ".2f"),
    "coil_voltage_at_peak_current_v": ("I_peak R_dc (DC voltage at peak current)", "V", 1.0, ".1f"),
    "bias_field_am": ("field of the magnets alone on the rod", "kA/m", 1e-3, ".2f"),
    "rod_field_am": ("H_rod at I_c (magnets + coil)", "kA/m", 1e-3, ".2f"),
    "rod_peak_field_am": ("H_rod at peak current", "kA/m", 1e-3, ".2f"),
    "yoke_peak_flux_density_t": ("end-yoke flux density at peak", "T", 1.0, ".3f"),
    "yoke_ac_flux_wb": ("AC flux of I_c through the circuit", "uWb", 1e6, ".2f"),
    "yoke_eddy_loss_w": ("W_yl, end-yoke eddy loss", "mW", 1e3, ".4f"),
    "rod_stiffness_n_per_m": ("k_m, rod stiffness", "N/um", 1e-6, ".2f"),
    "total_stiffness_n_per_m": ("k_m + k_disc", "N/um", 1e-6, ".2f"),
    "stroke_m": ("stroke at peak field", "um", 1e6, ".1f"),
    "n_cs": ("N_cs, sensing-coil turns", "", 1.0, ".1f"),
    "sensing_area_m2": ("A_cs, sensing area (eq. 14)", "mm^2", 1e6, ".1f"),
    "rod_mass_kg": ("m_m, rod", "g", 1e3, ".1f"),
    "drive_coil_mass_kg": ("m_ca, drive-coil copper", "g", 1e3, ".1f"),
    "sensing_coil_mass_kg": ("m_cs, sensing-coil copper", "g", 1e3, ".2f"),
    "end_yoke_mass_kg": ("m_y, one end yoke", "g", 1e3, ".1f"),
    "total_mass_kg": ("m, total (eq. 17)", "g", 1e3, ".1f"),
    "natural_frequency_hz": ("f_m", "Hz", 1.0, ".0f"),
}
# constraint display: unit -> (shown unit, factor)
_CONSTRAINT_UNITS = {"m": ("mm", 1e3), "A/m": ("kA/m", 1e-3), "A/mm^2": ("A/mm^2", 1.0), "T": ("T", 1.0)}


def register(subparsers, parent) -> None:
    """Add ``design evaluate`` and ``design optimize``. ``parent`` is not used: its --config help
    names the rig's file, while here --config is the design assumptions."""
    p = subparsers.add_parser(
        "design",
        help="the structural design model of the paper (section 3)",
        description="The paper's magnetic-circuit design model and its "
        "multi-objective optimisation (docs/DESIGN.md).",
    )
    sub = p.add_subparsers(dest="design_command", metavar="ACTION")
    sub.required = True

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--config",
        metavar="FILE",
        default=None,
        help=f"design assumptions, a YAML file with a 'design:' section "
        f"(default: {default_config_path('design.yaml')})",
    )
    common.add_argument("--json", action="store_true", help="print JSON instead of a table")
    common.add_argument(
        "--sensing-turns",
        choices=("maximize", "minimize"),
        default=None,
        help="override the sense of N_cs (eq. 22 maximises it, the text says keep it small)",
    )

    ev = sub.add_parser(
        "evaluate",
        parents=[common],
        help="every objective and constraint of one design",
        description="Evaluate one parameter set: every intermediate quantity, the six "
        "objectives of eq. 22 and each constraint with its margin. "
        "Lengths in mm; unspecified ones come from --preset.",
    )
    ev.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default="selected",
        help="Table 1's 'selected' (built) design or the optimiser's 'optimum' (default: selected)",
    )
    for name in PARAMETER_NAMES:
        ev.add_argument(
            f"--{name.replace('_', '-')}-mm",
            dest=name,
            type=float,
            default=None,
            metavar="MM",
            help=f"{name} in mm",
        )
    ev.set_defaults(func=cmd_evaluate, command="design evaluate")

    op = sub.add_parser(
        "optimize",
        parents=[common],
        help="Pareto front and weighted-sum particle swarm",
        description="Pareto front of the six objectives under the constraints "
        "(pymoo NSGA-III) and the weighted-sum optimum (pymoo PSO), "
        "compared with Table 1. Defaults from the config's optimizer section.",
    )
    op.add_argument("--seed", type=int, default=None, help="random seed (same seed, same front)")
    op.add_argument("--population", type=int, default=None, help="NSGA-III population")
    op.add_argument("--generations", type=int, default=None, help="NSGA-III generations")
    op.add_argument("--swarm", type=int, default=None, help="PSO swarm size")
    op.add_argument("--iterations", type=int, default=None, help="PSO iterations")
    op.add_argument("--plot", metavar="FILE.png", default=None, help="write a picture of the front")
    op.add_argument(
        "--front-csv",
        metavar="FILE",
        default=None,
        help="write the front (parameters in mm, objectives in SI) as CSV",
    )
    op.add_argument(
        "--no-check",
        action="store_true",
        help="skip the search for designs dominating Table 1's (two more swarms)",
    )
    op.set_defaults(func=cmd_optimize, command="design optimize")


# --------------------------------------------------------------------------------------------------


def _config(args) -> DesignConfig:
    from ssgmt_rt.cli import UserError

    cfg = load_design_config(args.config)
    if args.sensing_turns is not None:
        import dataclasses

        cfg = dataclasses.replace(
            cfg, objectives=dataclasses.replace(cfg.objectives, sensing_turns=args.sensing_turns)
        )
    if cfg.objectives.sensing_turns not in ("maximize", "minimize"):  # pragma: no cover - loader checks
        raise UserError(f"bad sensing_turns {cfg.objectives.sensing_turns!r}")
    return cfg


def _fmt(value: float, factor: float, fmt: str) -> str:
    return format(float(value) * factor, fmt)


def evaluation_to_json(ev: Evaluation) -> dict:
    """The whole evaluation as plain JSON-able values (SI, plus the parameters in mm)."""
    return {
        "params_mm": {k: float(f"{float(v):.12g}") for k, v in ev.params.as_mm().items()},
        "objectives": {n: {"value": float(ev.objectives[n]), "sense": ev.senses[n]} for n in OBJECTIVE_NAMES},
        "quantities": {k: float(v) for k, v in ev.quantities.items()},
        "constraints": [
            {
                "name": c.name,
                "value": float(c.value),
                "limit": float(c.limit),
                "kind": c.kind,
                "unit": c.unit,
                "violation": float(c.violation),
                "ok": bool(c.satisfied),
                "doc": c.doc,
            }
            for c in ev.constraints
        ],
        "feasible": bool(ev.feasible),
    }


def format_evaluation(ev: Evaluation, source: str) -> str:
    lines = []
    params = ev.params.as_mm()
    lines.append("design (mm): " + "  ".join(f"{n} {float(params[n]):g}" for n in PARAMETER_NAMES))
    lines.append(f"assumptions: {source}")
    lines.append("")
    lines.append("objectives (eq. 22)")
    for n in OBJECTIVE_NAMES:
        label, unit, factor, fmt = OBJECTIVE_DISPLAY[n]
        lines.append(f"  {label:<46} {_fmt(ev.objectives[n], factor, fmt):>12} {unit:<7} {ev.senses[n]}")
    lines.append("")
    lines.append("quantities")
    for k, v in ev.quantities.items():
        label, unit, factor, fmt = QUANTITY_DISPLAY[k]
        lines.append(f"  {label:<46} {_fmt(v, factor, fmt):>12} {unit}")
    lines.append("")
    lines.append("constraints")
    for c in ev.constraints:
        unit, factor = ("um", 1e6) if c.name == "stroke" else _CONSTRAINT_UNITS[c.unit]
        op = ">=" if c.kind == "min" else "<="
        status = "ok" if c.satisfied else "VIOLATED"
        margin = -float(c.violation) * 100
        lines.append(
            f"  {c.name:<22} {float(c.value) * factor:>10.4g} {op} {float(c.limit) * factor:<10.4g} "
            f"{unit:<7} {status:<8} (margin {margin:+.1f} %)"
        )
    lines.append("")
    lines.append(f"feasible: {'yes' if ev.feasible else 'no'}")
    return "\n".join(lines)


def cmd_evaluate(args) -> int:
    from ssgmt_rt.cli import UserError

    cfg = _config(args)
    values = dict(PRESETS[args.preset])
    for n in PARAMETER_NAMES:
        if getattr(args, n) is not None:
            values[n] = getattr(args, n)
    params = DesignParams.from_mm(values)
    try:
        params.check_physical(cfg.assumptions.coil_gap_m)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    ev = evaluate(params, cfg)
    if args.json:
        print(json.dumps(evaluation_to_json(ev), indent=2))
    else:
        print(format_evaluation(ev, args.config or str(default_config_path("design.yaml"))))
    return 0


# --------------------------------------------------------------------------------------------------


def _progress(stage: str):
    def report(msg: str) -> None:
        print(f"[design optimize] {stage} {msg}", file=sys.stderr, flush=True)

    return report


def _positive(name: str, value: int, minimum: int) -> int:
    from ssgmt_rt.cli import UserError

    if value < minimum:
        raise UserError(f"--{name} must be >= {minimum}, got {value}")
    return value


def cmd_optimize(args) -> int:
    require("pymoo", "design", "design optimize")  # the [design] extra, before any work
    from ssgmt_rt.design.optimize import (
        DesignObjectives,
        add_designs,
        improve_on,
        pareto_front,
        weighted_swarm,
    )

    cfg = _config(args)
    o = cfg.optimizer
    seed = o.seed if args.seed is None else args.seed
    population = _positive(
        "population", o.pareto_population if args.population is None else args.population, 8
    )
    generations = _positive(
        "generations", o.pareto_generations if args.generations is None else args.generations, 1
    )
    swarm = _positive("swarm", o.pso_swarm if args.swarm is None else args.swarm, 4)
    iterations = _positive("iterations", o.pso_iterations if args.iterations is None else args.iterations, 1)

    for flag, target in (("--plot", args.plot), ("--front-csv", args.front_csv)):
        _check_writable(flag, target)

    obj = DesignObjectives(cfg)
    t0 = time.perf_counter()
    front = pareto_front(obj, population, generations, seed, _progress("pareto (NSGA-III)"))
    t1 = time.perf_counter()
    best = weighted_swarm(obj, swarm, iterations, seed, _progress("weighted sum (PSO)"))
    t2 = time.perf_counter()
    checks = {}
    if not args.no_check:
        for name, point in PRESETS.items():
            checks[name] = improve_on(
                obj, point, swarm, iterations, seed, _progress(f"dominance of Table 1 {name}")
            )
    t3 = time.perf_counter()
    n_nsga = len(front)
    front = add_designs(obj, front, np.vstack([best.x_m] + [c.x_m for c in checks.values()]))

    if args.front_csv:
        _write_csv(args.front_csv, front)
    if args.plot:
        from ssgmt_rt.design.plot import plot_front

        marked = {
            "Table 1 selected": (_vector(TABLE1_SELECTED_MM), "tab:red"),
            "Table 1 optimum": (_vector(TABLE1_OPTIMUM_MM), "tab:orange"),
            "weighted-sum PSO": (best.x_m, "tab:blue"),
        }
        try:
            plot_front(args.plot, obj, front, marked)
        except OSError as exc:
            from ssgmt_rt.cli import UserError

            raise UserError(f"cannot write --plot {args.plot}: {exc.strerror or exc}") from None

    timing = {"pareto_s": t1 - t0, "pso_s": t2 - t1, "checks_s": t3 - t2}
    if args.json:
        print(json.dumps(_optimize_json(obj, front, best, checks, seed, timing), indent=2))
    else:
        print(
            _optimize_text(
                obj, front, n_nsga, best, checks, seed, population, generations, swarm, iterations, timing
            )
        )
        if args.plot:
            print(f"plot: {args.plot}")
        if args.front_csv:
            print(f"front: {args.front_csv}")
    return 0


def _check_writable(flag: str, target: str | None) -> None:
    """Fail before a long run, not after it, when an output file cannot be written."""
    from pathlib import Path

    from ssgmt_rt.cli import UserError

    if target is None:
        return
    parent = Path(target).resolve().parent
    if not parent.is_dir():
        raise UserError(f"{flag} {target}: directory {parent} does not exist")
    if Path(target).is_dir():
        raise UserError(f"{flag} {target}: is a directory")


def _vector(point_mm) -> np.ndarray:
    return np.array([point_mm[n] * 1e-3 for n in PARAMETER_NAMES])


def _write_csv(path: str, front) -> None:
    from ssgmt_rt.cli import UserError

    header = [f"{n}_mm" for n in PARAMETER_NAMES] + list(OBJECTIVE_NAMES)
    rows = [",".join(header)]
    for x, f in zip(front.x_m, front.objectives):
        rows.append(",".join([f"{v * 1e3:.6g}" for v in x] + [f"{v:.6g}" for v in f]))
    try:
        with open(path, "w") as fh:
            fh.write("\n".join(rows) + "\n")
    except OSError as exc:
        raise UserError(f"cannot write {path}: {exc.strerror or exc}") from None


def _optimize_json(obj, front, best, checks, seed, timing) -> dict:
    return {
        "seed": seed,
        "senses": obj.senses,
        "weights": dict(zip(OBJECTIVE_NAMES, obj.weights.tolist())),
        "reference_mm": obj.reference_mm,
        "front": {
            "n": len(front),
            "n_evaluations": front.n_evaluations,
            "params_mm": (front.x_m * 1e3).tolist(),
            "objectives": front.objectives.tolist(),
            "objective_names": list(OBJECTIVE_NAMES),
            "param_names": list(PARAMETER_NAMES),
        },
        "weighted_sum": {
            "params_mm": dict(zip(PARAMETER_NAMES, (best.x_m * 1e3).tolist())),
            "objectives": dict(zip(OBJECTIVE_NAMES, best.objectives.tolist())),
            "J": best.weighted_sum,
            "feasible": best.feasible,
            "n_evaluations": best.n_evaluations,
        },
        "table1": {
            name: {
                "params_mm": PRESETS[name],
                "dominated": c.worst_gain > 0 and c.feasible,
                "worst_gain": c.worst_gain,
                "gains": dict(zip(OBJECTIVE_NAMES, c.gains.tolist())),
                "dominating_params_mm": dict(zip(PARAMETER_NAMES, (c.x_m * 1e3).tolist())),
            }
            for name, c in checks.items()
        },
        "timing_s": timing,
    }


def _optimize_text(
    obj, front, n_nsga, best, checks, seed, population, generations, swarm, iterations, timing
) -> str:
    lines = []
    w = ", ".join(f"{n} {v:g}" for n, v in zip(OBJECTIVE_NAMES, obj.weights))
    lines.append(
        f"seed {seed}; N_cs is {obj.senses['n_cs']}d; objectives normalised by Table 1 selected; weights: {w}"
    )
    lines.append("")
    lines.append(
        f"Pareto front (NSGA-III, population {population}, {generations} generations, "
        f"{front.n_evaluations} evaluations, {timing['pareto_s']:.1f} s): {len(front)} feasible "
        f"non-dominated designs (NSGA-III's {n_nsga}, merged with the swarms' results below)"
    )
    if len(front):
        lines.append(f"  {'':<8} {'min':>9} {'max':>9}")
        for i, n in enumerate(PARAMETER_NAMES):
            lines.append(
                f"  {n + ' mm':<8} {front.x_m[:, i].min() * 1e3:>9.3f} {front.x_m[:, i].max() * 1e3:>9.3f}"
            )
        for i, n in enumerate(OBJECTIVE_NAMES):
            _, unit, factor, fmt = OBJECTIVE_DISPLAY[n]
            lo, hi = front.objectives[:, i].min() * factor, front.objectives[:, i].max() * factor
            lines.append(f"  {n:<8} {lo:>9.4g} {hi:>9.4g} {unit}")
        j = obj.weighted(front.normalised)
        k = int(np.argmin(j))
        lines.append(
            f"  best weighted sum on the front: J = {j[k]:+.4f} at "
            + " ".join(f"{n} {v * 1e3:.3f}" for n, v in zip(PARAMETER_NAMES, front.x_m[k]))
        )
    lines.append("")
    state = "feasible" if best.feasible else "INFEASIBLE"
    lines.append(
        f"weighted-sum optimum (PSO, swarm {swarm}, {iterations} iterations, {best.n_evaluations} "
        f"evaluations, {timing['pso_s']:.1f} s): J = {best.weighted_sum:+.4f}, {state}"
    )
    lines.append(f"  {'mm':<8} {'PSO':>9} {'Table1 opt':>11} {'diff':>8} {'selected':>9}")
    for i, n in enumerate(PARAMETER_NAMES):
        v = best.x_m[i] * 1e3
        lines.append(
            f"  {n:<8} {v:>9.3f} {TABLE1_OPTIMUM_MM[n]:>11g} "
            f"{(v - TABLE1_OPTIMUM_MM[n]) / TABLE1_OPTIMUM_MM[n] * 100:>+7.1f}% {TABLE1_SELECTED_MM[n]:>9g}"
        )
    ev_opt = evaluate(DesignParams.from_mm(TABLE1_OPTIMUM_MM), obj.config)
    ev_sel = evaluate(DesignParams.from_mm(TABLE1_SELECTED_MM), obj.config)
    lines.append(f"  {'':<8} {'PSO':>9} {'Table1 opt':>11} {'':>8} {'selected':>9}")
    for i, n in enumerate(OBJECTIVE_NAMES):
        _, unit, factor, fmt = OBJECTIVE_DISPLAY[n]
        lines.append(
            f"  {n:<8} {best.objectives[i] * factor:>9.4g} {float(ev_opt.objectives[n]) * factor:>11.4g} "
            f"{'':>8} {float(ev_sel.objectives[n]) * factor:>9.4g} {unit}"
        )
    j_opt, j_sel = (
        float(obj.weighted(obj.normalised(_vector(p)[None, :])[0])[0])
        for p in (TABLE1_OPTIMUM_MM, TABLE1_SELECTED_MM)
    )
    lines.append(f"  J: PSO {best.weighted_sum:+.4f}, Table 1 optimum {j_opt:+.4f}, selected {j_sel:+.4f}")
    if checks:
        lines.append("")
        lines.append(
            f"is Table 1 Pareto-optimal here? (search for a design better in all six objectives, "
            f"{timing['checks_s']:.1f} s)"
        )
        for name, c in checks.items():
            if c.feasible and c.worst_gain > 0:
                verdict = f"dominated: every objective at least {c.worst_gain * 100:.2f} % better at"
            else:
                verdict = f"not dominated (best uniform gain {c.worst_gain * 100:+.2f} %) nearest"
            lines.append(
                f"  {name:<9} {verdict} "
                + " ".join(f"{n} {v * 1e3:.3f}" for n, v in zip(PARAMETER_NAMES, c.x_m))
            )
            lines.append(
                "            gains: "
                + ", ".join(f"{n} {g * 100:+.1f} %" for n, g in zip(OBJECTIVE_NAMES, c.gains))
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the design commands alone (``python -m ssgmt_rt.cli.design evaluate``)."""
    from ssgmt_rt.cli import UserError

    parser = argparse.ArgumentParser(prog="ssgmt")
    sub = parser.add_subparsers(dest="command")
    register(sub, None)
    args = parser.parse_args(["design", *(argv if argv is not None else sys.argv[1:])])
    try:
        return int(args.func(args) or 0)
    except (ConfigError, UserError) as exc:
        print(f"ssgmt {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
