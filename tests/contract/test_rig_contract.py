"""ONE contract suite for drivers.interface.Rig, run unchanged against every rig factory:

* ``sim``: the simulated rig (drivers.sim, config/sim.yaml);
* ``sim-process``: the same in a process of its own (drivers/sim/process.py, ``rig.process``);
* ``lab-udp``: the lab rig (drivers.lab) on fakes: a fake cRIO UDP server in another process whose
  physics is the simulated rig, the fake LabOne data server and pyvisa-sim for the BP4610;
* ``lab-fpga``: the lab rig on the nifpga transport with a fake nifpga session, same physics.

Every kind runs with a spindle (the simulated rig's ``rig.spindle`` at 1 500 rpm, read by the lab
rigs through the fakes' cRIO counter block), so the spindle fields are covered on each.

Each test states one behaviour of the interface's docstrings. A rig-specific detail never appears
here: if a test needs to know which rig it runs on, it belongs elsewhere.
"""

from __future__ import annotations

import math

import pytest
import yaml

from drivers.interface import Capabilities, Flag, Rig, RigError, Sample
from drivers.registry import rig_from_config
from ssgmt_rt.config import default_config_path, read_yaml

from fakes import lab_fakes_config, start_crio_server

PERIOD_S = 1e-3
SPINDLE_RPM = 1500.0
COUNTS_PER_REV = 16384


@pytest.fixture(scope="module")
def sim_config(tmp_path_factory):
    """config/sim.yaml with the spindle on."""
    cfg = read_yaml(default_config_path("sim.yaml"))
    cfg["rig"]["spindle"] = {
        **cfg["rig"]["spindle"],
        "enabled": True,
        "speed_rpm": SPINDLE_RPM,
        "counts_per_rev": COUNTS_PER_REV,
    }
    path = tmp_path_factory.mktemp("contract") / "sim-spindle.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


@pytest.fixture(scope="module")
def udp_port(sim_config):
    with start_crio_server(physics="sim", sim_config=sim_config) as port:
        yield port


def _lab_fpga(tmp_path, sim_config) -> Rig:
    pytest.importorskip("nifpga")
    from drivers.lab.common import INPUT_FIELDS, load_channels
    from fakes.crio_server import SimPhysics
    from fakes.nifpga_fake import FakeFpgaTarget, install, write_lvbitx

    bitfile = write_lvbitx(tmp_path / "ssgmt_io.lvbitx")
    cfg = lab_fakes_config(
        fpga_bitfile=bitfile, fpga_resource="RIO-CONTRACT", encoder_counts_per_rev=COUNTS_PER_REV
    )
    crio = cfg["crio"]
    inputs = load_channels(crio["inputs"], "rig.crio.inputs", tuple(INPUT_FIELDS), "register")
    outputs = load_channels(crio["outputs"], "rig.crio.outputs", ("drive",), "register")
    install(
        "RIO-CONTRACT",
        FakeFpgaTarget(SimPhysics(inputs, outputs, PERIOD_S, str(sim_config)), inputs, outputs, PERIOD_S),
    )
    return rig_from_config(cfg)


@pytest.fixture(params=["sim", "sim-process", "lab-udp", "lab-fpga"])
def make_rig(request, tmp_path, sim_config):
    """A factory of unopened rigs of one kind."""
    kind = request.param
    if kind == "sim":
        return lambda: rig_from_config(read_yaml(sim_config)["rig"])
    if kind == "sim-process":
        return lambda: rig_from_config(
            {**read_yaml(sim_config)["rig"], "process": {"enabled": True}}, realtime=True
        )
    if kind == "lab-udp":
        port = request.getfixturevalue("udp_port")
        return lambda: rig_from_config(lab_fakes_config(udp_port=port, encoder_counts_per_rev=COUNTS_PER_REV))
    return lambda: _lab_fpga(tmp_path, sim_config)


@pytest.fixture
def rig(make_rig):
    r = make_rig()
    r.open(PERIOD_S)
    yield r
    r.close()


def run(rig: Rig, current_a: float, ticks: int) -> Sample:
    s = None
    for _ in range(ticks):
        rig.write(current_a)
        s = rig.read()
    return s


def test_open_reports_capabilities(make_rig):
    r = make_rig()
    caps = r.open(PERIOD_S)
    try:
        assert isinstance(caps, Capabilities)
        assert caps.period_s == PERIOD_S
        assert caps.current_limit_a > 0 and caps.stroke_m > 0
        assert abs(caps.safe_current_a) <= caps.current_limit_a
        assert r.capabilities() == caps
    finally:
        r.close()


def test_open_reports_what_each_device_says_it_is(make_rig):
    """Capabilities.identity: {device: {model, serial, ...}}, read at open; plain data (it goes
    into the daemon's status and every run file's attributes as JSON)."""
    import json

    r = make_rig()
    caps = r.open(PERIOD_S)
    try:
        ident = caps.identity
        assert ident and all(isinstance(k, str) and isinstance(v, dict) and v for k, v in ident.items())
        for dev, fields in ident.items():
            assert fields.get("serial") or fields.get("signature") or fields.get("target"), (dev, fields)
        assert json.loads(json.dumps(ident)) == ident
        assert r.capabilities().identity == ident
    finally:
        r.close()


@pytest.mark.parametrize("bad", [-1e-3, math.nan, 0.0])
def test_open_refuses_an_impossible_period(make_rig, bad):
    with pytest.raises(ValueError, match="period_s"):
        make_rig().open(bad)


def test_read_before_open_is_an_error(make_rig):
    with pytest.raises(RigError):
        make_rig().read()


