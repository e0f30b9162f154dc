"""Pieces shared by the real adapters: optional-library import, factory loading, channel scaling.

* :func:`require` imports an optional device library (zhinst-core, nifpga, pyvisa) only when an
  adapter is opened, and turns its absence into a :class:`RigError` that says what to install.
* :func:`load_factory` resolves a ``"module:attr"`` string from configuration. It is how a rig's
  configuration picks the real library (``zhinst.core:ziDAQServer``, ``nifpga:Session``) or a fake
  (``fakes.labone:FakeDAQServer``) without any ``if simulation:`` in the adapters.
* :class:`ChannelConfig` is one analog channel: where it sits in the transport (``slot`` in a UDP
  frame or a DMA FIFO block, ``register`` on an FPGA) and its linear scaling
  ``volts = offset_v + v_per_unit * value``, with the window of volts that counts as a valid reading.
* :class:`SplitAnalogIO` is an :class:`AnalogIO` whose write and read halves can be called apart:
  the lab rig sends the command as soon as ``Rig.write`` is called and collects the reply in the
  next ``Rig.read``, so no extra period of latency is added on a real target.
"""

from __future__ import annotations

import abc
import importlib
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

from ssgmt_rt.config import ConfigError, bounds, load_section

from ..interface import AnalogIO, Flag, RigError

INSTALL_HINT = "pip install 'ssgmt-rt[lab]'"

# Logical input channels the lab rig understands, and the Sample field each one fills.
INPUT_FIELDS = {
    "lockin_r": "lockin_r_v",  # MFLI aux output 1 = demod R (volts RMS)
    "lockin_theta": "lockin_theta_rad",  # MFLI aux output 2 = demod theta (optional)
    "current": "current_a",  # amplifier current monitor
    "amp_voltage": "amp_voltage_v",  # amplifier voltage monitor
    "temperature": "temperature_c",  # thermocouple (the target sends degrees C, see docs)
    "force": "force_n",  # force sensor
    "ref_displacement": "ref_displacement_m",  # laser displacement sensor
}
OUTPUT_CHANNELS = ("drive",)  # analog output to the amplifier's external input


