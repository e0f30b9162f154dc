"""Small stand-ins for the loop, supervisor and daemon tests (and scripts that start the tests'
daemon): a first-order plant behind the Rig interface, and controllers with the composite
controller's small protocol. Mock-level physics: the real ones are drivers.sim.rig.SimRig and
ssgmt_rt.control.composite."""

from __future__ import annotations

import math

from drivers.interface import Capabilities, Flag, Rig, RigError, Sample

R0_V = 0.35  # lock-in R at zero displacement
SENS_V_PER_UM = 1.95e-3  # R falls by this much per µm
GAIN_UM_PER_A = 40.0  # static gain of the plant


class FirstOrderRig(Rig):
    """y' = (gain·i − y)/tau, exact discretisation per read(); R = R0 − sens·y."""

    def __init__(
        self,
        tau_s: float = 2e-3,
        gain_um_per_a: float = GAIN_UM_PER_A,
        safe_current_a: float = 0.0,
        current_limit_a: float = 3.0,
    ):
        self.tau_s = tau_s
        self.gain = gain_um_per_a
        self.safe_current_a = safe_current_a
        self.current_limit_a = current_limit_a
        self.period_s = 1e-3
        self.y_um = 0.0
        self.cmd_a = safe_current_a
        self.on = False
        self.t_s = 0.0
        self.seq = 0
        self.reads = 0
        self.writes: list[float] = []
        self.enables: list[bool] = []
        self.safe_calls = 0
        self.closed = False
        self.fail_reads = 0  # raise RigError on the next n reads
        self.extra_flags = Flag.NONE
        self.nan_r = False

    def open(self, period_s: float) -> Capabilities:
        self.period_s = period_s
        return self.capabilities()

    def capabilities(self) -> Capabilities:
        return Capabilities(
            name="first-order stand-in",
            period_s=self.period_s,
            simulated=True,
            has_reference_displacement=True,
            has_force=False,
            has_temperature=False,
            has_lockin_phase=False,
            current_limit_a=self.current_limit_a,
            stroke_m=100e-6,
            safe_current_a=self.safe_current_a,
        )

    def close(self) -> None:
        self.safe()
        self.on = False
        self.closed = True

    def read(self) -> Sample:
        self.reads += 1
        if self.fail_reads > 0:
            self.fail_reads -= 1
            raise RigError("stand-in: read timed out")
        i = self.cmd_a if self.on else 0.0
        a = math.exp(-self.period_s / self.tau_s)
        self.y_um = a * self.y_um + (1 - a) * self.gain * i
        self.t_s += self.period_s
        self.seq += 1
        flags = self.extra_flags | (Flag.NONE if self.on else Flag.AMP_DISABLED)
        r = math.nan if self.nan_r else R0_V - SENS_V_PER_UM * self.y_um
        return Sample(
            t_s=self.t_s,
            seq=self.seq,
            lockin_x_v=r,
            lockin_y_v=0.0,
            lockin_r_v=r,
            lockin_theta_rad=0.0,
            current_a=i,
            ref_displacement_m=self.y_um * 1e-6,
            flags=flags,
        )

    def write(self, current_a: float) -> None:
        self.writes.append(current_a)
        self.cmd_a = current_a

    def enable_output(self, on: bool) -> None:
        self.enables.append(on)
        self.on = on

    def safe(self) -> None:
        self.safe_calls += 1
        self.cmd_a = self.safe_current_a


