"""The lab rig: the cRIO (analog I/O), the MFLI (lock-in) and the BP4610 (amplifier) behind
:class:`drivers.interface.Rig`.

The per-tick path is the cRIO's I/O only: ``write`` sends the drive command to the target at once,
``read`` collects the target's sample (lock-in R arrives as an analog voltage from the MFLI's
auxiliary output). The MFLI and the BP4610 are configured and verified at ``open`` and supervised
through ``status``/``check``; their remote interfaces are never used per tick.

Order of safety: the amplifier is opened first and its output stays off until ``enable_output``;
any failure while opening closes everything opened so far. ``safe`` drives the safe current and,
when that is 0 A, switches the amplifier output off.

Configuration (``rig:`` with ``driver: lab``): see config/lab.yaml. Each device section is validated
by its adapter's dataclass; the cross-checks between them (drive scaling = 1 / amplifier gain, R's
scaling = the MFLI's aux-output scale) are errors naming the key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

from ssgmt_rt.config import ConfigError, bounds, load_section

from ..interface import Capabilities, Flag, Rig, RigError, Sample
from .bp4610 import Bp4610, Bp4610Config
from .common import INPUT_FIELDS, ChannelConfig, EncoderConfig, EncoderDecoder, SplitAnalogIO, load_channels
from .crio_udp import CrioUdp, CrioUdpConfig
from .mfli import MfliConfig, MfliLockIn

HERE = Path(__file__).resolve().parent


@dataclass(frozen=True)
class CrioConfig:
    """``rig.crio``: transport, target loop period and the channel map."""

    transport: str = field(default="udp", metadata=bounds(choices=("udp", "fpga")))
    period_s: float = field(default=1e-3, metadata=bounds(gt=0, le=0.1))
    udp: CrioUdpConfig = field(default_factory=CrioUdpConfig)
    fpga: dict | None = None  # validated by drivers.lab.crio_fpga.CrioFpgaConfig
    inputs: dict = field(default_factory=dict)
    outputs: dict = field(default_factory=dict)
    encoder: dict | None = None  # the spindle encoder, validated by common.EncoderConfig (null: none)


@dataclass(frozen=True)
class LabRigConfig:
    name: str = "lab"
    stroke_m: float = field(default=95e-6, metadata=bounds(gt=0))
    # True only for the lab rig on fakes (tests/fakes): the fake target answers every frame at once,
    # so time is the host's and experiments may run in simulated time. A real target is never this.
    host_paced: bool = False
    safe_current_a: float = 0.0
    crio: CrioConfig = field(default_factory=CrioConfig)
    lockin: MfliConfig | None = field(default_factory=MfliConfig)
    amplifier: Bp4610Config = field(default_factory=Bp4610Config)


def _resolve_visa_library(lib: str) -> str:
    """A relative ``file.yaml@sim`` is looked up beside this driver if not found from the cwd."""
    if lib.endswith("@sim") and lib != "@sim":
        path = Path(lib[:-4])
        if not path.is_absolute() and not path.exists() and (HERE / path).exists():
            return f"{HERE / path}@sim"
    return lib


class LabRig(Rig):
    """The paper's rig (or any rig of the same shape) from one configuration section."""

    name = "lab"

    def __init__(
        self,
        config: LabRigConfig,
        inputs: dict[str, ChannelConfig],
        outputs: dict[str, ChannelConfig],
        aio: SplitAnalogIO,
        amplifier: Bp4610,
        lockin: MfliLockIn | None,
        encoder: EncoderConfig | None = None,
    ):
        self.config = config
        self.inputs, self.outputs = inputs, outputs
        self._has_theta = "lockin_theta" in inputs and "lockin_r" in inputs
        self.aio, self.amplifier, self.lockin = aio, amplifier, lockin
        self._caps: Capabilities | None = None
        self._open = False
        self._last_seq: int | None = None
        self._encoder = EncoderDecoder(encoder) if encoder is not None else None

    # --- construction ------------------------------------------------------------------------

    @classmethod
    def from_config(cls, mapping: Mapping[str, Any] | None, prefix: str = "rig") -> "LabRig":
        cfg = load_section(LabRigConfig, mapping, prefix)
        c = cfg.crio
        encoder = (
            load_section(EncoderConfig, c.encoder, f"{prefix}.crio.encoder")
            if c.encoder is not None
            else None
        )
        need = "slot" if c.transport == "udp" else None
        inputs = load_channels(c.inputs, f"{prefix}.crio.inputs", tuple(INPUT_FIELDS), need or "")
        outputs = load_channels(c.outputs, f"{prefix}.crio.outputs", ("drive",), need or "")
        if "drive" not in outputs:
            raise ConfigError(
                f"{prefix}.crio.outputs.drive", "is required (the analog output to the amplifier)"
            )
        if "lockin_r" not in inputs:
            raise ConfigError(f"{prefix}.crio.inputs.lockin_r", "is required (the self-sensing signal)")
        amp_cfg = cfg.amplifier
        drive = outputs["drive"]
        if abs(drive.v_per_unit * amp_cfg.gain_a_per_v - 1.0) > 1e-6:
            raise ConfigError(
                f"{prefix}.crio.outputs.drive.v_per_unit",
                f"must be 1 / amplifier.gain_a_per_v = {1.0 / amp_cfg.gain_a_per_v:g} V/A, "
                f"got {drive.v_per_unit:g}",
            )
        if abs(drive.to_volts(cfg.safe_current_a) - drive.safe_v) > 1e-9:
            raise ConfigError(
                f"{prefix}.crio.outputs.drive.safe_v",
                f"must be the volts of safe_current_a ({drive.to_volts(cfg.safe_current_a):g} V), "
                f"got {drive.safe_v:g}",
            )
        if abs(cfg.safe_current_a) > amp_cfg.current_limit_a:
            raise ConfigError(f"{prefix}.safe_current_a", "must be within ±amplifier.current_limit_a")
        if cfg.lockin is not None:
            r, aux = inputs["lockin_r"], cfg.lockin.auxout_r
            if abs(r.v_per_unit - aux.scale) > 1e-9 * abs(aux.scale) or abs(r.offset_v - aux.offset_v) > 1e-9:
                raise ConfigError(
                    f"{prefix}.crio.inputs.lockin_r",
                    f"v_per_unit/offset_v must match lockin.auxout_r scale/offset_v "
                    f"({aux.scale:g}, {aux.offset_v:g}), got ({r.v_per_unit:g}, {r.offset_v:g})",
                )
        if c.transport == "udp":
            aio: SplitAnalogIO = CrioUdp(inputs, outputs, c.udp)
        else:
            from .crio_fpga import CrioFpga, CrioFpgaConfig

            fpga_cfg = load_section(CrioFpgaConfig, c.fpga, f"{prefix}.crio.fpga")
            aio = CrioFpga(
                inputs, outputs, fpga_cfg, period_s=c.period_s, prefix=f"{prefix}.crio", encoder=encoder
            )
        amp_cfg = replace(amp_cfg, visa_library=_resolve_visa_library(amp_cfg.visa_library))
        amplifier = Bp4610(amp_cfg)
        lockin = MfliLockIn(cfg.lockin) if cfg.lockin is not None else None
        return cls(cfg, inputs, outputs, aio, amplifier, lockin, encoder)

    # --- Rig ---------------------------------------------------------------------------------

    def open(self, period_s: float) -> Capabilities:
        target = self.config.crio.period_s
        if not (
            isinstance(period_s, (int, float))
            and math.isfinite(period_s)
            and abs(period_s - target) <= 1e-9 * max(1.0, target)
        ):
            raise ValueError(
                f"lab rig: period_s must be the target's loop period rig.crio.period_s = "
                f"{target:g} s, got {period_s!r}"
            )
        if self._open:
            return self._caps
        try:
            a = self.config.amplifier
            self.amplifier.open()
            self.amplifier.configure(
                gain_a_per_v=a.gain_a_per_v,
                current_limit_a=a.current_limit_a,
                voltage_limit_v=a.voltage_limit_v,
            )
            applied = None
            if self.lockin is not None:
                self.lockin.connect()
                applied = self.lockin.configure(self.config.lockin.demod.settings())
            self.aio.open()
        except BaseException:
            self._close_devices()
            raise
        self._open = True
        self._last_seq = None
        if self._encoder is not None:
            self._encoder.reset()
        self._caps = Capabilities(
            name=self.config.name,
            period_s=float(period_s),
            simulated=self.config.host_paced,
            has_reference_displacement="ref_displacement" in self.inputs,
            has_force="force" in self.inputs,
            has_temperature="temperature" in self.inputs,
            has_lockin_phase=self._has_theta,
            current_limit_a=a.current_limit_a,
            stroke_m=self.config.stroke_m,
            safe_current_a=self.config.safe_current_a,
            lockin_frequency_hz=applied.frequency_hz if applied else math.nan,
            extras={
                "transport": self.config.crio.transport,
                "amplifier": self.amplifier.identity(),
                "lockin": self.lockin.identity() if self.lockin else None,
            },
            has_spindle=self._encoder is not None,
            spindle_counts_per_rev=self._encoder.cpr if self._encoder is not None else 0,
            identity=self._identity(),
        )
        return self._caps

    def _identity(self) -> dict[str, dict[str, Any]]:
        """What each device reported when it opened (``device_identity()`` of the interface)."""
        out: dict[str, dict[str, Any]] = {}
        for name, dev in (("amplifier", self.amplifier), ("lockin", self.lockin), ("crio", self.aio)):
            ident = dev.device_identity() if dev is not None else {}
            if ident:
                out[name] = ident
        return out

    def close(self) -> None:
        if self._open:
            self.safe()
        self._open = False
        self._close_devices()

    def _close_devices(self) -> None:
        for dev in (self.aio, self.amplifier, self.lockin):
            if dev is None:
                continue
            try:
                dev.close()
            except Exception:
                pass

    def capabilities(self) -> Capabilities:
        if self._caps is None:
            raise RigError("lab rig: capabilities() before open()")
        return self._caps

    def read(self) -> Sample:
        if not self._open:
            raise RigError("lab rig: read() before open() or after close()")
        try:
            values, flags, seq, t_s = self.aio.receive()
        except RigError:
            self.safe()
            raise
        if not self.amplifier.output_on():
            flags |= Flag.AMP_DISABLED
        s = Sample(t_s=t_s, seq=seq, flags=flags)
        for name, value in values.items():
            setattr(s, INPUT_FIELDS[name], value)
        if self._has_theta:  # X and Y follow from R and θ when both come in
            s.lockin_x_v = s.lockin_r_v * math.cos(s.lockin_theta_rad)
            s.lockin_y_v = s.lockin_r_v * math.sin(s.lockin_theta_rad)
        if self._encoder is not None:
            (s.spindle_angle_rad, s.spindle_revs, s.spindle_speed_hz, s.spindle_latch_t_s) = (
                self._encoder.decode(*self.aio.encoder_raw, t_s)
            )
        return s

    def write(self, current_a: float) -> None:
        if not isinstance(current_a, (int, float)) or not math.isfinite(current_a):
            raise ValueError(f"lab rig: write() needs a finite current in amperes, got {current_a!r}")
        if not self._open:
            raise RigError("lab rig: write() before open() or after close()")
        limit = self.config.amplifier.current_limit_a
        try:
            self.aio.send({"drive": min(max(float(current_a), -limit), limit)})
        except RigError:
            self.safe()
            raise

    def enable_output(self, on: bool) -> None:
        if not self._open:
            raise RigError("lab rig: enable_output() before open()")
        if on:
            try:
                self.amplifier.set_output(True)
            except RigError:
                self.safe()
                raise
            self.aio.set_enabled(True)
        else:
            self.aio.set_enabled(False)
            self.amplifier.set_output(False)

    def safe(self) -> None:
        safe_a = self.config.safe_current_a
        try:
            if safe_a == 0.0:
                self.aio.set_enabled(False)
            self.aio.send({"drive": safe_a})
        except Exception:
            pass
        if safe_a == 0.0:
            try:
                self.amplifier.set_output(False)
            except Exception:
                pass

    # --- supervision -------------------------------------------------------------------------

    def check(self) -> list[str]:
        """Supervisory poll of the slow devices (not per tick): amplifier faults and errors. A fault
        switches the amplifier output off (the adapter does it) and is returned."""
        try:
            return self.amplifier.faults()
        except RigError as exc:
            self.safe()
            return [str(exc)]

    def status(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "rig": "lab",
            "name": self.config.name,
            "open": self._open,
            "crio": self.aio.status(),
            "amplifier": {
                "identity": self.amplifier.identity(),
                "on": self.amplifier.output_on(),
                "applied": dict(self.amplifier.applied),
            },
        }
        if self.lockin is not None:
            try:
                settings = vars(self.lockin.settings())
            except RigError:
                settings = None
            out["lockin"] = {"identity": self.lockin.identity(), "settings": settings}
        return out
