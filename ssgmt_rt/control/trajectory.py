"""Desired-displacement trajectories: hold, step, staircase, ramp, sine, sweep, triangle, multi-sine, samples;
and the angle-indexed kinds of the spindle (profile, profile_table, surface:
ssgmt_rt.control.angle_trajectory).

Build one from a mapping with :func:`trajectory_from_config` (ConfigError naming the dotted key);
:func:`validate` checks it against stroke and slew limits before motion starts. The interface of a
trajectory, its analytic bounds and the kinds' keys: docs/CONTROL.md, "Trajectories"; the kinds'
table: docs/PROTOCOL.md.
"""

from __future__ import annotations

import bisect
import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ssgmt_rt.config import ConfigError, bounds, load_section
from ssgmt_rt.control.angle_kinds import ANGLE_KIND_CONFIGS, ANGLE_KINDS

__all__ = [
    "Trajectory",
    "Hold",
    "Step",
    "Staircase",
    "Ramp",
    "Sine",
    "Sweep",
    "Triangle",
    "MultiSine",
    "Samples",
    "TrajectoryLimits",
    "trajectory_from_config",
    "validate",
    "KINDS",
]

TWO_PI = 2.0 * math.pi


class Trajectory:
    """Base class. Subclasses implement ``value_um`` and ``values_um``."""

    kind = "base"
    continuous = True  # False for kinds with intended jumps (step, staircase)
    analytic = False  # True: range_um / max_slew_um_per_s are analytic bounds, not sampled
    range_note = ""  # how a bound that is not exact is made (said in a refusal)
    slew_note = ""

    def __init__(self, spec: Mapping[str, Any] | None = None):
        self.spec = dict(spec or {})

    def value_um(self, t_s: float) -> float:
        raise NotImplementedError

    def values_um(self, t_s) -> np.ndarray:
        t = np.asarray(t_s, dtype=float)
        return np.array([self.value_um(float(v)) for v in t.ravel()]).reshape(t.shape)

    @property
    def operating_point_um(self) -> float:
        return self.value_um(0.0)

    @property
    def duration_s(self) -> float | None:
        return None

    def max_slew_um_per_s(self, horizon_s: float) -> float:
        """Largest |dd/dt| over [0, horizon_s] (analytic where possible, else sampled)."""
        t = np.linspace(0.0, horizon_s, max(2, int(horizon_s * 20000) + 1))
        d = self.values_um(t)
        return float(np.max(np.abs(np.diff(d))) / (t[1] - t[0])) if t.size > 1 else 0.0

    def range_um(self, horizon_s: float) -> tuple[float, float]:
        t = np.linspace(0.0, horizon_s, max(2, int(horizon_s * 5000) + 1))
        d = self.values_um(t)
        return float(d.min()), float(d.max())

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.spec})"


class Hold(Trajectory):
    kind = "hold"
    analytic = True

    def __init__(self, value_um: float, spec=None):
        super().__init__(spec or {"kind": "hold", "value_um": value_um})
        self.value = float(value_um)

    def value_um(self, t_s: float) -> float:
        return self.value

    def values_um(self, t_s) -> np.ndarray:
        return np.full(np.shape(t_s), self.value)

    def max_slew_um_per_s(self, horizon_s: float) -> float:
        return 0.0

    def range_um(self, horizon_s: float) -> tuple[float, float]:
        return self.value, self.value


class Step(Trajectory):
    kind = "step"
    analytic = True
    continuous = False

    def __init__(self, initial_um: float, final_um: float, at_s: float = 0.0, spec=None):
        super().__init__(
            spec or {"kind": "step", "initial_um": initial_um, "final_um": final_um, "at_s": at_s}
        )
        self.initial, self.final, self.at = float(initial_um), float(final_um), float(at_s)

    def value_um(self, t_s: float) -> float:
        return self.final if t_s >= self.at else self.initial

    def values_um(self, t_s) -> np.ndarray:
        return np.where(np.asarray(t_s, dtype=float) >= self.at, self.final, self.initial)

    @property
    def operating_point_um(self) -> float:
        return self.initial

    @property
    def duration_s(self) -> float:
        return self.at

    def max_slew_um_per_s(self, horizon_s: float) -> float:
        return math.inf if self.final != self.initial else 0.0  # a jump (shaped by whoever follows it)

    def range_um(self, horizon_s: float) -> tuple[float, float]:
        return min(self.initial, self.final), max(self.initial, self.final)


