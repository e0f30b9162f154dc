"""The optimiser wrapper: reproducible fronts, feasible and mutually non-dominated results, a weighted
sum that beats the reference, the dominance check, and the hand-written archive merge."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from ssgmt_rt.design.assumptions import PARAMETER_NAMES, TABLE1_SELECTED_MM, DesignConfig, Objectives
from ssgmt_rt.design.model import DesignParams, evaluate
from ssgmt_rt.design.optimize import (
    DesignObjectives,
    add_designs,
    improve_on,
    merge_non_dominated,
    pareto_front,
    weighted_swarm,
)

SMALL = dict(population=24, generations=12)


@pytest.fixture(scope="module")
def obj():
    return DesignObjectives(DesignConfig())


@pytest.fixture(scope="module")
def front(obj):
    return pareto_front(obj, seed=3, **SMALL)


def test_same_seed_same_front_and_another_seed_another(obj, front):
    again = pareto_front(obj, seed=3, **SMALL)
    np.testing.assert_array_equal(front.x_m, again.x_m)
    np.testing.assert_array_equal(front.objectives, again.objectives)
    other = pareto_front(obj, seed=4, **SMALL)
    assert front.x_m.shape != other.x_m.shape or not np.array_equal(front.x_m, other.x_m)


def test_front_is_feasible_non_dominated_and_within_bounds(obj, front):
    assert len(front) > 10
    ev = evaluate(DesignParams.from_vector(front.x_m), obj.config)
    assert np.all(ev.feasible)
    f = front.normalised
    for i in range(len(f)):
        dominated = np.all(f <= f[i], axis=1) & np.any(f < f[i], axis=1)
        assert not dominated.any()
    assert np.all(front.x_m >= obj.lower) and np.all(front.x_m <= obj.upper)
    # objectives in their units agree with the model
    np.testing.assert_allclose(front.objectives[:, 0], ev.objectives["h_rod_am"], rtol=1e-12)


def test_progress_is_reported(obj):
    lines = []
    pareto_front(obj, population=12, generations=10, seed=1, progress=lines.append)
    assert lines[0].startswith("1/10") and lines[-1].startswith("10/10") and "feasible" in lines[-1]


def test_weighted_sum_is_zero_at_the_reference_and_the_swarm_beats_it(obj):
    x_ref = np.array([[TABLE1_SELECTED_MM[n] * 1e-3 for n in PARAMETER_NAMES]])
    f, _ = obj.normalised(x_ref)
    assert obj.weighted(f)[0] == pytest.approx(0.0, abs=1e-12)
    res = weighted_swarm(obj, swarm=16, iterations=40, seed=2)
    assert res.feasible and res.weighted_sum < -0.1
    assert bool(evaluate(DesignParams.from_vector(res.x_m), obj.config).feasible)
    again = weighted_swarm(obj, swarm=16, iterations=40, seed=2)
    np.testing.assert_array_equal(res.x_m, again.x_m)


@pytest.mark.parametrize("sense", ["maximize", "minimize"])
def test_every_normalised_objective_is_zero_at_the_reference(sense):
    o = DesignObjectives(DesignConfig(objectives=Objectives(sensing_turns=sense)))
    f, _ = o.normalised(np.array([[TABLE1_SELECTED_MM[n] * 1e-3 for n in PARAMETER_NAMES]]))
    np.testing.assert_allclose(f, 0.0, atol=1e-12)
    # physical() undoes the normalisation
    ev = evaluate(DesignParams.from_mm(TABLE1_SELECTED_MM))
    np.testing.assert_allclose(o.physical(f)[0], [float(v) for v in ev.objectives.values()], rtol=1e-12)
    # another design scores its relative change: + where worse, - where better
    other = dict(TABLE1_SELECTED_MM, l_cs=22.0, t_y=2.5)
    g, _ = o.normalised(np.array([[other[n] * 1e-3 for n in PARAMETER_NAMES]]))
    ev2 = evaluate(DesignParams.from_mm(other))
    assert g[0, 5] == pytest.approx(float(ev2.objectives["m_kg"] / ev.objectives["m_kg"]) - 1) and g[0, 5] > 0
    n_cs_change = float(ev2.objectives["n_cs"] / ev.objectives["n_cs"]) - 1  # +10 %
    assert g[0, 1] == pytest.approx(-n_cs_change if sense == "maximize" else n_cs_change)


def test_sense_of_sensing_turns_moves_l_cs_to_the_other_bound():
    i = PARAMETER_NAMES.index("l_cs")
    hi = weighted_swarm(DesignObjectives(DesignConfig()), swarm=16, iterations=40, seed=2)
    lo = weighted_swarm(
        DesignObjectives(DesignConfig(objectives=Objectives(sensing_turns="minimize"))),
        swarm=16,
        iterations=40,
        seed=2,
    )
    assert hi.x_m[i] == pytest.approx(25e-3, abs=0.2e-3)
    assert lo.x_m[i] == pytest.approx(18e-3, abs=0.2e-3)


def test_dominance_check_finds_a_better_design_for_a_poor_one_and_none_for_an_optimum(obj):
    # a heavy, lossy design well inside the box is dominated
    poor = dict(TABLE1_SELECTED_MM, r_ca2=14.0, t_y=2.9)
    res = improve_on(obj, poor, swarm=16, iterations=40, seed=1)
    assert res.feasible and res.worst_gain > 1e-3
    f_poor, _ = obj.normalised(np.array([[poor[n] * 1e-3 for n in PARAMETER_NAMES]]))
    f_new, _ = obj.normalised(res.x_m[None, :])
    assert np.all(f_new[0] < f_poor[0])
    # the weighted-sum optimum is Pareto-optimal: nothing improves all six objectives on it
    best = weighted_swarm(obj, swarm=16, iterations=60, seed=2)
    best_mm = {n: v * 1e3 for n, v in zip(PARAMETER_NAMES, best.x_m)}
    assert improve_on(obj, best_mm, swarm=16, iterations=40, seed=1).worst_gain < 1e-3


def test_add_designs_merges_only_feasible_non_dominated_points(obj, front):
    best = weighted_swarm(obj, swarm=16, iterations=40, seed=2)
    infeasible = np.array([[R * 1e-3 for R in (5, 11, 105, 0.45, 20, 2)]])  # below 100 kA/m
    merged = add_designs(obj, front, np.vstack([best.x_m, infeasible[0]]))
    assert any(np.array_equal(row, best.x_m) for row in merged.x_m)
    assert not any(np.array_equal(row, infeasible[0]) for row in merged.x_m)


def _brute_non_dominated(f):
    keep = []
    for i in range(len(f)):
        dominated = np.any(np.all(f <= f[i], axis=1) & np.any(f < f[i], axis=1))
        repeat = any(np.array_equal(f[i], f[j]) for j in keep)
        if not dominated and not repeat:
            keep.append(i)
    return {tuple(f[i]) for i in keep}


@settings(max_examples=60, deadline=None)
@given(
    arrays(np.float64, st.tuples(st.integers(1, 30), st.just(3)), elements=st.integers(0, 4).map(float)),
    st.integers(0, 30),
)
def test_incremental_merge_equals_brute_force_non_dominated_set(f, split):
    split = min(split, len(f))
    x = np.arange(len(f), dtype=float)[:, None]
    xa, fa = merge_non_dominated(np.empty((0, 1)), np.empty((0, 3)), x[:split], f[:split])
    xa, fa = merge_non_dominated(xa, fa, x[split:], f[split:])
    assert {tuple(r) for r in fa} == _brute_non_dominated(f)
    assert len(fa) == len({tuple(r) for r in fa})
    np.testing.assert_array_equal(f[xa[:, 0].astype(int)], fa)  # x travels with its f
