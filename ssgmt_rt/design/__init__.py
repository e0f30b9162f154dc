"""The structural design tool: the paper's section-3 model and its multi-objective optimisation.

- ``assumptions``: everything the paper leaves open (config/design.yaml), Table 1.
- ``model``: the equations as plain functions, and ``evaluate(DesignParams, DesignConfig)``.
- ``optimize``: Pareto front (pymoo NSGA-III) and weighted-sum particle swarm (pymoo PSO).
- ``plot``: a picture of a front; ``cli``: ``ssgmt design evaluate|optimize``.

docs/DESIGN.md says how close this lands to Table 1 and which printed equations were corrected.
"""

from ssgmt_rt.design.assumptions import (
    TABLE1_BOUNDS_MM,
    TABLE1_OPTIMUM_MM,
    TABLE1_SELECTED_MM,
    Assumptions,
    DesignConfig,
    load_design_config,
)
from ssgmt_rt.design.model import DesignParams, Evaluation, evaluate

__all__ = [
    "Assumptions",
    "DesignConfig",
    "DesignParams",
    "Evaluation",
    "TABLE1_BOUNDS_MM",
    "TABLE1_OPTIMUM_MM",
    "TABLE1_SELECTED_MM",
    "evaluate",
    "load_design_config",
]
