"""scripts/reliability_table.py renders the hostile-pass sections from recorded observations."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]


def _script():
    spec = importlib.util.spec_from_file_location(
        "reliability_table", REPO / "scripts" / "reliability_table.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_hostile_sections_show_their_paragraph_then_the_rows_recorded_under_their_name():
    rt = _script()
    sections = [s for s, _, _ in rt.HOSTILE_SECTIONS]
    obs = [
        {
            "section": s,
            "fault": f"case {i}",
            "test": f"tests/test_hostile_x.py::t{i}",
            "observed": f"seen {i} | piped",
        }
        for i, s in enumerate(sections)
    ]
    obs.append({"section": "process", "fault": "SIGTERM", "test": "tests/t.py::z", "observed": "other"})
    text = "\n".join(rt.hostile_sections(obs, {"tests/test_hostile_x.py::t1": "boom"}))
    for i, (section, title, _) in enumerate(rt.HOSTILE_SECTIONS):
        head = text.index(f"## Hostile input: {title.lower()}")
        row = text.index(f"| case {i} | `tests/test_hostile_x.py::t{i}`")
        nxt = text.find("## Hostile input:", head + 1)
        assert head < row and (nxt == -1 or row < nxt), section
    assert "seen 1 \\| piped" in text and "t1` **FAILED**" in text
    assert "other" not in text
    # not run at all vs run without a row
    assert text.count("not run") == 0
    assert "not run" in "\n".join(rt.hostile_sections(None, None))
    assert "no observation" in "\n".join(rt.hostile_sections([], {}))


def test_the_script_renders_a_record_file_and_runs_the_hostile_test_files(tmp_path):
    rt = _script()
    hostile = sorted(p.name for p in (REPO / "tests" / "system").glob("test_hostile_*.py"))
    assert [t for t in rt.DAEMON_TESTS if "test_hostile_" in t] == [f"tests/system/{n}" for n in hostile]
    rec = tmp_path / "obs.jsonl"
    rec.write_text(
        json.dumps(
            {
                "section": "hostile: one-line errors",
                "fault": "NaN in a scenario",
                "test": "tests/system/test_hostile_errors.py::t",
                "observed": "one line",
            }
        )
        + "\n"
    )
    out = tmp_path / "RELIABILITY.md"
    subprocess.run(
        [
            sys.executable,
            str(REPO / "scripts" / "reliability_table.py"),
            "--observations",
            str(rec),
            "--out",
            str(out),
        ],
        check=True,
        cwd=REPO,
        capture_output=True,
        timeout=300,
    )
    text = out.read_text()
    assert "| NaN in a scenario | `tests/system/test_hostile_errors.py::t` | one line |" in text
    assert text.count("## Hostile input:") == len(rt.HOSTILE_SECTIONS)
