"""The trigger language of ``ssgmt capture``: what it accepts, what it computes per tick, and the
one-line refusal (with the position) of anything outside the grammar."""

from __future__ import annotations

import numpy as np
import pytest

from ssgmt_rt.archive.trigger import EdgeDetector, TriggerError, parse_trigger
from ssgmt_rt.service.protocol import STATE_COLUMNS

COLS = [n for n, _ in STATE_COLUMNS]
ENUMS = {"state": ["idle", "armed", "running", "experiment", "fault", "off"], "mode": ["open_loop", "hybrid"]}


def frame(**cols):
    n = len(next(iter(cols.values())))
    base = {k: np.zeros(n) for k in COLS}
    base.update({k: np.asarray(v, dtype=float) for k, v in cols.items()})
    return base


@pytest.mark.parametrize(
    "text, cols, expected",
    [
        ("error_um > 0.5", {"error_um": [0.0, 0.5, 0.6, -1.0]}, [0, 0, 1, 0]),
        ("abs(error_um) > 0.5", {"error_um": [0.0, 0.5, 0.6, -1.0]}, [0, 0, 1, 1]),
        (
            "abs(desired_um - reference_um) >= 2",
            {"desired_um": [10, 10, 10], "reference_um": [8, 9, 12.5]},
            [1, 0, 1],
        ),
        (
            "current_a > 1 and not temperature_c < 50",
            {"current_a": [2, 2, 0], "temperature_c": [60, 40, 60]},
            [1, 0, 0],
        ),
        (
            "current_a > 1 or force_n < -100 and current_a < 0",
            {"current_a": [2, -1, -1], "force_n": [0, -200, 0]},
            [1, 1, 0],
        ),  # and binds tighter
        (
            "(current_a > 1 or force_n < -100) and current_a < 0",
            {"current_a": [2, -1, -1], "force_n": [0, -200, 0]},
            [0, 1, 0],
        ),
        ("-error_um > 1e-1", {"error_um": [-0.2, 0.2]}, [1, 0]),
        ("state == 'running' and error_um > 1", {"state": [2, 2, 1], "error_um": [2, 0, 2]}, [1, 0, 0]),
        ('state != "fault"', {"state": [4, 0]}, [0, 1]),
        ("error_um > 0.5", {"error_um": [np.nan, 1.0]}, [0, 1]),  # NaN compares false
        ("late_us + compute_us > 1000", {"late_us": [500, 900], "compute_us": [400, 200]}, [0, 1]),
    ],
)
def test_the_trigger_language_evaluates_per_tick(text, cols, expected):
    t = parse_trigger(text, COLS)
    assert t.evaluate(frame(**cols), ENUMS).tolist() == [bool(x) for x in expected]


def test_a_state_name_the_daemon_lacks_never_matches():
    t = parse_trigger("state == 'meltdown'", COLS)
    assert not t.evaluate(frame(state=[0, 1, 2]), ENUMS).any()


@pytest.mark.parametrize(
    "text, pos, needle",
    [
        ("eror_um > 0.5", 0, "unknown column 'eror_um'"),
        ("error_um > > 1", 11, "expected a number, a column, abs( or '('"),
        ("error_um", 0, "a trigger needs a condition"),
        ("error_um > 0.5 extra", 15, "expected 'and', 'or', an operator or the end"),
        ("abs error_um", 4, "expected '(' after abs"),
        ("(error_um > 1", 13, "expected ')', got the end"),
        ("error_um > 1 and 2", 17, "'and' needs a condition"),
        ("__import__('os').system('x') > 0", 16, "unexpected character '.'"),
        ("__import__ > 0", 0, "unknown column '__import__'"),
        ("error_um ** 2 > 1", 9, "unexpected character '*'"),
        ("error_um > 0.5; rm", 14, "unexpected character ';'"),
        ("state < 'running'", 6, "a quoted name can only be compared with == or !="),
        ("error_um == 'running'", 9, "a quoted name can only be compared"),
        ("not error_um", 4, "'not' needs a condition"),
        ("", 0, "the trigger is empty"),
        ("(" * 60 + "error_um > 1" + ")" * 60, 50, "nested deeper than 50"),
        ("1e999 > error_um", 0, "not finite"),
    ],
)
def test_anything_outside_the_grammar_is_refused_naming_the_position(text, pos, needle):
    with pytest.raises(TriggerError) as ei:
        parse_trigger(text, COLS)
    msg = str(ei.value)
    assert ei.value.pos == pos and msg.startswith(f"position {pos}: ") and needle in msg, msg
    assert "\n" not in msg


def test_a_condition_fires_on_the_tick_it_becomes_true_across_frames():
    t = parse_trigger("error_um > 1", COLS)
    edge = EdgeDetector()
    got = [edge.rising(t.evaluate(frame(error_um=e))).tolist() for e in ([0, 0], [2, 2], [2, 0], [0, 3])]
    assert got == [[], [0], [], [1]]
    # already true when watching starts: it must go false first
    edge = EdgeDetector()
    assert edge.rising(t.evaluate(frame(error_um=[2, 2, 0, 2]))).tolist() == [3]
