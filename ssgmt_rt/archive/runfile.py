"""The run file: one HDF5 file per run (docs/ARCHIVE.md has the layout).

    /                attributes: format, format_version, id, kind, complete, the context and the
                     run's figures (a dict or list attribute is JSON, its name ending in _json;
                     '' means not known)
    /columns/NAME    one 1-D dataset per telemetry column, chunked and resizable; attributes
                     unit, to_si (value × to_si is SI), and enum_json for state / mode
    /gaps            (n, 2) int64: first missing tick, ticks missing
    /events          UTF-8 JSON strings: the telemetry events during the run

:class:`RunWriter` appends while the run goes on and writes + flushes every ``flush_s``: the file
is touched only then, so a crash at any other moment leaves it readable up to the last flush.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import subprocess
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

FORMAT = "ssgmt-run"
FORMAT_VERSION = 1
SUFFIX = ".h5"
#: run ids: UTC start time to the millisecond, the kind, a counter if needed
ID_RE = re.compile(r"^\d{8}T\d{6}\.\d{3}Z-[a-z_]+(-\d+)?$")
KINDS = ("track", "setpoint", "identify", "calibrate", "experiment", "simulate", "capture", "blackbox")

#: unit of a column from its name's suffix (the project's naming rule), and the factor to SI
_UNITS = (
    ("_um", "µm", 1e-6),
    ("_us", "µs", 1e-6),
    ("_a", "A", 1.0),
    ("_v", "V", 1.0),
    ("_rad", "rad", 1.0),
    ("_c", "°C", 1.0),
    ("_n", "N", 1.0),
    ("_s", "s", 1.0),
    ("_hz", "Hz", 1.0),
    ("_pct", "%", 0.01),
)


class ArchiveError(Exception):
    """A run file could not be written or read (the message names the file)."""


def column_unit(name: str) -> tuple[str, float]:
    for suffix, unit, to_si in _UNITS:
        if name.endswith(suffix):
            return unit, to_si
    return "", 1.0


def h5py_module():
    try:
        import h5py
    except ImportError:
        raise ArchiveError("needs h5py, which is not installed: pip install 'ssgmt-rt[archive]'") from None
    return h5py


def new_run_id(kind: str, t_wall: float, folder: Path | None = None) -> str:
    stamp = datetime.fromtimestamp(t_wall, timezone.utc).strftime("%Y%m%dT%H%M%S.%f")[:-3] + "Z"
    rid = f"{stamp}-{kind}"
    if folder is not None:
        n = 2
        base = rid
        while (folder / (rid + SUFFIX)).exists() or (folder / (rid + SUFFIX + ".part")).exists():
            rid = f"{base}-{n}"
            n += 1
    return rid


def wall_iso(t: float | None) -> str:
    if t is None or not math.isfinite(t):
        return ""
    return datetime.fromtimestamp(t, timezone.utc).isoformat(timespec="milliseconds")


def sha256_file(path: str | Path, max_bytes: int = 1 << 30) -> str:
    h = hashlib.sha256()
    n = 0
    with open(path, "rb") as fh:
        while chunk := fh.read(1 << 20):
            n += len(chunk)
            if n > max_bytes:
                return ""
            h.update(chunk)
    return h.hexdigest()


_GIT: dict[str, str] = {}


def git_commit() -> str:
    """The commit of the source tree this package runs from, '' when it is not a git checkout."""
    if "commit" not in _GIT:
        root = Path(__file__).resolve().parents[2]
        commit = ""
        if (root / ".git").exists():
            try:
                r = subprocess.run(
                    ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5
                )
                if r.returncode == 0:
                    commit = r.stdout.strip()
                    dirty = subprocess.run(
                        ["git", "-C", str(root), "status", "--porcelain", "-uno"],
                        capture_output=True,
                        text=True,
                        timeout=5,
                    )
                    if dirty.returncode == 0 and dirty.stdout.strip():
                        commit += "-dirty"
            except (OSError, subprocess.SubprocessError):
                commit = ""
        _GIT["commit"] = commit
    return _GIT["commit"]


def serials_of(identity: Any) -> str:
    """``status.rig.identity`` in one line for h5dump and ``runs show``: ``device=serial`` each
    (``device=model`` where a device reports no serial), '' when the rig reports nothing."""
    if not isinstance(identity, dict):
        return ""
    out = []
    for dev, ident in sorted(identity.items()):
        if isinstance(ident, dict):
            what = ident.get("serial") or ident.get("signature") or ident.get("model") or ident.get("target")
            if what:
                out.append(f"{dev}={what}")
    return " ".join(out)


def _attr(value: Any) -> Any:
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return np.bool_(value)
    if isinstance(value, (int, np.integer)):
        return np.int64(value)
    if isinstance(value, (float, np.floating)):
        return np.float64(value)
    if isinstance(value, str):
        return value
    raise TypeError(f"attribute of type {type(value).__name__}")


def set_attrs(obj, attrs: Mapping[str, Any]) -> None:
    """Write ``attrs`` on an h5py object: dicts and lists as JSON under ``NAME_json``."""
    for k, v in attrs.items():
        if isinstance(v, (dict, list, tuple)):
            obj.attrs[k if k.endswith("_json") else f"{k}_json"] = json.dumps(v, default=str, sort_keys=True)
        else:
            obj.attrs[k] = _attr(v)


def get_attrs(obj) -> dict[str, Any]:
    """The attributes of an h5py object as Python values (``NAME_json`` decoded as ``NAME``)."""
    out: dict[str, Any] = {}
    for k, v in obj.attrs.items():
        if isinstance(v, bytes):
            v = v.decode("utf-8", "replace")
        if isinstance(v, np.generic):
            v = v.item()
        if k.endswith("_json") and isinstance(v, str):
            try:
                out[k[:-5]] = json.loads(v)
                continue
            except ValueError:
                pass
        out[k] = v
    return out


def compute_figures(cols: Mapping[str, np.ndarray], period_s: float | None = None) -> dict[str, Any]:
    """The run's figures from its columns: length, error and tracking RMS / max, timing."""
    fig: dict[str, Any] = {}
    tick = np.asarray(cols.get("tick", np.empty(0)))
    fig["rows"] = int(tick.size)
    if tick.size:
        fig["first_tick"], fig["last_tick"] = int(tick[0]), int(tick[-1])
    t = np.asarray(cols.get("t_s", np.empty(0)), dtype=float)
    fig["duration_s"] = float(t[-1] - t[0]) if t.size > 1 else 0.0

    def rms_max(prefix: str, e: np.ndarray) -> None:
        e = e[np.isfinite(e)]
        if e.size:
            fig[f"{prefix}_rms_um"] = float(np.sqrt(np.mean(e * e)))
            fig[f"{prefix}_max_abs_um"] = float(np.max(np.abs(e)))

    if "error_um" in cols:
        rms_max("error", np.asarray(cols["error_um"], dtype=float))
    truth = "reference_um" if "reference_um" in cols else "true_um" if "true_um" in cols else None
    if "desired_um" in cols and truth:
        rms_max("tracking", np.asarray(cols["desired_um"], float) - np.asarray(cols[truth], float))
    for key in ("late_us", "compute_us"):
        if key in cols:
            v = np.asarray(cols[key], dtype=float)
            v = v[np.isfinite(v)]
            if v.size:
                fig[f"{key[:-3]}_p99_us"] = float(np.percentile(v, 99))
                fig[f"{key[:-3]}_max_us"] = float(np.max(v))
    if period_s and "late_us" in cols and "compute_us" in cols:
        busy = np.asarray(cols["late_us"], float) + np.asarray(cols["compute_us"], float)
        fig["overruns"] = int(np.count_nonzero(busy > period_s * 1e6))
    return fig


