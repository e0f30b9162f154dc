"""The dashboard's HTTP and WebSocket server (aiohttp).

Routes (every one needs the session cookie; ``/?token=T`` exchanges the printed token for it):

    GET  /                      the page (static/index.html)
    GET  /static/NAME           its scripts and styles (a fixed list, shipped in the package)
    GET  /ws?axis=X             WebSocket: a ``hello`` snapshot of axis X (default: the first),
                                then ``update`` at update_hz; each carries every axis's state
    GET  /api/recording?t0_s=A&t1_s=B&format=npz|csv&axis=X   the full-rate ticks of that window
    POST /api/command/NAME?axis=X   arm | disarm | stop | reset | setpoint | track (a named
                                scenario); header X-CSRF-Token, body JSON; motion needs {"confirm": true}

One dashboard may watch several daemons (axes): each has its own feed, command client and status
poll; a browser watches one at a time (the page's axis picker) and sees the others' states.

No credentials: 401; a wrong token or CSRF token, a foreign Origin or Host: 403. Every response
carries a Content-Security-Policy that lets the page load and connect to its own origin only.
"""

from __future__ import annotations

import asyncio
import collections
import hmac
import itertools
import json
import logging
import math
import secrets
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from aiohttp import WSMsgType, web

from ssgmt_rt.service.client import Client, DaemonError, DaemonUnavailable
from ssgmt_rt.dashboard.feed import BrowserQueue, Feed
from ssgmt_rt.dashboard.settings import DashboardConfig, is_loopback

log = logging.getLogger("ssgmt_rt.dashboard")

STATIC_DIR = Path(__file__).resolve().parent / "static"
STATIC_FILES = {
    "index.html": "text/html",
    "app.js": "text/javascript",
    "style.css": "text/css",
    "uPlot.iife.min.js": "text/javascript",
    "uPlot.min.css": "text/css",
}
CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; object-src 'none'; base-uri 'none'; form-action 'self'; "
    "frame-ancestors 'none'"
)
COOKIE = "ssgmt_dashboard"
CSRF_HEADER = "X-CSRF-Token"
MAX_SESSIONS = 64
ACTIONS = ("arm", "disarm", "stop", "reset", "setpoint", "track")
MOTION = ("arm", "setpoint", "track")  # these need {"confirm": true}
HTTP_OF_CODE = {
    "forbidden": 403,
    "illegal_state": 409,
    "timeout": 504,
    "unavailable": 503,
    "not_supported": 501,
}


class DashboardClient(Client):
    """A daemon client whose request ids read ``dashboard:N``: the daemon's command log then names
    the dashboard, and the dashboard's log names the browser behind each id."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self._ids = (f"dashboard:{n}" for n in itertools.count(1))

    def call_with_id(self, cmd: str, **args) -> tuple[str, Any]:
        rid = next(self._ids)
        self._check_endpoint()
        from ssgmt_rt.service.protocol import encode_request

        self._send([b"", encode_request(cmd, args, rid)], cmd, self.timeout_s)
        return rid, self._wait(rid, cmd, self.timeout_s)


class Commander:
    """The command client, used from one worker thread (a ZeroMQ socket belongs to one thread)."""

    def __init__(self, factory: Callable[[], DashboardClient]):
        self._factory = factory
        self._client: DashboardClient | None = None
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="dashboard-commands")

    def _call(self, cmd: str, args: dict) -> tuple[str, Any]:
        if self._client is None:
            self._client = self._factory()
        return self._client.call_with_id(cmd, **args)

    async def call(self, cmd: str, **args) -> tuple[str, Any]:
        return await asyncio.get_running_loop().run_in_executor(self._pool, self._call, cmd, args)

    def close(self) -> None:
        if self._client is not None:
            self._pool.submit(self._client.close).result(5)
        self._pool.shutdown(wait=False)


@dataclass
class Session:
    sid: str
    csrf: str
    remote: str
    created: float = field(default_factory=time.time)


def _clean(obj: Any) -> Any:
    """JSON-safe: NaN/inf → null, bytes → length, numpy scalars → Python."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, (bytes, bytearray)):
        return f"<{len(obj)} bytes>"
    if hasattr(obj, "item"):
        return _clean(obj.item())
    return obj


