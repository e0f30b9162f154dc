"""``ssgmt capture``: a triggered capture, a client of the telemetry like the recorder. A window of
``pre_s`` before and ``post_s`` after each trigger goes into the archive as a run file of kind
``capture``. Triggers: an expression of the trigger language (ssgmt_rt.archive.trigger) firing
on the tick it becomes true, a state entered (``--on-state``, the same as
``--trigger "state == 'NAME'"``), or an event kind (``--on-event``). One capture at a time: a
trigger while the post-trigger window is still being filled is ignored."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from ssgmt_rt.archive.ring import Ring
from ssgmt_rt.archive.runfile import git_commit, serials_of, wall_iso, write_window
from ssgmt_rt.archive.trigger import EdgeDetector, Trigger


@dataclass
class Fired:
    tick: int
    why: str
    t_wall: float


def capture(
    client,
    folder: Path,
    *,
    trigger: Trigger | None = None,
    on_event: str | None = None,
    pre_s: float = 0.2,
    post_s: float = 0.5,
    repeat: int = 1,
    timeout_s: float = math.inf,
    hwm: int = 500_000,
    on_file: Callable[[Path], None] | None = None,
    ready: Callable[[], None] | None = None,
    clock=time.monotonic,
) -> list[Path]:
    """Capture up to ``repeat`` windows (0: until ``timeout_s``); the files written."""
    from ssgmt_rt import __version__
    from ssgmt_rt.service.protocol import STATE_COLUMNS

    sub = client.subscribe(["state", "event"], hwm=hwm)
    try:
        st = client.call("status", timeout_s=5.0)
        rate = float(st["loop"]["rate_hz"])
        period = 1.0 / rate
        ring = Ring(STATE_COLUMNS, int(math.ceil((pre_s + post_s + 2.0) * rate)))
        pre, post = int(round(pre_s * rate)), int(round(post_s * rate))
        models, rig = st.get("models") or {}, st.get("rig") or {}
        context = {
            "package_version": __version__,
            "git_commit": git_commit(),
            "daemon_version": (st.get("daemon") or {}).get("version"),
            "config_path": (st.get("daemon") or {}).get("config"),
            "models_path": models.get("path"),
            "models_sha256": models.get("sha256"),
            "rig_name": rig.get("name"),
            "rig": rig,
            "rig_serials": serials_of(rig.get("identity")),
            "axis": st.get("axis") or "",
            "rate_hz": rate,
        }
        edge = EdgeDetector()
        pending: Fired | None = None
        files: list[Path] = []
        enums: dict = {}
        next_tick = None
        gaps: list[tuple[int, int]] = []
        end = clock() + timeout_s
        if ready is not None:
            ready()
        while clock() < end and (repeat == 0 or len(files) < repeat):
            msg = sub.next(0.1)
            if msg is None:
                continue
            if msg["topic"] == "event":
                if on_event and msg.get("kind") == on_event and pending is None:
                    t_s = msg.get("t_s")
                    tick = int(round(t_s * rate)) if isinstance(t_s, (int, float)) else (next_tick or 0)
                    pending = Fired(tick, f"event {on_event}", time.time())
                continue
            if msg["topic"] != "state" or not msg["n"]:
                continue
            cols = msg["cols"]
            enums = msg.get("enums") or enums
            tick0 = int(msg["tick0"])
            if next_tick is not None and tick0 > next_tick:
                gaps.append((next_tick, tick0 - next_tick))
            next_tick = tick0 + int(msg["n"])
            ring.append(cols)
            if trigger is not None:
                hits = edge.rising(trigger.evaluate(cols, enums))
                if hits.size and pending is None:
                    pending = Fired(int(cols["tick"][hits[0]]), f"trigger {trigger.text}", time.time())
            if pending is not None and next_tick > pending.tick + post:
                win = ring.window(pending.tick - pre, pending.tick + post + 1)
                ticks = win["tick"]
                lo = int(ticks[0]) if ticks.size else pending.tick
                hi = int(ticks[-1]) if ticks.size else pending.tick
                attrs = {
                    "label": pending.why,
                    "trigger": trigger.text if trigger else "",
                    "on_event": on_event or "",
                    "outcome": "captured",
                    "trigger_tick": pending.tick,
                    "trigger_t_s": pending.tick * period,
                    "trigger_wall": pending.t_wall,
                    "trigger_wall_iso": wall_iso(pending.t_wall),
                    "start_tick": lo,
                    "stop_tick": hi + 1,
                    "start_wall": pending.t_wall - (pending.tick - lo) * period,
                    "start_wall_iso": wall_iso(pending.t_wall - (pending.tick - lo) * period),
                    "pre_s": (pending.tick - lo) * period,
                    "post_s": (hi - pending.tick) * period,
                    "pre_s_configured": pre_s,
                    "post_s_configured": post_s,
                    **context,
                }
                path = write_window(
                    folder,
                    "capture",
                    STATE_COLUMNS,
                    win,
                    attrs,
                    enums=enums,
                    gaps=[g for g in gaps if lo <= g[0] <= hi],
                    t_wall=pending.t_wall,
                    period_s=period,
                )
                files.append(path)
                if on_file is not None:
                    on_file(path)
                pending = None
        return files
    finally:
        sub.close()
