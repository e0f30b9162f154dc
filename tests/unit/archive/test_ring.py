"""The black box's ring: fixed capacity, oldest rows overwritten, windows by tick."""

from __future__ import annotations

import numpy as np

from ssgmt_rt.archive.ring import Ring

COLS = (("tick", "<i8"), ("error_um", "<f8"), ("state", "u1"))


def rows(lo, hi):
    t = np.arange(lo, hi)
    return {"tick": t, "error_um": t * 0.5, "state": (t % 3).astype("u1"), "extra": t}


def test_the_ring_keeps_the_newest_rows_across_the_wrap():
    r = Ring(COLS, 10)
    buf_ids = {k: id(v) for k, v in r.buf.items()}
    for lo in range(0, 23, 3):
        r.append(rows(lo, lo + 3))
    assert r.count == 10 and r.first_tick == 14 and r.last_tick == 23
    a = r.all()
    assert a["tick"].tolist() == list(range(14, 24))
    assert np.array_equal(a["error_um"], a["tick"] * 0.5) and a["state"].dtype == np.uint8
    assert {k: id(v) for k, v in r.buf.items()} == buf_ids  # preallocated, never reallocated


def test_a_window_is_the_rows_in_its_tick_range_and_skips_gaps():
    r = Ring(COLS, 100)
    r.append(rows(0, 10))
    r.append(rows(15, 20))  # ticks 10..14 never came
    w = r.window(8, 17)
    assert w["tick"].tolist() == [8, 9, 15, 16]
    w["tick"][0] = -1  # a copy
    assert r.window(8, 9)["tick"].tolist() == [8]


def test_a_block_larger_than_the_ring_keeps_its_tail():
    r = Ring(COLS, 4)
    r.append(rows(0, 10))
    assert r.all()["tick"].tolist() == [6, 7, 8, 9]
    r.clear()
    assert r.count == 0 and r.last_tick is None and r.window(0, 100)["tick"].size == 0