def require(module: str, package: str, what: str):
    """Import an optional device library or raise a RigError naming the package to install."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise RigError(
            f"{what} needs the Python package {package!r}, which is not installed "
            f"({exc}); install the lab extras with: {INSTALL_HINT}  (or: pip install {package})"
        ) from None


def load_factory(spec: str, key: str, what: str) -> Callable[..., Any]:
    """Resolve ``"module:attr"`` (config key ``key``) to a callable.

    A missing module that is one of the optional device libraries gives the install hint.
    """
    if not isinstance(spec, str) or ":" not in spec:
        raise ConfigError(key, f"must be 'module:attribute', got {spec!r}")
    module_name, _, attr = spec.partition(":")
    top = module_name.split(".")[0]
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        if top in ("zhinst", "nifpga", "pyvisa"):
            package = {"zhinst": "zhinst-core", "nifpga": "nifpga", "pyvisa": "pyvisa"}[top]
            raise RigError(
                f"{what} needs the Python package {package!r}, which is not installed "
                f"({exc}); install the lab extras with: {INSTALL_HINT}"
            ) from None
        raise ConfigError(key, f"cannot import module {module_name!r}: {exc}") from None
    try:
        target = getattr(module, attr)
    except AttributeError:
        raise ConfigError(key, f"module {module_name!r} has no attribute {attr!r}") from None
    if not callable(target):
        raise ConfigError(key, f"{spec!r} is not callable")
    return target


@dataclass(frozen=True)
class ChannelConfig:
    """One analog channel: transport address and linear scaling volts <-> physical units.

    ``value = (volts - offset_v) / v_per_unit``. A reading outside ``[min_v, max_v]`` is not
    trusted (sensor at its rail, open input): the lab rig reports NaN and a flag for it.
    For an output, ``safe_v`` is what the target drives when frames stop or the output is disabled.
    """

    slot: int | None = field(default=None, metadata=bounds(ge=0, le=63))
    register: str | None = None
    v_per_unit: float = 1.0
    offset_v: float = 0.0
    min_v: float = -10.0
    max_v: float = 10.0
    safe_v: float = 0.0

    def validate(self) -> None:
        if self.v_per_unit == 0.0:
            raise ConfigError("v_per_unit", "must not be 0")
        if not self.min_v < self.max_v:
            raise ConfigError("max_v", f"must be > min_v ({self.min_v}), got {self.max_v}")
        if not self.min_v <= self.safe_v <= self.max_v:
            raise ConfigError("safe_v", f"must lie in [{self.min_v}, {self.max_v}], got {self.safe_v}")

    def to_volts(self, value: float) -> float:
        return self.offset_v + self.v_per_unit * value

    def to_value(self, volts: float) -> float:
        return (volts - self.offset_v) / self.v_per_unit

    def in_range(self, volts: float) -> bool:
        return math.isfinite(volts) and self.min_v <= volts <= self.max_v


@dataclass(frozen=True)
class EncoderConfig:
    """``rig.crio.encoder``: the spindle's incremental encoder on a cRIO counter input (an NI 9411
    quadrature counter in the FPGA). Absent (null): the rig has no spindle. The FPGA latches the
    position counter, the counter at the last index pulse and the signed index count together, and
    reports how long before the acquisition that was (docs/CRIO-FRAMES.md, "Encoder")."""

    counts_per_rev: int = field(
        default=16384,
        metadata=bounds(ge=4, le=1 << 24, doc="counts per revolution after quadrature decoding"),
    )
    invert: bool = field(default=False, metadata=bounds(doc="the counter counts down for forward rotation"))
    # FPGA transport: the indicators holding the latched values
    count_register: str = "Encoder Count"  # I32 position counter (wraps)
    index_latch_register: str = "Encoder Index Latch"  # I32 position counter at the last index pulse
    index_count_register: str = "Encoder Index Count"  # I32 index pulses, signed by direction
    age_register: str = "Encoder Age us"  # U32 from the counter latch to the acquisition


def _wrap32(v: int) -> int:
    """A difference of two wrapping 32-bit counters as a signed int."""
    return ((int(v) + (1 << 31)) & 0xFFFFFFFF) - (1 << 31)


class EncoderDecoder:
    """Raw counter values → (angle_rad, revs, speed_hz, latch_t_s) for the Sample's spindle fields.
    Speed is the count difference over the latch-time difference of consecutive readings (NaN for
    the first)."""

    def __init__(self, cfg: EncoderConfig):
        self.cfg = cfg
        self.cpr = int(cfg.counts_per_rev)
        self._sign = -1 if cfg.invert else 1
        self._prev: tuple[int, float] | None = None
        self._speed_hz = math.nan

    def reset(self) -> None:
        self._prev = None
        self._speed_hz = math.nan

    def decode(
        self, count: int, index_latch: int, index_count: int, age_us: int, t_s: float
    ) -> tuple[float, int, float, float]:
        sg, cpr = self._sign, self.cpr
        angle = ((sg * _wrap32(count - index_latch)) % cpr) * (2.0 * math.pi / cpr)
        latch_t = t_s - age_us * 1e-6
        if self._prev is not None and latch_t > self._prev[1]:
            self._speed_hz = sg * _wrap32(count - self._prev[0]) / (cpr * (latch_t - self._prev[1]))
        if self._prev is None or latch_t > self._prev[1]:
            self._prev = (int(count), latch_t)
        return angle, sg * _wrap32(index_count), self._speed_hz, latch_t


def load_channels(
    mapping: Mapping[str, Any] | None, prefix: str, allowed: tuple[str, ...] | dict, need: str
) -> dict[str, ChannelConfig]:
    """A ``{name: ChannelConfig}`` map; names must be in ``allowed``; each needs ``slot``/``register``."""
    if mapping is None:
        mapping = {}
    if not isinstance(mapping, Mapping):
        raise ConfigError(prefix, f"must be a mapping of channel name to settings, got {mapping!r}")
    out: dict[str, ChannelConfig] = {}
    for name, section in mapping.items():
        key = f"{prefix}.{name}"
        if name not in allowed:
            raise ConfigError(key, f"unknown channel (known channels: {', '.join(allowed)})")
        ch = load_section(ChannelConfig, section, key)
        if need == "slot" and ch.slot is None:
            raise ConfigError(f"{key}.slot", "is required for this transport")
        if need == "register" and not ch.register:
            raise ConfigError(f"{key}.register", "is required for this transport")
        out[name] = ch
    if need == "slot":
        seen: dict[int, str] = {}
        for name, ch in out.items():
            if ch.slot in seen:
                raise ConfigError(
                    f"{prefix}.{name}.slot", f"slot {ch.slot} is already used by {seen[ch.slot]!r}"
                )
            seen[ch.slot] = name
    return out


def scale_inputs(
    channels: Mapping[str, ChannelConfig],
    volts: Mapping[str, float],
    lockin_names=("lockin_r", "lockin_theta"),
) -> tuple[dict[str, float], Flag]:
    """Volts -> physical units; out-of-window readings become NaN with a flag.

    A lock-in channel at its rail means the demodulator output is clipped (LOCKIN_OVERLOAD); any
    other channel out of its window is an I/O problem (IO_ERROR).
    """
    flags = Flag.NONE
    out: dict[str, float] = {}
    for name, ch in channels.items():
        v = volts[name]
        if ch.in_range(v):
            out[name] = ch.to_value(v)
        else:
            out[name] = math.nan
            flags |= Flag.LOCKIN_OVERLOAD if name in lockin_names else Flag.IO_ERROR
    return out, flags


class SplitAnalogIO(AnalogIO):
    """An AnalogIO whose two halves can be called apart: ``send`` now, ``receive`` next tick."""

    @abc.abstractmethod
    def open(self) -> None:
        """Connect, check the target, and drive the outputs to their safe values."""

    @abc.abstractmethod
    def send(self, outputs: dict[str, float]) -> None:
        """Command the outputs (physical units) for the next period."""

    @abc.abstractmethod
    def receive(self) -> tuple[dict[str, float], Flag, int, float]:
        """This period's inputs (physical units), flags, target sample counter and target time (s)."""

    @abc.abstractmethod
    def set_enabled(self, on: bool) -> None:
        """Let the outputs follow the commands (True) or hold them at their safe values (False)."""

    def exchange(self, outputs: dict[str, float]) -> tuple[dict[str, float], Flag]:
        self.send(outputs)
        inputs, flags, _seq, _t = self.receive()
        return inputs, flags

    def status(self) -> dict[str, Any]:
        return {}


def parse_idn(idn: str) -> dict[str, str]:
    """An IEEE 488.2 ``*IDN?`` answer (``maker,model,serial,firmware``) as fields; what does not
    split into four is kept whole under ``idn``."""
    parts = [p.strip() for p in idn.split(",")]
    out = {"idn": idn.strip()}
    if len(parts) == 4:
        out.update(zip(("manufacturer", "model", "serial", "firmware"), parts))
    return out
