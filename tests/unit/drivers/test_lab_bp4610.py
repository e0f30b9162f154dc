"""BP4610 adapter: against pyvisa-sim (real pyvisa, simulated instrument) and a stateful Python fake."""

from __future__ import annotations

import sys

import pytest

from drivers.interface import RigError
from drivers.lab.bp4610 import SIM_YAML, Bp4610, Bp4610Config, CommandTable, DEFAULT_COMMANDS
from ssgmt_rt.config import ConfigError, load_section

from fakes.bp4610_fake import FakeBp4610

pytest.importorskip("pyvisa_sim")


def sim_config(**kw) -> Bp4610Config:
    return load_section(
        Bp4610Config,
        {"resource": "ASRL1::INSTR", "visa_library": f"{SIM_YAML}@sim", "timeout_s": 0.2, **kw},
        "rig.amplifier",
    )


def fake_amp(**kw):
    cfg = load_section(Bp4610Config, kw, "rig.amplifier")
    fake = FakeBp4610(cfg.command_table())
    return Bp4610(cfg, resource_factory=fake.factory), fake


# --- pyvisa-sim: the real pyvisa stack -----------------------------------------------------


def test_pyvisa_sim_configure_reads_back_and_switches_output():
    amp = Bp4610(sim_config())
    assert "BP4610" in amp.open()
    amp.configure(gain_a_per_v=0.5, current_limit_a=2.5, voltage_limit_v=48.0)
    assert amp.applied == {"mode": "CC", "gain_a_per_v": 0.5, "current_limit_a": 2.5, "voltage_limit_v": 48.0}
    assert amp._query(amp.table.current_limit_query) == "2.5"
    amp.set_output(True)
    assert amp.output_on() and amp._read_output()
    assert amp.faults() == []
    amp.set_output(False)
    assert not amp.output_on() and not amp._read_output()
    amp.close()
    amp.close()  # idempotent


def test_pyvisa_sim_rejected_value_is_an_error_and_output_goes_off():
    amp = Bp4610(sim_config(rated_current_a=20.0, current_limit_a=3.0))
    amp.open()
    amp.set_output(True)
    # the simulated instrument accepts at most 10.5 A: the queued error must surface
    with pytest.raises(RigError, match=r"configuration rejected.*Command error.*output switched off"):
        amp.configure(gain_a_per_v=1.0, current_limit_a=15.0, voltage_limit_v=60.0)
    assert not amp.output_on() and not amp._read_output()
    amp.close()


def test_pyvisa_sim_absent_resource():
    amp = Bp4610(sim_config(resource="ASRL9::INSTR"))
    # pyvisa-sim opens any serial name; nothing answers there, which must not pass as a BP4610
    with pytest.raises(RigError, match=r"ASRL9::INSTR: (cannot open|wrong identity)"):
        amp.open()


# --- the stateful fake ------------------------------------------------------------------------


def test_fault_latches_switches_off_and_blocks_output_until_cleared():
    amp, fake = fake_amp()
    amp.open()
    amp.configure(gain_a_per_v=1.0, current_limit_a=3.0, voltage_limit_v=60.0)
    amp.set_output(True)
    assert fake.output
    fake.inject_fault(2)
    faults = amp.faults()
    assert any("over-temperature" in f for f in faults)
    assert not fake.output and not amp.output_on()
    with pytest.raises(RigError, match="active faults.*over-temperature"):
        amp.set_output(True)
    assert amp.clear_faults() != []  # cause still present: the latch holds
    fake.clear_fault()
    assert amp.clear_faults() == []
    amp.set_output(True)
    assert fake.output
    amp.close()
    assert not fake.output and fake.closed


def test_mode_cannot_change_while_output_on_so_configure_switches_off_first():
    amp, fake = fake_amp()
    amp.open()
    amp.configure(gain_a_per_v=1.0, current_limit_a=3.0, voltage_limit_v=60.0)
    amp.set_output(True)
    fake.write(fake.t.mode_set.format("CV"))  # what a careless client would do
    assert fake.mode == "CC" and "Settings conflict" in fake.errors[-1]
    fake.errors.clear()
    amp.configure(gain_a_per_v=2.0, current_limit_a=3.0, voltage_limit_v=60.0)
    assert fake.mode == "CC" and fake.gain == 2.0 and not fake.output


def test_wrong_identity():
    amp, fake = fake_amp()
    fake.idn = "KEPCO,BOP 20-20M,1234,1.0"
    with pytest.raises(RigError, match="wrong identity.*KEPCO"):
        amp.open()
    assert fake.closed and not fake.output