class RunWriter:
    """One run file written while the run goes on (see the module docstring).

    ``columns``: (name, dtype) pairs; ``attrs``: the context, written at once. ``append`` buffers
    rows in memory; ``maybe_flush`` writes them and flushes the file every ``flush_s``;
    ``close(**attrs)`` writes the rest, the figures and ``complete = True``. Every failure to
    write is an :class:`ArchiveError` naming the file.
    """

    def __init__(
        self,
        path: str | Path,
        columns: Sequence[tuple[str, str]],
        attrs: Mapping[str, Any],
        *,
        flush_s: float = 1.0,
        enums: Mapping[str, list] | None = None,
        period_s: float | None = None,
        chunk_rows: int = 4096,
        compress: bool = False,
        clock=time.monotonic,
    ):
        h5py = h5py_module()
        self.path = Path(path)
        self.flush_s = float(flush_s)
        self.period_s = period_s
        self.clock = clock
        self.columns = [(n, np.dtype(d)) for n, d in columns]
        self._bufs: dict[str, list[np.ndarray]] = {n: [] for n, _ in self.columns}
        self._gaps: list[tuple[int, int]] = []
        self._events: list[str] = []
        self.rows = 0
        self.gap_count = 0
        self.gap_ticks = 0
        self.closed = False
        self._last_flush = clock()
        try:
            self.f = h5py.File(self.path, "w-", locking=False)  # readers do not lock either
        except (OSError, ValueError) as exc:
            raise ArchiveError(f"{self.path}: cannot create: {_reason(exc)}") from None
        try:
            set_attrs(
                self.f, {"format": FORMAT, "format_version": FORMAT_VERSION, "complete": False, **attrs}
            )
            g = self.f.create_group("columns")
            kw = {"compression": "gzip", "compression_opts": 4, "shuffle": True} if compress else {}
            for name, dt in self.columns:
                ds = g.create_dataset(
                    name, shape=(0,), maxshape=(None,), chunks=(chunk_rows,), dtype=dt, **kw
                )
                unit, to_si = column_unit(name)
                ds.attrs["unit"] = unit
                ds.attrs["to_si"] = to_si
                if enums and name in enums:
                    ds.attrs["enum_json"] = json.dumps(list(enums[name]))
            gaps = self.f.create_dataset(
                "gaps", shape=(0, 2), maxshape=(None, 2), chunks=(256, 2), dtype="<i8"
            )
            gaps.attrs["columns"] = "first_tick, n_ticks"
            self.f.create_dataset(
                "events", shape=(0,), maxshape=(None,), chunks=(64,), dtype=h5py.string_dtype("utf-8")
            )
            self.f.flush()
        except Exception as exc:
            self._abandon()
            raise ArchiveError(f"{self.path}: cannot write: {_reason(exc)}") from None

    # -- while the run goes on ----------------------------------------------------------------------
    def append(self, cols: Mapping[str, np.ndarray]) -> None:
        n = len(cols["tick"])
        if n == 0:
            return
        for name, dt in self.columns:
            v = cols.get(name)
            if v is None:
                v = np.full(n, np.nan if dt.kind == "f" else 0, dtype=dt)
            self._bufs[name].append(np.array(v, dtype=dt, copy=True))

    def add_gap(self, first_tick: int, n_ticks: int) -> None:
        self._gaps.append((int(first_tick), int(n_ticks)))
        self.gap_count += 1
        self.gap_ticks += int(n_ticks)

    def add_event(self, event: Mapping[str, Any]) -> None:
        self._events.append(json.dumps(dict(event), default=str, sort_keys=True))

    def set_attrs(self, **attrs) -> None:
        try:
            set_attrs(self.f, attrs)
        except Exception as exc:
            raise ArchiveError(f"{self.path}: cannot write: {_reason(exc)}") from None

    def maybe_flush(self) -> bool:
        if self.clock() - self._last_flush >= self.flush_s:
            self.flush()
            return True
        return False

    #: a flush needs this much free space beyond its rows (HDF5's metadata, the chunk being filled)
    MIN_FREE_BYTES = 1 << 20

    def _check_space(self) -> None:
        """Refuse a flush the disk cannot hold before HDF5 half-writes it (the file then stays as
        it was at the last flush)."""
        try:
            st = os.statvfs(self.path.parent)
        except OSError:
            return
        need = sum(sum(p.nbytes for p in parts) for parts in self._bufs.values()) + self.MIN_FREE_BYTES
        if st.f_bavail * st.f_frsize < need:
            raise ArchiveError(
                f"{self.path}: cannot write: No space left on device "
                f"({st.f_bavail * st.f_frsize} bytes free, a flush needs {need})"
            )

    def flush(self) -> None:
        self._last_flush = self.clock()
        self._check_space()
        try:
            n = 0
            for name, _ in self.columns:
                parts = self._bufs[name]
                if not parts:
                    continue
                data = np.concatenate(parts) if len(parts) > 1 else parts[0]
                ds = self.f["columns"][name]
                ds.resize((self.rows + data.size,))
                ds[self.rows :] = data
                n = data.size
                parts.clear()
            self.rows += n
            for key, items in (("gaps", self._gaps), ("events", self._events)):
                if items:
                    ds = self.f[key]
                    old = ds.shape[0]
                    ds.resize((old + len(items),) + ds.shape[1:])
                    ds[old:] = np.asarray(items, dtype="<i8") if key == "gaps" else items
                    items.clear()
            self.f.attrs["rows"] = np.int64(self.rows)
            self.f.attrs["gap_count"] = np.int64(self.gap_count)
            self.f.attrs["gap_ticks"] = np.int64(self.gap_ticks)
            self.f.flush()
        except Exception as exc:
            raise ArchiveError(f"{self.path}: cannot write: {_reason(exc)}") from None

    def close(self, end_tick: int | None = None, **attrs) -> Path:
        """Write what is buffered, the figures, ``attrs`` and ``complete``; close. With
        ``end_tick``, rows from that tick on (appended before the end was known) are dropped."""
        if self.closed:
            return self.path
        try:
            self.flush()
            if end_tick is not None and self.rows:
                ticks = self.f["columns"]["tick"]
                tail = ticks[max(0, self.rows - 100_000) :]
                keep = self.rows - int(np.count_nonzero(tail >= end_tick))
                if keep < self.rows:
                    for name, _ in self.columns:
                        self.f["columns"][name].resize((keep,))
                    self.rows = keep
                    self.f.attrs["rows"] = np.int64(keep)
            cols = {
                name: self.f["columns"][name][...]
                for name, _ in self.columns
                if name
                in (
                    "tick",
                    "t_s",
                    "error_um",
                    "desired_um",
                    "reference_um",
                    "true_um",
                    "late_us",
                    "compute_us",
                )
            }
            set_attrs(self.f, {"figures": compute_figures(cols, self.period_s), **attrs, "complete": True})
            self.f.close()
        except ArchiveError:
            self._abandon()
            raise
        except Exception as exc:
            self._abandon()
            raise ArchiveError(f"{self.path}: cannot write: {_reason(exc)}") from None
        self.closed = True
        return self.path

    def _abandon(self) -> None:
        """Close without marking complete, ignoring errors (the disk is full, the file gone)."""
        self.closed = True
        try:
            self.f.close()
        except Exception:
            pass


