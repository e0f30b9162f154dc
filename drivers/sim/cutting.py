"""A cutting process for the simulated rig: the radial (thrust) force of a turning cut along the
tool-servo axis, sub-step by sub-step (config ``cutting``; docs/SIM-RIG.md).

The force is the sum of a constant, a step and a depth-proportional cutting force, modulated by
spindle harmonics and a seeded random variation::

    F_qs(t, x) = force_n + step_n [t >= step_at_s]
                 + radial_ratio * k_s * feed * max(0, depth + (x - x_engage))      (k_s a_p f)
    F(t, x)    = max(0, F_qs * (1 + sum_k a_k cos(2 pi n_k f_spindle (t - t_engage) + phi_k) + xi(t)))

``k_s`` is the specific cutting force of the material (:data:`MATERIALS`), ``a_p`` the depth of
cut, ``f`` the feed per revolution; the main force ``k_s a_p f`` is tangential, and the component
along the tool axis is ``radial_ratio`` of it (0.3–0.5, a rule of thumb). The depth follows the
tool's own true position ``x`` from where it stood at engagement, so the force grows as the tool
pushes in. ``xi`` is first-order low-passed white noise of RMS ``noise_rel``.

Pure: no I/O, no clock; time and the tool position come in as arguments, randomness from the
configured seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ssgmt_rt.config import ConfigError, bounds

#: Specific cutting force k_s (N/mm²) by material: tool makers' turning data (Sandvik Coromant's
#: k_c1 tables, Kyocera's turning formulas): steels 1860–2400, cast iron ~910, brass ~690,
#: aluminium alloys ~700–1000; the presets take a mid value.
MATERIALS = {
    "none": 0.0,
    "aluminium": 800.0,
    "steel": 2100.0,
    "stainless": 2400.0,
    "cast_iron": 910.0,
    "brass": 690.0,
}


@dataclass(frozen=True)
class Harmonic:
    """One spindle harmonic of the force: ``order`` times per revolution, relative amplitude."""

    order: int = field(default=1, metadata=bounds(ge=1, le=200, doc="per spindle revolution"))
    amplitude_rel: float = field(
        default=0.1, metadata=bounds(ge=0, le=1, doc="amplitude relative to the quasi-static force")
    )
    phase_deg: float = field(default=0.0, metadata=bounds(ge=-360, le=360))


@dataclass(frozen=True)
class CuttingConfig:
    """The cutting process (config ``cutting`` in the rig section or in a scenario)."""

    engage_at_s: float = field(
        default=0.0, metadata=bounds(ge=0, le=3600, doc="time the tool enters the cut (no force before)")
    )
    force_n: float = field(
        default=0.0, metadata=bounds(ge=0, le=5000, doc="constant radial force from engagement")
    )
    step_n: float = field(default=0.0, metadata=bounds(ge=-5000, le=5000, doc="force step"))
    step_at_s: float = field(default=0.0, metadata=bounds(ge=0, le=3600))
    material: str = field(
        default="none", metadata=bounds(choices=tuple(MATERIALS), doc="preset specific cutting force")
    )
    specific_force_n_per_mm2: float = field(
        default=0.0, metadata=bounds(ge=0, le=10000, doc="k_s; 0 takes the material's")
    )
    depth_mm: float = field(
        default=0.0, metadata=bounds(ge=0, le=10, doc="depth of cut a_p at the engagement position")
    )
    feed_mm_per_rev: float = field(default=0.1, metadata=bounds(gt=0, le=2))
    radial_ratio: float = field(
        default=0.4, metadata=bounds(ge=0, le=2, doc="force along the tool axis / main cutting force")
    )
    spindle_hz: float = field(default=0.0, metadata=bounds(ge=0, le=1000, doc="revolutions per second"))
    harmonics: tuple[Harmonic, ...] = field(default=())
    noise_rel: float = field(
        default=0.0, metadata=bounds(ge=0, le=0.5, doc="RMS of the random relative variation")
    )
    noise_bandwidth_hz: float = field(default=200.0, metadata=bounds(gt=0, le=10000))
    seed: int = field(default=0, metadata=bounds(ge=0))

    def validate(self) -> None:
        if self.harmonics and self.spindle_hz == 0.0:
            raise ConfigError("spindle_hz", "must be > 0 when harmonics are given")
        if self.depth_mm > 0.0 and self.specific_force() == 0.0:
            raise ConfigError("material", "a depth of cut needs a material or specific_force_n_per_mm2 > 0")

    def specific_force(self) -> float:
        """k_s (N/mm²): the configured one, else the material's."""
        return self.specific_force_n_per_mm2 or MATERIALS[self.material]

    @property
    def active(self) -> bool:
        """Whether the process ever exerts a force."""
        return self.force_n > 0.0 or self.step_n != 0.0 or self.depth_mm > 0.0


