"""The calibration's configuration: the optional ``calibration:`` section of the config file.

Six sections, one per experiment and the rest state that defines each temperature's zero; every
key has a default and a bound (``ssgmt_rt.config.load_section`` checks them).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ssgmt_rt.config import ConfigError, bounds, load_section
from ssgmt_rt.control.grnn import INPUT_FIELDS
from ssgmt_rt.control.params import ControlModels
from ssgmt_rt.control.rest import tare_rest_mapping


@dataclass(frozen=True)
class RestCfg:
    """The rest state that defines each temperature's displacement zero (the tare).

    A conditioning cycle (ramp to ``top_a``, hold, ramp down to ``current_a``) leaves the rod on the
    descending branch after a major excursion, whatever its magnetic history; after ``settle_s`` the
    reference is averaged over ``average_s``. ``current_a`` is the calibration's lowest current
    (``quasi_static.current_min_a``): from there to the top of the working range there is stroke
    enough for a 40 ± 20 µm trajectory at 70 °C (from 0 A there is not, by the compliance limit)."""

    top_a: float = 2.4  # below the amplifier's DC compliance (60 V / 22.4 Ω ≈ 2.68 A), also on a +10 % coil
    current_a: float = -0.45
    ramp_s: float = field(default=1.0, metadata=bounds(gt=0, le=60))
    hold_top_s: float = field(default=0.2, metadata=bounds(ge=0, le=60))
    settle_s: float = field(default=0.5, metadata=bounds(ge=0, le=60))
    average_s: float = field(default=0.3, metadata=bounds(gt=0, le=60))
    # the calibration tares at the start and at the end of each temperature: the rod warms during
    # the experiments, and the two zeros give the rest position's temperature slope, if their
    # (thermocouple) temperatures differ by at least this much; else the start's zero holds throughout
    min_span_c: float = field(default=0.3, metadata=bounds(gt=0, le=20))

    def validate(self):
        if not self.top_a > self.current_a:
            raise ConfigError("top_a", f"must be > current_a ({self.current_a}), got {self.top_a}")


@dataclass(frozen=True)
class QuasiStaticCfg:
    """Major loops over the working range, then minor loops around several centres."""

    current_min_a: float = -0.45
    current_max_a: float = 2.65  # the cap (the DC compliance is ≈ 2.68 A); see displacement_max_um
    # If set, a slow probe ramp first finds the current at which the reference reads this much, and
    # the sweeps stop there (never above current_max_a, nor where the amplifier's current no longer
    # follows the command): the working stroke (in the tared coordinate) is covered at every
    # temperature without wasting the PI model's operators on a range the trajectories never use.
    displacement_max_um: float | None = 72.0
    probe_rate_a_per_s: float = field(default=1.0, metadata=bounds(gt=0))
    frequency_hz: float = field(default=0.2, metadata=bounds(gt=0, le=2))
    major_loops: int = field(default=2, metadata=bounds(ge=1))
    minor_centres: list[float] = field(
        default_factory=lambda: [0.15, 0.3, 0.45, 0.6, 0.75, 0.9]
    )  # of the range
    minor_amplitudes: list[float] = field(default_factory=lambda: [0.25, 0.12])  # of the range
    minor_frequency_hz: float = field(default=0.5, metadata=bounds(gt=0, le=10))
    minor_loops: int = field(default=2, metadata=bounds(ge=1))

    def validate(self):
        if not self.current_max_a > self.current_min_a:
            raise ConfigError("current_max_a", f"must be > current_min_a ({self.current_min_a})")
        for i, c in enumerate(self.minor_centres):
            if not 0 < c < 1:
                raise ConfigError(f"minor_centres[{i}]", f"must be a fraction in (0, 1), got {c}")
        for i, a in enumerate(self.minor_amplitudes):
            if not 0 < a < 0.5:
                raise ConfigError(f"minor_amplitudes[{i}]", f"must be a fraction in (0, 0.5), got {a}")


@dataclass(frozen=True)
class StaticCfg:
    """The paper's static hysteresis experiment (5.3): sine current between two values."""

    current_min_a: float = 0.4
    current_max_a: float = 2.0
    frequency_hz: float = field(default=0.1, metadata=bounds(gt=0, le=2))
    periods: int = field(default=2, metadata=bounds(ge=1))

    def validate(self):
        if not self.current_max_a > self.current_min_a:
            raise ConfigError("current_max_a", f"must be > current_min_a ({self.current_min_a})")


