"""MFLI adapter against the fake LabOne data server (every node path and type checked against
shared/hardware/mfli-nodedoc.json)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from drivers.interface import RigError
from drivers.lab.mfli import MfliConfig, MfliLockIn
from ssgmt_rt.config import ConfigError, load_section

from fakes import labone
from fakes.labone import FakeDAQServer

HOST, PORT = "127.0.0.1", 18004


@pytest.fixture
def inst():
    labone.uninstall_all()
    yield labone.install(HOST, PORT, serial="dev4321")
    labone.uninstall_all()


def make(**kw) -> MfliLockIn:
    cfg = load_section(MfliConfig, {"host": HOST, "port": PORT, "device": "dev4321", **kw}, "rig.lockin")
    return MfliLockIn(cfg, daq_factory=FakeDAQServer, sleep=lambda s: None)


def test_configure_applies_and_reads_back_everything(inst):
    lock = make(auxout_theta={"channel": 1, "scale": 1.0})
    ident = lock.connect()
    assert ident["devtype"] == "MFLI" and ident["serial"] == "4321"
    want = lock.cfg.demod.settings()
    got = lock.configure(want)
    assert got.frequency_hz == 950.0 and got.order == 8
    assert got.input_range_v == 1.0
    assert got.time_constant_s == pytest.approx(want.time_constant_s, rel=0.01)
    n = inst.nodes
    assert n["oscs/0/freq"] == 950.0 and n["demods/0/enable"] == 1 and n["sigouts/0/on"] == 1
    assert n["sigouts/0/amplitudes/1"] == pytest.approx(3.3e-3) and n["sigouts/0/enables/1"] == 1
    assert n["auxouts/0/outputselect"] == 2 and n["auxouts/0/scale"] == 10.0  # R to the cRIO
    assert n["auxouts/1/outputselect"] == 3  # theta
    assert lock.settings() == got
    lock.close()
    assert inst.nodes["sigouts/0/on"] == 0  # excitation off on close


def test_input_range_rounds_up_and_is_reported(inst):
    lock = make(demod={"input_range_v": 0.2})
    got = lock.configure(lock.cfg.demod.settings())
    assert got.input_range_v == 0.3


def test_fake_rejects_paths_and_types_not_in_the_node_doc(inst):
    daq = FakeDAQServer(HOST, PORT, 6)
    daq.connectDevice("dev4321", "1GbE")
    with pytest.raises(RuntimeError, match="no such node"):
        daq.setDouble("/dev4321/demods/0/timeconstnat", 1e-3)
    with pytest.raises(RuntimeError, match="Integer \\(enumerated\\) node, got float"):
        daq.set([["/dev4321/demods/0/order", 8.0]])
    with pytest.raises(RuntimeError, match="not one of the options"):
        daq.setInt("/dev4321/demods/0/order", 9)
    with pytest.raises(RuntimeError, match="read-only"):
        daq.setDouble("/dev4321/clockbase", 1.0)
    with pytest.raises(RuntimeError, match="getDouble on .* which is String"):
        daq.getDouble("/dev4321/features/devtype")


def test_polled_path_and_recording(inst):
    lock = make()
    lock.configure(lock.cfg.demod.settings())
    x, y, over = lock.poll()
    assert np.hypot(x, y) == pytest.approx(0.35, rel=1e-6) and not over
    rec = lock.record(0.02)
    assert len(rec["t_s"]) == round(0.02 * 1674) and np.all(np.diff(rec["t_s"]) > 0)
    assert np.allclose(np.hypot(rec["x_v"], rec["y_v"]), 0.35)


def test_overload_is_reported(inst):
    lock = make(demod={"input_range_v": 0.1})
    lock.configure(lock.cfg.demod.settings())
    assert lock.poll()[2] is True


def test_frequency_sweep_finds_the_resonance(inst):
    lock = make()
    lock.configure(lock.cfg.demod.settings())
    sweep = lock.sweep(750.0, 1250.0, 21)
    assert sweep.peak_hz == 950.0
    assert sweep.r_v.max() == pytest.approx(0.35, rel=1e-6)
    assert inst.nodes["oscs/0/freq"] == 950.0  # restored


def test_device_absent():
    labone.uninstall_all()
    with pytest.raises(RigError, match=r"cannot reach the LabOne data server.*Connection refused"):
        make().connect()


def test_wrong_serial_is_not_found(inst):
    lock = make(device="dev9999")
    with pytest.raises(RigError, match=r"connectDevice\('dev9999'.*not found"):
        lock.connect()


def test_wrong_identity(inst):
    inst.nodes["features/devtype"] = "UHFLI"
    with pytest.raises(RigError, match=r"wrong identity: features/devtype is 'UHFLI', expected 'MFLI'"):
        make().connect()


def test_timeout(inst):
    lock = make()
    lock.connect()
    inst.timeout_nodes.add("demods/0/sample")
    lock.configure(lock.cfg.demod.settings())
    with pytest.raises(RigError, match=r"getSample\(demods/0/sample\) timed out"):
        lock.poll()


def test_out_of_range_readback(inst):
    inst.readback_override["demods/0/timeconstant"] = 0.1
    lock = make()
    with pytest.raises(RigError, match=r"demods/0/timeconstant: asked 0.000274, instrument applied 0.1"):
        lock.configure(lock.cfg.demod.settings())


def test_excitation_beyond_output_range(inst):
    lock = make(output_range_v=0.01, demod={"excitation_v": 0.05})
    with pytest.raises(RigError, match="sigouts/0/amplitudes/1|exceeds the applied output range"):
        lock.configure(lock.cfg.demod.settings())


def test_stale_data(inst):
    lock = make(max_stale_polls=2)
    lock.configure(lock.cfg.demod.settings())
    lock.poll()
    inst.freeze_samples = True
    lock.poll()
    lock.poll()
    with pytest.raises(RigError, match="stale data: demod timestamp stuck"):
        lock.poll()


def test_disabled_demodulator_times_out(inst):
    lock = make()
    lock.configure(lock.cfg.demod.settings())
    inst.nodes["demods/0/enable"] = 0
    with pytest.raises(RigError, match="timed out.*demods/0/enable is 0"):
        lock.poll()


def test_config_errors_name_the_key():
    with pytest.raises(ConfigError, match=r"rig.lockin.demod.order: must be <= 8"):
        load_section(MfliConfig, {"demod": {"order": 9}}, "rig.lockin")
    with pytest.raises(ConfigError, match=r"rig.lockin.device: must be the serial"):
        load_section(MfliConfig, {"device": "4321"}, "rig.lockin")


def test_without_zhinst_the_error_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "zhinst.core", None)
    monkeypatch.setitem(sys.modules, "zhinst", None)
    cfg = load_section(MfliConfig, {}, "rig.lockin")
    with pytest.raises(RigError, match=r"zhinst-core.*pip install 'ssgmt-rt\[lab\]'"):
        MfliLockIn(cfg).connect()


def test_identity_is_the_device_id_model_and_firmware(inst):
    lock = make()
    assert lock.device_identity() == {}
    lock.connect()
    ident = lock.device_identity()
    assert ident["serial"] == "4321" and ident["device"] == "dev4321" and ident["model"] == "MFLI"
    assert ident["manufacturer"] == "Zurich Instruments" and ident["firmware"] == 67629
    lock.close()
