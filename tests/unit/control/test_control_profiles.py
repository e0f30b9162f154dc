"""Angle-indexed profiles (ssgmt_rt/control/profiles.py): periodicity, interpolation, bounds,
feasibility against a spindle speed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ssgmt_rt.control.profiles import (
    HarmonicProfile,
    ProfileError,
    SurfaceProfile,
    TableProfile,
    feasibility_cause,
)

TWO_PI = 2.0 * math.pi
DENSE = np.linspace(0.0, TWO_PI, 200001)


def dense_bounds(p, z=0.0):
    r, s = p.depth_m(DENSE, z), p.slope_m_per_rad(DENSE, z)
    return r.min(), r.max(), np.abs(s).max()


# --- harmonics ---------------------------------------------------------------------------------


def test_an_oval_is_two_lobes_of_its_peak_to_valley():
    oval = HarmonicProfile.lobed(20e-6, 2)
    th = np.array([0.0, math.pi / 2, math.pi, 3 * math.pi / 2])
    assert oval.depth_m(th) == pytest.approx([10e-6, -10e-6, 10e-6, -10e-6], abs=1e-15)
    assert oval.depth_bounds_m() == (-10e-6, 10e-6)
    assert oval.max_slope_m_per_rad() == pytest.approx(20e-6)  # n a = 2 x 10 um
    assert oval.depth_m(th + TWO_PI * 7) == pytest.approx(oval.depth_m(th), abs=1e-15)


def test_the_slope_is_the_derivative():
    cam = HarmonicProfile([(3, 5e-6, 0.3), (6, 1e-6, -1.0), (1, 0.5e-6, 2.0)], offset_m=2e-6)
    th = np.linspace(0.0, TWO_PI, 97)
    h = 1e-6
    numeric = (cam.depth_m(th + h) - cam.depth_m(th - h)) / (2 * h)
    assert cam.slope_m_per_rad(th) == pytest.approx(numeric, rel=1e-6, abs=1e-14)


def test_bounds_of_a_sum_of_harmonics_contain_the_truth_and_are_tight():
    cam = HarmonicProfile([(3, 5e-6, 0.3), (6, 1e-6, -1.0), (1, 0.5e-6, 2.0)], offset_m=2e-6)
    lo, hi, slope = dense_bounds(cam)
    blo, bhi = cam.depth_bounds_m()
    assert blo <= lo and bhi >= hi  # never inside the truth
    assert lo - blo < 1e-10 and bhi - hi < 1e-10  # and within 0.1 nm of it
    assert cam.max_slope_m_per_rad() >= slope
    assert cam.max_slope_m_per_rad() - slope < 1e-9
    assert blo > 2e-6 - 6.5e-6  # tighter than Σ|a_n|


@pytest.mark.parametrize(
    "terms, expect",
    [
        ([(0, 1e-6, 0.0)], "harmonics[0].order: must be an integer in [1, 1000], got 0"),
        ([(2.5, 1e-6, 0.0)], "harmonics[0].order: must be an integer in [1, 1000], got 2.5"),
        ([(2, 1e-6, 0.0), (3, math.nan, 0.0)], "harmonics[1].amplitude_m: must be a finite number"),
        ([(2, 1e-6)], "harmonics[0]: must be (order, amplitude_m, phase_rad)"),
        ([], "harmonics: must have at least one term"),
    ],
)
def test_bad_harmonics_name_the_argument(terms, expect):
    with pytest.raises(ProfileError) as err:
        HarmonicProfile(terms)
    assert str(err.value).startswith(expect)


# --- table -------------------------------------------------------------------------------------


def table(n=24):
    th = np.arange(n) * TWO_PI / n
    depth = 8e-6 * np.cos(2 * th) + 2e-6 * np.sin(3 * th + 0.4)
    return th, depth, TableProfile(th, depth)


def test_table_is_exact_at_the_nodes_and_periodic():
    th, depth, t = table()
    assert t.depth_m(th) == pytest.approx(depth, abs=1e-18)
    assert t.depth_m(th + TWO_PI) == pytest.approx(depth, abs=1e-18)
    assert t.depth_m(th - 3 * TWO_PI) == pytest.approx(depth, abs=1e-17)


def test_table_is_smooth_across_the_seam():
    _, _, t = table()
    eps = 1e-9
    for d in (0, 1, 2):  # value, slope and curvature continuous at 0 = 2π
        a = t._spl(TWO_PI - eps, d)
        b = t._spl(0.0 + eps, d)
        assert a == pytest.approx(b, rel=1e-5, abs=1e-12)
    assert t.slope_m_per_rad(np.array([-eps]))[0] == pytest.approx(
        t.slope_m_per_rad(np.array([eps]))[0], rel=1e-5
    )


def test_table_interpolates_a_smooth_profile_closely():
    th, _, t = table(64)
    truth = 8e-6 * np.cos(2 * DENSE) + 2e-6 * np.sin(3 * DENSE + 0.4)
    assert np.abs(t.depth_m(DENSE) - truth).max() < 2e-9  # 64 nodes: nanometres


def test_table_bounds_are_exact():
    _, _, t = table(12)
    lo, hi, slope = dense_bounds(t)
    blo, bhi = t.depth_bounds_m()
    assert blo == pytest.approx(lo, abs=1e-13) and bhi == pytest.approx(hi, abs=1e-13)
    assert t.max_slope_m_per_rad() == pytest.approx(slope, rel=1e-6)
    assert blo <= lo and bhi >= hi


@pytest.mark.parametrize(
    "angles, depths, expect",
    [
        ([0.0, 1.0], [0.0, 1e-6], "table: angles must be a list of at least 3"),
        ([0.0, 2.0, 1.0], [0.0] * 3, "table: angles must increase strictly within [0, 2π) rad"),
        ([0.0, 1.0, 7.0], [0.0] * 3, "table: angles must increase strictly within [0, 2π) rad"),
        ([0.0, 1.0, 2.0], [0.0, 1e-6], "table: 2 depths for 3 angles"),
        ([0.0, 1.0, 2.0], [0.0, math.inf, 0.0], "table: angles and depths must be finite"),
    ],
)
def test_bad_tables_name_the_argument(angles, depths, expect):
    with pytest.raises(ProfileError) as err:
        TableProfile(angles, depths)
    assert str(err.value).startswith(expect)


# --- surface r(θ, z) ---------------------------------------------------------------------------


def surface(feed=20e-6):
    th = np.arange(36) * TWO_PI / 36
    z = np.linspace(0.0, 2e-3, 11)
    grid = np.array([3e-6 * np.cos(4 * th) * math.cos(math.pi * zz / 2e-3) + 1e-6 * zz / 2e-3 for zz in z])
    return th, z, grid, SurfaceProfile(th, z, grid, feed_per_rev_m=feed)


def test_surface_is_exact_on_the_grid_and_linear_between_rows():
    th, z, grid, s = surface()
    for j in (0, 4, 10):
        assert s.depth_m(th, z[j]) == pytest.approx(grid[j], abs=1e-18)
    mid = 0.5 * (z[3] + z[4])
    assert s.depth_m(th, mid) == pytest.approx(0.5 * (grid[3] + grid[4]), abs=1e-18)
    assert s.depth_m(th + TWO_PI, z[2]) == pytest.approx(grid[2], abs=1e-17)


def test_surface_feed_gives_z_from_the_revolutions():
    th, z, grid, s = surface(feed=200e-6)  # one grid row every revolution
    assert s.z_m([0.0, 1.0, 2.5]) == pytest.approx([0.0, 200e-6, 500e-6])
    assert s.at_revolutions([3.0]) == pytest.approx([grid[3][0]], abs=1e-18)
    assert s.revolutions_span() == pytest.approx(10.0)


def test_surface_bounds_contain_every_point_and_are_tight():
    _, z, _, s = surface()
    zz = np.linspace(z[0], z[-1], 41)
    vals = np.array([s.depth_m(DENSE[::20], q) for q in zz])
    slopes = np.array([np.abs(s.slope_m_per_rad(DENSE[::20], q)).max() for q in zz])
    lo, hi = s.depth_bounds_m()
    assert lo <= vals.min() + 1e-20 and hi >= vals.max() - 1e-20  # up to rounding
    assert vals.min() - lo < 1e-9 and hi - vals.max() < 1e-9
    assert s.max_slope_m_per_rad() >= slopes.max() and s.max_slope_m_per_rad() - slopes.max() < 1e-8
    dz = np.diff(np.array([s.depth_m(DENSE[::20], q) for q in z]), axis=0) / np.diff(z)[:, None]
    assert s.max_slope_z() >= np.abs(dz).max()


def test_bad_surfaces_name_the_argument():
    th, z, grid, _ = surface()
    with pytest.raises(ProfileError, match="depths_m: must be 11 rows"):
        SurfaceProfile(th, z, grid[:5], 1e-5)
    with pytest.raises(ProfileError, match="feed_per_rev_m: must be >= 0"):
        SurfaceProfile(th, z, grid, -1e-5)
    with pytest.raises(ProfileError, match="z_grid_m: must be at least 2 finite positions"):
        SurfaceProfile(th, z[::-1], grid, 1e-5)


# --- feasibility against the spindle speed -----------------------------------------------------


def test_max_feasible_speed_is_where_the_slew_limit_is_met():
    oval = HarmonicProfile.lobed(20e-6, 2)
    f = oval.max_feasible_speed_hz(20000.0)
    assert f == pytest.approx(20000e-6 / (TWO_PI * 20e-6))  # 159 Hz
    assert oval.max_speed_m_per_s(f) * 1e6 == pytest.approx(20000.0)
    # the truth at that speed: the steepest point of the profile moves at exactly the limit
    assert np.abs(oval.slope_m_per_rad(DENSE)).max() * TWO_PI * f * 1e6 == pytest.approx(20000.0, rel=1e-6)


def test_a_profile_fine_at_300_rpm_is_refused_at_3000_with_the_feasible_speed():
    cam = HarmonicProfile.lobed(40e-6, 3)  # 3 x 20 um/rad: 60 um/rad
    limits = dict(stroke_min_um=0.0, stroke_max_um=90.0, slew_limit_um_per_s=5000.0, offset_um=45.0)
    assert feasibility_cause(cam, 5.0, **limits) is None
    cause = feasibility_cause(cam, 50.0, **limits)
    f = 5000e-6 / (TWO_PI * 60e-6)
    assert cause == (
        f"profile needs {TWO_PI * 60e-6 * 50.0 * 1e6:.4g} um/s at 3000 rpm, above the "
        f"slew limit 5000 um/s: feasible up to {f * 60:.0f} rpm ({f:.3g} Hz)"
    )
    assert feasibility_cause(cam, -50.0, **limits) == cause  # reverse: the same speed


def test_the_feed_counts_in_the_slew_of_a_surface():
    _, _, _, flat_feed = surface(feed=0.0)
    _, _, _, fed = surface(feed=1e-3)
    assert fed.max_feasible_speed_hz(1000.0) < flat_feed.max_feasible_speed_hz(1000.0)
    assert fed.max_speed_m_per_s(10.0) == pytest.approx(
        (TWO_PI * fed.max_slope_m_per_rad() + 1e-3 * fed.max_slope_z()) * 10.0
    )


def test_a_profile_outside_the_stroke_is_refused_at_any_speed():
    oval = HarmonicProfile.lobed(20e-6, 2)
    cause = feasibility_cause(
        oval, 1.0, stroke_min_um=0.0, stroke_max_um=90.0, slew_limit_um_per_s=20000.0, offset_um=5.0
    )
    assert cause == "profile depth -5 .. 15 um leaves the stroke [0, 90] um at any speed"


def test_a_flat_profile_is_feasible_at_any_speed_and_a_bad_limit_is_named():
    flat = HarmonicProfile([(2, 0.0, 0.0)])
    assert flat.max_feasible_speed_hz(100.0) == math.inf
    with pytest.raises(ProfileError, match="slew_limit_um_per_s must be > 0, got -1"):
        flat.max_feasible_speed_hz(-1.0)