def test_output_stays_off_after_open(rig):
    s = rig.read()
    assert s.flags & Flag.AMP_DISABLED
    s = run(rig, 1.0, 20)  # commands do nothing while the output is off
    assert abs(s.current_a) < 1e-3


def test_each_read_is_one_period_later(rig):
    samples = [rig.read() for _ in range(5)]
    seqs = [s.seq for s in samples]
    assert seqs == list(range(seqs[0], seqs[0] + 5))
    dts = [b.t_s - a.t_s for a, b in zip(samples, samples[1:])]
    assert all(dt == pytest.approx(PERIOD_S, rel=1e-6) for dt in dts)


def test_the_current_follows_the_command_when_enabled(rig):
    rig.enable_output(True)
    s = run(rig, 1.0, 50)
    assert not s.flags & Flag.AMP_DISABLED
    assert s.current_a == pytest.approx(1.0, abs=0.02)
    s = run(rig, 0.5, 50)
    assert s.current_a == pytest.approx(0.5, abs=0.02)


def test_displacement_and_self_sensing_respond_to_the_current(rig):
    caps = rig.capabilities()
    rig.enable_output(True)
    lo = run(rig, 0.2, 100)
    hi = run(rig, 1.5, 100)
    assert math.isfinite(lo.lockin_r_v) and lo.lockin_r_v > 0
    assert abs(hi.lockin_r_v - lo.lockin_r_v) > 1e-3  # R carries the state
    if caps.has_reference_displacement:
        assert hi.ref_displacement_m - lo.ref_displacement_m > 10e-6


def test_fields_the_rig_claims_are_finite(rig):
    caps = rig.capabilities()
    rig.enable_output(True)
    s = run(rig, 0.5, 20)
    for claim, value in (
        (caps.has_force, s.force_n),
        (caps.has_temperature, s.temperature_c),
        (caps.has_reference_displacement, s.ref_displacement_m),
        (caps.has_lockin_phase, s.lockin_theta_rad),
        (True, s.lockin_r_v),
        (True, s.current_a),
    ):
        if claim:
            assert math.isfinite(value)


def test_non_finite_command_is_refused(rig):
    with pytest.raises(ValueError):
        rig.write(math.nan)
    with pytest.raises(ValueError):
        rig.write(math.inf)


def test_safe_goes_to_the_safe_current_and_never_raises(make_rig):
    r = make_rig()
    r.safe()  # before open: must not raise
    r.open(PERIOD_S)
    try:
        r.enable_output(True)
        run(r, 1.0, 30)
        r.safe()
        r.safe()
        s = r.read()
        for _ in range(30):
            s = r.read()
        assert s.current_a == pytest.approx(r.capabilities().safe_current_a, abs=0.02)
    finally:
        r.close()


def test_disable_output_drops_the_current(rig):
    rig.enable_output(True)
    run(rig, 1.0, 30)
    rig.enable_output(False)
    s = run(rig, 1.0, 30)
    assert abs(s.current_a) < 1e-3 and s.flags & Flag.AMP_DISABLED


def test_close_is_idempotent_and_final(make_rig):
    r = make_rig()
    r.open(PERIOD_S)
    r.enable_output(True)
    run(r, 1.0, 5)
    r.close()
    r.close()
    with pytest.raises(RigError):
        r.read()


def test_context_manager_closes(make_rig):
    r = make_rig()
    with r:
        r.open(PERIOD_S)
        r.read()
    with pytest.raises(RigError):
        r.read()


def test_status_is_a_mapping(rig):
    assert isinstance(rig.status(), dict)


# --- the spindle (Sample.spindle_*, Capabilities.has_spindle) ----------------------------------


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def test_spindle_fields_are_live_on_a_rig_with_a_spindle(rig):
    caps = rig.capabilities()
    samples = [rig.read() for _ in range(20)]
    assert caps.has_spindle  # every kind here is configured with one
    assert caps.spindle_counts_per_rev == COUNTS_PER_REV
    q = 2.0 * math.pi / caps.spindle_counts_per_rev
    for s in samples[1:]:
        assert 0.0 <= s.spindle_angle_rad < 2.0 * math.pi
        assert s.spindle_angle_rad / q == pytest.approx(round(s.spindle_angle_rad / q), abs=1e-6)
        assert s.spindle_latch_t_s <= s.t_s and s.t_s - s.spindle_latch_t_s < 0.1
        assert s.spindle_speed_hz == pytest.approx(SPINDLE_RPM / 60.0, rel=0.01)


def test_spindle_angle_advances_with_its_speed(rig):
    q = 2.0 * math.pi / rig.capabilities().spindle_counts_per_rev
    samples = [rig.read() for _ in range(30)]
    for a, b in zip(samples[1:], samples[2:]):
        step = _wrap(b.spindle_angle_rad - a.spindle_angle_rad)
        expect = 2.0 * math.pi * b.spindle_speed_hz * (b.spindle_latch_t_s - a.spindle_latch_t_s)
        assert abs(step - expect) <= 2 * q  # the speed is the count difference


def test_spindle_index_counts_each_revolution(rig):
    samples = [rig.read() for _ in range(130)]  # 3.25 revolutions at 1 500 rpm
    wraps = sum(b.spindle_angle_rad < a.spindle_angle_rad for a, b in zip(samples, samples[1:]))
    assert wraps == 3
    assert samples[-1].spindle_revs - samples[0].spindle_revs == wraps
    for a, b in zip(samples, samples[1:]):  # the index count changes where the angle wraps
        assert (b.spindle_revs != a.spindle_revs) == (b.spindle_angle_rad < a.spindle_angle_rad)
