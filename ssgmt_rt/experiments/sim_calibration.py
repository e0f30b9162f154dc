"""The rig and the models of ``ssgmt simulate``: the scenario's rig built from the configuration
(the simulated rig shaped by the scenario's seed, spread and temperature), and ``calibration: auto``
(``ssgmt calibrate``'s experiments on a fresh unit of the same rig, cached under
``$SSGMT_CACHE_DIR``, keyed by the rig, the calibration settings and the source of the code that
produces it).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable

from drivers.registry import rig_from_config
from drivers.sim import lockin
from drivers.sim.process_config import split_process_section
from drivers.sim.rig import SimRig, SimRigConfig
from ssgmt_rt.config import load_section, to_mapping
from ssgmt_rt.control.params import ParamFileError, load_models, save_models
from ssgmt_rt.experiments import spindle_scoring
from ssgmt_rt.experiments.calibrate.config import CalibrationConfig
from ssgmt_rt.experiments.calibrate.runner import run_calibration, sim_chamber

Progress = Callable[[str, float], None]


def _source_digest() -> str:
    """A digest of the code that produces a calibration (sim rig + experiments + control core):
    its Python and C sources, and whether the C accelerators are built (the lock-in's product sums
    in another order there: equal to rounding, not bit for bit)."""
    root = Path(__file__).resolve().parents[2]
    # where the rig runs (in a process of its own or not): never the calibration's business
    hosting = {root / "drivers/sim/process.py", root / "drivers/sim/process_config.py"}
    h = hashlib.sha256()
    for sub in (
        "drivers/sim",
        "ssgmt_rt/control",
        "ssgmt_rt/experiments/calibrate",
        "ssgmt_rt/experiments/calibrate_load.py",
        "ssgmt_rt/runtime/loop.py",
    ):
        p = root / sub
        files = sorted([*p.rglob("*.py"), *p.rglob("*.c")]) if p.is_dir() else [p]
        for f in files:
            if f.exists() and f not in hosting:
                h.update(f.name.encode())
                h.update(f.read_bytes())
    h.update(b"accelerated" if lockin._fast is not None else b"python")
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    return Path(os.environ.get("SSGMT_CACHE_DIR") or Path.home() / ".cache" / "ssgmt-rt")


def _is_sim(config: dict) -> bool:
    return (config.get("rig") or {}).get("driver", "sim") == "sim"


def _sim_rig_config(config: dict, config_path: Path, **overrides: Any):
    section, _ = split_process_section(config.get("rig"), "rig")  # hosting, not physics
    section.pop("driver", None)
    cfg = load_section(SimRigConfig, section, "rig")
    return replace(cfg, **overrides)


def build_rig(
    config: dict,
    config_path: Path,
    *,
    seed: int,
    variation: float,
    ambient_c: float | None = None,
    time_compression: float = 1.0,
    spindle: dict | None = None,
):
    """The rig of ``config``. The scenario's ``rig:`` entries (seed, spread, chamber temperature)
    shape the simulated rig; any other rig (the lab rig, on fakes or real) is built as configured.
    ``time_compression`` divides the rod's heat capacity and the thermocouple's lag (thermal time
    runs that much faster than the loop's)."""
    if _is_sim(config):
        extra = {} if ambient_c is None else {"ambient_c": ambient_c}
        cfg = _sim_rig_config(config, config_path, seed=seed, variation=variation, **extra)
        if spindle:  # a spindle scenario's speed and encoder (drivers/sim/spindle.py)
            cfg = replace(cfg, spindle=spindle_scoring.spindle_params(spindle, cfg.spindle))
        if time_compression != 1.0:
            th, se = cfg.plant.thermal, cfg.sensors
            cfg = replace(
                cfg,
                plant=replace(
                    cfg.plant, thermal=replace(th, c_th_j_per_k=th.c_th_j_per_k / time_compression)
                ),
                sensors=replace(se, thermocouple_tau_s=se.thermocouple_tau_s / time_compression),
            )
        return SimRig(cfg)
    return rig_from_config(config["rig"], "rig")


def auto_calibration(
    config: dict, config_path: Path, *, seed: int, variation: float, progress: Progress | None = None
) -> tuple[Any, Path, bool]:
    """The parameter set for this unit: from the cache, or calibrated now (then cached).
    Returns (models, path, from_cache). A rig without a chamber is calibrated at one temperature."""
    rig = build_rig(config, config_path, seed=seed, variation=variation)
    chamber = sim_chamber(rig)
    cal_section = dict(config.get("calibration") or {})
    if chamber is None:
        cal_section.setdefault("temperatures_c", [float(getattr(rig, "ambient_c", 22.0))])
        cal_section["temperatures_c"] = cal_section["temperatures_c"][:1]
    cal_cfg = load_section(CalibrationConfig, cal_section, "calibration")
    rig_doc = to_mapping(rig.config) if hasattr(rig, "config") else config.get("rig")
    key_doc = json.dumps(
        {
            "rig": rig_doc,
            "seed": seed,
            "variation": variation,
            "cal": to_mapping(cal_cfg),
            "code": _source_digest(),
        },
        sort_keys=True,
        default=str,
    )
    key = hashlib.sha256(key_doc.encode()).hexdigest()[:20]
    path = cache_dir() / f"cal-{key}.npz"
    if path.exists():
        try:
            return load_models(path), path, True
        except ParamFileError as exc:  # a corrupt cache entry is recalibrated, not trusted
            print(f"simulate: ignoring cached calibration: {exc}", file=sys.stderr)
    models, _ = run_calibration(
        rig,
        cal_cfg,
        chamber=chamber,
        progress=progress,
        rig_name=str((config.get("rig") or {}).get("driver", "sim")),
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    save_models(models, path)
    return models, path, False
