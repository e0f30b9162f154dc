"""The simulated SSGMT rig: plant, sensing coil, lock-in, amplifier and reference sensors composed
behind :class:`drivers.interface.Rig`.

One ``read()`` advances the whole rig by one loop period with the last ``write()`` command.
Simulation-only controls are plain methods and attributes that the controller never uses; one
``seed`` makes a run reproducible bit for bit. The composition: docs/SIM-RIG.md, "The rig".
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping, NamedTuple

import numpy as np

from drivers.interface import Capabilities, Flag, Rig, RigError, Sample
from ssgmt_rt.config import ConfigError, bounds, default_config_path, load_section, read_yaml

from .amplifier import AmplifierEmulator, AmplifierParams
from .cutting import CuttingConfig, CuttingProcess
from .lockin import LockInEmulator, LockInEmulatorParams
from .plant import MU0, Plant, PlantParams, vary
from .process_config import ProcessConfig, split_process_section
from .sensing import EddyFactorCache, SensingParams, coil_phasor
from .sensors import ForceSensor, Laser, SensorParams, Thermocouple
from .spindle import SpindleModel, SpindleParams

try:  # the C accelerator (setup.py; drivers/sim/_fast.c), else the Python below
    from drivers.sim import _fast
except ImportError:
    _fast = None

#: Minimum waveform samples per carrier period.
MIN_SAMPLES_PER_PERIOD = 20
PERIOD_MIN_S, PERIOD_MAX_S = 100e-6, 10e-3


@dataclass(frozen=True)
class SimRigConfig:
    """The simulated rig (config section ``rig`` with ``driver: sim``)."""

    seed: int = field(default=1, metadata=bounds(ge=0, doc="one seed for every random stream"))
    variation: float = field(
        default=0.0,
        metadata=bounds(ge=0, lt=0.5, doc="unit-to-unit spread: each physical parameter x U(1-v, 1+v)"),
    )
    plant_hz: float = field(default=20000.0, metadata=bounds(ge=1000, le=200000, doc="sub-step rate"))
    waveform_oversample: int = field(
        default=2, metadata=bounds(ge=1, le=16, doc="sensing waveform samples per plant sub-step")
    )
    ambient_c: float = field(default=22.0, metadata=bounds(ge=-20, le=150))
    stroke_m: float = field(default=95e-6, metadata=bounds(gt=0, doc="usable stroke (capabilities)"))
    command_ramp: bool = field(
        default=True,
        metadata=bounds(
            doc="the I/O ramps the amplifier command linearly over each period (first-order hold) "
            "instead of stepping it: no induced-voltage spike train at the loop rate"
        ),
    )
    plant: PlantParams = field(default_factory=PlantParams)
    sensing: SensingParams = field(default_factory=SensingParams)
    lockin: LockInEmulatorParams = field(default_factory=LockInEmulatorParams)
    amplifier: AmplifierParams = field(default_factory=AmplifierParams)
    sensors: SensorParams = field(default_factory=SensorParams)
    spindle: SpindleParams = field(default_factory=SpindleParams)
    cutting: CuttingConfig = field(default_factory=CuttingConfig)


def load_sim_config(path: str | Path | None = None, **overrides: Any) -> SimRigConfig:
    """The ``rig`` section of a configuration file (default config/sim.yaml) as a SimRigConfig.
    ``overrides`` replace top-level fields (``seed=3, variation=0.1, ambient_c=40``)."""
    path = default_config_path("sim.yaml") if path is None else Path(path)
    data = read_yaml(path)
    section = data.get("rig")
    if not isinstance(section, Mapping):
        raise ConfigError(f"{path}: rig", "must be a mapping with driver: sim")
    section, _ = split_process_section(section, "rig")
    driver = section.pop("driver", "sim")
    if driver != "sim":
        raise ConfigError("rig.driver", f"must be 'sim' for the simulated rig, got {driver!r}")
    cfg = load_section(SimRigConfig, section, "rig")
    if overrides:
        cfg = replace(cfg, **overrides)
    return cfg


class _Block(NamedTuple):
    """The fixed parts of the sensing-coil block (:meth:`SimRig._block_setup`)."""

    frequency_hz: float
    waveforms: np.ndarray
    key: tuple
    coef: np.ndarray
    coil_noise_v: float  # coil noise per waveform sample (RMS), 0 without
    phase_mean: complex


def _coil_coef_py(
    coef, hs, ms, a_re, a_im, b_re, b_im, h_prev, m_prev, emf_h, emf_m, monotone, bound
) -> float:
    """The sensing-coil block's coefficients of a moved block into ``coef`` (carrier ``a``, ``b``,
    the field and magnetisation before and over the block) and ``bound`` plus the induced
    voltage's bound from their spans: the reference of ``_fast.coil_coef`` (bit for bit, tests)."""
    n = len(hs)
    coef[0 : 6 + 2 * n] = [a_re, a_im, b_re, b_im, h_prev, *hs, m_prev, *ms]
    if monotone:
        # each step within the block is within its total change; the first step
        # (from the last block's end: M differs after a temperature-law refresh) apart
        h_span = abs(hs[0] - h_prev) + abs(hs[-1] - hs[0])
        m_span = abs(ms[0] - m_prev) + abs(ms[-1] - ms[0])
    else:
        h_hi, h_lo, m_hi, m_lo = max(hs), min(hs), max(ms), min(ms)
        h_span = (h_hi if h_hi > h_prev else h_prev) - (h_lo if h_lo < h_prev else h_prev)
        m_span = (m_hi if m_hi > m_prev else m_prev) - (m_lo if m_lo < m_prev else m_prev)
    return float(bound + (emf_h * h_span + emf_m * m_span))


