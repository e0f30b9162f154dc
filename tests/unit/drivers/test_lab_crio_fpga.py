"""cRIO nifpga transport against the fake nifpga session (bitfile parsed by the real nifpga.Bitfile)."""

from __future__ import annotations

import math
import sys
import time

import pytest

nifpga = pytest.importorskip("nifpga")

from drivers.interface import Flag, RigError
from drivers.lab.common import INPUT_FIELDS, load_channels
from drivers.lab.crio_fpga import CrioFpga, CrioFpgaConfig
from ssgmt_rt.config import ConfigError, load_section

from fakes import lab_fakes_config
from fakes.crio_server import LinearPhysics
from fakes.nifpga_fake import (
    DEFAULT_FIFOS,
    DEFAULT_REGISTERS,
    FakeFpgaTarget,
    install,
    write_lvbitx,
)


@pytest.fixture
def bitfile(tmp_path):
    return write_lvbitx(tmp_path / "ssgmt_io.lvbitx")


def make(bitfile, mode="registers", resource="RIO-FAKE", **kw):
    crio = lab_fakes_config(fpga_bitfile=bitfile, fpga_mode=mode, fpga_resource=resource)["crio"]
    inputs = load_channels(crio["inputs"], "rig.crio.inputs", tuple(INPUT_FIELDS), "register")
    outputs = load_channels(crio["outputs"], "rig.crio.outputs", ("drive",), "register")
    cfg = load_section(CrioFpgaConfig, {**crio["fpga"], **kw}, "rig.crio.fpga")
    target = install(resource, FakeFpgaTarget(LinearPhysics(inputs, outputs, 1e-3), inputs, outputs))
    return CrioFpga(inputs, outputs, cfg), target


def test_bitfile_written_by_the_fake_parses_with_the_real_nifpga(bitfile):
    bf = nifpga.Bitfile(str(bitfile))
    assert set(bf.registers) == {n for n, _, _ in DEFAULT_REGISTERS}
    assert bf.registers["Sample Count"].is_indicator and not bf.registers["AO0 (V)"].is_indicator
    assert set(bf.fifos) == {n for n, _ in DEFAULT_FIFOS}


@pytest.mark.parametrize("mode", ["registers", "fifo"])
def test_exchange(bitfile, mode):
    io, target = make(bitfile, mode)
    io.open()
    io.set_enabled(True)
    for _ in range(20):
        io.send({"drive": 1.0})
        values, flags, seq, t_s = io.receive()
    assert flags == Flag.NONE
    assert values["current"] == pytest.approx(1.0 - math.exp(-20 / 2), rel=1e-5)
    assert seq == 21 and t_s == pytest.approx(21e-3)  # open wrote the safe outputs: one period
    _, _, seq2, _ = io.receive()  # heartbeat without a send: a fresh sample
    assert seq2 == 22
    io.close()
    assert target.values["Output Enable"] is False and target.values["AO0 (V)"] == 0.0


def test_names_are_checked_against_the_bitfile(tmp_path):
    regs = [r for r in DEFAULT_REGISTERS if r[0] != "AI4 (V)"]
    bf = write_lvbitx(tmp_path / "other.lvbitx", registers=regs)
    io, _ = make(bf)
    with pytest.raises(
        ConfigError, match=r"rig.crio.inputs.current.register: register 'AI4 \(V\)' is not in"
    ):
        io.open()
    regs = [(n, t, (not ind) if n == "Host Heartbeat" else ind) for n, t, ind in DEFAULT_REGISTERS]
    bf = write_lvbitx(tmp_path / "dir.lvbitx", registers=regs)
    io, _ = make(bf)
    with pytest.raises(ConfigError, match=r"heartbeat_control: register 'Host Heartbeat' must be a control"):
        io.open()
    bf = write_lvbitx(tmp_path / "nofifo.lvbitx", fifos=[("AI FIFO", "SGL")])
    io, _ = make(bf, "fifo")
    with pytest.raises(ConfigError, match=r"ao_fifo: DMA FIFO 'AO FIFO' is not in"):
        io.open()
    io, _ = make(tmp_path / "missing.lvbitx")
    with pytest.raises(ConfigError, match=r"bitfile: no such file"):
        io.open()


def test_target_absent(bitfile):
    io, _ = make(bitfile, resource="RIO-FAKE")
    io.cfg = load_section(CrioFpgaConfig, {**io.cfg.__dict__, "resource": "RIO9"}, "rig.crio.fpga")
    with pytest.raises(RigError, match=r"cannot open an FPGA session.*ResourceNotFound"):
        io.open()


def test_stale_data(bitfile):
    io, target = make(bitfile, max_stale=2)
    io.open()
    target.freeze_after = 3
    with pytest.raises(RigError, match=r"stale data: 'Sample Count' stayed at 3 for 3 reads"):
        for _ in range(10):
            io.send({"drive": 0.0})
            io.receive()


def test_lost_samples_in_fifo_mode(bitfile):
    io, target = make(bitfile, "fifo", max_lost=1)
    io.open()
    target.drop_fifo_every = 3
    flags = []
    for _ in range(4):
        io.send({"drive": 0.0})
        flags.append(io.receive()[1])
    assert flags.count(Flag.STALE | Flag.IO_ERROR) == 1 and io.counters["lost"] == 1
    assert flags.count(Flag.NONE) == 3 and io.counters["overruns"] == 0
    target.drop_fifo_every = 1
    with pytest.raises(RigError, match="2 consecutive samples lost"):
        for _ in range(3):
            io.send({"drive": 0.0})
            io.receive()


def test_out_of_range_readback(bitfile):
    io, target = make(bitfile)
    io.open()
    target.overrange_slot = 2
    io.send({"drive": 0.0})
    values, flags, _, _ = io.receive()
    assert math.isnan(values["force"]) and flags & Flag.IO_ERROR


def test_watchdog(bitfile):
    io, target = make(bitfile, watchdog_ms=50)
    io.open()
    io.set_enabled(True)
    for _ in range(20):
        io.send({"drive": 1.0})
        io.receive()
    time.sleep(0.2)
    for _ in range(20):
        io.send({"drive": 1.0})
        values, flags, _, _ = io.receive()
    assert flags & Flag.WATCHDOG_TRIPPED and values["current"] < 1e-3
    io.set_enabled(False)
    io.set_enabled(True)
    for _ in range(20):
        io.send({"drive": 1.0})
        values, flags, _, _ = io.receive()
    assert not flags & Flag.WATCHDOG_TRIPPED and values["current"] > 0.99


def test_without_nifpga_the_error_says_what_to_install(bitfile, monkeypatch):
    io, _ = make(bitfile)
    monkeypatch.setitem(sys.modules, "nifpga", None)
    with pytest.raises(RigError, match=r"nifpga.*pip install 'ssgmt-rt\[lab\]'"):
        io.open()


def test_identity_is_the_resource_and_the_bitfiles_signature(bitfile):
    io, _ = make(bitfile)
    io.open()
    try:
        assert io.device_identity() == {
            "transport": "fpga",
            "resource": "RIO-FAKE",
            "bitfile": "ssgmt_io.lvbitx",
            "signature": nifpga.Bitfile(str(bitfile)).signature,
        }
        assert io.device_identity()["signature"]
    finally:
        io.close()
