"""The ``report`` command: a companion process's warning (the recorder's) into the daemon's event
log, bounded in length and rate, its source checked."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from ssgmt_rt.service.commands import REPORTS_PER_MINUTE, report
from ssgmt_rt.service.protocol import ProtocolError


def daemon():
    posted: list = []
    return SimpleNamespace(publisher=SimpleNamespace(post_event=lambda k, d: posted.append((k, d)))), posted


def test_report_posts_a_warning_event_cut_to_one_line_and_refuses_a_bad_source():
    d, posted = daemon()
    assert report(d, source="archive", message="recording stopped:\n disk full " + "x" * 500) == {
        "posted": True
    }
    ((kind, data),) = posted
    assert kind == "warning" and data["source"] == "archive"
    assert (
        data["message"].startswith("archive: recording stopped: disk full x") and "\n" not in data["message"]
    )
    assert len(data["message"]) <= len("archive: ") + 300
    with pytest.raises(ProtocolError) as exc:
        report(d, source="Not A Name!", message="m")
    assert exc.value.code == "bad_argument" and "source" in exc.value.message


def test_report_is_rate_limited_and_counts_what_it_drops():
    d, posted = daemon()
    for i in range(REPORTS_PER_MINUTE):
        assert report(d, source="archive", message=f"m{i}")["posted"] is True
    assert report(d, source="archive", message="one too many") == {"posted": False, "dropped": 1}
    assert len(posted) == REPORTS_PER_MINUTE
