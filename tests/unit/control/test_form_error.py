"""Form error per revolution (ssgmt_rt/control/form_error.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ssgmt_rt.control.form_error import form_error, harmonic_amplitudes, per_revolution
from ssgmt_rt.control.profiles import HarmonicProfile

TWO_PI = 2.0 * math.pi


def record(revs_total=10.0, per_rev=40, start=0.3, jitter=0.0, seed=0):
    """Sample revolutions as a loop at 1 kHz sees a 25 rev/s spindle (optionally uneven)."""
    rng = np.random.default_rng(seed)
    n = int(revs_total * per_rev)
    rev = start + np.arange(n) / per_rev
    if jitter:
        rev = rev + rng.uniform(-jitter, jitter, n) / per_rev
    return rev


def test_a_perfect_cut_has_no_form_error():
    oval = HarmonicProfile.lobed(20e-6, 2)
    rev = record()
    ref = oval.at_revolutions(rev)
    fe = form_error(rev, ref, ref)
    assert fe["pv_um"] == 0.0 and fe["rms_um"] == 0.0
    assert fe["scored_revs"] == list(range(1, 10))  # the partial first and last drop out


def test_pv_rms_and_harmonics_of_a_known_error():
    oval = HarmonicProfile.lobed(20e-6, 2)
    rev = record(per_rev=64)
    ref = oval.at_revolutions(rev)
    # a 0.4 um 3rd-harmonic error and a 0.1 um 1st, plus a 2 um size offset
    err = 0.4e-6 * np.cos(3 * TWO_PI * rev + 0.2) + 0.1e-6 * np.sin(TWO_PI * rev) + 2e-6
    fe = form_error(rev, ref + err, ref, n_harmonics=5)
    assert fe["mean_um"] == pytest.approx(2.0, abs=1e-9)  # size, not form
    assert fe["rms_um"] == pytest.approx(math.sqrt(0.4**2 / 2 + 0.1**2 / 2), rel=1e-6)
    assert fe["harmonics_um"][:4] == pytest.approx([0.1, 0.0, 0.4, 0.0], abs=1e-9)
    dense = np.linspace(0, 1, 100001)
    true_pv = np.ptp(0.4 * np.cos(3 * TWO_PI * dense + 0.2) + 0.1 * np.sin(TWO_PI * dense))
    assert fe["pv_um"] == pytest.approx(true_pv, abs=0.01)
    for r in fe["per_revolution"]:
        assert r["n_samples"] == 64
        assert r["harmonics_um"][2] == pytest.approx(0.4, abs=1e-9)


def test_uneven_angles_still_give_the_harmonics():
    rev = record(per_rev=40, jitter=0.4)
    err = 0.3e-6 * np.cos(2 * TWO_PI * rev)
    per = per_revolution(rev, err, np.zeros_like(err), n_harmonics=4)
    assert all(r.harmonics_um[1] == pytest.approx(0.3, abs=1e-9) for r in per)
    assert all(r.harmonics_um[0] == pytest.approx(0.0, abs=1e-9) for r in per)


def test_each_revolution_is_scored_on_its_own():
    rev = record(revs_total=21.0, start=0.0)
    shrink = 1.0 / (1.0 + np.floor(rev))  # learning: error falls per revolution
    err = 1e-6 * shrink * np.cos(2 * TWO_PI * rev)
    per = {r.rev: r for r in per_revolution(rev, err, np.zeros_like(err))}
    assert per[2].pv_um == pytest.approx(2.0 / 3.0, rel=1e-3)
    assert per[20].pv_um == pytest.approx(2.0 / 21.0, rel=1e-3)
    assert per[20].pv_um <= 0.5 * per[2].pv_um


def test_chosen_revolutions_are_scored_and_the_worst_named():
    rev = record(revs_total=12.0, start=0.0)
    amp = np.where(np.floor(rev) < 4, 2e-6, 0.2e-6)  # the run-in is excluded by score_revs
    err = amp * np.cos(2 * TWO_PI * rev)
    fe = form_error(rev, err, np.zeros_like(err), score_revs=range(5, 11))
    assert fe["scored_revs"] == [5, 6, 7, 8, 9, 10]
    assert fe["pv_um"] == pytest.approx(0.4, rel=1e-3)
    assert fe["worst_rev_pv_um"] == pytest.approx(0.4, rel=1e-3)
    everything = form_error(rev, err, np.zeros_like(err))
    assert everything["pv_um"] == pytest.approx(4.0, rel=1e-3)
    json.dumps(fe)  # JSON-ready for `simulate --json`


def test_bad_records_are_named():
    rev = record(revs_total=3.0, start=0.0)
    with pytest.raises(ValueError, match="score_revs: revolution"):
        form_error(rev, rev * 0, rev * 0, score_revs=[7])
    with pytest.raises(ValueError, match=r"lengths differ \(120, 119, 120\)"):
        form_error(rev, rev[:-1] * 0, rev * 0)


def test_nan_samples_are_left_out_and_few_samples_do_not_make_a_revolution():
    rev = record(revs_total=4.0, start=0.0)
    err = 0.5e-6 * np.cos(2 * TWO_PI * rev)
    err[45] = math.nan
    fe = form_error(rev, err, np.zeros_like(err))
    assert math.isfinite(fe["pv_um"])
    sparse = np.array([0.0, 0.3, 0.6, 0.9])
    assert per_revolution(sparse, sparse * 0, sparse * 0) == []
    assert all(math.isnan(a) for a in harmonic_amplitudes([0.0, 1.0], [0.0, 0.0], 3))
