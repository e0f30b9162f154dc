"""scripts/long_functions.py: functions over 80 lines need a reason in their docstring; modules
over 600 lines are split (but the remaining ones)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]


def _script():
    spec = importlib.util.spec_from_file_location("long_functions", REPO / "scripts" / "long_functions.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclass looks its module up
    spec.loader.exec_module(mod)
    return mod


def _function(name: str, body_lines: int, doc: str = "") -> str:
    head = f"    {doc!r}\n" if doc else ""
    return f"def {name}():\n{head}" + "    x = 1\n" * body_lines


def test_a_long_function_is_flagged_unless_its_docstring_says_why_it_is_kept_whole():
    lf = _script()
    src = (
        _function("short", 70)
        + _function("long", 90)
        + _function("kept", 90, "Kept as one function: a table, one block per entry.")
        + "class C:\n"
        + "\n".join("    " + line for line in _function("method", 85).splitlines())
        + "\n"
    )
    found = {f.where: f for f in lf.long_functions(src, "m.py")}
    assert sorted(found) == ["m.py::C.method", "m.py::kept", "m.py::long"]
    assert not found["m.py::long"].explained and found["m.py::kept"].explained
    assert found["m.py::long"].lines == 91


def test_no_function_of_the_tree_is_long_without_a_reason_but_the_remaining_ones():
    lf = _script()
    found = lf.scan()
    new = [f"{f.where} ({f.lines} lines)" for f in found if not f.explained and f.where not in lf.REMAINING]
    assert new == [], "add 'Kept as one …: why' to the docstring, or shorten them"
    modules = lf.long_modules()
    assert sorted(set(modules) - lf.REMAINING_MODULES) == [], "split them along their seams"
    assert lf.main([]) == 0


def test_a_module_over_the_limit_is_listed(tmp_path):
    lf = _script()
    (tmp_path / "ssgmt_rt").mkdir()
    (tmp_path / "ssgmt_rt" / "big.py").write_text("x = 1\n" * 601)
    (tmp_path / "ssgmt_rt" / "small.py").write_text("x = 1\n" * 600)
    assert lf.long_modules(tmp_path) == {"ssgmt_rt/big.py": 601}
