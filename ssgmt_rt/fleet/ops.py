"""One command on several axes at once: a thread per axis, each with its own client; every
axis's outcome is kept (a failure on one never hides the others). Before a command the daemon's
``ping`` must name the axis the fleet file expects (else ``miswired``: nothing is sent)."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from ssgmt_rt.fleet.file import Axis

UNAVAILABLE, MISWIRED = "unavailable", "miswired"


@dataclass
class Outcome:
    axis: str
    ok: bool
    result: Any = None
    code: str = ""  # unavailable | miswired | the daemon's error code | error
    error: str = ""
    elapsed_s: float = 0.0
    extra: dict = field(default_factory=dict)

    def as_json(self) -> dict:
        d = {"ok": self.ok, "elapsed_s": round(self.elapsed_s, 4)}
        if self.ok:
            d["result"] = self.result
        else:
            d["error"] = {"code": self.code, "message": self.error}
        return d


def check_axis(client, axis: Axis) -> None:
    """The daemon at this axis's endpoint must say it is this axis."""
    got = client.ping().get("axis")
    if got != axis.name:
        raise Miswired(
            f"the daemon at {axis.command_endpoint} is axis {got!r}, the fleet file says {axis.name!r}"
        )


class Miswired(Exception):
    pass


def on_axes(
    axes: list[Axis],
    fn: Callable[[Any, Axis], Any],
    timeout_s: float = 3.0,
    verify: bool = True,
    observer: bool = False,
) -> list[Outcome]:
    """``fn(client, axis)`` for every axis in parallel; the outcomes in the axes' order."""
    from ssgmt_rt.service.client import DaemonError, DaemonUnavailable

    out: list[Outcome | None] = [None] * len(axes)

    def work(i: int, ax: Axis) -> None:
        t0 = time.monotonic()
        try:
            with ax.client(timeout_s, observer=observer) as c:
                if verify:
                    check_axis(c, ax)
                res = Outcome(ax.name, True, fn(c, ax))
        except DaemonUnavailable as exc:
            res = Outcome(ax.name, False, code=UNAVAILABLE, error=str(exc))
        except Miswired as exc:
            res = Outcome(ax.name, False, code=MISWIRED, error=str(exc))
        except DaemonError as exc:
            res = Outcome(ax.name, False, code=exc.code, error=exc.message)
        except Exception as exc:  # one axis's surprise stays that axis's row
            res = Outcome(ax.name, False, code="error", error=f"{type(exc).__name__}: {exc}"[:300])
        res.elapsed_s = time.monotonic() - t0
        out[i] = res

    threads = [
        threading.Thread(target=work, args=(i, ax), name=f"fleet-{ax.name}", daemon=True)
        for i, ax in enumerate(axes)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout_s * 3 + 5)
    return [
        o if o is not None else Outcome(ax.name, False, code=UNAVAILABLE, error="no answer")
        for o, ax in zip(out, axes)
    ]
