"""``ssgmt runs`` and ``ssgmt capture`` on bad input, as typed: one line naming what was wrong."""

from __future__ import annotations

import json

import numpy as np
import pytest


from daemon_harness import run_cli
from ssgmt_rt.archive.runfile import write_window
from ssgmt_rt.service.protocol import STATE_COLUMNS

pytest.importorskip("h5py")


def one_line_error(r, *needles):
    assert r.returncode == 2 and r.stdout == "", r
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    for n in needles:
        assert n in lines[0], lines[0]


def test_runs_lists_an_unreadable_file_and_refuses_what_it_cannot_find(tmp_path):
    cols = {name: np.zeros(10, dtype=dt) for name, dt in STATE_COLUMNS}
    cols["tick"] = np.arange(10)
    good = write_window(
        tmp_path, "capture", STATE_COLUMNS, cols, {"label": "x", "outcome": "captured"}, t_wall=1.7e9
    )
    (tmp_path / "20250101T000000.000Z-track.h5").write_bytes(b"not hdf5")
    rows = json.loads(run_cli("runs", "list", "--dir", str(tmp_path), "--json").stdout)
    assert [r["outcome"] for r in rows] == ["captured", "unreadable"] and "cannot read" in rows[1]["error"]
    assert "unreadable" in run_cli("runs", "list", "--dir", str(tmp_path)).stdout
    one_line_error(run_cli("runs", "show", "nope", "--dir", str(tmp_path), check=False), "no run 'nope'")
    one_line_error(run_cli("runs", "show", "Z-", "--dir", str(tmp_path), check=False), "matches 2 runs")
    one_line_error(
        run_cli("runs", "plot", "20250101T000000", "--dir", str(tmp_path), check=False), "cannot read"
    )
    one_line_error(
        run_cli("runs", "list", "--since", "yesterday", "--dir", str(tmp_path), check=False),
        "--since: expected an ISO date/time",
    )
    assert good.stem in run_cli("runs", "show", good.stem, "--dir", str(tmp_path)).stdout


@pytest.mark.parametrize(
    "args, needles",
    [
        (["--trigger", "abs(eror_um) > 1"], ["--trigger: position 4: unknown column 'eror_um'"]),
        (["--trigger", "error_um >"], ["--trigger: position 10: expected a number"]),
        (["--on-state", "Fault; rm"], ["--on-state: a state name"]),
        ([], ["give --trigger EXPR, --on-state NAME or --on-event KIND"]),
    ],
)
def test_capture_refuses_a_bad_trigger_before_it_connects(tmp_path, args, needles):
    one_line_error(run_cli("capture", "--dir", str(tmp_path), *args, check=False), *needles)
