"""The driver interface: what a control loop needs from any SSGMT rig, real or simulated.

The loop sees one object, a :class:`Rig`. Per tick it calls :meth:`Rig.read` (one :class:`Sample`),
computes, and calls :meth:`Rig.write` with the drive-current command. Everything else (open, close,
safe output, output enable, capabilities) is supervisory.

Timing contract: ``read()`` returns the sample that belongs to the period just ended. A real rig's
time runs by itself; a simulated rig's time is *driven by* ``read()``: each call advances the
simulated plant by exactly one loop period (``Capabilities.period_s``) using the last command
written. That is what lets the same loop code run against a real-time clock (the daemon) or as fast
as the CPU allows (tests, scenarios, identification).

Below the rig sit device-level interfaces (:class:`PowerAmplifier`, :class:`LockIn`,
:class:`AnalogIO`) so that an emulator and a real adapter of the same device are interchangeable,
e.g. the lab rig on a fake cRIO with the emulated amplifier.

Units: SI with the unit in the name (``_m``, ``_a``, ``_v``, ``_rad``, ``_n``, ``_s``, ``_hz``);
temperature is in degrees Celsius (``_c``).
"""

from __future__ import annotations

import abc
import enum
import math
from dataclasses import dataclass, field
from typing import Any


class Flag(enum.IntFlag):
    """Status flags carried by every sample. Any flag other than NONE deserves the loop's attention."""

    NONE = 0
    LOCKIN_OVERLOAD = 1 << 0  # signal input above its range: R is not trustworthy
    LOCKIN_UNLOCKED = 1 << 1  # reference/oscillator not locked, or demodulator disabled
    AMP_FAULT = 1 << 2  # amplifier reports a fault (over-current, over-temperature, ...)
    AMP_CURRENT_LIMIT = 1 << 3  # output current clipped at the current limit
    AMP_VOLTAGE_LIMIT = 1 << 4  # output voltage at compliance: the current lags the command
    AMP_DISABLED = 1 << 5  # output stage off
    WATCHDOG_TRIPPED = 1 << 6  # amplifier watchdog zeroed the output (no fresh command)
    STALE = 1 << 7  # this sample repeats old data (no new frame from the I/O)
    IO_ERROR = 1 << 8  # a transport error occurred while reading this sample


@dataclass(slots=True)
class Sample:
    """One tick's worth of measurements. Fields a rig does not have are NaN (see Capabilities)."""

    t_s: float = 0.0  # rig time of the sample (monotonic, rig's own clock)
    seq: int = 0  # sample counter (gaps mean lost samples)
    lockin_x_v: float = math.nan  # demodulator X (RMS volts)
    lockin_y_v: float = math.nan  # demodulator Y (RMS volts)
    lockin_r_v: float = math.nan  # demodulator R = |X + jY| (RMS volts)
    lockin_theta_rad: float = math.nan
    current_a: float = math.nan  # drive-current monitor (amplifier output current)
    amp_voltage_v: float = math.nan  # amplifier output-voltage monitor
    temperature_c: float = math.nan  # thermocouple on the actuator
    force_n: float = math.nan  # force sensor (preload + tool load)
    ref_displacement_m: float = math.nan  # reference (laser) displacement, where the rig has one
    flags: Flag = Flag.NONE
    # The spindle's incremental encoder (Capabilities.has_spindle; NaN and 0 without one).
    spindle_angle_rad: float = math.nan  # angle from the index mark, [0, 2π), quantised to a count
    spindle_revs: int = 0  # index pulses counted (signed: reverse counts down)
    spindle_speed_hz: float = math.nan  # revolutions per second (signed), from the counts
    spindle_latch_t_s: float = math.nan  # rig time the angle was latched (t_s minus its latency)

    def copy(self) -> "Sample":
        return Sample(
            self.t_s,
            self.seq,
            self.lockin_x_v,
            self.lockin_y_v,
            self.lockin_r_v,
            self.lockin_theta_rad,
            self.current_a,
            self.amp_voltage_v,
            self.temperature_c,
            self.force_n,
            self.ref_displacement_m,
            self.flags,
            self.spindle_angle_rad,
            self.spindle_revs,
            self.spindle_speed_hz,
            self.spindle_latch_t_s,
        )


@dataclass(frozen=True)
class Capabilities:
    """What a rig can do and its hard limits, as reported by the rig itself."""

    name: str
    period_s: float  # loop period the rig was opened for
    simulated: bool
    has_reference_displacement: bool
    has_force: bool
    has_temperature: bool
    has_lockin_phase: bool
    current_limit_a: float  # |command| the rig accepts (amplifier limit)
    stroke_m: float  # usable stroke (for limits)
    safe_current_a: float = 0.0  # the output the rig goes to when made safe
    lockin_frequency_hz: float = math.nan
    extras: dict[str, Any] = field(default_factory=dict)
    has_spindle: bool = False  # the Sample's spindle_* fields are live
    spindle_counts_per_rev: int = 0  # encoder counts per revolution (the angle's quantum)
    #: what each device said it is, read when the rig opened: ``{device: {model, serial, firmware,
    #: ...}}`` with the fields the device reports (a lab rig: the amplifier's *IDN?, the lock-in's
    #: serial, the cRIO's bitfile signature; the simulated rig: its own name and seed); the
    #: daemon's ``status.rig.identity`` and every run file's attributes carry it
    identity: dict[str, dict[str, Any]] = field(default_factory=dict)


