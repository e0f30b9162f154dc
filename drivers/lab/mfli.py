"""Zurich Instruments MFLI lock-in over the LabOne API (zhinst-core ``ziDAQServer``).

What it does: checks the instrument's identity (``features/devtype``), configures the oscillator
(f_s), demodulator 0 (time constant, order, rate), signal input 0 (range, coupling), the excitation
on signal output 0 (amplitude on the output mixer channel), and the auxiliary output routing of R
(and optionally theta) to the cRIO; reads every value back and refuses values the instrument did not
apply within tolerance. It also offers the slower polled path (one demod sample over the API, or a
recording via subscribe/poll) and a stepped frequency sweep for the self-sensing resonance (Fig. 7).

zhinst-core is imported lazily: without it, opening the adapter raises a RigError that says what to
install. The API is not thread safe: one owner thread (the rig's).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from ssgmt_rt.config import ConfigError, bounds

from ..interface import DemodSettings, LockIn, RigError
from .common import load_factory

CLOCKBASE_HZ = 60e6  # MFLI timestamp ticks per second (read from /devN/clockbase at connect)


@dataclass(frozen=True)
class DemodConfig:
    """``rig.lockin.demod``: the DemodSettings to apply (see drivers.interface.DemodSettings)."""

    frequency_hz: float = field(default=950.0, metadata=bounds(gt=0, le=5e6))
    time_constant_s: float = field(default=2.74e-4, metadata=bounds(gt=0, le=100))
    order: int = field(default=8, metadata=bounds(ge=1, le=8))
    rate_hz: float = field(default=1674.0, metadata=bounds(gt=0, le=1e6))
    input_range_v: float = field(default=1.0, metadata=bounds(gt=0, le=3.0))
    excitation_v: float = field(default=3.3e-3, metadata=bounds(ge=0, le=10.0))

    def settings(self) -> DemodSettings:
        return DemodSettings(
            self.frequency_hz,
            self.time_constant_s,
            self.order,
            self.rate_hz,
            self.input_range_v,
            self.excitation_v,
        )


@dataclass(frozen=True)
class AuxOutConfig:
    """An auxiliary output carrying a demodulator quantity to the cRIO: V = scale * value + offset."""

    channel: int = field(default=0, metadata=bounds(ge=0, le=3))
    scale: float = 10.0
    offset_v: float = 0.0
    limit_lower_v: float = field(default=-10.0, metadata=bounds(ge=-10, le=10))
    limit_upper_v: float = field(default=10.0, metadata=bounds(ge=-10, le=10))

    def validate(self) -> None:
        if self.scale == 0:
            raise ConfigError("scale", "must not be 0")
        if not self.limit_lower_v < self.limit_upper_v:
            raise ConfigError("limit_upper_v", "must be > limit_lower_v")


@dataclass(frozen=True)
class MfliConfig:
    """``rig.lockin``: how to reach the MFLI and what to set on it."""

    host: str = "192.168.1.10"  # the MFLI runs its own data server
    port: int = field(default=8004, metadata=bounds(ge=1, le=65535))
    api_level: int = field(default=6, metadata=bounds(ge=1, le=6))
    device: str = "dev1234"
    interface: str = field(default="1GbE", metadata=bounds(choices=("1GbE", "USB", "PCIe")))
    daq_factory: str = "zhinst.core:ziDAQServer"
    expected_devtype: str = "MFLI"
    demod: DemodConfig = field(default_factory=DemodConfig)
    output_range_v: float = field(default=0.01, metadata=bounds(gt=0, le=10))
    output_mixer_channel: int = field(default=1, metadata=bounds(ge=0, le=3))
    input_ac: bool = True
    input_diff: bool = False
    auxout_r: AuxOutConfig = field(default_factory=AuxOutConfig)
    auxout_theta: AuxOutConfig | None = None
    # read-back tolerances: the instrument rounds to what it can do
    frequency_tolerance_hz: float = field(default=1e-3, metadata=bounds(gt=0))
    time_constant_tolerance_rel: float = field(default=0.05, metadata=bounds(gt=0))
    rate_tolerance_rel: float = field(default=1.0, metadata=bounds(gt=0))  # rates come in steps
    range_max_ratio: float = field(default=3.5, metadata=bounds(ge=1))  # next higher range
    amplitude_tolerance_rel: float = field(default=0.01, metadata=bounds(gt=0))
    max_stale_polls: int = field(default=3, metadata=bounds(ge=0))

    def validate(self) -> None:
        if not self.device.lower().startswith("dev"):
            raise ConfigError("device", f"must be the serial as 'devNNNN', got {self.device!r}")
        if self.auxout_theta is not None and self.auxout_theta.channel == self.auxout_r.channel:
            raise ConfigError("auxout_theta.channel", "must differ from auxout_r.channel")


@dataclass(frozen=True)
class DemodSample:
    t_s: float
    x_v: float
    y_v: float
    overload: bool
    stale: bool

    @property
    def r_v(self) -> float:
        return math.hypot(self.x_v, self.y_v)

    @property
    def theta_rad(self) -> float:
        return math.atan2(self.y_v, self.x_v)


@dataclass(frozen=True)
class SweepResult:
    frequency_hz: np.ndarray
    x_v: np.ndarray
    y_v: np.ndarray

    @property
    def r_v(self) -> np.ndarray:
        return np.hypot(self.x_v, self.y_v)

    @property
    def peak_hz(self) -> float:
        """Frequency of the largest R (the self-sensing resonance f_sr in the paper's Fig. 7)."""
        return float(self.frequency_hz[int(np.argmax(self.r_v))])

    @property
    def dip_hz(self) -> float:
        return float(self.frequency_hz[int(np.argmin(self.r_v))])


class MfliLockIn(LockIn):
    """The MFLI as a :class:`LockIn`. ``daq_factory(host, port, api_level)`` defaults to zhinst."""

    def __init__(
        self,
        config: MfliConfig,
        *,
        daq_factory: Callable[..., Any] | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ):
        self.cfg = config
        self._factory = daq_factory
        self._sleep = sleep
        self._daq = None
        self._settings: DemodSettings | None = None
        self._identity: dict[str, Any] = {}
        self._clockbase = CLOCKBASE_HZ
        self._last_ts: int | None = None
        self._stale_count = 0
        self.dev = config.device.lower()

    @property
    def name(self) -> str:
        return f"MFLI {self.dev} at {self.cfg.host}:{self.cfg.port}"

    def _p(self, node: str) -> str:
        return f"/{self.dev}/{node}"

    def _call(self, what: str, fn, *args):
        try:
            return fn(*args)
        except Exception as exc:  # zhinst raises CoreError/TimeoutError (RuntimeError subclasses)
            kind = "timed out" if isinstance(exc, TimeoutError) else "failed"
            raise RigError(f"{self.name}: {what} {kind}: {exc}") from None

    # --- connection and identity ----------------------------------------------------------

    def connect(self) -> dict[str, Any]:
        """Connect to the data server and the device; check the identity. Returns it."""
        if self._daq is not None:
            return self._identity
        factory = self._factory or load_factory(
            self.cfg.daq_factory, "rig.lockin.daq_factory", "the MFLI adapter"
        )
        try:
            daq = factory(self.cfg.host, self.cfg.port, self.cfg.api_level)
        except Exception as exc:
            raise RigError(
                f"{self.name}: cannot reach the LabOne data server: {exc} "
                "(is the MFLI on and its address right?)"
            ) from None
        self._daq = daq
        try:
            self._call(
                f"connectDevice({self.dev!r}, {self.cfg.interface!r})",
                daq.connectDevice,
                self.dev,
                self.cfg.interface,
            )
            devtype = str(self._call("reading features/devtype", daq.getString, self._p("features/devtype")))
            if devtype.strip().upper() != self.cfg.expected_devtype.upper():
                raise RigError(
                    f"{self.name}: wrong identity: features/devtype is {devtype!r}, "
                    f"expected {self.cfg.expected_devtype!r}"
                )
            serial = str(self._call("reading features/serial", daq.getString, self._p("features/serial")))
            options = str(self._call("reading features/options", daq.getString, self._p("features/options")))
            fw = int(self._call("reading system/fwrevision", daq.getInt, self._p("system/fwrevision")))
            self._clockbase = float(self._call("reading clockbase", daq.getDouble, self._p("clockbase")))
        except RigError:
            self._daq = None
            raise
        self._identity = {"devtype": devtype, "serial": serial, "options": options.split(), "fwrevision": fw}
        return self._identity

    # --- configuration ---------------------------------------------------------------------

    def configure(self, settings: DemodSettings) -> DemodSettings:
        self.connect()
        c, daq, p = self.cfg, self._daq, self._p
        mix = c.output_mixer_channel
        items: list[tuple[str, Any]] = [
            (p("oscs/0/freq"), float(settings.frequency_hz)),
            (p("demods/0/oscselect"), 0),
            (p("demods/0/adcselect"), 0),
            (p("demods/0/harmonic"), 1),
            (p("demods/0/order"), int(settings.order)),
            (p("demods/0/timeconstant"), float(settings.time_constant_s)),
            (p("demods/0/rate"), float(settings.rate_hz)),
            (p("demods/0/enable"), 1),
            (p("sigins/0/range"), float(settings.input_range_v)),
            (p("sigins/0/ac"), int(c.input_ac)),
            (p("sigins/0/imp50"), 0),
            (p("sigins/0/diff"), int(c.input_diff)),
            (p("sigouts/0/range"), float(c.output_range_v)),
            (p("sigouts/0/offset"), 0.0),
            (p(f"sigouts/0/amplitudes/{mix}"), float(settings.excitation_v)),
            (p(f"sigouts/0/enables/{mix}"), 1),
            (p("sigouts/0/on"), 1),
        ]
        for aux, select in ((c.auxout_r, 2), (c.auxout_theta, 3)):  # 2 = demod R, 3 = theta
            if aux is None:
                continue
            a = f"auxouts/{aux.channel}"
            items += [
                (p(f"{a}/outputselect"), select),
                (p(f"{a}/demodselect"), 0),
                (p(f"{a}/preoffset"), 0.0),
                (p(f"{a}/scale"), float(aux.scale)),
                (p(f"{a}/offset"), float(aux.offset_v)),
                (p(f"{a}/limitlower"), float(aux.limit_lower_v)),
                (p(f"{a}/limitupper"), float(aux.limit_upper_v)),
            ]
        self._call("set (configuration)", daq.set, items)
        self._call("sync", daq.sync)
        applied = self._verify(items, settings)
        self._settings = applied
        self._last_ts = None
        return applied

    def _read(self, path: str, value: Any):
        daq = self._daq
        if isinstance(value, int):
            return int(self._call(f"reading {path}", daq.getInt, path))
        return float(self._call(f"reading {path}", daq.getDouble, path))

    def _verify(self, items, asked: DemodSettings) -> DemodSettings:
        c = self.cfg
        got = {path: self._read(path, value) for path, value in items}

        def fail(path, want, have, rule):
            raise RigError(
                f"{self.name}: {path.split('/', 2)[2]}: asked {want!r}, instrument applied {have!r} ({rule})"
            )

        for path, want in items:
            have = got[path]
            node = path.split("/", 2)[2]
            if not math.isfinite(float(have)):
                fail(path, want, have, "not a number")
            if node == "oscs/0/freq":
                if abs(have - want) > c.frequency_tolerance_hz:
                    fail(path, want, have, f"tolerance {c.frequency_tolerance_hz} Hz")
            elif node == "demods/0/timeconstant":
                if abs(have - want) > c.time_constant_tolerance_rel * want:
                    fail(path, want, have, f"tolerance {c.time_constant_tolerance_rel:.0%}")
            elif node == "demods/0/rate":
                if abs(have - want) > c.rate_tolerance_rel * want:
                    fail(path, want, have, f"tolerance {c.rate_tolerance_rel:.0%}")
            elif node in ("sigins/0/range", "sigouts/0/range"):
                if not want * (1 - 1e-6) <= have <= want * c.range_max_ratio:
                    fail(path, want, have, f"range must be >= asked and <= {c.range_max_ratio}x")
            elif node.startswith("sigouts/0/amplitudes/"):
                if abs(have - want) > c.amplitude_tolerance_rel * max(abs(want), 1e-9):
                    fail(path, want, have, f"tolerance {c.amplitude_tolerance_rel:.0%}")
            elif isinstance(want, int):
                if have != want:
                    fail(path, want, have, "must be exact")
            elif abs(have - want) > 1e-6 * max(1.0, abs(want)):
                fail(path, want, have, "must match")
        rng = got[self._p("sigouts/0/range")]
        if asked.excitation_v > rng:
            raise RigError(
                f"{self.name}: excitation {asked.excitation_v} V exceeds the applied output "
                f"range {rng} V (raise rig.lockin.output_range_v)"
            )
        p = self._p
        return DemodSettings(
            frequency_hz=got[p("oscs/0/freq")],
            time_constant_s=got[p("demods/0/timeconstant")],
            order=got[p("demods/0/order")],
            rate_hz=got[p("demods/0/rate")],
            input_range_v=got[p("sigins/0/range")],
            excitation_v=got[p(f"sigouts/0/amplitudes/{self.cfg.output_mixer_channel}")],
        )

    def settings(self) -> DemodSettings:
        if self._settings is None:
            raise RigError(f"{self.name}: not configured")
        return self._settings

    # --- the polled path -------------------------------------------------------------------

    def poll_sample(self) -> DemodSample:
        """One demodulator sample over the API, with overload and staleness."""
        if self._daq is None:
            raise RigError(f"{self.name}: not connected")
        s = self._call("getSample(demods/0/sample)", self._daq.getSample, self._p("demods/0/sample"))
        try:
            ts = int(np.asarray(s["timestamp"]).ravel()[-1])
            x = float(np.asarray(s["x"]).ravel()[-1])
            y = float(np.asarray(s["y"]).ravel()[-1])
        except (KeyError, IndexError, TypeError, ValueError) as exc:
            raise RigError(f"{self.name}: malformed demod sample ({exc!r})") from None
        flags = int(
            self._call("reading status/flags/binary", self._daq.getInt, self._p("status/flags/binary"))
        )
        stale = self._last_ts is not None and ts <= self._last_ts
        self._stale_count = self._stale_count + 1 if stale else 0
        self._last_ts = ts
        if self._stale_count > self.cfg.max_stale_polls:
            raise RigError(
                f"{self.name}: stale data: demod timestamp stuck at {ts} for "
                f"{self._stale_count} polls (limit {self.cfg.max_stale_polls})"
            )
        if not (math.isfinite(x) and math.isfinite(y)):
            raise RigError(f"{self.name}: demod sample is not finite (x={x}, y={y})")
        return DemodSample(ts / self._clockbase, x, y, bool(flags & 1), stale)

    def poll(self) -> tuple[float, float, bool]:
        s = self.poll_sample()
        return s.x_v, s.y_v, s.overload

    def record(self, duration_s: float, timeout_ms: int = 500) -> dict[str, np.ndarray]:
        """Stream demod samples for ``duration_s`` (subscribe, poll, unsubscribe): t_s, x_v, y_v."""
        if self._daq is None:
            raise RigError(f"{self.name}: not connected")
        path = self._p("demods/0/sample")
        daq = self._daq
        self._call("sync", daq.sync)
        self._call(f"subscribe({path})", daq.subscribe, path)
        try:
            data = self._call("poll", daq.poll, float(duration_s), int(timeout_ms), 0, True)
        finally:
            self._call(f"unsubscribe({path})", daq.unsubscribe, path)
        block = data.get(path) if isinstance(data, dict) else None
        if not block or len(np.asarray(block.get("timestamp", []))) == 0:
            raise RigError(
                f"{self.name}: no demod samples in {duration_s} s (demodulator off, or rate too low?)"
            )
        ts = np.asarray(block["timestamp"], dtype=np.int64)
        if np.any(np.diff(ts) <= 0):
            raise RigError(f"{self.name}: demod timestamps do not increase (stale or reordered data)")
        return {
            "t_s": ts / self._clockbase,
            "x_v": np.asarray(block["x"], float),
            "y_v": np.asarray(block["y"], float),
        }

    def sweep(
        self, start_hz: float, stop_hz: float, points: int, *, settle_tc: float = 10.0, averages: int = 4
    ) -> SweepResult:
        """Stepped sweep of the oscillator: at each frequency wait ``settle_tc`` time constants and
        average ``averages`` polled samples. Restores the configured frequency afterwards."""
        if points < 2 or not (0 < start_hz < stop_hz):
            raise ValueError(
                f"sweep needs 0 < start_hz < stop_hz and points >= 2, got {start_hz}, {stop_hz}, {points}"
            )
        settings = self.settings()
        path = self._p("oscs/0/freq")
        freqs = np.linspace(start_hz, stop_hz, points)
        xs, ys, applied = np.empty(points), np.empty(points), np.empty(points)
        try:
            for i, f in enumerate(freqs):
                self._call(f"setting {path}", self._daq.setDouble, path, float(f))
                applied[i] = float(self._call(f"reading {path}", self._daq.getDouble, path))
                if abs(applied[i] - f) > self.cfg.frequency_tolerance_hz:
                    raise RigError(f"{self.name}: oscs/0/freq: asked {f}, applied {applied[i]}")
                self._sleep(settle_tc * settings.time_constant_s)
                self._last_ts = None
                samples = [self.poll_sample() for _ in range(averages)]
                xs[i] = np.mean([s.x_v for s in samples])
                ys[i] = np.mean([s.y_v for s in samples])
        finally:
            try:
                self._daq.setDouble(path, float(settings.frequency_hz))
            except Exception:
                pass
        return SweepResult(applied, xs, ys)

    # --- supervision -----------------------------------------------------------------------

    def identity(self) -> dict[str, Any]:
        return dict(self._identity)

    def device_identity(self) -> dict[str, Any]:
        """Model (features/devtype), serial (the device id, ``devNNNN``), firmware, options."""
        i = self._identity
        if not i:
            return {}
        return {
            "manufacturer": "Zurich Instruments",
            "model": i.get("devtype"),
            "serial": i.get("serial"),
            "device": self.dev,
            "firmware": i.get("fwrevision"),
            "options": list(i.get("options") or []),
        }

    def excitation_off(self) -> None:
        """Switch the signal output off (best effort, never raises)."""
        if self._daq is None:
            return
        try:
            self._daq.setInt(self._p("sigouts/0/on"), 0)
        except Exception:
            pass

    def close(self) -> None:
        daq, self._daq = self._daq, None
        if daq is None:
            return
        try:
            daq.setInt(self._p("sigouts/0/on"), 0)
        except Exception:
            pass
        try:
            daq.disconnectDevice(self.dev)
        except Exception:
            pass