class CuttingProcess:
    """The force of :class:`CuttingConfig` over time. ``forces_n(t0_s, dt_s, n, x_tool_m)``: the
    force of each of ``n`` sub-steps starting at ``t0_s`` (process time), with the tool at
    ``x_tool_m`` (its true position at the start of the block: the depth lags by at most a block,
    far faster than the process changes)."""

    def __init__(self, config: CuttingConfig):
        self.config = config
        cfg = config
        self._k_depth_n_per_m = cfg.radial_ratio * cfg.specific_force() * cfg.feed_mm_per_rev * 1e3
        self._depth_m = cfg.depth_mm * 1e-3
        self._rng = np.random.default_rng(cfg.seed)
        self._x_engage_m: float | None = None
        self._xi = 0.0
        self._xi_dt = None
        self._started = False
        self._harm = [
            (2.0 * math.pi * h.order * cfg.spindle_hz, h.amplitude_rel, math.radians(h.phase_deg))
            for h in cfg.harmonics
        ]

    @property
    def engaged(self) -> bool:
        return self._x_engage_m is not None

    def quasi_static_n(self, t_s: float, x_tool_m: float) -> float:
        """F_qs: the force without the spindle harmonics and the random variation."""
        cfg = self.config
        if t_s < cfg.engage_at_s:
            return 0.0
        if self._x_engage_m is None:
            self._x_engage_m = float(x_tool_m)
        f = cfg.force_n + (cfg.step_n if t_s >= cfg.step_at_s else 0.0)
        if self._depth_m > 0.0:
            depth = self._depth_m + (x_tool_m - self._x_engage_m)
            f += self._k_depth_n_per_m * (depth if depth > 0.0 else 0.0)
        return f

    def forces_n(self, t0_s: float, dt_s: float, n: int, x_tool_m: float) -> np.ndarray:
        cfg = self.config
        t = t0_s + dt_s * np.arange(n)
        if t[-1] < cfg.engage_at_s:
            return np.zeros(n)
        qs = np.array([self.quasi_static_n(float(tj), x_tool_m) for tj in t])
        mod = np.ones(n)
        if self._harm:
            tau = t - cfg.engage_at_s
            for w, amp, ph in self._harm:
                mod += amp * np.cos(w * tau + ph)
        if cfg.noise_rel > 0.0:
            mod += self._noise(n, dt_s, t >= cfg.engage_at_s)
        f = qs * mod
        np.maximum(f, 0.0, out=f)
        return f

    def _noise(self, n: int, dt_s: float, on: np.ndarray) -> np.ndarray:
        """First-order low-passed white noise of RMS noise_rel, exact per sub-step (an
        Ornstein–Uhlenbeck process), started stationary at engagement."""
        cfg = self.config
        if dt_s != self._xi_dt:
            self._rho = math.exp(-2.0 * math.pi * cfg.noise_bandwidth_hz * dt_s)
            self._kick = cfg.noise_rel * math.sqrt(1.0 - self._rho * self._rho)
            self._xi_dt = dt_s
        w = self._rng.standard_normal(n)
        out = np.zeros(n)
        xi, rho, kick = self._xi, self._rho, self._kick
        for j in range(n):
            if on[j]:
                xi = rho * xi + kick * w[j] if self._started else cfg.noise_rel * w[j]
                self._started = True
                out[j] = xi
        self._xi = xi
        return out
