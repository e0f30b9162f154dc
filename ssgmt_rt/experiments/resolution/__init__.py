"""``ssgmt resolution``: self-sensing on a 45 nm open-loop staircase (the paper's Fig. 9).

    ssgmt resolution [--config FILE] [--json] [--plot PNG] [--seed N] [--time-constant-s TC]
                     [--order N] [-q]

Drives any rig through the driver interface with the daemon's loop; the analysis functions are
pure. The procedure, the scoring and the error budget: docs/RESULTS.md, "Self-sensing on a 45 nm
open-loop staircase".

``config`` holds the ``resolution:`` section, ``analysis`` the pure functions, ``runner`` the
experiment through the loop, ``report`` the printed report, the plot and the JSON.
"""

from ssgmt_rt.experiments.resolution.analysis import (
    LocalPolynomial,
    enbw_hz,
    fit_local_polynomial,
    lockin_filter,
    plateau_stats,
    score_staircase,
    zero_field_current,
)
from ssgmt_rt.experiments.resolution.config import (
    INPUT_CHOICES,
    ResolutionConfig,
    StaticLockInCfg,
    load_config,
)
from ssgmt_rt.experiments.resolution.report import format_report, jsonable, write_plot
from ssgmt_rt.experiments.resolution.runner import BAD_FLAGS, PERIOD_S, print_progress, run_resolution

__all__ = [
    "BAD_FLAGS",
    "INPUT_CHOICES",
    "PERIOD_S",
    "StaticLockInCfg",
    "ResolutionConfig",
    "LocalPolynomial",
    "load_config",
    "lockin_filter",
    "enbw_hz",
    "zero_field_current",
    "fit_local_polynomial",
    "plateau_stats",
    "score_staircase",
    "print_progress",
    "run_resolution",
    "format_report",
    "jsonable",
    "write_plot",
]
