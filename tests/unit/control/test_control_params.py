"""The parameter file: round trip, corruption and version checks, merging temperatures."""

import dataclasses

import numpy as np
import pytest

from ssgmt_rt.control.params import ParamFileError, load_models, merge_models, save_models
from unit.control.test_control_composite import identify


@pytest.fixture(scope="module")
def models():
    return identify()


def test_round_trip_keeps_everything(models, tmp_path):
    path = save_models(models, tmp_path / "cal.npz")
    back = load_models(path)
    assert back.temperatures_c == models.temperatures_c
    assert np.array_equal(back.g_fir, models.g_fir)
    assert back.sensing_delay_ticks == models.sensing_delay_ticks
    assert back.levels[0].inverse == models.levels[0].inverse
    assert back.levels[0].forward == models.levels[0].forward
    assert np.array_equal(back.levels[0].sensor.centres, models.levels[0].sensor.centres)
    assert back.levels[0].sensor.sigma == models.levels[0].sensor.sigma
    assert back.provenance == models.provenance
    assert back.open_loop == models.open_loop
    # the write was atomic: no temporary file left beside it
    assert [p.name for p in tmp_path.iterdir()] == ["cal.npz"]


def test_corrupt_file_is_refused(models, tmp_path):
    path = save_models(models, tmp_path / "cal.npz")
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    bad = tmp_path / "flipped.npz"
    bad.write_bytes(bytes(raw))
    with pytest.raises(ParamFileError) as exc:
        load_models(bad)
    assert str(bad) in str(exc.value)
    assert "corrupt" in str(exc.value) or "checksum" in str(exc.value)
    trunc = tmp_path / "truncated.npz"
    trunc.write_bytes(bytes(raw[: len(raw) // 3]))
    with pytest.raises(ParamFileError, match="corrupt"):
        load_models(trunc)
    with pytest.raises(ParamFileError, match="cannot read"):
        load_models(tmp_path / "missing.npz")


def test_edited_entry_fails_the_checksum(models, tmp_path):
    path = save_models(models, tmp_path / "cal.npz")
    with np.load(path) as npz:
        arrays = {k: npz[k] for k in npz.files}
    arrays["g_fir"] = arrays["g_fir"] * 1.01  # a valid zip, an edited model
    edited = tmp_path / "edited.npz"
    with open(edited, "wb") as fh:
        np.savez(fh, **arrays)
    with pytest.raises(ParamFileError, match="checksum"):
        load_models(edited)


def test_not_a_parameter_file(tmp_path):
    other = tmp_path / "other.npz"
    with open(other, "wb") as fh:
        np.savez(fh, x=np.arange(3))
    with pytest.raises(ParamFileError, match="not a parameter file"):
        load_models(other)
    txt = tmp_path / "notes.npz"
    txt.write_text("hello")
    with pytest.raises(ParamFileError):
        load_models(txt)


def test_merge_adds_and_replaces_levels(models):
    lv = models.levels[0]
    hot = dataclasses.replace(
        models,
        levels=(dataclasses.replace(lv, temperature_c=40.0),),
        provenance={"rig": "stand-in", "run": 2},
    )
    merged = merge_models(models, hot)
    assert merged.temperatures_c == (25.0, 40.0)
    assert merged.provenance["history"][0]["rig"] == "stand-in"
    # a re-calibration near an existing temperature replaces it
    again = dataclasses.replace(models, levels=(dataclasses.replace(lv, temperature_c=25.8),))
    assert merge_models(merged, again).temperatures_c == (25.8, 40.0)
    with pytest.raises(ValueError, match="period"):
        merge_models(models, dataclasses.replace(hot, period_s=2e-3))
