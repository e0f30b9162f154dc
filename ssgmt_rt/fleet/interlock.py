"""``ssgmt fleet interlock``: the software rule "a fault on one axis stops the others".

A convenience, not a safety function: it runs in an ordinary process, reacts within its poll
period plus a command's round trip (tens of ms), and does nothing if it is not running. Hard
interlocks (emergency stop, the amplifiers' enable chain, the machine's door) are wired, in
hardware (docs/LAB.md).

It watches every axis: the ``event`` telemetry (a ``fault`` event trips at once) and a status poll
every ``interlock.poll_s`` (a lost event, and, with ``interlock.on_unavailable``, a daemon that
stopped answering). A trip sends ``interlock.action`` (``stop``: running axes go back to their rest
point and hold; ``disarm``: every armed or running axis ramps to safe, amplifier off) to the other
axes, once per trip; the tripped axis re-arms the rule when it is seen healthy again.
"""

from __future__ import annotations

import signal
import sys
import threading
import time

import zmq

from ssgmt_rt.fleet.file import Axis, Fleet
from ssgmt_rt.fleet.ops import on_axes

ACTS_ON = {"stop": ("running", "experiment"), "disarm": ("armed", "running", "experiment")}


def _say(text: str) -> None:
    print(f"{time.strftime('%H:%M:%S')} interlock: {text}", flush=True)


class Interlock:
    def __init__(self, fleet: Fleet, axes: list[Axis]):
        self.fleet = fleet
        self.axes = axes
        self.cfg = fleet.interlock
        self.tripped: dict[str, str] = {}  # axis → why, while it is not healthy again
        self.states: dict[str, str] = {}
        self.trips = 0

    def trip(self, axis: str, why: str) -> None:
        if axis in self.tripped:
            return
        self.tripped[axis] = why
        self.trips += 1
        action = self.cfg.action
        others = [a for a in self.axes if a.name != axis]
        _say(f"{axis}: {why}: {action} on {', '.join(a.name for a in others) or 'no other axis'}")

        def act(c, ax):
            st = c.status()
            if st.get("state") not in ACTS_ON[action]:
                return {"state": st.get("state"), "action": "none needed"}
            return c.call(action)

        for o in on_axes(others, act, self.fleet.timeout_s):
            _say(f"  {o.axis}: " + (f"{o.result}" if o.ok else f"{o.code}: {o.error}"))

    def poll(self) -> None:
        for o in on_axes(
            self.axes, lambda c, ax: c.status(), min(self.fleet.timeout_s, 2.0), verify=False, observer=True
        ):
            if not o.ok:
                if self.cfg.on_unavailable:
                    self.trip(o.axis, f"{o.code} ({o.error})")
                continue
            st = o.result.get("state")
            self.states[o.axis] = st
            if st == "fault":
                self.trip(o.axis, f"fault: {o.result.get('fault')}")
            elif o.axis in self.tripped:
                _say(f"{o.axis}: healthy again ({st}): the rule is armed for it")
                del self.tripped[o.axis]

    def run(self, stop: threading.Event, duration_s: float | None = None) -> int:
        ctx = zmq.Context()
        subs = {}
        poller = zmq.Poller()
        try:
            for ax in self.axes:
                c = ax.client(self.fleet.timeout_s, observer=True, context=ctx)
                s = c.subscribe(["event"])
                subs[s.sock] = (ax.name, s)
                poller.register(s.sock, zmq.POLLIN)
            _say(
                f"watching {', '.join(a.name for a in self.axes)}; a fault on one: "
                f"{self.cfg.action} the others"
            )
            end = None if duration_s is None else time.monotonic() + duration_s
            next_poll = 0.0
            while not stop.is_set() and (end is None or time.monotonic() < end):
                for sock, _ in poller.poll(int(self.cfg.poll_s * 1000)):
                    name, s = subs[sock]
                    m = s.next(0)
                    if m is not None and m.get("kind") == "fault":
                        self.trip(name, f"fault event: {m.get('cause')}")
                if time.monotonic() >= next_poll:
                    next_poll = time.monotonic() + self.cfg.poll_s
                    self.poll()
        finally:
            for _, s in subs.values():
                s.close()
            ctx.destroy(0)
        _say(f"stopped ({self.trips} trips)")
        return 0


def run_interlock(fleet: Fleet, axes: list[Axis], duration_s: float | None = None) -> int:
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
    if len(axes) < 2:
        print("ssgmt fleet interlock: note: one axis only: there is no other axis to stop", file=sys.stderr)
    return Interlock(fleet, axes).run(stop, duration_s)