def _reason(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    text = " ".join(str(exc).split())
    m = re.search(r"error message = '([^']*)'", text)  # HDF5's report of a failed write
    if m:
        return m.group(1)
    return text[:200] or type(exc).__name__


def write_window(
    folder: str | Path,
    kind: str,
    columns: Sequence[tuple[str, str]],
    cols: Mapping[str, np.ndarray],
    attrs: Mapping[str, Any],
    *,
    enums: Mapping[str, list] | None = None,
    events: Iterable[Mapping] = (),
    gaps: Iterable[tuple[int, int]] = (),
    t_wall: float | None = None,
    period_s: float | None = None,
) -> Path:
    """A whole window (black box, capture, a simulation) as one run file, made under a temporary
    name and renamed: it appears complete or not at all."""
    folder = Path(folder)
    t_wall = time.time() if t_wall is None else t_wall
    rid = new_run_id(kind, t_wall, folder)
    final = folder / (rid + SUFFIX)
    part = folder / (rid + SUFFIX + ".part")
    try:
        w = RunWriter(
            part,
            columns,
            {"id": rid, "kind": kind, **attrs},
            flush_s=math.inf,
            enums=enums,
            period_s=period_s,
            compress=True,
        )
        w.append(cols)
        for first, n in gaps:
            w.add_gap(first, n)
        for e in events:
            w.add_event(e)
        w.close()
        os.replace(part, final)
    except BaseException:
        try:
            part.unlink()
        except OSError:
            pass
        raise
    return final


# -- reading ---------------------------------------------------------------------------------------
def open_file(path: str | Path):
    """An h5py File for reading that does not take HDF5's file lock (a run in progress is open
    for writing in the recorder)."""
    h5py = h5py_module()
    try:
        return h5py.File(path, "r", locking=False)
    except (OSError, ValueError) as exc:
        raise ArchiveError(f"{path}: cannot read: {_reason(exc)}") from None


def run_info(path: str | Path) -> dict[str, Any]:
    """The root attributes of a run file, plus ``path``, ``bytes`` and the columns' names."""
    path = Path(path)
    with open_file(path) as f:
        if f.attrs.get("format") not in (FORMAT, FORMAT.encode()):
            raise ArchiveError(f"{path}: not a run file (no format = {FORMAT!r} attribute)")
        info = get_attrs(f)
        info["columns"] = sorted(f["columns"].keys()) if "columns" in f else []
        if "rows" not in info and "columns" in f and "tick" in f["columns"]:
            info["rows"] = int(f["columns"]["tick"].shape[0])
    info["path"] = str(path)
    info["bytes"] = path.stat().st_size
    return info


def load_run(path: str | Path, columns: Iterable[str] | None = None) -> dict[str, Any]:
    """``{"info", "cols", "enums", "gaps", "events"}`` of a run file (``columns``: only these)."""
    path = Path(path)
    info = run_info(path)
    with open_file(path) as f:
        try:
            names = (
                list(f["columns"].keys()) if columns is None else [c for c in columns if c in f["columns"]]
            )
            cols, enums = {}, {}
            n = min((f["columns"][c].shape[0] for c in names), default=0)  # equal unless torn
            for c in names:
                ds = f["columns"][c]
                cols[c] = ds[:n]
                if "enum_json" in ds.attrs:
                    enums[c] = json.loads(ds.attrs["enum_json"])
            gaps = f["gaps"][...] if "gaps" in f else np.empty((0, 2), dtype=np.int64)
            events = []
            for raw in f["events"][...] if "events" in f else []:
                text = raw.decode("utf-8", "replace") if isinstance(raw, bytes) else str(raw)
                try:
                    events.append(json.loads(text))
                except ValueError:
                    events.append({"raw": text})
        except (OSError, KeyError, ValueError) as exc:
            raise ArchiveError(f"{path}: cannot read: {_reason(exc)}") from None
    return {"info": info, "cols": cols, "enums": enums, "gaps": gaps, "events": events}


def run_files(folder: str | Path) -> list[Path]:
    """The run files in ``folder`` (names of the archive's own form), oldest first."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if p.suffix == SUFFIX and ID_RE.match(p.stem) and p.is_file())


def archive_simulation(
    folder: str | Path,
    rec: Any,
    report: Mapping[str, Any],
    scenario_path: str | Path,
    config_path: str | Path | None,
    t_wall0: float,
) -> Path:
    """A ``ssgmt simulate`` run (its Recording and report) as a run file of kind ``simulate``."""
    import getpass

    from ssgmt_rt import __version__
    from ssgmt_rt.config import default_config_path

    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ArchiveError(f"--archive: {folder}: cannot create: {_reason(exc)}") from None
    n = len(rec.t_s)
    period = float(rec.t_s[1] - rec.t_s[0]) if n > 1 else 1e-3
    cols = {
        "tick": np.arange(n, dtype="<i8"),
        "t_s": rec.t_s,
        "desired_um": rec.desired_um,
        "true_um": rec.true_um,
        "sensed_um": rec.sensed_um,
        "current_a": rec.current_a,
    }
    columns = [(k, "<i8" if k == "tick" else "<f8") for k in cols]
    cfg = Path(config_path) if config_path else default_config_path()
    cal = (report.get("calibration") or {}).get("path")
    t_wall1 = time.time()
    try:
        started_by = getpass.getuser()
    except (KeyError, OSError):
        started_by = str(os.getuid())
    attrs = {
        "label": f"simulate {report.get('scenario')}",
        "outcome": "fault" if report.get("state_at_end") == "fault" else "done",
        "cause": report.get("fault") or "",
        "scenario": report.get("scenario"),
        "scenario_path": str(Path(scenario_path).resolve()),
        "scenario_sha256": sha256_file(scenario_path),
        "mode": report.get("mode"),
        "config_path": str(cfg.resolve()),
        "config_sha256": sha256_file(cfg),
        "config_yaml": cfg.read_text(errors="replace"),
        "models_path": cal or "",
        "models_sha256": sha256_file(cal) if cal else "",
        "package_version": __version__,
        "git_commit": git_commit(),
        "axis": "",
        "rig_name": report.get("rig"),
        "rig_simulated": True,
        "started_by": f"ssgmt simulate by {started_by}",
        "start_wall": t_wall0,
        "start_wall_iso": wall_iso(t_wall0),
        "stop_wall": t_wall1,
        "stop_wall_iso": wall_iso(t_wall1),
        "start_tick": 0,
        "stop_tick": n,
        "rate_hz": 1.0 / period,
        "track_start_s": rec.track_start_s,
        "score_from_s": rec.score_from_s,
        "report": dict(report),
    }
    return write_window(folder, "simulate", columns, cols, attrs, t_wall=t_wall0, period_s=period)
