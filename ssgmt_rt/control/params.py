"""The parameter file: every model the composite controller needs, with provenance.

Written by ``ssgmt calibrate``, read by the controller; :class:`ControlModels` holds the models,
:class:`ParamFileError` names a refused file, :func:`merge_models` joins calibrations made at
different temperatures. Contents and file format: docs/CONTROL.md, "The parameter file".
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import tempfile
import zipfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ssgmt_rt.config import ConfigError, FileWords, read_file_bytes

from .force import LoadModel
from .grnn import GRNN, INPUT_FIELDS
from .hysteresis import PIModel

__all__ = [
    "FORMAT",
    "VERSION",
    "ParamFileError",
    "LevelModels",
    "ControlModels",
    "save_models",
    "load_models",
    "load_models_bytes",
    "read_param_file",
    "merge_models",
    "attach_load_models",
]

FORMAT = "ssgmt-params"
# Version 2: displacements in the tared coordinate (each level's laser zeroed at its rest position,
# calibrate.rest_and_zero). A version-1 file holds the untared coordinate: read as version 2 it would
# be off by the tare (≈ 7 µm at 22 °C), so it is refused, not converted.
VERSION = 2

# Cost bounds of reading a file (a calibration is ~100 kB: 20 taps, 1000 GRNN centres per level).
# The controller evaluates every tap and centre each tick, so these bound the per-tick cost too.
MAX_FILE_BYTES = 16 * 1024 * 1024  # the file, and the sum of its entries once decompressed
MAX_ENTRIES = 256
MAX_TAPS = 1024
MAX_CENTRES = 20_000  # per calibrated temperature
MAX_LEVELS = 64
MAX_META_BYTES = 1024 * 1024  # the JSON document (its parse holds the GIL)
MAX_OPERATORS = 1024  # play operators of a hysteresis model


class ParamFileError(ConfigError):
    """A parameter file cannot be used (missing, corrupt, wrong format or version). ``key`` is the path."""


@dataclass(frozen=True)
class LevelModels:
    """The models calibrated at one temperature."""

    temperature_c: float  # mean measured rod temperature during this calibration
    forward: PIModel  # current (A) → displacement (µm)
    inverse: PIModel  # displacement (µm) → current (A)
    sensor: GRNN  # sample inputs → displacement (µm)
    sensor_temp_slope_um_per_c: float = 0.0  # ŷ = GRNN(x) + slope·(T − temperature_c)
    ambient_c: float | None = None  # the chamber setpoint, if known
    fit: dict = field(default_factory=dict)
    load: LoadModel | None = None  # self-sensing under load (control/force.py); None: unloaded only


@dataclass(frozen=True)
class ControlModels:
    levels: tuple[LevelModels, ...]
    g_fir: np.ndarray  # Ĝ taps, tap k ↔ command k + 1 ticks ago (sensed output)
    period_s: float
    sensing_delay_ticks: float = 0.0
    g_fir_ref: np.ndarray | None = None  # the same against the reference sensor
    open_loop: tuple[float, float] = (0.0, 1.0)  # displacement ≈ a + b·current (µm, µm/A)
    current_range_a: tuple[float, float] = (0.0, 1.0)
    displacement_range_um: tuple[float, float] = (0.0, 100.0)
    provenance: dict = field(default_factory=dict)

    def __post_init__(self):
        if not self.levels:
            raise ValueError("parameter set has no calibrated temperature")
        levels = tuple(sorted(self.levels, key=lambda lv: lv.temperature_c))
        temps = [lv.temperature_c for lv in levels]
        if any(b - a < 0.5 for a, b in zip(temps, temps[1:])):
            raise ValueError(f"calibrated temperatures must be at least 0.5 °C apart, got {temps}")
        names = {lv.sensor.input_names for lv in levels}
        if len(names) > 1:
            raise ValueError(
                f"every level's self-sensing network must use the same inputs, got {sorted(names)}"
            )
        object.__setattr__(self, "levels", levels)
        object.__setattr__(self, "g_fir", np.asarray(self.g_fir, dtype=float).ravel())
        if self.g_fir_ref is not None:
            object.__setattr__(self, "g_fir_ref", np.asarray(self.g_fir_ref, dtype=float).ravel())

    @property
    def temperatures_c(self) -> tuple[float, ...]:
        return tuple(lv.temperature_c for lv in self.levels)

    @property
    def taps(self) -> int:
        return int(self.g_fir.size)

    @property
    def sensor_inputs(self) -> tuple[str, ...]:
        return self.levels[0].sensor.input_names


# ------------------------------------------------------------------------------------------------
# Writing
# ------------------------------------------------------------------------------------------------


def _checksum(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(name.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _to_arrays(models: ControlModels) -> dict[str, np.ndarray]:
    arrays: dict[str, np.ndarray] = {}
    levels_meta = []
    for i, lv in enumerate(models.levels):
        net = lv.sensor.to_dict()
        for key in ("centres", "targets", "mean", "std"):
            arrays[f"level{i}.sensor.{key}"] = np.asarray(net[key], dtype=float)
        levels_meta.append(
            {
                "temperature_c": lv.temperature_c,
                "ambient_c": lv.ambient_c,
                "forward": lv.forward.to_dict(),
                "inverse": lv.inverse.to_dict(),
                "sensor": {"sigma": net["sigma"], "input_names": net["input_names"]},
                "sensor_temp_slope_um_per_c": lv.sensor_temp_slope_um_per_c,
                "fit": lv.fit,
                **({"load": lv.load.to_dict()} if lv.load is not None else {}),
            }
        )
    arrays["g_fir"] = models.g_fir
    if models.g_fir_ref is not None:
        arrays["g_fir_ref"] = models.g_fir_ref
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "period_s": models.period_s,
        "sensing_delay_ticks": models.sensing_delay_ticks,
        "open_loop": list(models.open_loop),
        "current_range_a": list(models.current_range_a),
        "displacement_range_um": list(models.displacement_range_um),
        "levels": levels_meta,
        "provenance": models.provenance,
    }
    arrays["meta"] = np.frombuffer(
        json.dumps(meta, sort_keys=True, default=_json_default).encode(), dtype=np.uint8
    )
    return arrays


def _json_default(obj: Any):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def save_models(models: ControlModels, path: str | Path) -> Path:
    """Write ``models`` to ``path`` atomically (temp file + fsync + rename); returns the path."""
    path = Path(path)
    arrays = _to_arrays(models)
    arrays["checksum"] = np.frombuffer(_checksum(arrays).encode(), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]  # numpy's stub has no **arrays after a file
    folder = path.parent if str(path.parent) else Path(".")
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(buf.getvalue())
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return path


# ------------------------------------------------------------------------------------------------
# Reading
# ------------------------------------------------------------------------------------------------


#: the parameter file's words for config.read_file_bytes's refusals
_PARAM_FILE_WORDS = FileWords(
    missing="cannot read parameter file: {reason}",
    unreadable="cannot read parameter file: {reason}",
    not_regular="not a regular file (a parameter file is a .npz file)",
    too_large="file of {size} bytes exceeds the limit of {limit} bytes for a parameter file",
    grew="file exceeds the limit of {limit} bytes for a parameter file",
)


def read_param_file(path: str | Path, max_bytes: int = MAX_FILE_BYTES) -> bytes:
    """The bytes of a parameter file: a regular file of at most ``max_bytes`` (a device, FIFO or
    directory is refused without blocking; the read stops at the cap even if the file grows)."""
    return read_file_bytes(path, str(path), max_bytes, error=ParamFileError, words=_PARAM_FILE_WORDS)


def _read_npz(raw: bytes, key: str, max_bytes: int) -> dict[str, np.ndarray]:
    """The arrays of an .npz, each entry's size checked before it is decompressed (the zip's
    declared sizes, which the reader enforces) and each array's header before it is allocated."""
    try:
        with zipfile.ZipFile(io.BytesIO(raw)) as zf:
            infos = zf.infolist()
            if len(infos) > MAX_ENTRIES:
                raise ParamFileError(key, f"{len(infos)} entries, at most {MAX_ENTRIES} allowed")
            total = sum(i.file_size for i in infos)
            if total > max_bytes:
                raise ParamFileError(
                    key, f"entries of {total} bytes once decompressed exceed the limit of {max_bytes} bytes"
                )
            arrays = {}
            for info in infos:
                name = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
                data = io.BytesIO(zf.read(info))
                version = np.lib.format.read_magic(data)
                shape, fortran, dtype = (
                    np.lib.format.read_array_header_1_0(data)
                    if version == (1, 0)
                    else np.lib.format.read_array_header_2_0(data)
                )
                need = math.prod(shape) * dtype.itemsize
                if dtype.hasobject or need > len(data.getbuffer()) - data.tell():
                    raise ParamFileError(
                        key,
                        f"entry {name!r}: its header claims {shape} "
                        f"{dtype} but the entry holds less (corrupt)",
                    )
                data.seek(0)
                arrays[name] = np.lib.format.read_array(data, allow_pickle=False)
            return arrays
    except ParamFileError:
        raise
    except (
        zipfile.BadZipFile,
        zipfile.LargeZipFile,
        ValueError,
        OSError,
        EOFError,
        KeyError,
        NotImplementedError,
        RuntimeError,
    ) as exc:
        raise ParamFileError(key, f"not a readable parameter file (corrupt or wrong format): {exc}") from None


