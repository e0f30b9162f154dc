"""Optional dependencies (the extras of pyproject.toml): import one, or say in one line which extra
to install."""

from __future__ import annotations

import importlib
from typing import Any

from ssgmt_rt.config import UserError


def require(module: str, extra: str, what: str) -> Any:
    """``module`` imported (matplotlib with its file-only backend), or a UserError naming the extra."""
    try:
        if module.startswith("matplotlib"):
            import matplotlib

            matplotlib.use("Agg")
        return importlib.import_module(module)
    except ImportError:
        top = module.split(".")[0]
        raise UserError(
            f"{what} needs {top}, which is not installed: pip install 'ssgmt-rt[{extra}]'"
        ) from None
