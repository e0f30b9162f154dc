"""Optimising the design model: the Pareto front of eq. 22 and the paper's weighted-sum particle swarm.

Both use pymoo (https://pymoo.org): NSGA-III for the front (the usual choice past three objectives:
NSGA-II's crowding distance stops discriminating when almost every point is non-dominated) and its PSO
for the weighted sum, which is what the paper did with MATLAB's single-objective ``particleswarm``.
Constraints go to pymoo as g(x) <= 0 (relative violations, see ``model.Constraint.violation``) and are
handled feasibility-first; the parameter bounds are the search box.

Every objective enters in the same normalised, minimised form F_i = s_i (f_i / f_i(ref) - 1) with
s_i = -1 for a maximised one and ref the design of ``reference`` (default: Table 1's selected design):
F_i is the relative change from the reference, negative where better. The weighted sum
J = sum w_i F_i / sum w_i is then 0 at the reference and negative where a design is better on balance. Same seed, same settings -> the same front and the same optimum.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping

import numpy as np
from pymoo.algorithms.moo.nsga3 import NSGA3
from pymoo.algorithms.soo.nonconvex.pso import PSO
from pymoo.core.callback import Callback
from pymoo.core.problem import Problem
from pymoo.optimize import minimize
from pymoo.util.ref_dirs import get_reference_directions

from ssgmt_rt.design.assumptions import (
    OBJECTIVE_NAMES,
    PARAMETER_NAMES,
    TABLE1_SELECTED_MM,
    DesignConfig,
)
from ssgmt_rt.design.model import DesignParams, evaluate

Progress = Callable[[str], None]


def _quiet(_: str) -> None:
    pass


class DesignObjectives:
    """The six objectives and the constraints of a config, as arrays an optimiser can use."""

    def __init__(self, config: DesignConfig, reference_mm: Mapping[str, float] = TABLE1_SELECTED_MM):
        self.config = config
        self.reference_mm = dict(reference_mm)
        ref = evaluate(DesignParams.from_mm(self.reference_mm), config)
        self.senses = ref.senses
        self.sign = np.array([-1.0 if self.senses[n] == "maximize" else 1.0 for n in OBJECTIVE_NAMES])
        self.scale = np.array([float(ref.objectives[n]) for n in OBJECTIVE_NAMES])
        if np.any(self.scale <= 0):
            bad = [n for n, s in zip(OBJECTIVE_NAMES, self.scale) if s <= 0]
            raise ValueError(f"reference design gives non-positive {', '.join(bad)}; cannot normalise")
        self.constraint_names = tuple(c.name for c in ref.constraints if c.name not in self._bound_names())
        w = config.objectives.weights
        self.weights = np.array([getattr(w, n) for n in OBJECTIVE_NAMES])
        self.lower = np.array(config.bounds.lower_m())
        self.upper = np.array(config.bounds.upper_m())

    @staticmethod
    def _bound_names() -> set[str]:
        return {f"{n}_{side}" for n in PARAMETER_NAMES for side in ("min", "max")}

    def normalised(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """F (n, 6), minimised and normalised, and G (n, n_constraints) for designs ``x`` (n, 6), metres."""
        ev = evaluate(DesignParams.from_vector(x), self.config)
        f = np.column_stack([np.broadcast_to(ev.objectives[n], len(x)) for n in OBJECTIVE_NAMES])
        g = np.column_stack(
            [np.broadcast_to(c.violation, len(x)) for c in ev.constraints if c.name in self.constraint_names]
        )
        return self.sign * (f / self.scale - 1.0), g

    def weighted(self, f_normalised: np.ndarray) -> np.ndarray:
        return f_normalised @ self.weights / self.weights.sum()

    def physical(self, f_normalised: np.ndarray) -> np.ndarray:
        """Back from the normalised form to the objectives in their units."""
        return (f_normalised / self.sign + 1.0) * self.scale


class _DesignProblem(Problem):
    """``scalar`` None: the six normalised objectives; else a function F (n, 6) -> (n,) to minimise."""

    def __init__(self, obj: DesignObjectives, scalar=None):
        self.obj = obj
        self.scalar = scalar
        super().__init__(
            n_var=len(PARAMETER_NAMES),
            n_obj=len(OBJECTIVE_NAMES) if scalar is None else 1,
            n_ieq_constr=len(obj.constraint_names),
            xl=obj.lower,
            xu=obj.upper,
        )

    def _evaluate(self, x, out, *args, **kwargs):
        f, g = self.obj.normalised(x)
        out["F"] = f if self.scalar is None else self.scalar(f)[:, None]
        out["G"] = g


class _Report(Callback):
    def __init__(self, total: int, every: int, progress: Progress, describe):
        super().__init__()
        self.total, self.every, self.progress, self.describe = total, max(1, every), progress, describe

    def notify(self, algorithm):
        gen = algorithm.n_gen
        if gen == 1 or gen % self.every == 0 or gen == self.total:
            self.progress(f"{gen}/{self.total}: {self.describe(algorithm)}")


@dataclass(frozen=True)
class ParetoFront:
    """Feasible non-dominated designs. ``x_m`` (n, 6) metres, ``objectives`` (n, 6) in their units,
    ``normalised`` the minimised form F; rows sorted by x so that equal runs compare equal."""

    x_m: np.ndarray
    objectives: np.ndarray
    normalised: np.ndarray
    n_evaluations: int
    seed: int

    def __len__(self) -> int:
        return len(self.x_m)


@dataclass(frozen=True)
class SwarmResult:
    x_m: np.ndarray  # (6,) best design, metres
    objectives: np.ndarray  # (6,) its objectives in their units
    weighted_sum: float  # J at the best design (0 = the reference design)
    feasible: bool
    n_evaluations: int
    seed: int


def _reference_directions(population: int) -> np.ndarray:
    """The richest Das-Dennis set for 6 objectives that fits in ``population``."""
    partitions = 1
    while _n_das_dennis(len(OBJECTIVE_NAMES), partitions + 1) <= population:
        partitions += 1
    return get_reference_directions("das-dennis", len(OBJECTIVE_NAMES), n_partitions=partitions)


def _n_das_dennis(n_obj: int, partitions: int) -> int:
    from math import comb

    return comb(partitions + n_obj - 1, n_obj - 1)


def _dominates(f_a: np.ndarray, f_b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) bool: row i of ``f_a`` dominates row j of ``f_b`` (all minimised)."""
    le = np.ones((len(f_a), len(f_b)), dtype=bool)
    lt = np.zeros((len(f_a), len(f_b)), dtype=bool)
    for k in range(f_a.shape[1]):  # one objective at a time: much faster than reducing a short axis
        a, b = f_a[:, k, None], f_b[None, :, k]
        le &= a <= b
        lt |= a < b
    return le & lt