class SimRig(Rig):
    """The simulated rig. ``SimRig(config)``; or ``SimRig.from_config(mapping, prefix)`` (registry);
    or ``SimRig.from_file(path=None, seed=..., variation=..., ambient_c=...)``."""

    name = "sim"

    def __init__(self, config: SimRigConfig | None = None):
        self.config = SimRigConfig() if config is None else config
        cfg = self.config
        seeds = np.random.SeedSequence(cfg.seed).spawn(6)  # the first five as before the spindle
        rng_unit, rng_lockin, rng_coil, rng_laser, rng_force, rng_spindle = (
            np.random.default_rng(s) for s in seeds
        )
        params = vary(cfg.plant, cfg.variation, rng_unit) if cfg.variation > 0 else cfg.plant
        self.plant = Plant(params, cfg.ambient_c, 0.0)
        self.sub_dt_s = 1.0 / cfg.plant_hz
        self.waveform_hz = cfg.plant_hz * cfg.waveform_oversample
        self.lockin = LockInEmulator(cfg.lockin, self.waveform_hz, rng_lockin)
        self.amplifier = AmplifierEmulator(cfg.amplifier)
        self.laser = Laser(cfg.sensors, rng_laser)
        self.thermocouple = Thermocouple(cfg.sensors, self.plant.state.temperature_c)
        self.force_sensor = ForceSensor(cfg.sensors, rng_force)
        self._rng_coil = rng_coil
        self.spindle = SpindleModel(cfg.spindle, rng_spindle) if cfg.spindle.enabled else None
        self.time_s = 0.0
        self.seq = 0
        self._open = False
        self._caps: Capabilities | None = None
        self._period_s = 1e-3
        self._n_sub = 0
        coil = params.coil
        self._h_per_a = coil.field_efficiency * coil.field_per_a_am
        rod = self.plant.small_signal()
        self._hm_prev = (self.plant.state.h_am, self.plant.state.m_am)
        emf_per_b = cfg.sensing.turns_gain * cfg.sensing.drive_coupling * MU0 * rod.area_m2 * cfg.plant_hz
        self._emf_h = emf_per_b * (1.0 + cfg.sensing.air_area_ratio)
        self._emf_m = emf_per_b
        self._v_prev = 0j
        self._freq_checked = None
        self._ramps: dict[int, np.ndarray] = {}
        self._block: _Block | None = None
        self._ph_key: tuple = (None, None, None)
        self._ph = None
        self._emf_zero = True
        self._eddy = EddyFactorCache()
        self._dphi = 0.0
        self._v_ramp_from = 0.0
        self._true_x_m = self.plant.displacement_m()
        self._last_sample = Sample()
        self._cutting: CuttingProcess | None = None
        self._cut_t0_s = 0.0
        self._load_mean_n = 0.0
        if cfg.cutting.active:
            self.start_cutting(cfg.cutting, t0_s=0.0)

    # ------------------------------------------------------------------------------ factories
    @classmethod
    def from_config(cls, mapping: Mapping[str, Any] | None, prefix: str = "rig") -> "SimRig":
        """In-process, whatever ``process`` says (simulated time: the caller drives the rig)."""
        return cls(cls.split_config(mapping, prefix)[0])

    @classmethod
    def split_config(
        cls, mapping: Mapping[str, Any] | None, prefix: str = "rig"
    ) -> tuple[SimRigConfig, ProcessConfig]:
        """The section's rig configuration and its ``process`` entry (where the rig runs: in a
        process of its own, drivers.registry decides), both validated."""
        section, proc = split_process_section(mapping, prefix)
        return load_section(SimRigConfig, section, prefix), proc

    @classmethod
    def from_file(cls, path: str | Path | None = None, **overrides: Any) -> "SimRig":
        return cls(load_sim_config(path, **overrides))

    # ------------------------------------------------------------------------------- the Rig
    def open(self, period_s: float = 1e-3) -> Capabilities:
        if not (
            isinstance(period_s, (int, float))
            and math.isfinite(period_s)
            and PERIOD_MIN_S - 1e-12 <= period_s <= PERIOD_MAX_S + 1e-12
        ):
            raise ValueError(
                f"sim rig: period_s must be in [{PERIOD_MIN_S:g}, {PERIOD_MAX_S:g}] s, got {period_s!r}"
            )
        n = round(period_s * self.config.plant_hz)
        if n < 1 or abs(n / self.config.plant_hz - period_s) > 1e-9 * max(1.0, period_s):
            raise ValueError(
                f"sim rig: period_s {period_s!r} is not a whole number of plant sub-steps "
                f"at plant_hz {self.config.plant_hz:g}"
            )
        self._period_s = float(period_s)
        self._n_sub = int(n)
        self._check_frequency()
        self._block = None
        self.amplifier.set_output(False)
        self._open = True
        amp = self.amplifier
        self._caps = Capabilities(
            name=self.name,
            period_s=self._period_s,
            simulated=True,
            has_reference_displacement=True,
            has_force=True,
            has_temperature=True,
            has_lockin_phase=True,
            current_limit_a=amp.current_limit_a,
            stroke_m=self.config.stroke_m,
            safe_current_a=0.0,
            lockin_frequency_hz=self.lockin.settings().frequency_hz,
            extras={
                "plant_hz": self.config.plant_hz,
                "waveform_hz": self.waveform_hz,
                "seed": self.config.seed,
                "variation": self.config.variation,
            },
            has_spindle=self.spindle is not None,
            spindle_counts_per_rev=self.spindle.cpr if self.spindle is not None else 0,
            identity={  # no serials to read: the seed and variation make this rig this one
                "rig": {
                    "manufacturer": "ssgmt-rt",
                    "model": "simulated SSGMT rig (drivers.sim)",
                    "serial": f"sim-seed-{self.config.seed}",
                    "variation": self.config.variation,
                }
            },
        )
        return self._caps

    def close(self) -> None:
        if self._open:
            self.safe()
            self.amplifier.set_output(False)
        self._open = False

    def capabilities(self) -> Capabilities:
        if self._caps is None:
            raise RigError("sim rig: capabilities() before open()")
        return self._caps

    def write(self, current_a: float) -> None:
        if not isinstance(current_a, (int, float)) or not math.isfinite(current_a):
            raise ValueError(f"sim rig: write() needs a finite current in amperes, got {current_a!r}")
        self.amplifier.command(float(current_a) / self.amplifier.gain_a_per_v, self.time_s)

    def enable_output(self, on: bool) -> None:
        self.amplifier.set_output(bool(on))

    def safe(self) -> None:
        try:
            self.amplifier.command(0.0, self.time_s)
            self.amplifier.set_output(False)
        except Exception:  # must not raise
            pass

    def status(self) -> dict[str, Any]:
        st = self.plant.state
        return {
            "rig": "sim",
            "time_s": self.time_s,
            "seq": self.seq,
            "open": self._open,
            "amplifier": {
                "on": self.amplifier.output_on(),
                "faults": self.amplifier.faults(),
                "current_a": self.amplifier.current_a,
            },
            "lockin": vars(self.lockin.settings())
            if hasattr(self.lockin.settings(), "__dict__")
            else str(self.lockin.settings()),
            "plant": {
                "temperature_c": st.temperature_c,
                "ambient_c": st.ambient_c,
                "load_force_n": st.load_force_n,
                "h_am": st.h_am,
            },
        }

    def read(self) -> Sample:
        """Kept as one function: one tick of the simulated rig in the order the devices act (amplifier, plant, sensing, lock-in, sensors)."""
        if not self._open:
            raise RigError("sim rig: read() before open() or after close()")
        n = self._n_sub
        dt = self.sub_dt_s
        plant, lockin, amp = self.plant, self.lockin, self.amplifier
        coil = plant.params.coil
        v_cmd = amp.input_v
        ramp = None
        if self.config.command_ramp and v_cmd != self._v_ramp_from:
            ramp = (self._ramp_shape(n), self._v_ramp_from - v_cmd)
        self._v_ramp_from = v_cmd
        i_a, v_end, flags = amp.step_values(
            self.time_s, dt, n, coil.resistance_ohm, coil.inductance_h, ramp=ramp
        )
        if self._cutting is None:
            res = plant.step_block(i_a, dt)
            self._load_mean_n = plant.state.load_force_n
        else:  # the cutting load of each sub-step, on top of the held one
            loads = self._cutting.forces_n(self.time_s - self._cut_t0_s, dt, n, self._true_x_m)
            loads += plant.state.load_force_n
            res = plant.step_block(i_a, dt, loads)
            self._load_mean_n = float(loads.mean())

        # sensing coil: phasor at the new state, slow induced voltage from the sub-step flux
        settings = lockin.settings()
        blk = self._block
        if blk is None or settings.frequency_hz != blk.frequency_hz:
            blk = self._block_setup()
        rod = plant.small_signal()
        h_s = self._h_per_a * amp.gain_a_per_v * settings.excitation_v if amp.output_on() else 0.0
        ph = self._ph
        if rod is not self._ph_key[0] or (settings.frequency_hz, h_s) != self._ph_key[1:]:
            # a pure function of these (the eddy cache answers the same for the same rod), so a
            # held magnetic state keeps its phasor
            ph = self._ph = coil_phasor(rod, settings.frequency_hz, h_s, self.config.sensing, self._eddy)
            self._ph_key = (rod, settings.frequency_hz, h_s)
        # The block is linear in: the carrier phasor, interpolated from the last block's to this
        # one's (Re(e^{j phase_0} (V0 + dV f_k) e^{j k dphi})), the field and magnetisation of each
        # sub-step and the one before the block (the induced voltage N_cs G dPhi/dt with
        # Phi = mu0 A_m ((1 + A_air/A_m) H + M) is their difference), and the coil noise per sample
        # (see _block_setup). For the overload check: |carrier| <= max(|V0|, |V1|) and |induced|
        # <= its gains times the spans of H and M over the block.
        rot = cmath.exp(1j * lockin.next_phase_rad())
        v0, v1 = self._v_prev, ph.v
        self._v_prev = v1
        a = v0 * rot
        b = (v1 - v0) * rot
        coef = blk.coef
        av0, av1 = abs(v0), abs(v1)
        bound = av0 if av0 > av1 else av1
        if res.moved:
            hs, ms = res.h_am, res.m_am
            h_prev, m_prev = self._hm_prev
            self._hm_prev = (float(hs[-1]), float(ms[-1]))
            if self._emf_h != 0.0:
                self._emf_zero = False
                fill = _coil_coef_py if _fast is None or isinstance(hs, list) else _fast.coil_coef
                bound = fill(
                    coef, hs, ms, a.real, a.imag, b.real, b.imag, h_prev, m_prev,
                    self._emf_h, self._emf_m, res.monotone, bound,
                )  # fmt: skip
            else:
                coef[0:4] = (a.real, a.imag, b.real, b.imag)
        else:
            coef[0:4] = (a.real, a.imag, b.real, b.imag)
            if not self._emf_zero:
                coef[4 : 6 + 2 * n] = 0.0
                self._emf_zero = True
        if blk.coil_noise_v:
            noise = coef[6 + 2 * n :]
            self._rng_coil.standard_normal(out=noise)
            noise *= blk.coil_noise_v
            bound += float(np.abs(noise).max())
        x_v, y_v, r_v, theta, overload = lockin.demodulate_linear(blk.waveforms, blk.key, coef, bound)
        if overload:
            flags |= Flag.LOCKIN_OVERLOAD

        # reference sensors: the laser sees the block mean including the excitation's vibration
        vib = 0.0
        if h_s > 0.0:
            vib = (ph.x * rot * blk.phase_mean).real
        self.time_s = t_s = self.time_s + self._period_s
        self.seq = seq = self.seq + 1
        self._true_x_m = res.x_end_m
        # positional: t_s, seq, lock-in X, Y, R, theta, current, amplifier voltage, temperature,
        # force, reference displacement, flags
        s = Sample(
            t_s,
            seq,
            x_v,
            y_v,
            r_v,
            theta,
            amp.current_a,
            v_end,
            self.thermocouple.step(plant.state.temperature_c, self._period_s),
            self.force_sensor.measure(plant.force_on_sensor_n()),
            self.laser.measure(res.x_mean_m + vib),
            flags,
        )
        if self.spindle is not None:
            enc = self.spindle.read(t_s, self._period_s)
            s.spindle_angle_rad, s.spindle_revs = enc.angle_rad, enc.revs
            s.spindle_speed_hz, s.spindle_latch_t_s = enc.speed_hz, enc.latch_t_s
        self._last_sample = s
        return s

    def _block_setup(self) -> "_Block":
        """The sensing-coil block's fixed parts at the present lock-in frequency and period (made
        again when either changes). The waveforms, one column per coefficient, over the ``nw = n
        ov`` samples of a block (``ov`` per sub-step): ``cos(k dphi), -sin(k dphi), f_k cos(k dphi),
        -f_k sin(k dphi)`` with ``f_k = (k+1)/nw`` (the carrier of an interpolated phasor, as
        :class:`~drivers.sim.sensing.CarrierSynth`); the field at the sub-step before the block
        and at each sub-step, then the same for the magnetisation, whose differences times the
        induced-voltage gains give each sub-step's ``ov`` samples; with coil noise, one unit
        column per sample. Also the mean of ``exp(j k dphi)`` over the block (the laser's view of
        the excitation's vibration)."""
        self._check_frequency()
        f = self._freq_checked
        n, ov = self._n_sub, self.config.waveform_oversample
        nw = n * ov
        dphi = self._dphi
        k = np.arange(nw, dtype=float)
        frac = np.arange(1, nw + 1, dtype=float) / nw
        c, s = np.cos(k * dphi), np.sin(k * dphi)
        diff = np.eye(n, n + 1, 1) - np.eye(n, n + 1)  # x_j - x_{j-1}, x_{-1} first
        per_sample = np.repeat(diff, ov, axis=0)
        cols = [
            np.stack([c, -s, frac * c, -frac * s], axis=1),
            self._emf_h * per_sample,
            self._emf_m * per_sample,
        ]
        sens = self.config.sensing
        coil_noise_v = sens.noise_v_per_rthz * math.sqrt(self.waveform_hz / 2.0)
        if coil_noise_v > 0:
            cols.append(np.eye(nw))
        waveforms = np.ascontiguousarray(np.hstack(cols))
        self._emf_zero = True
        self._block = _Block(
            frequency_hz=f,
            waveforms=waveforms,
            key=("sensing-coil", n, ov, dphi, coil_noise_v > 0),
            coef=np.zeros(waveforms.shape[1]),
            coil_noise_v=coil_noise_v,
            phase_mean=complex(np.exp(1j * dphi * np.arange(nw)).mean()),
        )
        return self._block

    def _ramp_shape(self, n: int) -> np.ndarray:
        """1 - (k+1)/n for the sub-steps k of a period: the command ramp's remaining fraction
        (one array per n, read only)."""
        got = self._ramps.get(n)
        if got is None:
            got = self._ramps[n] = 1.0 - np.arange(1, n + 1, dtype=float) / n
            got.flags.writeable = False
        return got

    def _check_frequency(self) -> None:
        f = self.lockin.settings().frequency_hz
        if self.waveform_hz / f < MIN_SAMPLES_PER_PERIOD:
            raise RigError(
                f"sim rig: lock-in frequency {f:g} Hz leaves fewer than "
                f"{MIN_SAMPLES_PER_PERIOD} waveform samples per period at "
                f"{self.waveform_hz:g} Sa/s (raise rig.waveform_oversample)"
            )
        self._freq_checked = f
        self._dphi = 2.0 * math.pi * f / self.waveform_hz

    # --------------------------------------------------------------- simulation-only controls
    def set_ambient_c(self, ambient_c: float) -> None:
        """The temperature chamber: the thermal state then relaxes towards it (minutes)."""
        if not math.isfinite(ambient_c) or not -20 <= ambient_c <= 150:
            raise ValueError(f"sim rig: ambient_c must be in [-20, 150] °C, got {ambient_c!r}")
        self.plant.set_ambient_c(ambient_c)

    def settle_thermal(self, current_rms_a: float | None = None) -> None:
        """Jump the thermal state (and the thermocouple) to equilibrium with the ambient at the
        present coil current (or at ``current_rms_a``, e.g. the RMS of a planned excitation): a
        calibration at a new temperature without minutes of simulated time."""
        i = abs(self.amplifier.current_a) if current_rms_a is None else float(current_rms_a)
        if not math.isfinite(i):
            raise ValueError(f"sim rig: current_rms_a must be finite, got {current_rms_a!r}")
        self.plant.settle_thermal(i)
        self.thermocouple = Thermocouple(self.config.sensors, self.plant.state.temperature_c)

    def set_load_force_n(self, force_n: float) -> None:
        """External (cutting) load on the tool, newtons, positive pushes it back."""
        if not math.isfinite(force_n):
            raise ValueError(f"sim rig: load force must be finite, got {force_n!r}")
        self.plant.set_load_force_n(force_n)

    def start_cutting(
        self, config: CuttingConfig | Mapping[str, Any] | None, t0_s: float | None = None
    ) -> None:
        """Run a cutting process (:mod:`drivers.sim.cutting`) from now on, its times counted from
        ``t0_s`` (default: now); ``None`` (or a process that exerts no force) stops it."""
        if config is not None and not isinstance(config, CuttingConfig):
            config = load_section(CuttingConfig, config, "cutting")
        if config is None or not config.active:
            self._cutting = None
            return
        self._cutting = CuttingProcess(config)
        self._cut_t0_s = self.time_s if t0_s is None else float(t0_s)

    def true_displacement_m(self) -> float:
        """The tool's true displacement at the end of the last period, for scoring: the plant's
        displacement without the excitation's small vibration at the lock-in frequency (the plant
        keeps the two apart by linearity), so it carries neither carrier ripple nor filter delay."""
        return self._true_x_m

    def applied_load_n(self) -> float:
        """The external load on the tool over the last period (mean, N), for scoring."""
        return self._load_mean_n

    def temperature_c(self) -> float:
        """The rod's true (lumped) temperature."""
        return self.plant.state.temperature_c

    def _spindle(self) -> SpindleModel:
        if self.spindle is None:
            raise RigError("sim rig: no spindle (set rig.spindle.enabled: true)")
        return self.spindle

    def set_spindle_speed_rpm(self, rpm: float, ramp_s: float = 0.0) -> None:
        """From now on, ramp the spindle to ``rpm`` over ``ramp_s`` (0 = a step; 0 rpm stops it)."""
        self._spindle().set_speed_rpm(self.time_s, rpm, ramp_s)

    def spindle_encoder_fault(self, *, jump_counts: int = 0, index_lost: bool | None = None) -> None:
        """Encoder faults: the counter jumps by ``jump_counts``; the index signal lost (True) or back."""
        sp = self._spindle()
        if jump_counts:
            sp.inject_count_jump(jump_counts)
        if index_lost is not None:
            sp.set_index_lost(index_lost)

    def true_spindle_revolutions(self, t_s: float | None = None) -> float:
        """The spindle's true unwrapped angle in revolutions at ``t_s`` (default: now), for scoring."""
        return self._spindle().revolutions(self.time_s if t_s is None else float(t_s))
