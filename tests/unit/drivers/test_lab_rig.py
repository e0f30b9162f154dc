"""The lab rig composed on fakes: equivalence with the simulated rig, the loop closing through the
fakes, failures that must leave the amplifier off, and the configuration cross-checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.interface import Flag, RigError
from drivers.lab.rig import LabRig
from drivers.registry import rig_from_config
from ssgmt_rt.config import ConfigError, default_config_path, read_yaml

from fakes import LAB_FAKES_CONFIG, lab_fakes_config, start_crio_server
from fakes import labone
from fakes.bp4610_fake import FakeBp4610

SIM_CONFIG = default_config_path("sim.yaml")
FIELDS = ("lockin_r_v", "current_a", "ref_displacement_m", "force_n", "temperature_c", "lockin_theta_rad")


@pytest.fixture(scope="module")
def sim_port():
    with start_crio_server(physics="sim", sim_config=SIM_CONFIG) as port:
        yield port


def sine_current(n: int) -> np.ndarray:
    t = np.arange(n) * 1e-3
    return 1.0 + 0.6 * np.sin(2 * np.pi * 3.0 * t)


def test_lab_rig_on_fakes_reproduces_the_simulated_rig(sim_port):
    """Same commands, same samples (to float32 volts): the fakes carry the physics faithfully."""
    lab = rig_from_config(lab_fakes_config(udp_port=sim_port))
    sim = rig_from_config(read_yaml(SIM_CONFIG)["rig"])
    caps = lab.open(1e-3)
    sim.open(1e-3)
    # what each device said it is, read through the adapters: *IDN?, the MFLI's id, the target
    assert (
        caps.identity["amplifier"]["serial"] == "SIM0001" and caps.identity["amplifier"]["model"] == "BP4610"
    )
    assert caps.identity["lockin"]["model"] == "MFLI" and caps.identity["lockin"]["device"].startswith("dev")
    assert caps.identity["crio"]["target"] == f"127.0.0.1:{sim_port}" and caps.identity["crio"]["answered"]
    sim.read()  # the lab rig's open handshake is one target period
    try:
        a, b = lab.read(), sim.read()
        lab.enable_output(True)
        sim.enable_output(True)
        worst = {f: 0.0 for f in FIELDS}
        for u in sine_current(400):
            lab.write(float(u))
            sim.write(float(u))
            a, b = lab.read(), sim.read()
            assert a.seq == b.seq and a.t_s == pytest.approx(b.t_s)
            for f in FIELDS:
                x, y = getattr(a, f), getattr(b, f)
                worst[f] = max(worst[f], abs(x - y) / max(abs(y), 1e-12))
        assert max(worst.values()) < 1e-5, worst  # float32 in the frame: ~6e-8 relative
        # X/Y do not travel the analog path: the rig derives them from R and θ
        assert a.lockin_x_v == pytest.approx(b.lockin_x_v, rel=1e-4, abs=1e-7)
        assert a.lockin_y_v == pytest.approx(b.lockin_y_v, rel=1e-4, abs=1e-6)
        # sim-only flags (lock-in overload, amplifier at compliance) do not travel either: in the lab
        # they are not on the cRIO's inputs (see docs/LAB.md)
    finally:
        lab.close()
        sim.close()


def track(rig, n: int = 1500) -> tuple[float, np.ndarray]:
    """A plain PI loop on the laser displacement tracking 40 + 20 sin(2 pi 3 t) um (a stand-in for the
    project's controller: it shows the loop closing through the fakes, it is no accuracy claim)."""
    rig.open(1e-3)
    rig.enable_output(True)
    t = np.arange(n) * 1e-3
    d = 40e-6 + 20e-6 * np.sin(2 * np.pi * 3.0 * t)
    x = np.empty(n)
    integ, u = 0.0, 0.5
    s = rig.read()
    for k in range(n):
        e = d[k] - s.ref_displacement_m
        integ += e
        u = float(np.clip(0.4 + 1e4 * e + 1e4 * integ, -1.5, 2.5))  # hysteresis: it needs u < 0
        rig.write(u)
        s = rig.read()
        x[k] = s.ref_displacement_m
    rig.close()
    err = d[500:] - x[500:]
    return float(np.sqrt(np.mean(err**2))), x


def test_a_loop_closes_through_the_fakes_like_on_the_simulated_rig(sim_port):
    rms_lab, x_lab = track(rig_from_config(lab_fakes_config(udp_port=sim_port)))
    rms_sim, x_sim = track(rig_from_config(read_yaml(SIM_CONFIG)["rig"]))
    assert rms_lab < 1e-6, rms_lab  # it tracks (on the laser, not self-sensing)
    assert rms_lab == pytest.approx(rms_sim, rel=0.05)


def test_lost_target_raises_and_leaves_the_amplifier_off():
    with start_crio_server(LAB_FAKES_CONFIG, "--silent-after", "20") as port:
        cfg = lab_fakes_config(udp_port=port)
        cfg["crio"]["udp"]["timeout_s"] = 0.05
        rig = rig_from_config(cfg)
        rig.open(1e-3)
        rig.enable_output(True)
        assert rig.amplifier._read_output()
        with pytest.raises(RigError, match="consecutive frames lost"):
            for _ in range(100):
                rig.write(1.0)
                rig.read()
        assert not rig.amplifier.output_on() and not rig.amplifier._read_output()
        rig.close()


def _with_fake_amp(port) -> tuple[LabRig, FakeBp4610]:
    rig = rig_from_config(lab_fakes_config(udp_port=port))
    fake = FakeBp4610(rig.amplifier.table)
    rig.amplifier._factory = fake.factory
    return rig, fake


def test_amplifier_fault_is_found_by_check_and_blocks_enable(sim_port):
    rig, fake = _with_fake_amp(sim_port)
    rig.open(1e-3)
    rig.enable_output(True)
    rig.write(1.0)
    rig.read()
    fake.inject_fault(2)
    faults = rig.check()
    assert any("over-temperature" in f for f in faults) and not fake.output
    assert rig.read().flags & Flag.AMP_DISABLED
    with pytest.raises(RigError, match="active faults"):
        rig.enable_output(True)
    assert not fake.output
    rig.close()


def test_failure_while_opening_leaves_the_amplifier_off_and_closed(sim_port):
    rig, fake = _with_fake_amp(sim_port)
    labone.uninstall_all()
    labone.install("fake-mfli", 8004, devtype="UHFLI")
    try:
        with pytest.raises(RigError, match="wrong identity"):
            rig.open(1e-3)
    finally:
        labone.uninstall_all()
    assert not fake.output and fake.closed


def test_period_must_be_the_targets(sim_port):
    rig = rig_from_config(lab_fakes_config(udp_port=sim_port))
    with pytest.raises(ValueError, match=r"rig.crio.period_s = 0.001"):
        rig.open(2e-3)


def test_shipped_lab_config_is_valid():
    rig = rig_from_config(read_yaml(default_config_path("lab.yaml"))["rig"])
    assert isinstance(rig, LabRig)
    assert rig.config.crio.udp.watchdog_ms == 20 and rig.config.lockin.demod.frequency_hz == 950.0


def test_cross_checks_name_the_key():
    cfg = lab_fakes_config(udp_port=1)
    cfg["crio"]["outputs"]["drive"]["v_per_unit"] = 2.0
    with pytest.raises(
        ConfigError, match=r"rig.crio.outputs.drive.v_per_unit: must be 1 / amplifier.gain_a_per_v"
    ):
        rig_from_config(cfg)
    cfg = lab_fakes_config(udp_port=1)
    cfg["crio"]["inputs"]["lockin_r"]["v_per_unit"] = 1.0
    with pytest.raises(
        ConfigError, match=r"rig.crio.inputs.lockin_r: v_per_unit/offset_v must match lockin.auxout_r"
    ):
        rig_from_config(cfg)
    cfg = lab_fakes_config(udp_port=1)
    del cfg["crio"]["inputs"]["lockin_r"]
    with pytest.raises(ConfigError, match=r"rig.crio.inputs.lockin_r: is required"):
        rig_from_config(cfg)
    cfg = lab_fakes_config(udp_port=1)
    cfg["crio"]["inputs"]["laser"] = {"slot": 7}
    with pytest.raises(ConfigError, match=r"rig.crio.inputs.laser: unknown channel"):
        rig_from_config(cfg)
    cfg = lab_fakes_config(udp_port=1)
    cfg["amplifier"]["gain_a_per_v"] = "one"
    with pytest.raises(ConfigError, match=r"rig.amplifier.gain_a_per_v: must be a number"):
        rig_from_config(cfg)


def test_a_rig_without_the_mfli(sim_port):
    """``lockin: null``: R still arrives on the cRIO input; nothing talks to a lock-in."""
    cfg = lab_fakes_config(udp_port=sim_port)
    cfg["lockin"] = None
    rig = rig_from_config(cfg)
    assert rig.lockin is None
    caps = rig.open(1e-3)
    try:
        assert math.isnan(caps.lockin_frequency_hz)
        rig.enable_output(True)
        for _ in range(20):
            rig.write(1.0)
            s = rig.read()
        assert s.lockin_r_v > 0 and "lockin" not in rig.status()
    finally:
        rig.close()
