"""Picture of a Pareto front of the design model, with Table 1's designs and the swarm's optimum marked."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from ssgmt_rt.extras import require
from ssgmt_rt.design.assumptions import OBJECTIVE_NAMES, PARAMETER_NAMES
from ssgmt_rt.design.optimize import DesignObjectives, ParetoFront

_OBJ_LABEL = {
    "h_rod_am": "H_rod\n(kA/m)",
    "n_cs": "N_cs",
    "f_m_hz": "f_m\n(Hz)",
    "w_ca_w": "W_ca\n(W)",
    "w_yl_w": "W_yl\n(mW)",
    "m_kg": "m\n(g)",
}
_OBJ_SCALE = {"h_rod_am": 1e-3, "n_cs": 1.0, "f_m_hz": 1.0, "w_ca_w": 1.0, "w_yl_w": 1e3, "m_kg": 1e3}


def plot_front(
    path: str | Path,
    obj: DesignObjectives,
    front: ParetoFront,
    marked: Mapping[str, tuple[np.ndarray, str]],
    max_lines: int = 400,
) -> Path:
    """Write a PNG: the front's objectives and parameters as parallel coordinates (at most
    ``max_lines`` of its designs, evenly picked), and two trade-off scatters (all of them).
    ``marked`` maps a label to (design in metres (6,), matplotlib colour)."""
    plt = require("matplotlib.pyplot", "plot", "a design plot")  # the [plot] extra

    path = Path(path)
    marks = {}
    for label, (x_m, colour) in marked.items():
        f, _ = obj.normalised(np.asarray(x_m, dtype=float)[None, :])
        marks[label] = (np.asarray(x_m, dtype=float), f[0], obj.physical(f)[0], colour)

    fig, axes = plt.subplots(2, 2, figsize=(13, 9))
    fn = front.normalised
    lo = fn.min(axis=0) if len(front) else np.zeros(6)
    hi = fn.max(axis=0) if len(front) else np.ones(6)
    span = np.where(hi > lo, hi - lo, 1.0)

    drawn = (
        np.unique(np.linspace(0, len(front) - 1, min(len(front), max_lines)).astype(int))
        if len(front)
        else np.zeros(0, dtype=int)
    )
    ax = axes[0, 0]
    xs = np.arange(len(OBJECTIVE_NAMES))
    for row in fn[drawn]:
        ax.plot(xs, (hi - row) / span, color="0.75", lw=0.6)
    for label, (_, f, _, colour) in marks.items():
        ax.plot(xs, (hi - f) / span, color=colour, lw=2, marker="o", label=label)
    ax.set_xticks(xs, [_OBJ_LABEL[n] for n in OBJECTIVE_NAMES])
    ax.set_ylabel("better →  (0 = worst, 1 = best on the front)")
    ax.set_title(f"objectives on the Pareto front ({len(front)} designs, {len(drawn)} drawn)")
    ax.legend(fontsize=8, loc="lower left")

    ax = axes[0, 1]
    lower, upper = obj.lower, obj.upper
    for row in front.x_m[drawn]:
        ax.plot(xs, (row - lower) / (upper - lower), color="0.75", lw=0.6)
    for label, (x_m, _, _, colour) in marks.items():
        ax.plot(xs, (x_m - lower) / (upper - lower), color=colour, lw=2, marker="o", label=label)
    ax.set_xticks(
        xs,
        [f"{n}\n[{lo_ * 1e3:g}, {hi_ * 1e3:g}] mm" for n, lo_, hi_ in zip(PARAMETER_NAMES, lower, upper)],
        fontsize=8,
    )
    ax.set_ylabel("position within the bounds")
    ax.set_ylim(-0.05, 1.05)
    ax.set_title("design parameters")

    def scatter(ax, xname, yname, cname):
        i, j, k = (OBJECTIVE_NAMES.index(n) for n in (xname, yname, cname))
        sc = ax.scatter(
            front.objectives[:, i] * _OBJ_SCALE[xname],
            front.objectives[:, j] * _OBJ_SCALE[yname],
            c=front.objectives[:, k] * _OBJ_SCALE[cname],
            s=4,
            cmap="viridis",
        )
        fig.colorbar(sc, ax=ax, label=_OBJ_LABEL[cname].replace("\n", " "))
        for label, (_, _, phys, colour) in marks.items():
            ax.scatter(
                phys[i] * _OBJ_SCALE[xname],
                phys[j] * _OBJ_SCALE[yname],
                marker="*",
                s=220,
                color=colour,
                edgecolor="k",
                zorder=5,
                label=label,
            )
        ax.set_xlabel(_OBJ_LABEL[xname].replace("\n", " "))
        ax.set_ylabel(_OBJ_LABEL[yname].replace("\n", " "))
        ax.legend(fontsize=8)

    scatter(axes[1, 0], "h_rod_am", "w_ca_w", "m_kg")
    axes[1, 0].set_title("field on the rod vs coil loss")
    scatter(axes[1, 1], "m_kg", "f_m_hz", "w_ca_w")
    axes[1, 1].set_title("mass vs natural frequency")
    fig.suptitle(f"SSGMT design: Pareto front of eq. 22 (NSGA-III, seed {front.seed})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