def test_absent_device():
    amp, fake = fake_amp()
    fake.absent = True
    with pytest.raises(RigError, match="cannot open"):
        amp.open()


def test_timeout_makes_the_output_safe():
    amp, fake = fake_amp()
    amp.open()
    amp.configure(gain_a_per_v=1.0, current_limit_a=3.0, voltage_limit_v=60.0)
    amp.set_output(True)
    fake.timeout_queries = True
    with pytest.raises(RigError, match="timed out.*output switched off"):
        amp.faults()
    assert not fake.output
    assert fake.writes[-1] == fake.t.output_set.format("0")


def test_failed_write_switches_output_off():
    amp, fake = fake_amp()
    amp.open()
    amp.configure(gain_a_per_v=1.0, current_limit_a=3.0, voltage_limit_v=60.0)
    amp.set_output(True)
    fake.fail_next_writes = 1  # one write fails: the adapter's next act is output off
    with pytest.raises(RigError, match="write .* failed.*output switched off"):
        amp.set_output(True)
    assert not amp.output_on() and not fake.output
    assert fake.writes[-1] == fake.t.output_set.format("0")


def test_out_of_range_readback():
    amp, fake = fake_amp()
    amp.open()
    fake.gain_readback_scale = 1.1
    with pytest.raises(RigError, match=r"gain read back 1.1, asked 1.0"):
        amp.configure(gain_a_per_v=1.0, current_limit_a=3.0, voltage_limit_v=60.0)
    assert not fake.output


def test_limits_beyond_ratings_are_refused_before_anything_is_sent():
    with pytest.raises(ConfigError, match=r"rig.amplifier.current_limit_a: must be <= rated_current_a"):
        load_section(Bp4610Config, {"current_limit_a": 12.0}, "rig.amplifier")
    amp, fake = fake_amp()
    amp.open()
    with pytest.raises(RigError, match=r"voltage_limit_v must be in \(0, 60.0\]"):
        amp.configure(gain_a_per_v=1.0, current_limit_a=3.0, voltage_limit_v=80.0)


def test_command_table_errors_name_the_entry(tmp_path):
    text = DEFAULT_COMMANDS.read_text().replace('gain_set: ":SOURce:CURRent:EXTernal:GAIN {:g}"', "")
    bad = tmp_path / "cmds.yaml"
    bad.write_text(text)
    with pytest.raises(ConfigError, match=r"rig.amplifier.commands .*missing entries: gain_set"):
        CommandTable.load(bad)
    bad.write_text(DEFAULT_COMMANDS.read_text() + '\nextra_thing: "X"\n')
    with pytest.raises(ConfigError, match=r"extra_thing: unknown entry"):
        CommandTable.load(bad)


def test_shipped_table_says_it_must_be_checked():
    text = DEFAULT_COMMANDS.read_text()
    assert "BELIEVED CORRECT, MUST BE CHECKED AGAINST THE MAKER'S MANUAL" in text


def test_pyvisa_sim_answers_every_command_of_the_table():
    """The simulated instrument and the table must not drift apart."""
    import pyvisa

    t = CommandTable.load(DEFAULT_COMMANDS)
    rm = pyvisa.ResourceManager(f"{SIM_YAML}@sim")
    r = rm.open_resource("ASRL1::INSTR", read_termination="\n", write_termination="\n", timeout=200)
    for q in (
        t.identify,
        t.mode_query,
        t.gain_query,
        t.current_limit_query,
        t.voltage_limit_query,
        t.output_query,
        t.status_query,
    ):
        assert r.query(q) != "", q
    for cmd in (
        t.clear_status,
        t.mode_set.format(t.mode_values["current"]),
        t.gain_set.format(0.5),
        t.current_limit_set.format(2.0),
        t.voltage_limit_set.format(30.0),
        t.output_set.format(t.output_values["on"]),
    ):
        r.write(cmd)
        assert r.query(t.error_query).startswith(t.no_error_prefix), cmd
    rm.close()


def test_without_pyvisa_the_error_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyvisa", None)
    amp = Bp4610(sim_config())
    with pytest.raises(RigError, match=r"pip install 'ssgmt-rt\[lab\]'"):
        amp.open()


def test_pyvisa_sim_identity_is_the_idn_answer_as_fields():
    amp = Bp4610(sim_config())
    assert amp.device_identity() == {}  # nothing known before open
    amp.open()
    try:
        assert amp.device_identity() == {
            "idn": "NF Corporation,BP4610,SIM0001,1.00",
            "manufacturer": "NF Corporation",
            "model": "BP4610",
            "serial": "SIM0001",
            "firmware": "1.00",
        }
    finally:
        amp.close()