class RigError(RuntimeError):
    """A rig failed: device absent, wrong identity, timeout, out-of-range readback, lost frames.

    The message names the device and what was wrong. A rig raising this has already tried to make its
    output safe.
    """


class Rig(abc.ABC):
    """A complete rig: the control loop's only view of hardware."""

    @abc.abstractmethod
    def open(self, period_s: float) -> Capabilities:
        """Connect and configure every device for a loop period of ``period_s``; output stays off."""

    @abc.abstractmethod
    def close(self) -> None:
        """Make the output safe, disable it and release every device. Idempotent."""

    @abc.abstractmethod
    def capabilities(self) -> Capabilities:
        """The rig's capabilities (valid after open)."""

    @abc.abstractmethod
    def read(self) -> Sample:
        """The sample of the period just ended (on a simulated rig this advances time one period)."""

    @abc.abstractmethod
    def write(self, current_a: float) -> None:
        """Command the drive current (amperes) for the next period. Also feeds the watchdog."""

    @abc.abstractmethod
    def enable_output(self, on: bool) -> None:
        """Switch the amplifier output stage on or off."""

    @abc.abstractmethod
    def safe(self) -> None:
        """Go to the safe output at once (command the safe current; the output stays enabled only if
        the safe current needs it). Must not raise: it is called on the way out of every failure."""

    def status(self) -> dict[str, Any]:
        """Supervisory status of the devices (identity, settings, errors) for ``ssgmt status``."""
        return {}

    # Context-manager sugar: ``with rig_from_config(cfg) as rig:`` closes on any exit.
    def __enter__(self) -> "Rig":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class DelegatingRig(Rig):
    """Base of a rig that wraps another (fault injection, debug hooks): attributes it does not
    define — the wrapped rig's sim-only controls, ``lockin``, ``amplifier`` — come from ``_rig``."""

    _rig: Rig

    def __getattr__(self, name: str) -> Any:
        rig = self.__dict__.get("_rig")
        if rig is None or name.startswith("__"):
            raise AttributeError(name)
        return getattr(rig, name)

    @property
    def wrapped(self) -> Rig:
        return self._rig


# --------------------------------------------------------------------------------------------------
# Device-level interfaces. Each real adapter (drivers/lab/...) and each emulator (drivers/sim/...)
# implements one of these, so a rig can be composed from any mix of them.
# --------------------------------------------------------------------------------------------------


class PowerAmplifier(abc.ABC):
    """A current-mode power amplifier (BP4610-like)."""

    @abc.abstractmethod
    def configure(self, *, gain_a_per_v: float, current_limit_a: float, voltage_limit_v: float) -> None:
        """Current mode with this transconductance and these limits; verified by read-back."""

    @abc.abstractmethod
    def set_output(self, on: bool) -> None:
        """Output stage on/off."""

    @abc.abstractmethod
    def output_on(self) -> bool:
        """Whether the output stage is on."""

    def device_identity(self) -> dict[str, Any]:
        """What the device says it is (model, serial, firmware...), read at open; {} if unknown."""
        return {}

    @abc.abstractmethod
    def faults(self) -> list[str]:
        """Active faults or errors reported by the device (empty when healthy)."""

    def close(self) -> None:
        """Output off and release the device."""


@dataclass(frozen=True)
class DemodSettings:
    """Lock-in demodulator and oscillator settings (MFLI node names in comments)."""

    frequency_hz: float = 950.0  # oscs/0/freq
    time_constant_s: float = 1e-3  # demods/0/timeconstant
    order: int = 8  # demods/0/order (1..8)
    rate_hz: float = 1000.0  # demods/0/rate
    input_range_v: float = 1.0  # sigins/0/range (peak)
    excitation_v: float = 0.1  # sigouts/0/amplitudes/N (peak volts)


class LockIn(abc.ABC):
    """A lock-in amplifier (MFLI-like): oscillator, one demodulator, signal input and output."""

    @abc.abstractmethod
    def configure(self, settings: DemodSettings) -> DemodSettings:
        """Apply the settings; returns the values the instrument actually applied."""

    @abc.abstractmethod
    def settings(self) -> DemodSettings:
        """The settings in force."""

    def device_identity(self) -> dict[str, Any]:
        """What the device says it is (model, serial, firmware...), read at open; {} if unknown."""
        return {}

    @abc.abstractmethod
    def poll(self) -> tuple[float, float, bool]:
        """The latest demodulator sample (x_v, y_v, overload) over the slow (polled) path."""

    def close(self) -> None:
        """Release the instrument."""


class AnalogIO(abc.ABC):
    """Per-tick analog I/O (cRIO-like): named input channels in, named output channels out."""

    def device_identity(self) -> dict[str, Any]:
        """What the device says it is (model, serial, firmware...), read at open; {} if unknown."""
        return {}

    @abc.abstractmethod
    def exchange(self, outputs: dict[str, float]) -> tuple[dict[str, float], Flag]:
        """Write the outputs, return this tick's inputs (physical units) and status flags."""

    def close(self) -> None:
        """Drive the outputs to their safe values and release the I/O."""