class Staircase(Trajectory):
    kind = "staircase"
    analytic = True
    continuous = False

    def __init__(self, start_um: float, step_um: float, dwell_s: float, n_steps: int, spec=None):
        super().__init__(
            spec
            or {
                "kind": "staircase",
                "start_um": start_um,
                "step_um": step_um,
                "dwell_s": dwell_s,
                "n_steps": n_steps,
            }
        )
        self.start, self.step, self.dwell, self.n = (
            float(start_um),
            float(step_um),
            float(dwell_s),
            int(n_steps),
        )

    def value_um(self, t_s: float) -> float:
        k = int(t_s // self.dwell) if t_s > 0 else 0
        return self.start + self.step * min(k, self.n)

    def values_um(self, t_s) -> np.ndarray:
        t = np.asarray(t_s, dtype=float)
        k = np.clip(np.floor(np.maximum(t, 0.0) / self.dwell), 0, self.n)
        return self.start + self.step * k

    @property
    def operating_point_um(self) -> float:
        return self.start

    @property
    def duration_s(self) -> float:
        return self.dwell * (self.n + 1)

    def max_slew_um_per_s(self, horizon_s: float) -> float:
        return math.inf if self.step != 0.0 else 0.0  # jumps (shaped by whoever follows them)

    def range_um(self, horizon_s: float) -> tuple[float, float]:
        a, b = self.start, self.start + self.step * self.n
        return min(a, b), max(a, b)


class Ramp(Trajectory):
    kind = "ramp"
    analytic = True

    def __init__(self, start_um: float, end_um: float, duration_s: float, at_s: float = 0.0, spec=None):
        super().__init__(
            spec
            or {
                "kind": "ramp",
                "start_um": start_um,
                "end_um": end_um,
                "duration_s": duration_s,
                "at_s": at_s,
            }
        )
        self.start, self.end, self.dur, self.at = (
            float(start_um),
            float(end_um),
            float(duration_s),
            float(at_s),
        )
        self._rate = (self.end - self.start) / self.dur

    def value_um(self, t_s: float) -> float:
        if t_s <= self.at:
            return self.start
        if t_s >= self.at + self.dur:
            return self.end
        return self.start + self._rate * (t_s - self.at)

    def values_um(self, t_s) -> np.ndarray:
        t = np.clip(np.asarray(t_s, dtype=float) - self.at, 0.0, self.dur)
        return self.start + self._rate * t

    @property
    def operating_point_um(self) -> float:
        return 0.5 * (self.start + self.end)

    @property
    def duration_s(self) -> float:
        return self.at + self.dur

    def max_slew_um_per_s(self, horizon_s: float) -> float:
        return abs(self._rate)

    def range_um(self, horizon_s: float) -> tuple[float, float]:
        return min(self.start, self.end), max(self.start, self.end)


class Sine(Trajectory):
    kind = "sine"
    analytic = True

    def __init__(
        self,
        amplitude_um: float,
        frequency_hz: float,
        offset_um: float = 0.0,
        phase_rad: float = 0.0,
        spec=None,
    ):
        super().__init__(
            spec
            or {
                "kind": "sine",
                "amplitude_um": amplitude_um,
                "frequency_hz": frequency_hz,
                "offset_um": offset_um,
                "phase_rad": phase_rad,
            }
        )
        self.a, self.f, self.off, self.ph = (
            float(amplitude_um),
            float(frequency_hz),
            float(offset_um),
            float(phase_rad),
        )
        self._w = TWO_PI * self.f

    def value_um(self, t_s: float) -> float:
        return self.off + self.a * math.sin(self._w * t_s + self.ph)

    def values_um(self, t_s) -> np.ndarray:
        return self.off + self.a * np.sin(self._w * np.asarray(t_s, dtype=float) + self.ph)

    @property
    def operating_point_um(self) -> float:
        return self.off

    def max_slew_um_per_s(self, horizon_s: float) -> float:
        return abs(self.a) * self._w

    def range_um(self, horizon_s: float) -> tuple[float, float]:
        return self.off - abs(self.a), self.off + abs(self.a)


class Sweep(Trajectory):
    """Chirp d = offset + A sin φ(t): linear φ = 2π(f0 t + k t²/2), or logarithmic
    φ = 2π f0 T (β^{t/T} − 1)/ln β with β = f1/f0; after T it continues at f1."""

    kind = "sweep"
    analytic = True

    def __init__(
        self,
        amplitude_um: float,
        f0_hz: float,
        f1_hz: float,
        duration_s: float,
        offset_um: float = 0.0,
        method: str = "linear",
        spec=None,
    ):
        super().__init__(
            spec
            or {
                "kind": "sweep",
                "amplitude_um": amplitude_um,
                "f0_hz": f0_hz,
                "f1_hz": f1_hz,
                "duration_s": duration_s,
                "offset_um": offset_um,
                "method": method,
            }
        )
        self.a, self.f0, self.f1 = float(amplitude_um), float(f0_hz), float(f1_hz)
        self.dur, self.off, self.method = float(duration_s), float(offset_um), method
        if method not in ("linear", "log"):
            raise ValueError(f"sweep method must be linear or log, got {method!r}")
        if method == "log" and self.f0 == self.f1:
            self.method = "linear"
        self._k = (self.f1 - self.f0) / self.dur
        self._lnb = math.log(self.f1 / self.f0) if self.method == "log" else 0.0
        self._phase_end = self._phase(self.dur)

    def _phase(self, t: float) -> float:
        if self.method == "linear":
            return TWO_PI * (self.f0 * t + 0.5 * self._k * t * t)
        return TWO_PI * self.f0 * self.dur * (math.exp(self._lnb * t / self.dur) - 1.0) / self._lnb

    def value_um(self, t_s: float) -> float:
        if t_s <= self.dur:
            ph = self._phase(t_s if t_s > 0.0 else 0.0)
        else:
            ph = self._phase_end + TWO_PI * self.f1 * (t_s - self.dur)
        return self.off + self.a * math.sin(ph)

    def values_um(self, t_s) -> np.ndarray:
        t = np.maximum(np.asarray(t_s, dtype=float), 0.0)
        tc = np.minimum(t, self.dur)
        if self.method == "linear":
            ph = TWO_PI * (self.f0 * tc + 0.5 * self._k * tc * tc)
        else:
            ph = TWO_PI * self.f0 * self.dur * (np.exp(self._lnb * tc / self.dur) - 1.0) / self._lnb
        ph = ph + TWO_PI * self.f1 * (t - tc)
        return self.off + self.a * np.sin(ph)

    @property
    def operating_point_um(self) -> float:
        return self.off

    @property
    def duration_s(self) -> float:
        return self.dur

    def max_slew_um_per_s(self, horizon_s: float) -> float:
        # exact: the instantaneous frequency is monotonic from f0 to f1 and the slope reaches
        # |a| 2π f0 at t = 0 (sin φ, φ(0) = 0) and |a| 2π f1 after duration_s (it continues at f1)
        return abs(self.a) * TWO_PI * max(self.f0, self.f1)

    def range_um(self, horizon_s: float) -> tuple[float, float]:
        return self.off - abs(self.a), self.off + abs(self.a)  # reached: it runs on at f1


class Triangle(Trajectory):
    kind = "triangle"
    analytic = True

    def __init__(self, amplitude_um: float, frequency_hz: float, offset_um: float = 0.0, spec=None):
        super().__init__(
            spec
            or {
                "kind": "triangle",
                "amplitude_um": amplitude_um,
                "frequency_hz": frequency_hz,
                "offset_um": offset_um,
            }
        )
        self.a, self.f, self.off = float(amplitude_um), float(frequency_hz), float(offset_um)

    def value_um(self, t_s: float) -> float:
        # phase in [0, 1): 0 → offset rising, 0.25 → peak, 0.75 → trough
        p = (t_s * self.f + 0.25) % 1.0
        tri = 4.0 * p - 1.0 if p < 0.5 else 3.0 - 4.0 * p
        return self.off + self.a * tri

    def values_um(self, t_s) -> np.ndarray:
        p = np.mod(np.asarray(t_s, dtype=float) * self.f + 0.25, 1.0)
        tri = np.where(p < 0.5, 4.0 * p - 1.0, 3.0 - 4.0 * p)
        return self.off + self.a * tri

    @property
    def operating_point_um(self) -> float:
        return self.off

    def max_slew_um_per_s(self, horizon_s: float) -> float:
        return 4.0 * abs(self.a) * self.f

    def range_um(self, horizon_s: float) -> tuple[float, float]:
        return self.off - abs(self.a), self.off + abs(self.a)


class MultiSine(Trajectory):
    kind = "multisine"
    analytic = True
    range_note = "the worst case: offset_um ± Σ|amplitudes_um|"
    slew_note = "the worst case: Σ 2π frequencies_hz × |amplitudes_um|"

    def __init__(self, amplitudes_um, frequencies_hz, phases_rad=None, offset_um: float = 0.0, spec=None):
        a = [float(v) for v in amplitudes_um]
        f = [float(v) for v in frequencies_hz]
        ph = [0.0] * len(a) if phases_rad is None else [float(v) for v in phases_rad]
        if not (len(a) == len(f) == len(ph)) or not a:
            raise ValueError("amplitudes, frequencies and phases must be non-empty and of equal length")
        super().__init__(
            spec
            or {
                "kind": "multisine",
                "amplitudes_um": a,
                "frequencies_hz": f,
                "phases_rad": ph,
                "offset_um": offset_um,
            }
        )
        self.terms = tuple(zip(a, [TWO_PI * v for v in f], ph))
        self.off = float(offset_um)
        self._a = np.array(a)[:, None]
        self._w = np.array([TWO_PI * v for v in f])[:, None]
        self._ph = np.array(ph)[:, None]

    def value_um(self, t_s: float) -> float:
        acc = self.off
        for a, w, ph in self.terms:
            acc += a * math.sin(w * t_s + ph)
        return acc

    def values_um(self, t_s) -> np.ndarray:
        t = np.asarray(t_s, dtype=float)
        flat = t.ravel()[None, :]
        return (self.off + np.sum(self._a * np.sin(self._w * flat + self._ph), axis=0)).reshape(t.shape)

    @property
    def operating_point_um(self) -> float:
        return self.off

    def max_slew_um_per_s(self, horizon_s: float) -> float:
        return float(sum(abs(a) * w for a, w, _ in self.terms))  # the worst case (slew_note)

    def range_um(self, horizon_s: float) -> tuple[float, float]:
        s = float(sum(abs(a) for a, _, _ in self.terms))  # the worst case (range_note)
        return self.off - s, self.off + s


class Samples(Trajectory):
    """Linear interpolation through (t, d) samples; the first value before, the last value after."""

    kind = "samples"
    analytic = True

    def __init__(self, t_s, d_um, spec=None, source: str = ""):
        t = np.asarray(t_s, dtype=float).ravel()
        d = np.asarray(d_um, dtype=float).ravel()
        where = f"{source}: " if source else ""
        if t.size != d.size:
            raise ValueError(f"{where}{t.size} times but {d.size} displacements")
        if t.size < 2:
            raise ValueError(f"{where}needs at least two samples, got {t.size}")
        bad = np.flatnonzero(~(np.isfinite(t) & np.isfinite(d)))
        if bad.size:
            raise ValueError(f"{where}sample {int(bad[0])} is not finite (t={t[bad[0]]}, d={d[bad[0]]})")
        dt = np.diff(t)
        nonmono = np.flatnonzero(dt <= 0)
        if nonmono.size:
            i = int(nonmono[0]) + 1
            raise ValueError(
                f"{where}time must increase strictly; sample {i} has t={t[i]} after t={t[i - 1]}"
            )
        super().__init__(spec or {"kind": "samples", "n": int(t.size)})
        self.t, self.d = t, d
        self._tl, self._dl = t.tolist(), d.tolist()
        self.source = source

    def value_um(self, t_s: float) -> float:
        tl = self._tl
        if t_s <= tl[0]:
            return self._dl[0]
        if t_s >= tl[-1]:
            return self._dl[-1]
        j = bisect.bisect_right(tl, t_s)
        t0, t1 = tl[j - 1], tl[j]
        d0, d1 = self._dl[j - 1], self._dl[j]
        return d0 + (d1 - d0) * (t_s - t0) / (t1 - t0)

    def values_um(self, t_s) -> np.ndarray:
        return np.interp(np.asarray(t_s, dtype=float), self.t, self.d)

    @property
    def operating_point_um(self) -> float:
        return float(0.5 * (self.d.min() + self.d.max()))

    @property
    def duration_s(self) -> float:
        return float(self.t[-1])

    def max_slew_um_per_s(self, horizon_s: float) -> float:
        # the steepest segment (exact for linear interpolation); overflow gives inf, refused
        with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
            slope = np.abs(np.diff(self.d) / np.diff(self.t))
        return float(np.max(slope)) if np.all(np.isfinite(slope)) else math.inf

    def range_um(self, horizon_s: float) -> tuple[float, float]:
        return float(self.d.min()), float(self.d.max())


# ------------------------------------------------------------------------------------------------
# Building from configuration
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _HoldCfg:
    value_um: float


@dataclass(frozen=True)
class _StepCfg:
    initial_um: float
    final_um: float
    at_s: float = field(default=0.0, metadata=bounds(ge=0))


@dataclass(frozen=True)
class _StaircaseCfg:
    start_um: float
    step_um: float
    dwell_s: float = field(metadata=bounds(gt=0))
    n_steps: int = field(metadata=bounds(ge=1))


@dataclass(frozen=True)
class _RampCfg:
    start_um: float
    end_um: float
    duration_s: float = field(metadata=bounds(gt=0))
    at_s: float = field(default=0.0, metadata=bounds(ge=0))


@dataclass(frozen=True)
class _SineCfg:
    amplitude_um: float
    frequency_hz: float = field(metadata=bounds(gt=0))
    offset_um: float = 0.0
    phase_rad: float = 0.0


@dataclass(frozen=True)
class _SweepCfg:
    amplitude_um: float
    f0_hz: float = field(metadata=bounds(gt=0))
    f1_hz: float = field(metadata=bounds(gt=0))
    offset_um: float = 0.0
    duration_s: float | None = field(default=None, metadata=bounds(gt=0))
    method: str = field(default="linear", metadata=bounds(choices=("linear", "log")))


@dataclass(frozen=True)
class _TriangleCfg:
    amplitude_um: float
    frequency_hz: float = field(metadata=bounds(gt=0))
    offset_um: float = 0.0


@dataclass(frozen=True)
class _MultiSineCfg:
    amplitudes_um: list[float]
    frequencies_hz: list[float] = field(metadata=bounds(gt=0))
    phases_rad: list[float] | None = None
    offset_um: float = 0.0


@dataclass(frozen=True)
class _SamplesCfg:
    t_s: list[float] | None = None
    d_um: list[float] | None = None
    file: str | None = None


KINDS = (
    "hold",
    "step",
    "staircase",
    "ramp",
    "sine",
    "sweep",
    "triangle",
    "multisine",
    "samples",
) + ANGLE_KINDS
#: kind → the dataclass of its keys (types, defaults, bounds: docs/PROTOCOL.md's table of kinds)
KIND_CONFIGS = {
    "hold": _HoldCfg,
    "step": _StepCfg,
    "staircase": _StaircaseCfg,
    "ramp": _RampCfg,
    "sine": _SineCfg,
    "sweep": _SweepCfg,
    "triangle": _TriangleCfg,
    "multisine": _MultiSineCfg,
    "samples": _SamplesCfg,
    **ANGLE_KIND_CONFIGS,
}
assert tuple(KIND_CONFIGS) == KINDS

# Count bounds, checked before anything is built: a multisine is evaluated term by term every tick
# (64 terms: ~10 µs), and the samples are held as arrays and lists (~50 bytes each).
MAX_MULTISINE_TERMS = 64
MAX_SAMPLES = 200_000


def _check_count(mapping: Mapping[str, Any], name: str, prefix: str, limit: int, what: str) -> None:
    v = mapping.get(name)
    if isinstance(v, (list, tuple, np.ndarray)) and len(v) > limit:
        raise ConfigError(f"{prefix}.{name}", f"has {len(v)} {what}, at most {limit} allowed")


MAX_SAMPLES_FILE_BYTES = 64 << 20


def _read_samples_file(path: Path, key: str) -> tuple[np.ndarray, np.ndarray]:
    from ssgmt_rt.config import decode_text, read_file_bytes

    if not path.exists():
        raise ConfigError(key, f"no such file: {path}")
    raw = read_file_bytes(path, key, MAX_SAMPLES_FILE_BYTES)  # regular files only: no FIFO hangs
    try:
        if path.suffix == ".npy":
            arr = np.load(io.BytesIO(raw), allow_pickle=False)
        else:
            arr = np.loadtxt(
                io.StringIO(decode_text(raw, path, key)),
                delimiter="," if path.suffix == ".csv" else None,
                comments="#",
                ndmin=2,
            )
    except (OSError, ValueError, EOFError) as exc:
        raise ConfigError(key, f"cannot read {path}: {' '.join(str(exc).split())[:200]}") from None
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ConfigError(key, f"{path} must hold two columns (t_s, d_um), got shape {arr.shape}")
    if arr.shape[0] > MAX_SAMPLES:
        raise ConfigError(key, f"{path} has {arr.shape[0]} samples, at most {MAX_SAMPLES} allowed")
    return arr[:, 0], arr[:, 1]


def trajectory_from_config(
    mapping: Mapping[str, Any],
    prefix: str = "trajectory",
    *,
    default_duration_s: float | None = None,
    base_dir: str | Path | None = None,
) -> Trajectory:
    """Build a trajectory from ``{kind: ..., ...}``; errors are ConfigError naming ``prefix.key``.

    ``default_duration_s``: the sweep time when a sweep gives none (e.g. the scenario's duration).
    ``base_dir``: where a relative ``file`` of the samples kind is looked up.
    Kept as one function: one branch per kind, each a few lines, read as a table.
    """
    if not isinstance(mapping, Mapping):
        raise ConfigError(prefix, f"must be a mapping with a 'kind', got {type(mapping).__name__}")
    if "kind" not in mapping:
        raise ConfigError(f"{prefix}.kind", f"is required (one of {', '.join(KINDS)})")
    kind = mapping["kind"]
    if kind not in KINDS:
        raise ConfigError(f"{prefix}.kind", f"unknown kind {kind!r} (one of {', '.join(KINDS)})")
    rest = {k: v for k, v in mapping.items() if k != "kind"}
    spec = dict(mapping)
    if kind == "hold":
        c = load_section(_HoldCfg, rest, prefix)
        return Hold(c.value_um, spec)
    if kind == "step":
        c = load_section(_StepCfg, rest, prefix)
        return Step(c.initial_um, c.final_um, c.at_s, spec)
    if kind == "staircase":
        c = load_section(_StaircaseCfg, rest, prefix)
        return Staircase(c.start_um, c.step_um, c.dwell_s, c.n_steps, spec)
    if kind == "ramp":
        c = load_section(_RampCfg, rest, prefix)
        return Ramp(c.start_um, c.end_um, c.duration_s, c.at_s, spec)
    if kind == "sine":
        c = load_section(_SineCfg, rest, prefix)
        return Sine(c.amplitude_um, c.frequency_hz, c.offset_um, c.phase_rad, spec)
    if kind == "sweep":
        c = load_section(_SweepCfg, rest, prefix)
        dur = c.duration_s if c.duration_s is not None else default_duration_s
        if dur is None:
            raise ConfigError(f"{prefix}.duration_s", "is required for a sweep (no scenario duration to use)")
        if dur <= 0:
            raise ConfigError(f"{prefix}.duration_s", f"must be > 0, got {dur}")
        spec.setdefault("duration_s", dur)
        return Sweep(c.amplitude_um, c.f0_hz, c.f1_hz, dur, c.offset_um, c.method, spec)
    if kind == "triangle":
        c = load_section(_TriangleCfg, rest, prefix)
        return Triangle(c.amplitude_um, c.frequency_hz, c.offset_um, spec)
    if kind == "multisine":
        for name in ("amplitudes_um", "frequencies_hz", "phases_rad"):
            _check_count(rest, name, prefix, MAX_MULTISINE_TERMS, "terms")
        c = load_section(_MultiSineCfg, rest, prefix)
        n = len(c.amplitudes_um)
        if n == 0:
            raise ConfigError(f"{prefix}.amplitudes_um", "must not be empty")
        if len(c.frequencies_hz) != n:
            raise ConfigError(
                f"{prefix}.frequencies_hz", f"has {len(c.frequencies_hz)} entries, amplitudes_um has {n}"
            )
        if c.phases_rad is not None and len(c.phases_rad) != n:
            raise ConfigError(
                f"{prefix}.phases_rad", f"has {len(c.phases_rad)} entries, amplitudes_um has {n}"
            )
        return MultiSine(c.amplitudes_um, c.frequencies_hz, c.phases_rad, c.offset_um, spec)
    if kind in ANGLE_KINDS:  # functions of the spindle angle (their module imports this one)
        from ssgmt_rt.control.angle_trajectory import angle_trajectory_from_config

        return angle_trajectory_from_config(kind, rest, prefix, spec, base_dir)
    # samples
    for name in ("t_s", "d_um"):
        _check_count(rest, name, prefix, MAX_SAMPLES, "samples")
    # float64 arrays (the daemon's decoded bins) bypass the per-value coercion of load_section
    arrays = {
        k: rest.pop(k)
        for k in ("t_s", "d_um")
        if isinstance(rest.get(k), np.ndarray) and rest[k].dtype == np.float64
    }
    c = load_section(_SamplesCfg, {**rest, **{k: [] for k in arrays}}, prefix)
    if arrays:
        c = _SamplesCfg(**{"t_s": c.t_s, "d_um": c.d_um, "file": c.file, **arrays})
    if c.file is not None:
        if c.t_s is not None or c.d_um is not None:
            raise ConfigError(f"{prefix}.file", "give either file or t_s and d_um, not both")
        path = Path(c.file)
        if base_dir is not None and not path.is_absolute():
            path = Path(base_dir) / path
        key = f"{prefix}.file"
        t, d = _read_samples_file(path, key)
        source = str(path)
    else:
        if c.t_s is None or c.d_um is None:
            missing = "t_s" if c.t_s is None else "d_um"
            raise ConfigError(f"{prefix}.{missing}", "is required (or give file)")
        key = f"{prefix}.t_s"
        t, d = np.asarray(c.t_s, dtype=float), np.asarray(c.d_um, dtype=float)
        source = ""
    try:
        return Samples(t, d, spec, source=source)
    except ValueError as exc:
        raise ConfigError(key, str(exc)) from None


@dataclass(frozen=True)
class TrajectoryLimits:
    """What a trajectory may ask of the actuator (checked before motion starts)."""

    min_um: float = 0.0
    max_um: float = 95.0
    max_slew_um_per_s: float = 20000.0
    slew_key: str = ""  # the configuration key of max_slew_um_per_s (named in refusals)

    def validate(self):
        if not self.max_um > self.min_um:
            raise ConfigError("max_um", f"must be > min_um ({self.min_um}), got {self.max_um}")
        if not self.max_slew_um_per_s > 0:
            raise ConfigError("max_slew_um_per_s", f"must be > 0, got {self.max_slew_um_per_s}")


def validate(
    traj: Trajectory, limits: TrajectoryLimits, horizon_s: float | None = None, key: str = "trajectory"
) -> None:
    """Raise ConfigError (naming ``key``) if ``traj`` leaves the stroke or exceeds the slew limit.

    ``horizon_s``: how far ahead a kind without analytic bounds is sampled (default: its duration,
    or 10 s for endless kinds); the kinds here are bounded over all time. Kinds with intended jumps
    (step, staircase) are checked for stroke only: whoever follows them shapes their edges (the
    supervisor at its slew limit, the controller at its command slew).
    """
    h = horizon_s if horizon_s is not None else (traj.duration_s or 10.0)
    h = max(h, 1e-3)
    lo, hi = traj.range_um(h)

    def num(v: float, fmt: str) -> str:  # 1e300 as such, not as 300 digits
        return format(v, fmt) if abs(v) < 1e9 else f"{v:.4g}"

    note = f" ({traj.range_note})" if traj.range_note else ""
    if not (lo >= limits.min_um - 1e-9 and hi <= limits.max_um + 1e-9):
        raise ConfigError(
            key,
            f"{traj.kind} trajectory spans {num(lo, '.3f')}..{num(hi, '.3f')} µm{note}, "
            f"outside the stroke {limits.min_um:g}..{limits.max_um:g} µm",
        )
    if traj.continuous:
        slew = traj.max_slew_um_per_s(h)
        note = f" ({traj.slew_note})" if traj.slew_note else ""
        if not slew <= limits.max_slew_um_per_s * (1 + 1e-9):
            raise ConfigError(
                key,
                f"{traj.kind} trajectory needs a slew rate of {num(slew, '.1f')} µm/s{note}, "
                f"above the limit {limits.max_slew_um_per_s:g} µm/s",
            )
