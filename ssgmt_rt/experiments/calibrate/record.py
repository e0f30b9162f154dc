"""The samples of a calibration experiment (:class:`Record`), one temperature's set of them
(:class:`LevelRecords`), and the check a record passes before anything is fitted to it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.interface import Flag
from ssgmt_rt.control.grnn import INPUT_FIELDS

#: The sample fields every record keeps, one column each.
SAMPLE_FIELDS = (
    "current_a",
    "lockin_r_v",
    "lockin_theta_rad",
    "lockin_x_v",
    "lockin_y_v",
    "temperature_c",
    "ref_displacement_m",
)


@dataclass
class Record:
    """One experiment's samples. Sample n was read at tick n, *before* command n was written
    (so it reflects command n − 1)."""

    period_s: float
    command_a: np.ndarray
    data: dict[str, np.ndarray]
    flags: np.ndarray

    def __len__(self) -> int:
        return self.command_a.size

    @property
    def ref_um(self) -> np.ndarray:
        return self.data["ref_displacement_m"] * 1e6

    @property
    def temperature_c(self) -> np.ndarray:
        return self.data["temperature_c"]

    def features(self, names) -> np.ndarray:
        return np.column_stack([self.data[INPUT_FIELDS[n]] for n in names])

    def applied_a(self) -> np.ndarray:
        """The command in force during each sample's period (command n − 1; the first: command 0)."""
        return np.concatenate(([self.command_a[0]], self.command_a[:-1]))

    def slice(self, start: int) -> "Record":
        return Record(
            self.period_s,
            self.command_a[start:],
            {k: v[start:] for k, v in self.data.items()},
            self.flags[start:],
        )


@dataclass
class LevelRecords:
    """One temperature's experiment records, in the order they ran."""

    quasi_static: Record
    static: Record
    frequency_response_wide: Record  # the paper's band (laser FIR)
    frequency_response_tracking: Record  # the tracking band (sensed FIR, sensing delay)
    validation: list[tuple[float, int, Record]]  # (frequency Hz, lead-in ticks, record)
    temperature_cov: np.ndarray | None  # the sweeps' rod temperature if it spans enough to be a covariate
    current_max_a: float  # the top of the swept range (after the probe, if any)
    end_a: float  # the last command played

    def by_name(self) -> dict[str, Record]:
        out = {
            "quasi_static": self.quasi_static,
            "static": self.static,
            "frequency_response_wide": self.frequency_response_wide,
            "frequency_response_tracking": self.frequency_response_tracking,
        }
        out.update({f"validation_{fv:g}": rec for fv, _, rec in self.validation})
        return out


# Flags that mean the plant did not receive the commanded current: a record carrying any of them
# measured something else than the experiment (a tripped watchdog once turned a stopped plant into
# models of the wrong sign), so it is refused rather than fitted.
_REFUSED_FLAGS = Flag.WATCHDOG_TRIPPED | Flag.AMP_DISABLED | Flag.AMP_FAULT | Flag.IO_ERROR


def check_record(rec: Record, what: str) -> None:
    """Refuse a record the plant did not follow or the reference did not see; fill what can be filled
    (a missing thermocouple by 22 °C, a few missing reference readings by interpolation)."""
    bad_flags = np.bitwise_and(rec.flags.astype(np.int64), int(_REFUSED_FLAGS))
    if np.any(bad_flags):
        i = int(np.flatnonzero(bad_flags)[0])
        raise RuntimeError(
            f"{what}: the rig reported {Flag(int(bad_flags[i]))!r} at sample {i} of "
            f"{bad_flags.size}: the plant did not follow the command; not fitted"
        )
    ref = rec.ref_um
    bad = ~np.isfinite(ref)
    if bad.mean() > 0.01:
        raise RuntimeError(
            f"{what}: the reference sensor gave no reading for {100 * bad.mean():.1f} % of the "
            f"samples (out of range?)"
        )
    if not np.all(np.isfinite(rec.temperature_c)):
        # a rig without a thermocouple: a constant (the covariates then carry no information)
        rec.data["temperature_c"] = np.where(np.isfinite(rec.temperature_c), rec.temperature_c, 22.0)
    if bad.any():
        good = np.flatnonzero(~bad)
        rec.data["ref_displacement_m"] = np.interp(
            np.arange(ref.size), good, rec.data["ref_displacement_m"][good]
        )
