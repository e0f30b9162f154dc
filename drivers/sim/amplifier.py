"""An NF BP4610-like power amplifier emulator in current mode (constant-current, CC).

The output current follows the commanded input through a current limit, a first-order bandwidth,
a slew limit and the voltage compliance across the coil; a command watchdog zeroes the target.
The model: docs/SIM-RIG.md, "The amplifier".
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

try:  # the C accelerator (setup.py; drivers/sim/_fast.c), else the Python below
    from drivers.sim import _fast
except ImportError:
    _fast = None

from drivers.interface import Flag, PowerAmplifier, RigError
from ssgmt_rt.config import ConfigError, bounds, load_section, to_mapping


@dataclass(frozen=True)
class AmplifierParams:
    """The emulated BP4610 (config section ``rig.amplifier``). Ratings as remembered from the
    maker's catalogue (±10 A, ±60 V, DC-150 kHz); the configured limits must not exceed them."""

    gain_a_per_v: float = field(default=1.0, metadata=bounds(gt=0, doc="transconductance (CC mode)"))
    current_limit_a: float = field(default=3.0, metadata=bounds(gt=0, doc="configured current limit"))
    rated_current_a: float = field(default=10.0, metadata=bounds(gt=0, doc="rated output current"))
    voltage_limit_v: float = field(default=60.0, metadata=bounds(gt=0, doc="configured voltage compliance"))
    rated_voltage_v: float = field(default=60.0, metadata=bounds(gt=0, doc="rated output voltage"))
    slew_a_per_s: float = field(default=2e4, metadata=bounds(gt=0, doc="current slew limit"))
    bandwidth_hz: float = field(
        default=150e3, metadata=bounds(gt=0, doc="first-order small-signal bandwidth")
    )
    watchdog_s: float = field(default=0.05, metadata=bounds(ge=0, doc="command watchdog; 0 disables"))

    def validate(self) -> None:
        if self.current_limit_a > self.rated_current_a:
            raise ConfigError(
                "current_limit_a",
                f"must be <= rated_current_a {self.rated_current_a:g} A, got {self.current_limit_a!r}",
            )
        if self.voltage_limit_v > self.rated_voltage_v:
            raise ConfigError(
                "voltage_limit_v",
                f"must be <= rated_voltage_v {self.rated_voltage_v:g} V, got {self.voltage_limit_v!r}",
            )


def _positive(name: str, value: float) -> float:
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not math.isfinite(value)
        or value <= 0
    ):
        raise ConfigError(f"amplifier.{name}", f"must be a finite number > 0, got {value!r}")
    return float(value)


