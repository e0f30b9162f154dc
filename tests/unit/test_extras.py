"""The optional dependencies: a command that needs one says which extra to install."""

from __future__ import annotations

import subprocess
import sys

import pytest

from ssgmt_rt.config import UserError
from ssgmt_rt.extras import require


def test_a_missing_module_names_its_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as if not installed
    with pytest.raises(UserError, match=r"plot a thing needs matplotlib.*pip install 'ssgmt-rt\[plot\]'"):
        require("matplotlib.pyplot", "plot", "plot a thing")


def test_ssgmt_plot_without_matplotlib_says_which_extra(tmp_path):
    import numpy as np

    rec = tmp_path / "rec.npz"
    n = 10
    np.savez(rec, t_s=np.arange(n) * 1e-3, desired_um=np.zeros(n), late_us=np.zeros(n), enums="{}")
    # a Python whose `import matplotlib` fails, running the CLI as a user types it
    code = (
        "import sys; sys.modules['matplotlib'] = None; sys.modules['matplotlib.pyplot'] = None; "
        "from ssgmt_rt.cli import main; sys.exit(main(sys.argv[1:]))"
    )
    r = subprocess.run(
        [sys.executable, "-c", code, "plot", str(rec), "--out", str(tmp_path / "p.png")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2, r.stderr
    assert "pip install 'ssgmt-rt[plot]'" in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "p.png").exists()
