"""The trigger language of ``ssgmt capture --trigger``: a tokenizer and a recursive-descent parser
over the telemetry's column names (no ``eval``). Grammar (docs/ARCHIVE.md)::

    expr    := and ("or" and)*
    and     := not ("and" not)*
    not     := "not" not | compare
    compare := sum (("<" | "<=" | ">" | ">=" | "==" | "!=") sum)?
    sum     := unary (("+" | "-") unary)*
    unary   := "-" unary | atom
    atom    := NUMBER | COLUMN | "abs" "(" sum ")" | "(" expr ")" | STRING

A STRING ('running', "fault") is allowed only compared with ``==`` / ``!=`` to ``state`` or
``mode``: it stands for that name's code in the frame's enums. The whole expression must be a
condition (a comparison, or and/or/not of them). It is evaluated per tick on a frame's columns;
a comparison with NaN is false (``!=`` with NaN is true).

    t = parse_trigger("abs(error_um) > 0.5 and state == 'running'", COLUMNS)
    mask = t.evaluate(cols, enums)        # one bool per tick
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Mapping

import numpy as np

MAX_TRIGGER_CHARS = 1000  # a real trigger is a line
MAX_DEPTH = 50  # nesting of parentheses / not


class TriggerError(ValueError):
    """A trigger outside the grammar: one line naming the position."""

    def __init__(self, pos: int, message: str):
        self.pos = pos
        super().__init__(f"position {pos}: {message}")


_TOKEN = re.compile(
    r"""
    (?P<ws>\s+)
  | (?P<num>(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)
  | (?P<name>[A-Za-z_][A-Za-z0-9_]*)
  | (?P<str>'[^']*'|"[^"]*")
  | (?P<op><=|>=|==|!=|<|>|\+|-|\(|\))
""",
    re.VERBOSE,
)

COMPARE = {
    "<": np.less,
    "<=": np.less_equal,
    ">": np.greater,
    ">=": np.greater_equal,
    "==": np.equal,
    "!=": np.not_equal,
}
KEYWORDS = ("and", "or", "not", "abs")
ENUM_COLUMNS = ("state", "mode")


@dataclass
class Token:
    kind: str  # num, name, str, op, end
    text: str
    pos: int


def tokenize(text: str) -> list[Token]:
    if len(text) > MAX_TRIGGER_CHARS:
        raise TriggerError(MAX_TRIGGER_CHARS, f"the trigger is longer than {MAX_TRIGGER_CHARS} characters")
    out, i = [], 0
    while i < len(text):
        m = _TOKEN.match(text, i)
        if m is None:
            raise TriggerError(i, f"unexpected character {text[i]!r}")
        kind = m.lastgroup
        if kind != "ws":
            out.append(Token(kind, m.group(), i))
        i = m.end()
    out.append(Token("end", "", len(text)))
    return out


# A node: (type, evaluate(cols, enums) -> array). type is "num", "bool" or "str".
Node = tuple[str, Callable[[Mapping[str, np.ndarray], Mapping[str, list]], Any], int, str]


class _Parser:
    def __init__(self, text: str, columns: Iterable[str]):
        self.toks = tokenize(text)
        self.i = 0
        self.columns = list(columns)
        self.depth = 0
        self.used: set[str] = set()

    @property
    def tok(self) -> Token:
        return self.toks[self.i]

    def take(self) -> Token:
        t = self.toks[self.i]
        self.i += 1
        return t

    def is_(self, kind: str, text: str | None = None) -> bool:
        t = self.tok
        return t.kind == kind and (text is None or t.text == text)

    def fail(self, what: str, tok: Token | None = None):
        tok = tok or self.tok
        got = "the end" if tok.kind == "end" else repr(tok.text)
        raise TriggerError(tok.pos, f"expected {what}, got {got}")

    def need(self, node: Node, kind: str, what: str) -> Node:
        if node[0] != kind:
            raise TriggerError(
                node[2], f"{what} needs {'a condition' if kind == 'bool' else 'a number'}, got {node[3]!r}"
            )
        return node

    def nest(self, tok: Token):
        self.depth += 1
        if self.depth > MAX_DEPTH:
            raise TriggerError(tok.pos, f"nested deeper than {MAX_DEPTH}")

    # -- grammar --------------------------------------------------------------------------------
    def parse(self) -> Node:
        node = self.expr()
        if not self.is_("end"):
            self.fail("'and', 'or', an operator or the end")
        return self.need(node, "bool", "a trigger")

    def expr(self) -> Node:
        left = self.and_()
        while self.is_("name", "or"):
            op = self.take()
            right = self.and_()
            a, b = self.need(left, "bool", "'or'")[1], self.need(right, "bool", "'or'")[1]
            left = ("bool", lambda c, e, a=a, b=b: a(c, e) | b(c, e), left[2], f"{left[3]} or {right[3]}")
            del op
        return left

    def and_(self) -> Node:
        left = self.not_()
        while self.is_("name", "and"):
            self.take()
            right = self.not_()
            a, b = self.need(left, "bool", "'and'")[1], self.need(right, "bool", "'and'")[1]
            left = ("bool", lambda c, e, a=a, b=b: a(c, e) & b(c, e), left[2], f"{left[3]} and {right[3]}")
        return left

    def not_(self) -> Node:
        if self.is_("name", "not"):
            t = self.take()
            self.nest(t)
            inner = self.need(self.not_(), "bool", "'not'")
            self.depth -= 1
            f = inner[1]
            return ("bool", lambda c, e, f=f: ~f(c, e), t.pos, f"not {inner[3]}")
        return self.compare()

    def compare(self) -> Node:
        left = self.sum_()
        if self.is_("op") and self.tok.text in COMPARE:
            op = self.take()
            right = self.sum_()
            if left[0] == "str" or right[0] == "str":
                return self._enum_compare(left, op, right)
            self.need(left, "num", f"{op.text!r}")
            self.need(right, "num", f"{op.text!r}")
            fn, a, b = COMPARE[op.text], left[1], right[1]
            return (
                "bool",
                lambda c, e, fn=fn, a=a, b=b: fn(a(c, e), b(c, e)),
                left[2],
                f"{left[3]} {op.text} {right[3]}",
            )
        return left

    def _enum_compare(self, left: Node, op: Token, right: Node) -> Node:
        col, name = (left, right) if right[0] == "str" else (right, left)
        if op.text not in ("==", "!=") or col[3] not in ENUM_COLUMNS or name[0] != "str":
            raise TriggerError(
                op.pos, f"a quoted name can only be compared with == or != to {' or '.join(ENUM_COLUMNS)}"
            )
        column, value, eq = col[3], name[3].strip("'\""), op.text == "=="

        def ev(c, e, column=column, value=value, eq=eq):
            names = list(e.get(column, []))
            if value not in names:  # a name this daemon does not have: never equal
                hit = np.zeros(len(c[column]), dtype=bool)
            else:
                hit = np.asarray(c[column]) == names.index(value)
            return hit if eq else ~hit

        return ("bool", ev, col[2], f"{column} {op.text} {name[3]}")

    def sum_(self) -> Node:
        left = self.unary()
        while self.is_("op", "+") or self.is_("op", "-"):
            op = self.take()
            right = self.unary()
            self.need(left, "num", f"{op.text!r}")
            self.need(right, "num", f"{op.text!r}")
            a, b = left[1], right[1]
            fn = (
                (lambda c, e, a=a, b=b: a(c, e) + b(c, e))
                if op.text == "+"
                else (lambda c, e, a=a, b=b: a(c, e) - b(c, e))
            )
            left = ("num", fn, left[2], f"{left[3]} {op.text} {right[3]}")
        return left

    def unary(self) -> Node:
        if self.is_("op", "-"):
            t = self.take()
            self.nest(t)
            inner = self.need(self.unary(), "num", "'-'")
            self.depth -= 1
            f = inner[1]
            return ("num", lambda c, e, f=f: -f(c, e), t.pos, f"-{inner[3]}")
        return self.atom()

    def atom(self) -> Node:
        t = self.tok
        if t.kind == "num":
            self.take()
            v = float(t.text)
            if not math.isfinite(v):
                raise TriggerError(t.pos, f"number {t.text[:20]} is not finite")
            return ("num", lambda c, e, v=v: v, t.pos, t.text)
        if t.kind == "str":
            self.take()
            return ("str", lambda c, e: None, t.pos, t.text)
        if t.kind == "op" and t.text == "(":
            self.take()
            self.nest(t)
            inner = self.expr()
            self.depth -= 1
            if not self.is_("op", ")"):
                self.fail("')'")
            self.take()
            return inner
        if t.kind == "name" and t.text == "abs":
            self.take()
            if not self.is_("op", "("):
                self.fail("'(' after abs")
            self.take()
            self.nest(t)
            inner = self.need(self.sum_(), "num", "abs()")
            self.depth -= 1
            if not self.is_("op", ")"):
                self.fail("')'")
            self.take()
            f = inner[1]
            return ("num", lambda c, e, f=f: np.abs(f(c, e)), t.pos, f"abs({inner[3]})")
        if t.kind == "name" and t.text not in KEYWORDS:
            if t.text not in self.columns:
                raise TriggerError(t.pos, f"unknown column {t.text!r} (columns: {', '.join(self.columns)})")
            self.take()
            self.used.add(t.text)
            name = t.text
            return ("num", lambda c, e, name=name: np.asarray(c[name], dtype=float), t.pos, name)
        self.fail("a number, a column, abs( or '('")
        raise AssertionError  # unreachable


@dataclass
class Trigger:
    text: str
    columns: tuple[str, ...]  # the columns it reads
    _fn: Callable

    def evaluate(self, cols: Mapping[str, np.ndarray], enums: Mapping[str, list] | None = None) -> np.ndarray:
        """One bool per tick of ``cols``."""
        n = len(next(iter(cols.values()))) if cols else 0
        with np.errstate(invalid="ignore"):
            out = self._fn(cols, enums or {})
        return np.broadcast_to(np.asarray(out, dtype=bool), (n,))


def parse_trigger(text: str, columns: Iterable[str]) -> Trigger:
    """The trigger ``text`` over ``columns``; TriggerError (naming the position) if it is outside
    the grammar, names an unknown column, or is not a condition."""
    if not isinstance(text, str) or not text.strip():
        raise TriggerError(0, "the trigger is empty")
    p = _Parser(text, columns)
    node = p.parse()
    return Trigger(text, tuple(sorted(p.used)), node[1])


class EdgeDetector:
    """The ticks where a condition becomes true (false → true), across frames."""

    def __init__(self):
        self.prev = True  # a condition already true when watching starts does not fire

    def rising(self, mask: np.ndarray) -> np.ndarray:
        if mask.size == 0:
            return np.empty(0, dtype=np.int64)
        before = np.concatenate(([self.prev], mask[:-1]))
        self.prev = bool(mask[-1])
        return np.flatnonzero(mask & ~before)