def _equal(f_a: np.ndarray, f_b: np.ndarray) -> np.ndarray:
    eq = np.ones((len(f_a), len(f_b)), dtype=bool)
    for k in range(f_a.shape[1]):
        eq &= f_a[:, k, None] == f_b[None, :, k]
    return eq


def merge_non_dominated(x_a: np.ndarray, f_a: np.ndarray, x_new: np.ndarray, f_new: np.ndarray):
    """Non-dominated union of an archive (x_a, f_a) and new points (all minimised); a new point equal
    in objectives to one already kept is dropped. Costs O(len(new) * (len(archive) + len(new)))."""
    if not len(x_new):
        return x_a, f_a
    # new points: not dominated by the archive nor by another new point, and not a repeat
    keep = ~np.any(_dominates(f_new, f_new), axis=0)
    if len(f_a):
        keep &= ~np.any(_dominates(f_a, f_new), axis=0)
        keep &= ~np.any(_equal(f_a, f_new), axis=0)
    same = _equal(f_new, f_new)
    keep &= ~np.any(np.tril(same, k=-1), axis=1)  # a later copy of an earlier new point
    x_new, f_new = x_new[keep], f_new[keep]
    if not len(x_a):
        return x_new, f_new
    drop = np.any(_dominates(f_new, f_a), axis=0) if len(f_new) else np.zeros(len(f_a), dtype=bool)
    return np.vstack([x_a[~drop], x_new]), np.vstack([f_a[~drop], f_new])


class _Archive(Callback):
    """Collects every feasible non-dominated design evaluated during a run."""

    def __init__(self, n_var: int, n_obj: int):
        super().__init__()
        self.x = np.empty((0, n_var))
        self.f = np.empty((0, n_obj))

    def notify(self, algorithm):
        pop = algorithm.off if algorithm.off is not None else algorithm.pop
        if pop is None or not len(pop):
            return
        x, f, cv = pop.get("X"), pop.get("F"), pop.get("CV").ravel()
        ok = cv <= 0
        self.x, self.f = merge_non_dominated(self.x, self.f, x[ok], f[ok])


class _Both(Callback):
    def __init__(self, *callbacks):
        super().__init__()
        self.callbacks = callbacks

    def notify(self, algorithm):
        for cb in self.callbacks:
            cb.notify(algorithm)


