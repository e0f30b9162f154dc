"""The spindle encoder on the cRIO: the host's decoding of the counter block (docs/CRIO-FRAMES.md,
"Encoder"), its configuration and the FPGA register check."""

from __future__ import annotations

import math

import pytest

from drivers.lab.common import EncoderConfig, EncoderDecoder
from drivers.registry import rig_from_config
from ssgmt_rt.config import ConfigError

from fakes import lab_fakes_config

TWO_PI = 2.0 * math.pi


def test_angle_revs_speed_and_latch_time_from_the_counter_block():
    dec = EncoderDecoder(EncoderConfig(counts_per_rev=1000))
    a = dec.decode(1250, 1000, 1, 200, 0.010)
    assert a[0] == pytest.approx(TWO_PI * 0.25) and a[1] == 1
    assert math.isnan(a[2])  # no speed from one reading
    assert a[3] == pytest.approx(0.0098)
    b = dec.decode(1275, 1000, 1, 200, 0.011)
    assert b[2] == pytest.approx(25.0)  # 25 counts per ms of 1000 per rev


def test_the_32_bit_counters_wrap_harmlessly():
    dec = EncoderDecoder(EncoderConfig(counts_per_rev=16384))
    top = (1 << 31) - 100  # just below the i32 maximum
    dec.decode(top, top - 16384 + 50, 7, 0, 1.000)
    angle, revs, speed, _ = dec.decode(-(1 << 31) + 309, top - 16384 + 50, 7, 0, 1.001)
    assert speed == pytest.approx(409 / 16384 / 1e-3)  # 409 counts across the wrap
    assert angle == pytest.approx(TWO_PI * ((16384 - 50 + 409) % 16384) / 16384)


def test_invert_flips_the_sense_of_rotation():
    dec = EncoderDecoder(EncoderConfig(counts_per_rev=1000, invert=True))
    dec.decode(0, 0, 0, 0, 0.0)
    angle, revs, speed, _ = dec.decode(-30, 0, -1, 0, 0.001)
    assert speed == pytest.approx(30.0) and revs == 1
    assert angle == pytest.approx(TWO_PI * 0.03)


def test_a_stale_reading_keeps_the_speed():
    dec = EncoderDecoder(EncoderConfig(counts_per_rev=1000))
    dec.decode(0, 0, 0, 0, 0.000)
    dec.decode(20, 0, 0, 0, 0.001)
    assert dec.decode(20, 0, 0, 0, 0.001)[2] == pytest.approx(20.0)  # same latch: no new speed


@pytest.mark.parametrize(
    "encoder, expect",
    [
        ({"counts_per_rev": 2}, "rig.crio.encoder.counts_per_rev: must be >= 4, got 2"),
        ({"count_per_rev": 2}, "rig.crio.encoder.count_per_rev: unknown key"),
        ({"invert": "yes"}, "rig.crio.encoder.invert: must be true or false"),
    ],
)
def test_bad_encoder_config_names_the_key(encoder, expect):
    cfg = lab_fakes_config(udp_port=5005)
    cfg["crio"]["encoder"] = encoder
    with pytest.raises(ConfigError) as err:
        rig_from_config(cfg)
    assert str(err.value).startswith(expect)


def test_no_spindle_unless_the_encoder_is_configured():
    cfg = lab_fakes_config(udp_port=5005)
    assert rig_from_config(cfg)._encoder is None
    cfg["crio"]["encoder"] = {"counts_per_rev": 4096}
    assert rig_from_config(cfg)._encoder.cpr == 4096


def test_fpga_encoder_registers_are_checked_against_the_bitfile(tmp_path):
    pytest.importorskip("nifpga")
    from fakes.nifpga_fake import DEFAULT_REGISTERS, ENCODER_REGISTERS, write_lvbitx

    bitfile = write_lvbitx(
        tmp_path / "no_encoder.lvbitx",
        registers=[r for r in DEFAULT_REGISTERS if r[0] not in ENCODER_REGISTERS],
    )
    cfg = lab_fakes_config(fpga_bitfile=bitfile, fpga_resource="RIO-NOENC", encoder_counts_per_rev=4096)
    rig = rig_from_config(cfg)
    with pytest.raises(
        ConfigError,
        match=r"rig.crio.encoder.count_register: register 'Encoder Count' "
        r"is not in",
    ):
        rig.aio.check_bitfile()
