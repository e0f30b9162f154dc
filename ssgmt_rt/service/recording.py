"""The recording file of `ssgmt telemetry --record` (CSV or NPZ of the state columns, with the
state/mode codes), read by `ssgmt plot`, written by the dashboard's save button and `ssgmt runs
export`; and its standard plot."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from ssgmt_rt.config import UserError, read_file_bytes
from ssgmt_rt.extras import require


def _user_error(msg: str) -> Exception:
    return UserError(msg)


MAX_RECORDING_BYTES = 1 << 30  # what `ssgmt plot` reads (a recording: 100 B/tick as CSV)


def save_recording(path: str | Path, data: dict[str, np.ndarray], enums: dict) -> None:
    path = Path(path)
    if path.suffix not in (".csv", ".npz"):
        raise _user_error(f"telemetry --record: {path}: the file must end in .csv or .npz")
    try:
        _write_recording(path, data, enums)
    except OSError as exc:
        raise _user_error(f"--record: {path}: cannot write: {exc.strerror or exc}") from None


def _write_recording(path: Path, data: dict[str, np.ndarray], enums: dict) -> None:
    if path.suffix == ".npz":
        np.savez(path, **data, enums=json.dumps(enums))
        return
    names = list(data)
    with open(path, "w") as fh:
        fh.write("# ssgmt telemetry; state/mode codes: " + json.dumps(enums) + "\n")
        fh.write(",".join(names) + "\n")
        cols = [data[n] for n in names]
        for i in range(len(cols[0]) if cols else 0):
            fh.write(
                ",".join(repr(float(c[i])) if c.dtype.kind == "f" else str(int(c[i])) for c in cols) + "\n"
            )


def load_recording(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    path = Path(path)
    if not path.exists():
        raise _user_error(f"plot: no such file: {path}")
    raw = read_file_bytes(path, "plot", MAX_RECORDING_BYTES)
    try:
        if path.suffix == ".npz":
            with np.load(io.BytesIO(raw), allow_pickle=False) as z:
                data = {k: z[k] for k in z.files if k != "enums"}
                enums = json.loads(str(z["enums"])) if "enums" in z.files else {}
            return data, enums
        with io.StringIO(raw.decode("utf-8")) as fh:
            first = fh.readline()
            enums = json.loads(first.split(":", 1)[1]) if first.startswith("#") else {}
            header = fh.readline().strip().split(",") if first.startswith("#") else first.strip().split(",")
            arr = np.loadtxt(fh, delimiter=",", ndmin=2)
        return {name: arr[:, i] for i, name in enumerate(header)}, enums
    except (ValueError, OSError, KeyError, IndexError, json.JSONDecodeError) as exc:
        raise _user_error(f"plot: cannot read {path}: {' '.join(str(exc).split())[:200]}") from None


def plot_recording(data: dict[str, np.ndarray], out: str | Path, title: str = "") -> Path:
    plt = require("matplotlib.pyplot", "plot", "plotting a recording")

    t = data["t_s"]
    fig, ax = plt.subplots(3, 1, figsize=(9, 9))
    for key, label in (
        ("desired_um", "desired"),
        ("sensed_um", "sensed (self-sensing)"),
        ("reference_um", "reference (laser)"),
    ):
        if key in data and np.isfinite(data[key]).any():
            ax[0].plot(t, data[key], label=label, lw=1)
    ax[0].set_ylabel("displacement (um)")
    ax[0].legend(loc="upper right")
    ax[0].set_title(title or "tracking")
    if "desired_um" in data and "reference_um" in data:
        ax[1].plot(t, data["desired_um"] - data["reference_um"], lw=1, label="desired - reference")
    if "error_um" in data:
        ax[1].plot(t, data["error_um"], lw=1, label="controller error (target - sensed)")
    ax[1].set_ylabel("error (um)")
    ax[1].set_xlabel("loop time (s)")
    ax[1].legend(loc="upper right")
    if "late_us" in data:
        late = data["late_us"][np.isfinite(data["late_us"])]
        if late.size:
            ax[2].hist(late, bins=100, log=True, label="wake-up lateness")
        if "compute_us" in data:
            comp = data["compute_us"][np.isfinite(data["compute_us"])]
            ax[2].hist(comp, bins=100, log=True, alpha=0.6, label="compute")
        ax[2].set_xlabel("us")
        ax[2].set_ylabel("ticks")
        ax[2].legend(loc="upper right")
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