def pareto_front(
    obj: DesignObjectives, population: int, generations: int, seed: int, progress: Progress = _quiet
) -> ParetoFront:
    """The Pareto front of the six objectives under the constraints: NSGA-III, keeping every feasible
    non-dominated design it evaluates (an external archive: with six objectives the final population
    alone is a sparse sample of the front)."""
    problem = _DesignProblem(obj)
    algorithm = NSGA3(ref_dirs=_reference_directions(population), pop_size=population)
    archive = _Archive(problem.n_var, problem.n_obj)

    def describe(alg):
        cv = alg.pop.get("CV").ravel()
        return f"{int(np.sum(cv <= 0))} of {len(cv)} feasible, archive {len(archive.x)}"

    report = _Report(generations, max(1, generations // 10), progress, describe)
    res = minimize(
        problem, algorithm, ("n_gen", generations), seed=seed, verbose=False, callback=_Both(archive, report)
    )
    x, f = archive.x, archive.f
    if len(x):
        order = np.lexsort(x.T[::-1])
        x, f = x[order], f[order]
    return ParetoFront(
        x_m=x,
        objectives=obj.physical(f),
        normalised=f,
        n_evaluations=int(res.algorithm.evaluator.n_eval),
        seed=seed,
    )


def add_designs(obj: DesignObjectives, front: ParetoFront, x_m: np.ndarray) -> ParetoFront:
    """``front`` with the feasible designs ``x_m`` (n, 6) merged in (those not dominated), e.g. the
    swarms' optima, which NSGA-III's sample of a six-objective front tends to miss at its edges."""
    x_m = np.atleast_2d(np.asarray(x_m, dtype=float))
    f, g = obj.normalised(x_m)
    ok = np.all(g <= 1e-12, axis=1)
    x, fn = merge_non_dominated(front.x_m, front.normalised, x_m[ok], f[ok])
    order = np.lexsort(x.T[::-1])
    x, fn = x[order], fn[order]
    return ParetoFront(
        x_m=x, objectives=obj.physical(fn), normalised=fn, n_evaluations=front.n_evaluations, seed=front.seed
    )


def _swarm(
    obj: DesignObjectives, scalar, swarm: int, iterations: int, seed: int, progress: Progress, label: str
):
    problem = _DesignProblem(obj, scalar)

    def describe(alg):
        best = alg.opt[0]
        state = "feasible" if best.CV[0] <= 0 else f"infeasible (CV {best.CV[0]:.3g})"
        return f"best {label} = {best.F[0]:+.5f}, {state}"

    res = minimize(
        problem,
        PSO(pop_size=swarm),
        ("n_gen", iterations),
        seed=seed,
        verbose=False,
        callback=_Report(iterations, max(1, iterations // 10), progress, describe),
    )
    best = res.opt[0]
    return np.array(best.X), float(best.F[0]), bool(best.CV[0] <= 0), int(res.algorithm.evaluator.n_eval)


def weighted_swarm(
    obj: DesignObjectives, swarm: int, iterations: int, seed: int, progress: Progress = _quiet
) -> SwarmResult:
    """Minimise the weighted sum J with pymoo's particle swarm (constraints feasibility-first)."""
    x, j, ok, n = _swarm(obj, obj.weighted, swarm, iterations, seed, progress, "J")
    f, _ = obj.normalised(x[None, :])
    return SwarmResult(
        x_m=x, objectives=obj.physical(f)[0], weighted_sum=j, feasible=ok, n_evaluations=n, seed=seed
    )


@dataclass(frozen=True)
class Improvement:
    """The feasible design that improves every objective of ``point`` the most, uniformly:
    x* = argmin max_i (F_i(x) - F_i(point)). ``worst_gain`` > 0 means ``point`` is dominated (every
    objective better by at least that fraction of the reference design's value)."""

    point_mm: dict
    x_m: np.ndarray
    objectives: np.ndarray
    gains: np.ndarray  # per objective, (F_i(point) - F_i(x*)), fraction of the reference value
    worst_gain: float
    feasible: bool


def improve_on(
    obj: DesignObjectives,
    point_mm: Mapping[str, float],
    swarm: int,
    iterations: int,
    seed: int,
    progress: Progress = _quiet,
) -> Improvement:
    """Is ``point_mm`` Pareto-optimal? Search for a feasible design better in all six objectives."""
    target, _ = obj.normalised(np.array([[point_mm[n] * 1e-3 for n in PARAMETER_NAMES]]))

    def chebyshev(f):
        return np.max(f - target, axis=1)

    x, _, ok, _ = _swarm(obj, chebyshev, swarm, iterations, seed, progress, "max loss")
    f, _ = obj.normalised(x[None, :])
    gains = (target - f)[0]
    return Improvement(
        point_mm=dict(point_mm),
        x_m=x,
        objectives=obj.physical(f)[0],
        gains=gains,
        worst_gain=float(gains.min()),
        feasible=ok,
    )


def dominating_count(front: ParetoFront, f_normalised: np.ndarray) -> int:
    """How many front points dominate a design whose normalised objectives are ``f_normalised`` (6,)."""
    if not len(front):
        return 0
    le = np.all(front.normalised <= f_normalised + 1e-12, axis=1)
    lt = np.any(front.normalised < f_normalised - 1e-12, axis=1)
    return int(np.sum(le & lt))