class StandinController:
    """Feedforward by the inverse static gain plus an optional PI on the error (hybrid_feedback)."""

    MODES = ("open_loop", "feedforward", "hybrid", "hybrid_feedback")

    def __init__(self, period_s: float = 1e-3):
        self.period_s = period_s
        self.mode = "hybrid"
        self.traj = None
        self.t0 = None
        self.kp = 0.0
        self.ki_per_s = 0.0
        self.integ_a = 0.0
        self.last_sensed_um = math.nan
        self.last_desired_um = math.nan
        self.last_error_um = math.nan
        self.last_current_a = math.nan
        self.steps = 0
        self.raise_next = False
        self.output_override = None

    def sense_um(self, sample: Sample) -> float:
        return (R0_V - sample.lockin_r_v) / SENS_V_PER_UM

    def set_mode(self, name: str) -> None:
        if name not in self.MODES:
            raise ValueError(f"unknown mode {name!r}")
        self.mode = name

    def set_trajectory(self, traj, start_s=None) -> None:
        self.traj = traj
        self.t0 = start_s

    def set_params(self, **kw):
        for k, v in kw.items():
            if k not in ("kp", "ki_per_s"):
                raise KeyError(f"unknown parameter {k!r} (known: kp, ki_per_s)")
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"{k} must be a finite number, got {v!r}")
            setattr(self, k, float(v))
        return self.params()

    def params(self) -> dict:
        return {"kp": self.kp, "ki_per_s": self.ki_per_s}

    def weights(self) -> dict:
        return {"g": [1.0, 0.0], "c": [1.0 / GAIN_UM_PER_A, 0.0]}

    def reset_state(self) -> None:
        self.integ_a = 0.0

    def step(self, sample: Sample, t_s: float) -> float:
        self.steps += 1
        if self.raise_next:
            self.raise_next = False
            raise RuntimeError("stand-in controller blew up")
        if self.output_override is not None:
            return self.output_override
        y = self.sense_um(sample)
        if self.traj is not None and self.t0 is None:
            self.t0 = t_s
        d = self.traj.value_um(t_s - self.t0) if self.traj is not None else y
        e = d - y
        u = d / GAIN_UM_PER_A
        if self.mode == "hybrid_feedback":
            self.integ_a += self.ki_per_s * e * self.period_s / GAIN_UM_PER_A
            u += self.kp * e / GAIN_UM_PER_A + self.integ_a
        self.last_sensed_um, self.last_desired_um, self.last_error_um = y, d, e
        self.last_current_a = u
        return u


class SineTrajectory:
    """Minimal trajectory with the control core's protocol (value_um, duration_s)."""

    def __init__(self, amplitude_um=20.0, frequency_hz=3.0, offset_um=40.0, duration_s=2.0):
        self.a, self.f, self.o, self.duration_s = amplitude_um, frequency_hz, offset_um, duration_s

    def value_um(self, t_s: float) -> float:
        return self.o + self.a * math.sin(2 * math.pi * self.f * t_s)


class LaserPIController:
    """Test-only stand-in for the composite controller on the *simulated* rig, before calibrated
    models exist: a PI on the laser reference (the real controller never reads the laser; this
    one is for exercising the daemon, not for accuracy)."""

    MODES = ("open_loop", "feedforward", "hybrid", "hybrid_feedback")

    def __init__(self, period_s: float, bias_current_a: float = 1.2, ki_a_per_um_s: float = 0.8):
        self.period_s = period_s
        self.mode = "hybrid"
        self.traj = None
        self.t0 = None
        self.u = bias_current_a
        self.ki = ki_a_per_um_s
        self.last_sensed_um = math.nan
        self.last_desired_um = math.nan
        self.last_error_um = math.nan

    def sense_um(self, sample: Sample) -> float:
        return sample.ref_displacement_m * 1e6

    def set_mode(self, name):
        if name not in self.MODES:
            raise ValueError(f"unknown mode {name!r}")
        self.mode = name

    def set_trajectory(self, traj, start_s=None):
        self.traj, self.t0 = traj, start_s

    def set_params(self, **kw):
        for k, v in kw.items():
            if k != "ki_a_per_um_s":
                raise KeyError(f"unknown parameter {k!r} (known: ki_a_per_um_s)")
            self.ki = float(v)
        return self.params()

    def params(self):
        return {"ki_a_per_um_s": self.ki}

    def weights(self):
        return {"g": [self.ki], "c": [self.u]}

    def reset_state(self):
        pass

    def step(self, sample: Sample, t_s: float) -> float:
        y = self.sense_um(sample)
        if self.t0 is None:
            self.t0 = t_s
        d = self.traj.value_um(t_s - self.t0) if self.traj is not None else y
        e = d - y
        self.u = min(max(self.u + self.ki * e * self.period_s, 0.0), 2.5)
        self.last_sensed_um, self.last_desired_um, self.last_error_um = y, d, e
        return self.u


def laser_pi_factory(config, period_s, caps, base_dir):
    """daemon.controller_factory for the subprocess tests: "ssgmt_rt.testing.standins:laser_pi_factory"."""
    return LaserPIController(period_s)
