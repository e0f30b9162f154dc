"""Retention: keep N days / N GB, oldest first (by the run id's start time), never the run in
progress, nothing but the archive's own files."""

from __future__ import annotations

import time

import pytest

from ssgmt_rt.archive.retention import apply_retention
from ssgmt_rt.archive.runfile import new_run_id

DAY = 86400.0


def make(folder, t_wall, kind="track", size=1000):
    p = folder / (new_run_id(kind, t_wall, folder) + ".h5")
    p.write_bytes(b"\0" * size)
    return p


def test_keep_days_deletes_the_runs_older_than_that_and_not_the_current_one(tmp_path):
    now = time.time()
    old = [make(tmp_path, now - d * DAY) for d in (30, 20, 10)]
    recent = make(tmp_path, now - 1 * DAY)
    current = make(tmp_path, now - 40 * DAY)  # a very long run still going on
    other = tmp_path / "notes.h5"
    other.write_bytes(b"x")  # not named as the archive names files
    deleted = apply_retention(tmp_path, keep_days=7, protect=[current], now=now)
    assert deleted == old  # oldest first
    assert recent.exists() and current.exists() and other.exists()
    assert not any(p.exists() for p in old)


def test_keep_gb_deletes_oldest_first_until_under_the_limit_never_the_current_run(tmp_path):
    now = time.time()
    files = [make(tmp_path, now - i * 60, size=1000) for i in range(10, 0, -1)]  # oldest first
    current = files[0]  # the oldest is the run in progress
    deleted = apply_retention(tmp_path, keep_bytes=4500, protect=[current], now=now)
    # 10 kB → at most 4.5 kB: the current run stays, the next six oldest go
    assert deleted == files[1:7]
    assert [p.exists() for p in files] == [True] + [False] * 6 + [True] * 3


@pytest.mark.parametrize("limits", [{}, {"keep_days": 0, "keep_bytes": 0}])
def test_no_limit_deletes_nothing(tmp_path, limits):
    make(tmp_path, time.time() - 1000 * DAY)
    assert apply_retention(tmp_path, **limits) == []