def dumps(obj: Any) -> str:
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False)
    except (ValueError, TypeError):
        return json.dumps(_clean(obj), separators=(",", ":"), allow_nan=False)


def _status_summary(st: dict) -> dict:
    loop = st.get("loop") or {}
    return {
        "state": st.get("state"),
        "mode": st.get("mode"),
        "activity": st.get("activity"),
        "fault": st.get("fault"),
        "output_on": st.get("output_on"),
        "rate_hz": loop.get("rate_hz"),
        "warnings": loop.get("warnings"),
        "rig": (st.get("rig") or {}).get("name"),
        "simulated": (st.get("rig") or {}).get("simulated"),
        "pid": (st.get("daemon") or {}).get("pid"),
        "curve": (st.get("security") or {}).get("curve"),
    }


@dataclass
class AxisView:
    """One daemon the dashboard watches: its telemetry feed, its command client and the role its
    key has there (None: unknown, the daemon decides)."""

    name: str
    feed: Feed
    commander: Commander | None
    role: str | None = None
    browsers: set = field(default_factory=set)
    status_fresh: bool = False

    def summary(self) -> dict:
        st = self.feed.status or {}
        return {
            "state": "unavailable" if st.get("error") else (self.feed.state or st.get("state")),
            "mode": self.feed.mode or st.get("mode"),
            "fault": st.get("fault"),
            "error": st.get("error") or self.feed.reader_error,
        }