def _check_model_sizes(key: str, arrays: dict[str, np.ndarray]) -> None:
    for name, a in arrays.items():
        if name in ("meta", "checksum"):
            continue
        if a.dtype.kind not in "fiu":
            raise ParamFileError(key, f"entry {name!r} must hold numbers, got dtype {a.dtype}")
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise ParamFileError(key, f"entry {name!r} holds non-finite values (NaN or inf)")
    for name in ("g_fir", "g_fir_ref"):
        if name in arrays and arrays[name].size > MAX_TAPS:
            raise ParamFileError(key, f"{name} has {arrays[name].size} taps, at most {MAX_TAPS} allowed")
    for name, a in arrays.items():
        if name.endswith(".sensor.centres") and a.shape[:1] and a.shape[0] > MAX_CENTRES:
            raise ParamFileError(key, f"{name} has {a.shape[0]} centres, at most {MAX_CENTRES} allowed")


def load_models(path: str | Path, max_bytes: int = MAX_FILE_BYTES) -> ControlModels:
    """Read a parameter file; refuses (ParamFileError naming the file) anything not intact, not a
    regular file, or over a size bound (file, entries, taps, centres)."""
    return load_models_bytes(read_param_file(path, max_bytes), str(path), max_bytes)


def load_models_bytes(raw: bytes, key: str, max_bytes: int = MAX_FILE_BYTES) -> ControlModels:
    """:func:`load_models` of a file's bytes (read with :func:`read_param_file`); ``key`` names it."""
    arrays = _read_npz(raw, key, max_bytes)
    if "meta" not in arrays or "checksum" not in arrays:
        raise ParamFileError(key, "not a parameter file (no meta/checksum entries)")
    stored = bytes(arrays.pop("checksum")).decode(errors="replace")
    actual = _checksum(arrays)
    if stored != actual:
        raise ParamFileError(
            key,
            "checksum mismatch: the file is corrupt or was edited "
            f"(stored {stored[:12]}…, computed {actual[:12]}…)",
        )
    if arrays["meta"].nbytes > MAX_META_BYTES:
        raise ParamFileError(
            key, f"meta entry of {arrays['meta'].nbytes} bytes exceeds the limit of {MAX_META_BYTES} bytes"
        )
    try:
        meta = json.loads(bytes(arrays["meta"]).decode())
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise ParamFileError(key, f"meta entry is not JSON: {exc}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ParamFileError(
            key, f"not an {FORMAT} file (format {meta.get('format') if isinstance(meta, dict) else None!r})"
        )
    if meta.get("version") != VERSION:
        raise ParamFileError(
            key,
            f"parameter file version {meta.get('version')!r}, this software reads "
            f"version {VERSION}: re-run ssgmt calibrate",
        )
    _check_model_sizes(key, arrays)
    if not isinstance(meta.get("levels"), list) or len(meta["levels"]) > MAX_LEVELS:
        raise ParamFileError(key, f"meta.levels must be a list of at most {MAX_LEVELS} levels")
    try:
        levels = []
        for i, lm in enumerate(meta["levels"]):
            for which in ("forward", "inverse"):
                if len(lm[which]["r"]) > MAX_OPERATORS:
                    raise ParamFileError(
                        key,
                        f"meta.levels[{i}].{which} has {len(lm[which]['r'])} "
                        f"operators, at most {MAX_OPERATORS} allowed",
                    )
            sensor = GRNN(
                arrays[f"level{i}.sensor.centres"],
                arrays[f"level{i}.sensor.targets"],
                float(lm["sensor"]["sigma"]),
                mean=arrays[f"level{i}.sensor.mean"],
                std=arrays[f"level{i}.sensor.std"],
                input_names=tuple(lm["sensor"]["input_names"]),
            )
            levels.append(
                LevelModels(
                    temperature_c=float(lm["temperature_c"]),
                    forward=PIModel.from_dict(lm["forward"]),
                    inverse=PIModel.from_dict(lm["inverse"]),
                    sensor=sensor,
                    sensor_temp_slope_um_per_c=float(lm.get("sensor_temp_slope_um_per_c", 0.0)),
                    ambient_c=lm.get("ambient_c"),
                    fit=dict(lm.get("fit", {})),
                    load=LoadModel.from_dict(lm["load"]) if lm.get("load") else None,
                )
            )
        return ControlModels(
            levels=tuple(levels),
            g_fir=arrays["g_fir"],
            period_s=float(meta["period_s"]),
            sensing_delay_ticks=float(meta["sensing_delay_ticks"]),
            g_fir_ref=arrays.get("g_fir_ref"),
            open_loop=tuple(meta["open_loop"]),
            current_range_a=tuple(meta["current_range_a"]),
            displacement_range_um=tuple(meta["displacement_range_um"]),
            provenance=dict(meta.get("provenance", {})),
        )
    except KeyError as exc:
        raise ParamFileError(key, f"parameter file lacks entry {exc}") from None
    except (TypeError, ValueError, AttributeError, IndexError) as exc:
        raise ParamFileError(key, f"parameter file has an invalid model: {exc}") from None


