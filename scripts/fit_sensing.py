#!/usr/bin/env python3
"""Calibrate the simulated rig to the paper's targets (spec/physics.md, "Targets"), least squares.

    python scripts/fit_sensing.py                 # fit, print the result and the YAML values
    python scripts/fit_sensing.py --write         # ... and write them into config/sim.yaml

What is fitted, under this repository's model (drivers/sim/plant.py, drivers/sim/sensing.py):

* Jiles–Atherton shape and scale (``ja.a_am``, ``ja.lambda_sat``) so that the quasi-static displacement
  of the Fig. 8 protocol (bias → 17 kA/m, then up to 100 kA/m) is 13.6 → 95.6 µm;
* the magneto-elastic laws and the coil (``magnetoelastic.d_max_m_per_a``, ``h_d_am``, ``mu_t_extra``,
  ``mu_t_h_am``, ``e_b_pa``, ``mechanics.q_m``, ``sensing.turns_gain``) so that the lock-in R at
  950 Hz is 345.6 → 185.7 mV over the same sweep, falling monotonically, and the self-sensing
  resonance f_sr (the f_s of maximum R, Fig. 7 protocol: bias → 10 kA/m, then up) has its minimum
  at H_a = 20 kA/m at 950 Hz;
* every parameter is pulled weakly towards the value it starts from (the configuration's; the first
  calibration started from spec/physics.md), so the fit stays physical where the targets leave it
  free and a rerun on a calibrated file moves nothing by more than a fraction of a percent.

The model is evaluated exactly as the rig runs it at rest (the lock-in's R at steady state is the
phasor's RMS), with the plant moved quasi-statically (``Plant.move_quasi_static``) along the same field
path ``ssgmt characterize`` drives. Check the result with ``ssgmt characterize``.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares, minimize_scalar

ROOT = Path(__file__).resolve().parent.parent

from drivers.sim.plant import Plant  # noqa: E402
from drivers.sim.rig import SimRigConfig, load_sim_config  # noqa: E402
from drivers.sim.sensing import coil_phasor  # noqa: E402
from ssgmt_rt.experiments import characterize as ch  # noqa: E402

TARGET_X_UM = (13.6, 95.6)
TARGET_R_MV = (345.6, 185.7)
TARGET_FSR_HZ = 950.0
TARGET_FSR_MIN_KAM = 20.0

# (config path, starting value taken from the config, log-scale in the fit)
FITTED = (
    ("plant.ja.a_am",),
    ("plant.ja.k_am",),
    ("plant.ja.lambda_sat",),
    ("plant.magnetoelastic.d_max_m_per_a",),
    ("plant.magnetoelastic.h_d_am",),
    ("plant.magnetoelastic.mu_t_extra",),
    ("plant.magnetoelastic.mu_t_h_am",),
    ("plant.magnetoelastic.e_b_pa",),
    ("plant.mechanics.q_m",),
    ("sensing.turns_gain",),
)
RISE_MV = 1.0
PRIOR_WEIGHT = 2.0  # residual per unit of log(value / starting value); a target % is 1


def _get(cfg, path: str):
    obj = cfg
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


def _set(cfg, path: str, value):
    head, _, rest = path.partition(".")
    if not rest:
        return replace(cfg, **{head: value})
    return replace(cfg, **{head: _set(getattr(cfg, head), rest, value)})


def excitation_field_am(cfg: SimRigConfig) -> float:
    coil = cfg.plant.coil
    return coil.field_efficiency * coil.field_per_a_am * cfg.amplifier.gain_a_per_v * cfg.lockin.excitation_v


def walk(cfg: SimRigConfig, plant_params, h_start_kam: float, h_points_kam):
    """Move a fresh unit quasi-statically: bias → ``h_start_kam`` → each of ``h_points_kam`` in
    turn; yields the plant at each point."""
    plant = Plant(plant_params, plant_params.thermal.t0_c, 0.0)
    plant.move_quasi_static(plant.current_for_field_a(h_start_kam * 1e3))
    for h in h_points_kam:
        plant.move_quasi_static(plant.current_for_field_a(h * 1e3))
        yield h, plant


def model_sweep(cfg: SimRigConfig, freq_hz: float = 950.0):
    """Fig. 8 protocol at rest: (H_a kA/m, x µm, R mV) along the sweep."""
    hs = excitation_field_am(cfg)
    out = []
    for h, plant in walk(cfg, cfg.plant, ch.SWEEP_START_KAM, ch.SWEEP_H_A_KAM):
        r = coil_phasor(plant.small_signal(), freq_hz, hs, cfg.sensing).r_v
        out.append((h, plant.displacement_m() * 1e6, r * 1e3))
    return np.array(out)


def resonance_hz(cfg: SimRigConfig, rod) -> float:
    hs = excitation_field_am(cfg)
    res = minimize_scalar(
        lambda f: -coil_phasor(rod, f, hs, cfg.sensing).r_v,
        bounds=(ch.RESONANCE_F_MIN_HZ, ch.RESONANCE_F_MAX_HZ),
        method="bounded",
        options={"xatol": 0.01},
    )
    return float(res.x)


def model_resonance(cfg: SimRigConfig, h_points_kam=None):
    """Fig. 7 protocol at rest: (H_a kA/m, f_sr Hz)."""
    pts = ch.RESONANCE_H_A_KAM if h_points_kam is None else h_points_kam
    return np.array(
        [
            (h, resonance_hz(cfg, plant.small_signal()))
            for h, plant in walk(cfg, cfg.plant, ch.RESONANCE_START_KAM, pts)
        ]
    )


def residuals(theta, cfg0: SimRigConfig, starts):
    cfg = cfg0
    for (path,), t, s in zip(FITTED, theta, starts):
        cfg = _set(cfg, path, s * math.exp(t))
    sweep = model_sweep(cfg)
    i0, i1 = (ch.SWEEP_H_A_KAM.index(h) for h in ch.SWEEP_TARGET_KAM)
    x, r = sweep[:, 1], sweep[:, 2]
    res = [
        (x[i0] - TARGET_X_UM[0]) / (0.01 * TARGET_X_UM[0]),
        (x[i1] - TARGET_X_UM[1]) / (0.01 * TARGET_X_UM[1]),
        (r[i0] - TARGET_R_MV[0]) / (0.01 * TARGET_R_MV[0]),
        (r[i1] - TARGET_R_MV[1]) / (0.01 * TARGET_R_MV[1]),
    ]
    # monotone fall of R from 17 to 100 kA/m: penalise any rise
    rises = np.clip(np.diff(r[i0 : i1 + 1]), 0.0, None)
    res.extend(rises / 1.0)
    # R vs displacement most monotonic at 950 Hz: above the resonance minimum (1000 Hz) the f_sr
    # crossing must show as a local rise of R between 17 and 100 kA/m (at least RISE_MV)
    r_hi = model_sweep(cfg, 1000.0)[i0 : i1 + 1, 2]
    res.append(max(0.0, RISE_MV - float(np.diff(r_hi).max())) / 0.5)
    h0 = TARGET_FSR_MIN_KAM
    fr = model_resonance(cfg, [h0 - 2.0, h0, h0 + 2.0])[:, 1]
    res.append((fr[1] - TARGET_FSR_HZ) / 5.0)  # 5 Hz per unit
    res.append((fr[2] - fr[0]) / 1.0)  # slope zero at the minimum
    res.extend(PRIOR_WEIGHT * np.asarray(theta))
    return np.asarray(res, dtype=float)


def fit(cfg: SimRigConfig, verbose: int = 1):
    starts = [float(_get(cfg, p)) for (p,) in FITTED]
    sol = least_squares(
        residuals,
        np.zeros(len(FITTED)),
        args=(cfg, starts),
        x_scale=0.1,
        diff_step=1e-4,
        verbose=verbose,
        max_nfev=400,
    )
    out = cfg
    for (path,), t, s in zip(FITTED, sol.x, starts):
        out = _set(out, path, s * math.exp(t))
    return out, sol


def update_yaml(path: Path, values: dict[str, float]) -> None:
    """Rewrite ``key: value`` lines of the nested ``rig:`` mapping in place (comments kept)."""
    lines = path.read_text().splitlines(keepends=True)
    stack: list[tuple[int, str]] = []
    done = set()
    for i, line in enumerate(lines):
        m = re.match(r"^(\s*)([A-Za-z_][A-Za-z0-9_]*):(\s*)([^#\n]*?)(\s*#.*)?$", line.rstrip("\n"))
        if not m:
            continue
        indent = len(m.group(1))
        while stack and stack[-1][0] >= indent:
            stack.pop()
        key = ".".join([k for _, k in stack] + [m.group(2)])
        if m.group(4) == "":
            stack.append((indent, m.group(2)))
            continue
        dotted = key[len("rig.") :] if key.startswith("rig.") else None
        if dotted in values:
            lines[i] = f"{m.group(1)}{m.group(2)}: {values[dotted]:.6g}{m.group(5) or ''}\n"
            done.add(dotted)
    missing = set(values) - done
    if missing:
        raise SystemExit(f"fit_sensing: keys not found in {path}: {sorted(missing)}")
    path.write_text("".join(lines))


def report(cfg: SimRigConfig) -> None:
    sweep = model_sweep(cfg)
    print("Fig. 8 sweep at 950 Hz (model at rest):")
    for h, x, r in sweep:
        print(f"  H_a {h:6.1f} kA/m   x {x:7.2f} um   R {r:7.1f} mV")
    print("Fig. 7 resonance:")
    for h, f in model_resonance(cfg):
        print(f"  H_a {h:6.1f} kA/m   f_sr {f:7.1f} Hz")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=None, help="configuration file (default config/sim.yaml)")
    ap.add_argument("--write", action="store_true", help="write the fitted values into the file")
    args = ap.parse_args(argv)
    path = Path(args.config) if args.config else ROOT / "config" / "sim.yaml"
    cfg = load_sim_config(path)
    print("before:")
    report(cfg)
    fitted, sol = fit(cfg)
    print(f"\nleast_squares: {sol.message} (cost {sol.cost:.4g}, {sol.nfev} evaluations)")
    print("after:")
    report(fitted)
    values = {p: float(_get(fitted, p)) for (p,) in FITTED}
    print("\nfitted values:")
    for k, v in values.items():
        print(f"  {k}: {v:.6g}   (was {float(_get(cfg, k)):.6g})")
    if args.write:
        update_yaml(path, values)
        print(f"written to {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
