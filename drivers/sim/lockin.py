"""An MFLI-like lock-in amplifier emulator: oscillator, signal output, one demodulator.

:func:`demodulate_signal` is the pure block-wise reference demodulator; :class:`LockInEmulator` is
the instrument behind :class:`drivers.interface.LockIn` (noise, overload, the same filter per block,
the fused :meth:`LockInEmulator.demodulate_linear` hot path). Conventions and the filter's
discretisation: docs/SIM-RIG.md, "The lock-in".
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass, field, replace

import numpy as np

try:  # the C accelerator (setup.py; drivers/sim/_fast.c), else the Python below
    from drivers.sim import _fast
except ImportError:
    _fast = None

from drivers.interface import DemodSettings, LockIn
from ssgmt_rt.config import ConfigError, bounds, load_section, to_mapping

SQRT2 = math.sqrt(2.0)

#: MFLI signal-input ranges (peak volts); a requested range snaps to the next higher one.
INPUT_RANGES_V = (1e-3, 3e-3, 10e-3, 30e-3, 100e-3, 300e-3, 1.0, 3.0)
#: MFLI signal-output amplitude limit (peak volts, 10 V range).
MAX_EXCITATION_V = 10.0
#: MFLI oscillator frequency limit (without the 5 MHz option).
MAX_FREQUENCY_HZ = 500e3


def bandwidth_hz(time_constant_s: float, order: int) -> float:
    """The -3 dB bandwidth of an ``order``-th order cascade of first-order sections of time constant
    ``time_constant_s``: ``sqrt(2**(1/n) - 1) / (2 pi TC)`` (the MFLI formula)."""
    _check_filter(time_constant_s, order)
    return math.sqrt(2.0 ** (1.0 / order) - 1.0) / (2.0 * math.pi * time_constant_s)


def time_constant_for_bandwidth(f_hz: float, order: int) -> float:
    """The time constant that gives an ``order``-th order filter a -3 dB bandwidth of ``f_hz``."""
    if not (math.isfinite(f_hz) and f_hz > 0):
        raise ValueError(f"bandwidth f_hz must be finite and > 0, got {f_hz!r}")
    _check_filter(1.0, order)
    return math.sqrt(2.0 ** (1.0 / order) - 1.0) / (2.0 * math.pi * f_hz)


def _check_filter(time_constant_s: float, order: int) -> None:
    if isinstance(order, bool) or int(order) != order or not 1 <= order <= 8:
        raise ValueError(f"filter order must be an integer 1..8, got {order!r}")
    if not (math.isfinite(time_constant_s) and time_constant_s > 0):
        raise ValueError(f"time_constant_s must be finite and > 0, got {time_constant_s!r}")


def section_pole(sample_rate_hz: float, time_constant_s: float) -> float:
    """The pole ``p = exp(-dt/TC)`` of one exactly discretised first-order section."""
    if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0):
        raise ValueError(f"sample_rate_hz must be finite and > 0, got {sample_rate_hz!r}")
    return math.exp(-1.0 / (sample_rate_hz * time_constant_s))


def demod_sos(sample_rate_hz: float, time_constant_s: float, order: int) -> np.ndarray:
    """The demodulator filter as scipy second-order sections: one first-order section per row
    (``[1-p, 0, 0, 1, -p, 0]``), ``order`` rows."""
    _check_filter(time_constant_s, order)
    p = section_pole(sample_rate_hz, time_constant_s)
    return np.tile([1.0 - p, 0.0, 0.0, 1.0, -p, 0.0], (int(order), 1))


def demodulate_signal(v, phase_rad, sample_rate_hz: float, time_constant_s: float, order: int, zi=None):
    """Demodulate the sampled signal ``v`` (volts) against the reference phase ``phase_rad``.

    Returns ``(x_v, y_v, zf)``: per-sample X and Y (RMS volts) and the final filter state, a complex
    array of shape ``(order, 2)`` (scipy.signal.sosfilt's ``zi`` for :func:`demod_sos`). Pass ``zf``
    as ``zi`` of the next block to continue; ``zi=None`` starts from rest. Pure: no state is kept.
    """
    v = np.asarray(v, dtype=float)
    phase_rad = np.asarray(phase_rad, dtype=float)
    if v.ndim != 1 or v.shape != phase_rad.shape:
        raise ValueError(
            f"v and phase_rad must be 1-D of equal length, got shapes {v.shape} and {phase_rad.shape}"
        )
    sos = demod_sos(sample_rate_hz, time_constant_s, order)
    if zi is None:
        zi = np.zeros((int(order), 2), dtype=complex)
    else:
        zi = np.asarray(zi, dtype=complex)
        if zi.shape != (int(order), 2):
            raise ValueError(f"zi must have shape ({int(order)}, 2) for order {order}, got {zi.shape}")
    import scipy.signal  # here, not at module level: the rig's hot path never needs it

    z = SQRT2 * v * np.exp(-1j * phase_rad)
    out, zf = scipy.signal.sosfilt(sos, z, zi=zi)
    return out.real.copy(), out.imag.copy(), zf


class _CascadeFilter:
    """The demodulator's low-pass in block form, for the per-tick hot path.

    The state is the output of each of the ``order`` sections (one column per channel). For a block
    of ``m`` samples, one precomputed matrix maps ``[state; input]`` to ``[outputs; new state]``,
    so a block costs one small matmul instead of a Python-level filter call. Same discretisation as
    :func:`demod_sos`; equal to :func:`demodulate_signal` to rounding (checked in the tests).
    Blocks longer than ``CHUNK`` samples are processed in chunks.
    """

    CHUNK = 64

    def __init__(self, sample_rate_hz: float, time_constant_s: float, order: int, channels: int = 2):
        self.order = int(order)
        self.channels = channels
        self.state = np.zeros((self.order, channels))
        self._mats: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._out: dict[int, np.ndarray] = {}
        self.set_filter(sample_rate_hz, time_constant_s, order)

    def set_filter(self, sample_rate_hz: float, time_constant_s: float, order: int) -> None:
        """Change TC or order. Section outputs carry over on a TC change; on an order change every
        section starts at the last output (the steady state for the present output)."""
        _check_filter(time_constant_s, order)
        order = int(order)
        if order != self.order:
            last = self.state[-1].copy()
            self.state = np.tile(last, (order, 1))
            self.order = order
        self.pole = section_pole(sample_rate_hz, time_constant_s)
        self._mats.clear()

    def _matrices(self, m: int):
        got = self._mats.get(m)
        if got is None:
            n, p = self.order, self.pole
            g = 1.0 - p
            a = np.zeros((n, n))
            for j in range(n):
                for i in range(j + 1):
                    a[j, i] = p * g ** (j - i)
            b = g ** np.arange(1, n + 1)
            powers = [np.eye(n)]
            for _ in range(m):
                powers.append(a @ powers[-1])
            h = np.array([(powers[j] @ b)[-1] for j in range(m)])  # impulse response
            big = np.zeros((m + n, n + m))
            for k in range(m):
                big[k, :n] = powers[k + 1][-1]
                big[k, n : n + k + 1] = h[k::-1]
            big[m:, :n] = powers[m]
            for i in range(m):
                big[m:, n + i] = powers[m - 1 - i] @ b
            got = (big, np.empty((n + m, self.channels)), np.empty((m + n, self.channels)))
            self._mats[m] = got
        return got

    def run(self, u: np.ndarray) -> np.ndarray:
        """Filter ``u`` (shape ``(N, channels)``) and advance the state. Returns a buffer of shape
        ``(N, channels)`` that is reused by the next call with the same ``N``."""
        nsamp = u.shape[0]
        out = self._out.get(nsamp)
        if out is None:
            out = self._out[nsamp] = np.empty((nsamp, self.channels))
        n = self.order
        i = 0
        while i < nsamp:
            m = min(self.CHUNK, nsamp - i)
            big, inp, res = self._matrices(m)
            inp[:n] = self.state
            inp[n:] = u[i : i + m]
            np.matmul(big, inp, out=res)
            out[i : i + m] = res[:m]
            self.state[:] = res[m:]
            i += m
        return out

    def reset(self) -> None:
        self.state[:] = 0.0


class _NormalStream:
    """Standard normal draws from ``rng``, generated ``CHUNK`` at a time and handed out in order: the
    same numbers as drawing each block directly (numpy's Generator gives the same sequence however
    the draws are split), at a fraction of the per-call cost. Also an upper bound of ``|draw|`` over
    the chunk in hand, for the overload check of :meth:`LockInEmulator.demodulate_linear`."""

    CHUNK = (
        512  # small: a refill is one tick's cost (4096 made every 512th 5 kHz tick miss; docs/BENCHMARKS.md)
    )

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self._buf = np.empty(0)
        self._i = 0
        self._abs_max = 0.0

    def take(self, n: int) -> tuple[np.ndarray, float]:
        """The next ``n`` draws (a view, valid until the next call) and a bound of their ``|.|``."""
        i = self._i
        if i + n > len(self._buf):
            new = self.rng.standard_normal(max(self.CHUNK, n))
            self._buf = np.concatenate([self._buf[i:], new])
            self._abs_max = float(np.abs(self._buf).max())
            i = 0
        self._i = i + n
        return self._buf[i : i + n], self._abs_max


_DEFAULT_TC_S = time_constant_for_bandwidth(175.0, 8)  # ≈ 2.736e-4 s


@dataclass(frozen=True)
class LockInEmulatorParams:
    """The emulated MFLI (config section ``rig.lockin``). Units in the names; peak volts for the input
    range and the excitation (as on the MFLI), RMS for X/Y."""

    frequency_hz: float = field(default=950.0, metadata=bounds(gt=0, doc="oscillator (excitation) frequency"))
    time_constant_s: float = field(
        default=_DEFAULT_TC_S,
        metadata=bounds(gt=0, doc="filter time constant; the default gives f_-3dB = 175 Hz at order 8"),
    )
    order: int = field(default=8, metadata=bounds(ge=1, le=8, doc="filter order (6 dB/oct each)"))
    rate_hz: float = field(default=1000.0, metadata=bounds(gt=0, doc="demodulator output rate"))
    input_range_v: float = field(
        default=1.0,
        metadata=bounds(
            gt=0, le=INPUT_RANGES_V[-1], doc="signal-input range (peak); snaps up to an MFLI range"
        ),
    )
    excitation_v: float = field(
        default=0.1, metadata=bounds(ge=0, le=MAX_EXCITATION_V, doc="signal-output amplitude (peak)")
    )
    input_noise_v_per_rthz: float = field(
        default=9e-6, metadata=bounds(ge=0, doc="white noise density added at the signal input")
    )
    harmonic: int = field(default=1, metadata=bounds(ge=1, le=1023, doc="demodulate at n x oscillator"))
    phase_offset_rad: float = field(default=0.0, metadata=bounds(doc="reference phase shift"))

    def demod_settings(self) -> DemodSettings:
        return DemodSettings(
            frequency_hz=self.frequency_hz,
            time_constant_s=self.time_constant_s,
            order=self.order,
            rate_hz=self.rate_hz,
            input_range_v=self.input_range_v,
            excitation_v=self.excitation_v,
        )


def snap_input_range(range_v: float) -> float:
    """The MFLI input range the instrument applies for a requested one: the next higher available."""
    for r in INPUT_RANGES_V:
        if range_v <= r * (1 + 1e-9):
            return r
    raise ConfigError(
        "lockin.input_range_v", f"must be <= {INPUT_RANGES_V[-1]} V (largest MFLI range), got {range_v!r}"
    )


class LockInEmulator(LockIn):
    """The emulated MFLI. Drive it per tick with::

        phase = lockin.oscillator_phase(n)          # advances the oscillator by n waveform samples
        drive = lockin.excitation_v(phase)          # signal output, summed into the amplifier input
        v = ...sensing-coil waveform at those phases...
        x, y, r, theta, overload = lockin.demodulate(v, phase)

    ``sample_rate_hz`` is the rate of the waveform blocks (the plant's sub-step rate). The random
    generator is used only for the input noise.
    """

    def __init__(self, params: LockInEmulatorParams, sample_rate_hz: float, rng: np.random.Generator):
        self.params = load_section(LockInEmulatorParams, to_mapping(params), "rig.lockin")
        if not (
            isinstance(sample_rate_hz, (int, float)) and math.isfinite(sample_rate_hz) and sample_rate_hz > 0
        ):
            raise ValueError(
                f"lock-in waveform sample_rate_hz must be finite and > 0, got {sample_rate_hz!r}"
            )
        self.sample_rate_hz = float(sample_rate_hz)
        self.rng = rng
        self._normals = _NormalStream(rng)
        self._settings: DemodSettings | None = None
        self._filter: _CascadeFilter | None = None
        self._frame_rad: float | None = None  # None: filter state in the lab frame (see _to_lab)
        self._fused: dict = {}  # (key, n) -> (input buffer, {k_last: (matrix, result)})
        self._hot: tuple | None = None  # the block form in use (_enter_fused)
        self._bufs: dict[int, tuple[np.ndarray, ...]] = {}
        self._ramps: dict[int, np.ndarray] = {}
        self._phase_rad = 0.0
        self._n_since_rate = 0  # waveform samples since the output-rate grid was (re)started
        self._x_v = self._y_v = 0.0  # held demodulator output
        self._overload = False
        self.configure(self.params.demod_settings())

    # ----------------------------------------------------------------------------------- settings
    def configure(self, settings: DemodSettings) -> DemodSettings:
        """Validate and apply; returns what was applied (input range snapped up to an MFLI range).
        Invalid values raise ConfigError naming the field (``lockin.order`` ...); nothing changes then."""
        s = settings
        nyquist = self.sample_rate_hz / 2.0
        h = self.params.harmonic
        if isinstance(s.order, bool) or not isinstance(s.order, (int, np.integer)) or not 1 <= s.order <= 8:
            raise ConfigError("lockin.order", f"must be an integer 1..8, got {s.order!r}")
        if not (math.isfinite(s.time_constant_s) and s.time_constant_s > 0):
            raise ConfigError("lockin.time_constant_s", f"must be finite and > 0, got {s.time_constant_s!r}")
        if not (
            math.isfinite(s.frequency_hz)
            and 0 < s.frequency_hz <= MAX_FREQUENCY_HZ
            and h * s.frequency_hz < nyquist
        ):
            raise ConfigError(
                "lockin.frequency_hz",
                f"must be > 0, <= {MAX_FREQUENCY_HZ:g} Hz and (x harmonic {h}) below the "
                f"waveform Nyquist frequency {nyquist:g} Hz, got {s.frequency_hz!r}",
            )
        if not (math.isfinite(s.rate_hz) and 0 < s.rate_hz <= self.sample_rate_hz):
            raise ConfigError(
                "lockin.rate_hz",
                f"must be > 0 and <= the waveform sample rate {self.sample_rate_hz:g} Hz, got {s.rate_hz!r}",
            )
        if not (math.isfinite(s.input_range_v) and s.input_range_v > 0):
            raise ConfigError("lockin.input_range_v", f"must be finite and > 0, got {s.input_range_v!r}")
        if not (math.isfinite(s.excitation_v) and 0 <= s.excitation_v <= MAX_EXCITATION_V):
            raise ConfigError(
                "lockin.excitation_v", f"must be 0..{MAX_EXCITATION_V:g} V peak, got {s.excitation_v!r}"
            )
        applied = replace(s, order=int(s.order), input_range_v=snap_input_range(s.input_range_v))
        self._to_lab()
        self._fused.clear()
        if self._filter is None:
            self._filter = _CascadeFilter(self.sample_rate_hz, applied.time_constant_s, applied.order)
        elif (applied.time_constant_s, applied.order) != (
            self._settings.time_constant_s,
            self._settings.order,
        ):
            self._filter.set_filter(self.sample_rate_hz, applied.time_constant_s, applied.order)
        if self._settings is None or applied.rate_hz != self._settings.rate_hz:
            self._n_since_rate = 0
        self._settings = applied
        self._wdt = 2.0 * math.pi * applied.frequency_hz / self.sample_rate_hz
        self._out_per_sample = applied.rate_hz / self.sample_rate_hz
        self._noise_std_v = self.params.input_noise_v_per_rthz * math.sqrt(self.sample_rate_hz / 2.0)
        return applied

    def settings(self) -> DemodSettings:
        return self._settings

    def bandwidth_hz(self) -> float:
        """The -3 dB bandwidth of the filter in force."""
        return bandwidth_hz(self._settings.time_constant_s, self._settings.order)

    # --------------------------------------------------------------------------------- oscillator
    def next_phase_rad(self) -> float:
        """The oscillator phase (rad, in [0, 2 pi)) of the next waveform sample; does not advance."""
        return self._phase_rad

    def oscillator_phase(self, n: int) -> np.ndarray:
        """The oscillator phase (rad, wrapped to [0, 2 pi) at the block start) of the next ``n``
        waveform samples; advances the oscillator. Continuous across frequency changes. A new array."""
        ramp = self._ramps.get(n)
        if ramp is None:
            ramp = self._ramps[n] = np.arange(n, dtype=float)
        phase = ramp * self._wdt
        phase += self._phase_rad
        self._phase_rad = (self._phase_rad + n * self._wdt) % (2.0 * math.pi)
        return phase

    def excitation_v(self, phase: np.ndarray) -> np.ndarray:
        """The signal-output waveform at these oscillator phases: ``excitation_v * cos(phase)`` (peak
        volts). A new array."""
        out = np.cos(phase)
        out *= self._settings.excitation_v
        return out

    # ------------------------------------------------------------------------------ demodulator
    def _buffers(self, n: int):
        got = self._bufs.get(n)
        if got is None:
            got = self._bufs[n] = (np.empty(n), np.empty(n), np.empty(n), np.empty((n, 2)))
        return got

    def demodulate(self, v_block: np.ndarray, phase_block: np.ndarray):
        """Demodulate one block of the signal input at the given oscillator phases.

        Adds the input noise, flags overload if ``|v|`` exceeds the input range at any sample (the
        input then clips at the range, so R reads low), filters with state carried across blocks and
        returns the latest demodulator output sample ``(x_v, y_v, r_v, theta_rad, overload)``; between
        output samples (``rate_hz``) the output holds.
        """
        n = len(v_block)
        if n == 0:
            return (
                self._x_v,
                self._y_v,
                math.hypot(self._x_v, self._y_v),
                math.atan2(self._y_v, self._x_v),
                self._overload,
            )
        if len(phase_block) != n:
            raise ValueError(f"demodulate: v_block has {n} samples but phase_block {len(phase_block)}")
        vn = self._buffers(n)[0]
        if self._noise_std_v > 0:
            np.multiply(self._normals.take(n)[0], self._noise_std_v, out=vn)
            vn += v_block
        else:
            vn[:] = v_block
        return self._demodulate_input(vn, phase_block)

    def _demodulate_input(self, vn: np.ndarray, phase_block: np.ndarray):
        """:meth:`demodulate` of a block that already carries the input noise (``vn``, a buffer of
        :meth:`_buffers`, clipped in place)."""
        n = len(vn)
        _, ref, tmp, u = self._buffers(n)
        s = self._settings
        self._to_lab()
        rng_v = s.input_range_v
        hi, lo = vn.max(), vn.min()
        if not (math.isfinite(hi) and math.isfinite(lo)):
            raise ValueError("demodulate: the signal-input block contains NaN or inf")
        overload = hi > rng_v or lo < -rng_v
        if overload:
            np.clip(vn, -rng_v, rng_v, out=vn)
        h, off = self.params.harmonic, self.params.phase_offset_rad
        if h == 1 and off == 0.0:
            ref[:] = phase_block
        else:
            np.multiply(phase_block, h, out=ref)
            ref += off
        np.cos(ref, out=tmp)
        np.multiply(vn, tmp, out=u[:, 0])
        np.sin(ref, out=tmp)
        np.multiply(vn, tmp, out=u[:, 1])
        filtered = self._filter.run(u)  # low-passed v cos(ref), v sin(ref)
        k_last = self._output_index(n)
        if k_last is not None:
            self._x_v = SQRT2 * float(filtered[k_last, 0])
            self._y_v = -SQRT2 * float(filtered[k_last, 1])
        self._n_since_rate += n
        self._overload = bool(overload)
        x, y = self._x_v, self._y_v
        return x, y, math.hypot(x, y), math.atan2(y, x), self._overload

    def _output_index(self, n: int) -> int | None:
        """The sample of the next ``n``-sample block that the output reports, or None (hold).
        Demodulator output samples fall on sample k (counted since the rate grid started) when
        floor((k+1) * rate/fs) steps up; the last one inside the block is reported."""
        n0 = self._n_since_rate
        q = self._out_per_sample
        if _fast is not None:
            k = _fast.output_index(n0, n, q)
            return None if k < 0 else k
        m_end = math.floor((n0 + n) * q + 1e-9)
        if m_end > math.floor(n0 * q + 1e-9):
            k_last = math.ceil(m_end / q - 1e-9) - 1 - n0
            return min(max(k_last, 0), n - 1)
        return None

    # ----------------------------------------------------------------- linear blocks (hot path)
    def demodulate_linear(self, waveforms: np.ndarray, key, coef: np.ndarray, peak_bound_v: float):
        """:meth:`demodulate` of the block ``waveforms @ coef`` at the next ``n`` oscillator phases,
        advancing the oscillator as :meth:`oscillator_phase` does, without forming the block.

        For the simulated rig, whose sensing-coil block is linear in a few numbers per tick (the
        carrier phasor, the induced voltage of each sub-step): ``waveforms`` is a fixed ``(n, p)``
        matrix and ``key`` a hashable name for it (the same key must mean the same matrix);
        ``peak_bound_v`` an upper bound of ``max |waveforms @ coef|``. The input noise (the same
        draws :meth:`demodulate` would take), the mixer and the filter are folded into one matrix per
        (key, settings, output sample), so a block costs one small matrix-vector product; the
        filter state is then kept in a frame that rotates with the reference (``_to_lab`` turns
        it back). When the bound plus the noise could reach the input range, or is not finite, the
        block is formed and demodulated exactly as :meth:`demodulate` does (overload flag and
        clipping exact). Equal to ``demodulate(waveforms @ coef, oscillator_phase(n))`` to
        rounding (tests)."""
        n = waveforms.shape[0]
        xi, xi_max = self._normals.take(n) if self._noise_std_v > 0 else (None, 0.0)
        s = self._settings
        if not peak_bound_v + self._noise_std_v * xi_max < s.input_range_v * (1.0 - 1e-9):
            vn = self._buffers(n)[0]
            waveforms.dot(coef, out=vn)
            if xi is not None:
                vn += xi * self._noise_std_v
            return self._demodulate_input(vn, self.oscillator_phase(n))
        k_last = self._output_index(n)
        hot = self._hot
        if hot is None or hot[1] != n or hot[2] != k_last or (hot[0] is not key and hot[0] != key):
            hot = self._enter_fused(waveforms, key, k_last)
        h, off = self.params.harmonic, self.params.phase_offset_rad
        if _fast is not None:  # the same steps in C (the product summed in index order)
            g, w, res, o2 = hot[3:7]
            self._phase_rad, f_re, f_im = _fast.fused_block(
                g, w, res, coef, xi, o2, self._phase_rad, n, self._wdt, h, off, k_last is not None
            )
            self._frame_rad = h * self._phase_rad + off
            if k_last is not None:
                self._x_v = SQRT2 * f_re
                self._y_v = -SQRT2 * f_im
            self._n_since_rate += n
            self._overload = False
            x, y = self._x_v, self._y_v
            return x, y, math.hypot(x, y), math.atan2(y, x), False
        g, w, res, o2, w_coef, w_noise, w_state, res_state = hot[3:]
        w_coef[...] = coef  # w[o2:o2 + p] = coef (views made once)
        if xi is not None:
            w_noise[...] = xi  # w[o2 + p:] = xi
        g.dot(w, out=res)
        w_state[...] = res_state  # the filter state, in the rotating frame
        phase0 = self._phase_rad
        self._phase_rad = (phase0 + n * self._wdt) % (2.0 * math.pi)
        self._frame_rad = h * self._phase_rad + off
        if k_last is not None:
            f = complex(res.item(o2), res.item(o2 + 1)) * cmath.exp(1j * (h * phase0 + off))
            self._x_v = SQRT2 * f.real
            self._y_v = -SQRT2 * f.imag
        self._n_since_rate += n
        self._overload = False
        x, y = self._x_v, self._y_v
        return x, y, math.hypot(x, y), math.atan2(y, x), False

    def _enter_fused(self, waveforms: np.ndarray, key, k_last: int | None):
        """Make ``(key, n, k_last)`` the block form in use: its matrices (built once per settings),
        and the filter state in its input buffer, in the frame of the next block's reference. While
        a block form is in use its input buffer holds the filter state (``_to_lab`` puts it back)."""
        n, p = waveforms.shape
        o2 = 2 * self._filter.order
        state = self._filter.state
        if self._hot is not None:  # leave the form in use: state back, still rotated
            state.reshape(-1)[:] = self._hot[4][: self._hot[6]]
            self._hot = None
        if self._frame_rad is None:  # into the frame of the next block's reference
            self._frame_rad = self.params.harmonic * self._phase_rad + self.params.phase_offset_rad
            state.view(np.complex128)[:, 0] *= cmath.exp(-1j * self._frame_rad)
        form = self._fused.get((key, n))
        if form is None:
            w = np.empty(o2 + p + (n if self._noise_std_v > 0 else 0))
            form = self._fused[(key, n)] = (w, {})
        w, mats = form
        got = mats.get(k_last)
        if got is None:
            g = self._build_fused(waveforms, k_last)
            got = mats[k_last] = (g, np.empty(g.shape[0]))
        w[:o2] = state.reshape(-1)
        res = got[1]
        # (key, n, k_last, matrix, input, result, o2, then views of the input's coefficients,
        # noise draws and state and of the result's state)
        self._hot = (key, n, k_last, got[0], w, res, o2, w[o2 : o2 + p], w[o2 + p :], w[:o2], res[:o2])
        return self._hot

    def _build_fused(self, waveforms: np.ndarray, k_last: int | None):
        """The real matrix of one linear block in the rotating frame. Input ``[state (Re, Im per
        section), coef, noise draws]``; result ``[state', (Re, Im of the output sample k_last, in
        this block's frame)]``. With ``E_i = exp(j i dr)``
        (dr the reference step per sample) and ``P``/``Q``/``r_k``/``h_k`` the filter's block
        matrices: ``state' = exp(-j n dr) (P state + (Q E) v)``, ``out = r_k state + (h_k E) v``,
        ``v = waveforms @ coef + sigma xi``."""
        n, p = waveforms.shape
        o = self._filter.order
        big = self._filter._matrices(n)[0]
        dr = self.params.harmonic * self._wdt
        e = np.exp(1j * dr * np.arange(n))
        rot = cmath.exp(-1j * dr * n)
        rows = [(rot * big[n:, :o], rot * big[n:, o:] * e)]
        if k_last is not None:
            rows.append((big[k_last : k_last + 1, :o].astype(complex), big[k_last : k_last + 1, o:] * e))
        sig = self._noise_std_v
        blocks = []
        for a, qe in rows:  # complex state map a, complex input map qe
            m = a.shape[0]
            real = np.zeros((2 * m, 2 * o + p + (n if sig > 0 else 0)))
            real[0::2, 0 : 2 * o : 2], real[0::2, 1 : 2 * o : 2] = a.real, -a.imag
            real[1::2, 0 : 2 * o : 2], real[1::2, 1 : 2 * o : 2] = a.imag, a.real
            qw = qe @ waveforms
            real[0::2, 2 * o : 2 * o + p], real[1::2, 2 * o : 2 * o + p] = qw.real, qw.imag
            if sig > 0:
                real[0::2, 2 * o + p :], real[1::2, 2 * o + p :] = sig * qe.real, sig * qe.imag
            blocks.append(real)
        return np.ascontiguousarray(np.vstack(blocks))

    def _to_lab(self) -> None:
        """Bring the filter state back from :meth:`demodulate_linear`'s input buffer and rotating
        frame into the filter."""
        if self._hot is not None:
            self._filter.state.reshape(-1)[:] = self._hot[4][: self._hot[6]]
            self._hot = None
        if self._frame_rad is not None:
            self._filter.state.view(np.complex128)[:, 0] *= cmath.exp(1j * self._frame_rad)
            self._frame_rad = None

    def poll(self) -> tuple[float, float, bool]:
        """The latest demodulator sample ``(x_v, y_v, overload)``."""
        return self._x_v, self._y_v, self._overload

    def reset(self) -> None:
        """Back to rest: filter state, oscillator phase and output hold to zero; settings kept."""
        self._hot = None
        self._frame_rad = None
        self._filter.reset()
        self._phase_rad = 0.0
        self._n_since_rate = 0
        self._x_v = self._y_v = 0.0
        self._overload = False