def merge_models(base: ControlModels, new: ControlModels, *, replace_within_c: float = 2.0) -> ControlModels:
    """Combine two calibrations: ``new``'s levels are added to ``base``'s, replacing any base level
    within ``replace_within_c`` of one of them. The dynamic model (Ĝ, sensing delay) and ranges come
    from ``new`` (the latest measurement); provenance keeps both histories."""
    if abs(base.period_s - new.period_s) > 1e-12:
        raise ValueError(
            f"cannot merge calibrations made at different loop periods "
            f"({base.period_s} s and {new.period_s} s)"
        )
    if base.sensor_inputs != new.sensor_inputs:
        raise ValueError(
            f"cannot merge: self-sensing inputs differ ({base.sensor_inputs} vs {new.sensor_inputs})"
        )
    kept = [
        lv
        for lv in base.levels
        if all(abs(lv.temperature_c - n.temperature_c) > replace_within_c for n in new.levels)
    ]
    history = list(base.provenance.get("history", [])) + [
        {k: v for k, v in base.provenance.items() if k != "history"}
    ]
    prov = dict(new.provenance)
    prov["history"] = history
    lo = min(base.current_range_a[0], new.current_range_a[0])
    hi = max(base.current_range_a[1], new.current_range_a[1])
    dlo = min(base.displacement_range_um[0], new.displacement_range_um[0])
    dhi = max(base.displacement_range_um[1], new.displacement_range_um[1])
    return replace(
        new,
        levels=tuple(kept) + tuple(new.levels),
        current_range_a=(lo, hi),
        displacement_range_um=(dlo, dhi),
        provenance=prov,
    )


def attach_load_models(base: ControlModels, loads, *, within_c: float = 3.0) -> ControlModels:
    """``base`` with load models (``[(temperature_c, LoadModel)]``, a load calibration made later)
    attached to the level nearest each temperature; a load model farther than ``within_c`` from
    every level is refused (ValueError naming both)."""
    levels = list(base.levels)
    for temp, model in loads:
        k = min(range(len(levels)), key=lambda j: abs(levels[j].temperature_c - temp))
        if abs(levels[k].temperature_c - temp) > within_c:
            raise ValueError(
                f"the load calibration at {temp:.1f} °C has no level within {within_c:g} °C "
                f"(levels at {', '.join(f'{lv.temperature_c:.1f}' for lv in levels)} °C)"
            )
        unknown = [n for n in model.input_names if n not in INPUT_FIELDS]
        if unknown or "current" not in model.input_names:
            raise ValueError(
                f"the load model's inputs {model.input_names} must be sample fields "
                f"({', '.join(INPUT_FIELDS)}) and include the current"
            )
        levels[k] = replace(levels[k], load=model)
    return replace(base, levels=tuple(levels))