@dataclass(frozen=True)
class FrequencyResponseCfg:
    """Random demand through H⁻¹ around ``operating_um``: the paper's 0.1–100 Hz band (laser FIR:
    bandwidth, Hammerstein model), then the tracking band (sensed FIR: Ĝ's start, sensing delay).
    The second run exists because fast drive-current changes induce voltages in the sensing coil
    that land near the carrier once the command is updated at the loop rate: the self-sensing is
    only trusted in the band it is used in."""

    operating_um: float = 40.0  # demand offset (the trajectories' operating point)
    rms_um: float = field(default=3.0, metadata=bounds(gt=0))
    band_min_hz: float = field(default=0.1, metadata=bounds(gt=0))
    band_max_hz: float = field(default=100.0, metadata=bounds(gt=0))
    duration_s: float = field(default=20.0, metadata=bounds(gt=1))
    sensing_band_max_hz: float = field(default=20.0, metadata=bounds(gt=0))
    sensing_duration_s: float = field(default=20.0, metadata=bounds(gt=1))
    taps: int = field(default=20, metadata=bounds(ge=2, le=200))
    ridge: float = field(default=1e-3, metadata=bounds(ge=0))
    ridge_growth: float = field(default=1.5, metadata=bounds(ge=1))

    def validate(self):
        if not self.band_max_hz > self.band_min_hz:
            raise ConfigError("band_max_hz", f"must be > band_min_hz ({self.band_min_hz})")
        if not self.sensing_band_max_hz > self.band_min_hz:
            raise ConfigError("sensing_band_max_hz", f"must be > band_min_hz ({self.band_min_hz})")


@dataclass(frozen=True)
class ValidationCfg:
    frequencies_hz: list[float] = field(default_factory=lambda: [0.5, 1.0, 5.0, 10.0], metadata=bounds(gt=0))
    amplitude_a: float = field(default=0.35, metadata=bounds(gt=0))
    periods: int = field(default=3, metadata=bounds(ge=2))
    min_duration_s: float = field(default=2.0, metadata=bounds(gt=0))


@dataclass(frozen=True)
class CalibrationConfig:
    temperatures_c: list[float] = field(
        default_factory=lambda: [22.0, 40.0, 70.0], metadata=bounds(ge=-20, le=150)
    )
    period_s: float = field(default=1e-3, metadata=bounds(ge=1e-4, le=1e-2))
    settle_s: float = field(default=1.0, metadata=bounds(ge=0))
    pi_m: int = field(default=10, metadata=bounds(ge=1, le=40))
    pi_order: int = field(default=4, metadata=bounds(ge=1, le=8))
    sensor_inputs: list[str] | None = None  # None: chosen by leave-one-out error
    max_centres: int = field(default=2000, metadata=bounds(ge=50, le=20000))
    # within one level the temperature enters the models linearly only if the record spans at
    # least this much (a thermocouple with 0.1 °C resolution over a few tenths says nothing)
    min_temperature_span_c: float = field(default=1.0, metadata=bounds(gt=0))
    # how far the reference sensor's reading lags the sample instant, in ticks: 0.5 for a reading
    # averaged over the period (the simulated laser), 0 for an instantaneous one. The sensing delay
    # is stored relative to the sample instant, which is what the controller aligns the error to.
    reference_lag_ticks: float = field(default=0.5, metadata=bounds(ge=0, le=5))
    rest: RestCfg = field(default_factory=RestCfg)
    quasi_static: QuasiStaticCfg = field(default_factory=QuasiStaticCfg)
    static: StaticCfg = field(default_factory=StaticCfg)
    frequency_response: FrequencyResponseCfg = field(default_factory=FrequencyResponseCfg)
    validation: ValidationCfg = field(default_factory=ValidationCfg)
    seed: int = field(default=0, metadata=bounds(ge=0))
    load: dict = field(default_factory=dict)  # calibrate_load.LoadCalCfg, checked there

    def validate(self):
        if not self.temperatures_c:
            raise ConfigError("temperatures_c", "needs at least one temperature")
        if self.sensor_inputs is not None:
            for i, name in enumerate(self.sensor_inputs):
                if name not in INPUT_FIELDS or name == "temperature":
                    raise ConfigError(
                        f"sensor_inputs[{i}]", f"unknown input {name!r} (one of r, theta, current, x, y)"
                    )


def tare_rest_cfg(models: ControlModels) -> RestCfg | None:
    """The rest state a parameter set was tared at (None: a file from before the tare)."""
    rest = tare_rest_mapping(models)
    return None if rest is None else load_section(RestCfg, rest, "tare.rest")