class AmplifierEmulator(PowerAmplifier):
    """The emulated BP4610 in current mode. Per tick: :meth:`command` (input voltage, feeds the
    watchdog), then :meth:`step` over the plant's sub-steps with the coil's present R and L."""

    def __init__(self, params: AmplifierParams):
        self.params = load_section(AmplifierParams, to_mapping(params), "rig.amplifier")
        self._bufs: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._load_key = None
        self.configure(
            gain_a_per_v=self.params.gain_a_per_v,
            current_limit_a=self.params.current_limit_a,
            voltage_limit_v=self.params.voltage_limit_v,
        )
        self.reset()

    # ------------------------------------------------------------------------------ supervision
    def configure(self, *, gain_a_per_v: float, current_limit_a: float, voltage_limit_v: float) -> None:
        """Current mode with this gain and these (symmetric) limits. Limits above the ratings raise
        ConfigError naming the field (``amplifier.current_limit_a`` ...); nothing changes then."""
        gain = _positive("gain_a_per_v", gain_a_per_v)
        ilim = _positive("current_limit_a", current_limit_a)
        vlim = _positive("voltage_limit_v", voltage_limit_v)
        p = self.params
        if ilim > p.rated_current_a:
            raise ConfigError(
                "amplifier.current_limit_a", f"{ilim:g} A is above the rated {p.rated_current_a:g} A"
            )
        if vlim > p.rated_voltage_v:
            raise ConfigError(
                "amplifier.voltage_limit_v", f"{vlim:g} V is above the rated {p.rated_voltage_v:g} V"
            )
        self.gain_a_per_v, self.current_limit_a, self.voltage_limit_v = gain, ilim, vlim

    def set_output(self, on: bool) -> None:
        """Output stage on/off. Switching on with an active fault raises RigError (clear it first)."""
        if on and self._faults:
            raise RigError(
                f"amplifier: cannot switch the output on with active faults: {'; '.join(self._faults)}"
            )
        self._on = bool(on)

    def output_on(self) -> bool:
        return self._on

    def faults(self) -> list[str]:
        return list(self._faults)

    def inject_fault(self, reason: str) -> None:
        """Simulate a protection trip (over-temperature, ...): the output switches off and AMP_FAULT
        is flagged until :meth:`clear_faults` (the output then stays off until switched on)."""
        self._faults.append(str(reason))
        self._on = False

    def clear_faults(self) -> None:
        self._faults.clear()

    def close(self) -> None:
        self._on = False

    def reset(self) -> None:
        """Power-on state: output off, no current, input 0 V, watchdog not armed, no faults."""
        self._on = False
        self._faults: list[str] = []
        self._v_in = 0.0
        self._last_cmd_t: float | None = None
        self._i_a = 0.0
        self._v_out = 0.0

    # ---------------------------------------------------------------------------------- signals
    @property
    def current_a(self) -> float:
        """The output current at the end of the last step."""
        return self._i_a

    @property
    def input_v(self) -> float:
        return self._v_in

    def command(self, v_in: float, t_s: float) -> None:
        """Set the input voltage at time ``t_s`` (the watchdog counts from here)."""
        if not math.isfinite(v_in):
            raise ValueError(f"amplifier command: input voltage must be finite, got {v_in!r}")
        if not math.isfinite(t_s):
            raise ValueError(f"amplifier command: time must be finite, got {t_s!r}")
        self._v_in = float(v_in)
        self._last_cmd_t = float(t_s)

    def step(self, t_s: float, dt_s: float, n: int, r_ohm: float, l_h: float, v_extra=None):
        """Advance ``n`` sub-steps of ``dt_s`` from time ``t_s`` into a load of ``r_ohm``, ``l_h``.

        Returns ``(i_a, v_out_v, flags)``: the output current and voltage at the end of each sub-step
        and the Flags seen during the block. The two arrays are buffers owned by the emulator and
        reused by the next call with the same ``n``: copy them to keep them.
        """
        i_list, v_list, _, flags = self._advance(t_s, dt_s, n, r_ohm, l_h, v_extra, True)
        bufs = self._bufs.get(n)
        if bufs is None:
            bufs = self._bufs[n] = (np.empty(n), np.empty(n))
        i_out, v_out = bufs
        i_out[:] = i_list
        v_out[:] = v_list
        return i_out, v_out, flags

    def step_values(
        self,
        t_s: float,
        dt_s: float,
        n: int,
        r_ohm: float,
        l_h: float,
        v_extra=None,
        ramp: tuple | None = None,
    ):
        """:meth:`step` for the simulated rig's hot path: ``(i_a, v_end_v, flags)``, the output
        current of each sub-step and the output voltage at the end of the block. ``i_a``: with the
        C accelerator the emulator's buffer for this ``n`` (reused by the next call: copy it to keep
        it), else a new list of floats; :attr:`current_a` is its last value, a float. ``v_extra``: None, or ``n`` values (a list or an array); or ``ramp = (fractions,
        dv)``, the same as ``v_extra = [f * dv for f in fractions]`` (a ramp of the input)."""
        i_list, _, v_end, flags = self._advance(t_s, dt_s, n, r_ohm, l_h, v_extra, False, ramp)
        return i_list, v_end, flags

    def _advance(self, t_s, dt_s, n, r_ohm, l_h, v_extra, all_v: bool, ramp=None):
        """The block: ``(i_list, v_list or None unless all_v, v_end, flags)``.
        Kept as one function: the Python reference of the C block's per-sub-step rule, in the same order."""
        key = (dt_s, r_ohm, l_h)
        if key != self._load_key:
            self._load_constants(dt_s, r_ohm, l_h)
        if v_extra is not None and len(v_extra) != n:
            raise ValueError(f"amplifier step: v_extra has {len(v_extra)} samples, expected n={n}")
        if ramp is not None and (v_extra is not None or len(ramp[0]) != n):
            raise ValueError(f"amplifier step: ramp needs n={n} fractions and no v_extra")
        if self._faults or not self._on:
            self._i_a = self._v_out = 0.0
            flags = Flag.AMP_DISABLED | (Flag.AMP_FAULT if self._faults else Flag.NONE)
            return [0.0] * n, [0.0] * n, 0.0, flags

        # exact response of the R-L load to a constant voltage v over dt: i' = a i + g v
        a, g, alpha, max_di = self._a, self._g, self._alpha, self._max_di
        ilim, vlim, gain = self.current_limit_a, self.voltage_limit_v, self.gain_a_per_v
        if _fast is not None:  # the loop below in C (its values: the fast path's too)
            bufs = self._bufs.get(n)
            if bufs is None:
                bufs = self._bufs[n] = (np.empty(n), np.empty(n))
            i_out, v_out = bufs
            if ramp is not None:
                extra, mode, dv = ramp[0], 1, float(ramp[1])
            elif v_extra is not None:
                extra, mode, dv = v_extra, 2, 0.0
            else:
                extra, mode, dv = None, 0, 0.0
            if extra is not None and not (type(extra) is np.ndarray and extra.dtype == np.float64):
                extra = np.asarray(extra, dtype=float)
            i, v, bits = _fast.amp_block(
                i_out,
                v_out if all_v else None,
                extra,
                mode,
                dv,
                a,
                g,
                alpha,
                max_di,
                ilim,
                vlim,
                gain,
                self._v_in,
                self.params.watchdog_s,
                self._last_cmd_t,
                t_s,
                dt_s,
                self._i_a,
                self._v_out,
            )
            self._i_a, self._v_out = i, v
            flags = Flag.NONE
            if bits:
                if bits & 1:
                    flags |= Flag.AMP_CURRENT_LIMIT
                if bits & 2:
                    flags |= Flag.AMP_VOLTAGE_LIMIT
                if bits & 4:
                    flags |= Flag.WATCHDOG_TRIPPED
            return i_out, v_out if all_v else None, v, flags
        gv = g * vlim
        v_in = self._v_in
        if ramp is not None:
            fractions, dv = ramp
            if isinstance(fractions, np.ndarray):
                fractions = fractions.tolist()
            targets = [gain * (v_in + f * dv) for f in fractions]
        elif v_extra is None:
            targets = [gain * v_in] * n
        else:
            extra = v_extra.tolist() if isinstance(v_extra, np.ndarray) else v_extra
            targets = [gain * (v_in + e) for e in extra]
        wd = self.params.watchdog_s
        last = self._last_cmd_t
        tripped_any = False
        i = self._i_a
        # the watchdog time t_s + k dt - last grows with k: if the last sub-step is inside, all are
        if wd > 0 and last is not None and t_s + (n - 1) * dt_s - last > wd:
            for k in range(n):
                if t_s + k * dt_s - last > wd:
                    targets[k] = 0.0
                    tripped_any = True
        elif alpha == 1.0:
            # Nothing binds and the output is the target itself when: no target beyond the current
            # limit; the targets and the present current of one sign within a factor 2 of each
            # other, so that i + (target - i) is the target exactly (Sterbenz); their spread within
            # the slew limit; and v = (target - a i_prev) / g = (target - i_prev) / g + r_eff i_prev
            # bounded inside the compliance with a margin far above rounding. The loop below
            # would then give exactly these values.
            t_hi, t_lo = max(targets), min(targets)
            hi = t_hi if t_hi > i else i
            lo = t_lo if t_lo < i else i
            if (
                -ilim <= t_lo
                and t_hi <= ilim
                and hi - lo <= max_di
                and (hi == lo or (lo > 0.0 and hi <= 2.0 * lo) or (hi < 0.0 and lo >= 2.0 * hi))
                and (hi - lo) / g + self._r_eff * (hi if hi > -lo else -lo) < vlim * (1.0 - 1e-9)
                and gv > 1e-6 * (hi if hi > -lo else -lo)
            ):
                t_end = targets[-1]
                v_end = (t_end - a * (targets[-2] if n > 1 else i)) / g
                v_list = [(t - a * tp) / g for t, tp in zip(targets, [i, *targets])] if all_v else None
                self._i_a, self._v_out = t_end, v_end
                return targets, v_list, v_end, Flag.NONE
        hit_i = hit_v = False
        i_list = [0.0] * n
        v_list = [0.0] * n
        for k, target in enumerate(targets):
            if target > ilim:
                target, hit_i = ilim, True
            elif target < -ilim:
                target, hit_i = -ilim, True
            di = target - i if alpha == 1.0 else (target - i) * alpha
            if di > max_di:
                di = max_di
            elif di < -max_di:
                di = -max_di
            want = i + di
            free = a * i
            if want > free + gv:
                want, v, hit_v = free + gv, vlim, True
            elif want < free - gv:
                want, v, hit_v = free - gv, -vlim, True
            else:
                v = (want - free) / g
            i = want
            i_list[k] = i
            v_list[k] = v
        self._i_a, self._v_out = i, v
        flags = Flag.NONE
        if hit_i:
            flags |= Flag.AMP_CURRENT_LIMIT
        if hit_v:
            flags |= Flag.AMP_VOLTAGE_LIMIT
        if tripped_any:
            flags |= Flag.WATCHDOG_TRIPPED
        return i_list, v_list, v, flags

    def _load_constants(self, dt_s: float, r_ohm: float, l_h: float) -> None:
        """Validate a sub-step and load, and cache what :meth:`step_values` needs for them."""
        if not (dt_s > 0 and math.isfinite(dt_s)):
            raise ValueError(f"amplifier step: dt_s must be finite and > 0, got {dt_s!r}")
        if not (r_ohm >= 0 and l_h >= 0 and math.isfinite(r_ohm) and math.isfinite(l_h)) or r_ohm + l_h == 0:
            raise ValueError(
                f"amplifier step: load needs r_ohm >= 0, l_h >= 0, not both 0; "
                f"got r_ohm={r_ohm!r}, l_h={l_h!r}"
            )
        if l_h > 0:
            a = math.exp(-r_ohm * dt_s / l_h)
            g = (1.0 - a) / r_ohm if r_ohm > 0 else dt_s / l_h
        else:
            a, g = 0.0, 1.0 / r_ohm
        self._a, self._g = a, g
        self._r_eff = (1.0 - a) / g  # v = (i - i_prev) / g + r_eff i_prev
        self._alpha = -math.expm1(-2.0 * math.pi * self.params.bandwidth_hz * dt_s)
        self._max_di = self.params.slew_a_per_s * dt_s
        self._load_key = (dt_s, r_ohm, l_h)