class Dashboard:
    def __init__(
        self,
        cfg: DashboardConfig,
        axes: list[AxisView],
        token: str,
        *,
        scenarios: dict[str, Path] | None = None,
        warnings: list[str] | None = None,
        status_interval_s: float = 1.0,
    ):
        if not axes:
            raise ValueError("a dashboard needs at least one axis")
        self.cfg = cfg
        self.axes = {a.name: a for a in axes}
        if len(self.axes) != len(axes):
            raise ValueError("two axes of the same name")
        self.token = token
        self.scenarios = dict(scenarios or {})
        self.warnings = list(warnings or [])
        self.status_interval_s = status_interval_s
        self.sessions: collections.OrderedDict[str, Session] = collections.OrderedDict()
        self.sockets: set[web.WebSocketResponse] = set()
        self.actions = 0
        self._tasks: list[asyncio.Task] = []
        self.app = web.Application(client_max_size=64 * 1024)
        self.app.on_response_prepare.append(self._headers)
        self.app.router.add_get("/", self.index)
        self.app.router.add_get("/static/{name}", self.static)
        self.app.router.add_get("/ws", self.websocket)
        self.app.router.add_get("/api/recording", self.recording)
        self.app.router.add_post("/api/command/{name}", self.command)
        self.app.on_startup.append(self._start)
        self.app.on_cleanup.append(self._cleanup)

    @property
    def first(self) -> AxisView:
        return next(iter(self.axes.values()))

    @property
    def feed(self) -> Feed:
        """The first axis's feed (a dashboard of one daemon: its only one)."""
        return self.first.feed

    @property
    def browsers(self) -> set:
        return {q for a in self.axes.values() for q in a.browsers}

    def controls(self, axis: AxisView) -> bool:
        return self.cfg.allow_commands and axis.commander is not None and axis.role != "observer"

    def axis_of(self, request: web.Request) -> AxisView:
        name = request.query.get("axis")
        if name is None:
            return self.first
        if name not in self.axes:
            raise _error(404, "not_found", f"axis: {name[:40]!r} is not one of {', '.join(self.axes)}")
        return self.axes[name]

    # -- lifecycle -------------------------------------------------------------------------------------
    async def _start(self, app) -> None:
        for a in self.axes.values():
            a.feed.start()
        self._tasks = [asyncio.create_task(self._broadcast())]
        self._tasks += [asyncio.create_task(self._poll_status(a)) for a in self.axes.values()]

    async def _cleanup(self, app) -> None:
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        for ws in list(self.sockets):
            await ws.close()
        loop = asyncio.get_running_loop()
        for a in self.axes.values():
            await loop.run_in_executor(None, a.feed.stop)
            if a.commander is not None:
                a.commander.close()

    def axes_summary(self) -> dict:
        return {name: a.summary() for name, a in self.axes.items()}

    async def _broadcast(self) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / self.cfg.update_hz
        due = loop.time()
        while True:
            due += period
            await asyncio.sleep(max(0.0, due - loop.time()))
            if loop.time() - due > period:
                due = loop.time()  # fell behind: skip, never burst
            summary = self.axes_summary() if len(self.axes) > 1 else None
            for a in self.axes.values():
                upd = a.feed.take_update()
                upd["axis"] = a.name
                if a.status_fresh:
                    upd["status"] = a.feed.status
                    a.status_fresh = False
                if summary is not None:
                    upd["axes"] = summary
                if not a.browsers:
                    continue
                upd["t_wall_sent"] = time.time()
                text = dumps(upd)
                for q in list(a.browsers):
                    q.put(text)

    async def _poll_status(self, axis: AxisView) -> None:
        if axis.commander is None:
            return
        while True:
            try:
                _, st = await axis.commander.call("status")
                axis.feed.status = _status_summary(st)
                named = st.get("axis")
                if named is not None and named != axis.name:  # a miswired config or fleet file
                    axis.feed.status = {
                        "error": f"this daemon names its axis {named!r} (daemon.axis), not {axis.name!r}"
                    }
            except (DaemonUnavailable, DaemonError) as exc:
                axis.feed.status = {"error": str(exc)}
            except Exception as exc:  # e.g. a key the daemon refuses: shown, not fatal
                axis.feed.status = {"error": f"{type(exc).__name__}: {exc}"}
            axis.status_fresh = True
            await asyncio.sleep(self.status_interval_s)

    # -- access ----------------------------------------------------------------------------------------
    async def _headers(self, request: web.Request, response: web.StreamResponse) -> None:
        h = response.headers
        h["Content-Security-Policy"] = CSP
        h["X-Content-Type-Options"] = "nosniff"
        h["Referrer-Policy"] = "no-referrer"
        h["X-Frame-Options"] = "DENY"
        h["Cache-Control"] = "no-store"
        h["Cross-Origin-Opener-Policy"] = "same-origin"
        h["Cross-Origin-Resource-Policy"] = "same-origin"

    def _check_host(self, request: web.Request) -> None:
        # DNS rebinding: on a loopback bind only a loopback Host is ours
        if is_loopback(self.cfg.bind):
            host = (
                (request.host or "").rsplit(":", 1)[0]
                if not (request.host or "").startswith("[")
                else (request.host or "").split("]")[0] + "]"
            )
            if not is_loopback(host):
                raise _error(403, "forbidden", f"Host {request.host!r} is not this dashboard's (loopback)")

    def _check_origin(self, request: web.Request) -> None:
        origin = request.headers.get("Origin")
        expected = f"{request.scheme}://{request.host}"
        if origin != expected:
            raise _error(403, "forbidden", f"Origin {origin!r} is not this page's ({expected})")

    def session_of(self, request: web.Request) -> Session | None:
        sid = request.cookies.get(COOKIE)
        return self.sessions.get(sid) if sid else None

    def _require(self, request: web.Request) -> Session:
        self._check_host(request)
        s = self.session_of(request)
        if s is None:
            if "token" in request.query:
                raise _error(403, "forbidden", "wrong token (use the URL `ssgmt dashboard` printed)")
            raise _error(
                401, "unauthorized", "no session: open the URL with the token that `ssgmt dashboard` printed"
            )
        return s

    def _new_session(self, request: web.Request) -> Session:
        s = Session(secrets.token_urlsafe(32), secrets.token_urlsafe(32), request.remote or "?")
        self.sessions[s.sid] = s
        while len(self.sessions) > MAX_SESSIONS:
            self.sessions.popitem(last=False)
        log.info("new session %s from %s", s.sid[:8], s.remote)
        return s

    # -- pages -------------------------------------------------------------------------------------------
    async def index(self, request: web.Request) -> web.StreamResponse:
        self._check_host(request)
        token = request.query.get("token")
        if token is not None:
            if not hmac.compare_digest(token.encode(), self.token.encode()):
                raise _error(403, "forbidden", "wrong token (use the URL `ssgmt dashboard` printed)")
            s = self._new_session(request)
            resp = web.Response(status=303, headers={"Location": "/"})
            resp.set_cookie(COOKIE, s.sid, httponly=True, samesite="Strict", secure=self.cfg.tls, path="/")
            return resp
        self._require(request)
        return self._file("index.html")

    async def static(self, request: web.Request) -> web.StreamResponse:
        self._require(request)
        name = request.match_info["name"]
        if name not in STATIC_FILES:
            raise _error(404, "not_found", f"no such file: {name}")
        return self._file(name)

    def _file(self, name: str) -> web.Response:
        return web.Response(
            body=(STATIC_DIR / name).read_bytes(), content_type=STATIC_FILES[name], charset="utf-8"
        )

    # -- telemetry --------------------------------------------------------------------------------------
    async def websocket(self, request: web.Request) -> web.StreamResponse:
        s = self._require(request)
        self._check_origin(request)
        axis = self.axis_of(request)
        if len(self.browsers) >= self.cfg.max_browsers:
            raise _error(
                503,
                "unavailable",
                f"{len(self.browsers)} browsers connected (dashboard.max_browsers = {self.cfg.max_browsers})",
            )
        ws = web.WebSocketResponse(heartbeat=30.0, max_msg_size=4096)
        await ws.prepare(request)
        q = BrowserQueue(self.cfg.queue_updates)
        hello = axis.feed.snapshot()
        hello.update(
            axis=axis.name,
            axes=self.axes_summary(),
            controls=self.controls(axis),
            csrf=s.csrf,
            role=axis.role,
            scenarios=sorted(self.scenarios),
            warnings=self.warnings,
            update_hz=self.cfg.update_hz,
            queue_updates=self.cfg.queue_updates,
            motion=list(MOTION),
        )
        await ws.send_str(dumps(hello))
        axis.browsers.add(q)
        self.sockets.add(ws)
        sender = asyncio.create_task(self._send(ws, q))
        try:
            async for msg in ws:
                if msg.type == WSMsgType.ERROR:
                    break  # the page sends nothing the server acts on
        finally:
            axis.browsers.discard(q)
            self.sockets.discard(ws)
            sender.cancel()
            await asyncio.gather(sender, return_exceptions=True)
        return ws

    async def _send(self, ws: web.WebSocketResponse, q: BrowserQueue) -> None:
        told = 0
        while not ws.closed:
            text = await q.get()
            await ws.send_str(text)
            if q.dropped != told:
                told = q.dropped
                await ws.send_str(dumps({"type": "queue", "dropped": told, "maxlen": q.maxlen}))

    async def recording(self, request: web.Request) -> web.StreamResponse:
        self._require(request)
        feed = self.axis_of(request).feed
        q = request.query
        args = {}
        for key in ("t0_s", "t1_s"):
            try:
                args[key] = float(q[key])
            except KeyError:
                raise _error(400, "bad_argument", f"{key}: is required") from None
            except ValueError:
                raise _error(400, "bad_argument", f"{key}: must be a number, got {q[key]!r}") from None
            if not math.isfinite(args[key]):
                raise _error(400, "bad_argument", f"{key}: must be finite, got {q[key]!r}")
        if args["t1_s"] <= args["t0_s"]:
            raise _error(
                400, "out_of_range", f"t1_s: must be > t0_s ({args['t0_s']:g}), got {args['t1_s']:g}"
            )
        fmt = q.get("format", "npz")
        if fmt not in ("npz", "csv"):
            raise _error(400, "bad_argument", f"format: must be one of 'npz', 'csv', got {fmt!r}")
        data, enums = feed.window(args["t0_s"], args["t1_s"])
        if not data or not len(data.get("t_s", ())):
            kept = feed.kept_range()
            where = f"kept: {kept[0]:.3f} .. {kept[1]:.3f} s" if kept else "nothing kept yet"
            raise _error(
                404,
                "not_found",
                f"no ticks in [{args['t0_s']:g}, {args['t1_s']:g}] s "
                f"({where}; dashboard.history_s = {self.cfg.history_s:g})",
            )
        from ssgmt_rt.service.recording import save_recording

        name = f"ssgmt-dashboard-{self.axis_of(request).name}-{args['t0_s']:.3f}-{args['t1_s']:.3f}.{fmt}"
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / name
            save_recording(path, data, enums)
            body = path.read_bytes()
        return web.Response(
            body=body,
            content_type="application/octet-stream",
            headers={"Content-Disposition": f'attachment; filename="{name}"'},
        )

    # -- commands ---------------------------------------------------------------------------------------
    async def command(self, request: web.Request) -> web.StreamResponse:
        s = self._require(request)
        self._check_origin(request)
        sent = request.headers.get(CSRF_HEADER, "")
        if not hmac.compare_digest(sent.encode(), s.csrf.encode()):
            raise _error(403, "forbidden", f"missing or wrong {CSRF_HEADER} header")
        name = request.match_info["name"]
        axis = self.axis_of(request)
        if not self.cfg.allow_commands or axis.commander is None:
            raise _error(403, "forbidden", "commands are off (dashboard.allow_commands: false)")
        if name not in ACTIONS:
            raise _error(404, "unknown_command", f"{name}: not a dashboard action ({', '.join(ACTIONS)})")
        try:
            body = await request.json() if request.can_read_body else {}
        except (ValueError, UnicodeDecodeError):
            raise _error(400, "bad_request", "the body must be JSON") from None
        if not isinstance(body, dict):
            raise _error(400, "bad_request", "the body must be a JSON object")
        if name in MOTION and body.get("confirm") is not True:
            raise _error(400, "bad_argument", f"confirm: {name} moves the tool: send confirm: true")
        args: dict[str, Any] = {}
        label = name
        if name == "setpoint":
            um = body.get("um")
            if isinstance(um, bool) or not isinstance(um, (int, float)) or not math.isfinite(um):
                raise _error(400, "bad_argument", f"um: must be a finite number, got {um!r}")
            args["um"] = float(um)
            label = f"setpoint {um:g} um"
        elif name == "track":
            scen = body.get("scenario")
            if scen not in self.scenarios:
                raise _error(
                    400,
                    "bad_argument",
                    f"scenario: {scen!r} is not one of {', '.join(sorted(self.scenarios)) or '(none)'}",
                )
            from ssgmt_rt.config import ConfigError
            from ssgmt_rt.experiments.scenario import load_scenario

            try:
                sc = load_scenario(self.scenarios[scen])
            except ConfigError as exc:
                raise _error(400, "bad_argument", f"scenario {scen}: {exc}") from None
            args = {"trajectory": dict(sc.trajectory), "label": f"scenario {scen} (dashboard)"}
            label = f"track scenario {scen}"
        who = f"browser {s.remote} (session {s.sid[:8]})"
        label = f"axis {axis.name}: {label}"
        self.actions += 1
        try:
            rid, result = await axis.commander.call(name, **args)
        except DaemonError as exc:
            log.warning("%s by %s: refused: %s: %s", label, who, exc.code, exc.message)
            return web.json_response(
                {"ok": False, "error": {"code": exc.code, "message": exc.message}},
                status=HTTP_OF_CODE.get(exc.code, 400),
                dumps=dumps,
            )
        except DaemonUnavailable as exc:
            log.warning("%s by %s: no daemon: %s", label, who, exc)
            return web.json_response(
                {"ok": False, "error": {"code": "unavailable", "message": str(exc)}}, status=503, dumps=dumps
            )
        log.info("%s by %s: done (request %s)", label, who, rid)
        return web.json_response({"ok": True, "result": result, "request": rid}, dumps=dumps)


def _error(status: int, code: str, message: str) -> web.HTTPException:
    cls = {
        400: web.HTTPBadRequest,
        401: web.HTTPUnauthorized,
        403: web.HTTPForbidden,
        404: web.HTTPNotFound,
        503: web.HTTPServiceUnavailable,
    }[status]
    return cls(
        text=dumps({"ok": False, "error": {"code": code, "message": message}}),
        content_type="application/json",
    )
