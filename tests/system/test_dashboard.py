"""``ssgmt dashboard``: the access rules (token → cookie, CSRF, Origin, Host, CSP, bind), the
decimation to min/max envelopes, the per-browser bounded queues, and the server on a real daemon
(IPC as operator; CurveZMQ with an observer key, which the daemon refuses any command).

The server runs in this process on aiohttp's test server: real HTTP and WebSockets on loopback.
"""

from __future__ import annotations

import asyncio
import hashlib
import html.parser
import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from aiohttp import WSServerHandshakeError
from aiohttp.test_utils import TestClient, TestServer

from daemon_harness import Running, free_port, nodeid, read_yaml, record, run_cli, sim_config
from ssgmt_rt.config import ConfigError
from ssgmt_rt.dashboard import load_settings
from ssgmt_rt.dashboard.feed import TRACES, BrowserQueue, Envelope, Feed
from ssgmt_rt.dashboard.run import build
from ssgmt_rt.dashboard.server import CSP, CSRF_HEADER, STATIC_DIR
from ssgmt_rt.dashboard.settings import check_access

TOKEN = "test-token-0123456789"


# -- helpers -------------------------------------------------------------------------------------------
def dashboard(tmp: Path, config: dict | None = None, **section):
    config = dict(config) if config is not None else {"daemon": {"runtime_dir": str(tmp / "nodaemon")}}
    cfg = load_settings({**config, "dashboard": section})
    dash, _, _ = build(config, cfg, token=TOKEN, status_interval_s=0.2)
    return dash


def run(dash, fn, timeout_s: float = 60.0):
    """``fn(client, origin)`` against ``dash`` served on 127.0.0.1."""

    async def main():
        server = TestServer(dash.app, host="127.0.0.1")
        async with TestClient(server) as client:
            origin = f"http://127.0.0.1:{server.port}"
            return await asyncio.wait_for(fn(client, origin), timeout_s)

    return asyncio.run(main())


async def login(client) -> None:
    r = await client.get(f"/?token={TOKEN}", allow_redirects=False)
    assert r.status == 303


async def until(ws, pred, timeout_s: float = 20.0) -> dict:
    """WebSocket messages until ``pred(msg)``; that message."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        msg = await ws.receive_json(timeout=max(0.1, end - time.monotonic()))
        if pred(msg):
            return msg
    raise AssertionError("no such message")


async def hello(client, origin) -> tuple:
    ws = await client.ws_connect("/ws", origin=origin)
    return ws, await until(ws, lambda m: m["type"] == "hello")


# -- vendored files ---------------------------------------------------------------------------------
def test_vendored_files_match_their_recorded_checksums():
    table = (STATIC_DIR / "VENDORED.md").read_text()
    rows = re.findall(r"^\| `([^`]+)` \| (\S+) \| (\S+) \|.*\| `([0-9a-f]{64})` \|$", table, re.M)
    assert {r[0] for r in rows} == {"uPlot.iife.min.js", "uPlot.min.css", "uPlot.LICENSE"}
    for name, package, version, sha in rows:
        assert hashlib.sha256((STATIC_DIR / name).read_bytes()).hexdigest() == sha, name
        assert (package, version) == ("uplot", "1.6.32")
    assert "MIT License" in (STATIC_DIR / "uPlot.LICENSE").read_text()
    assert "v1.6.32" in (STATIC_DIR / "uPlot.iife.min.js").read_text()[:200]


class _Inline(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.found: list[str] = []
        self._in_script = False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "style":
            self.found.append("<style>")
        if tag == "script" and not a.get("src"):
            self.found.append("inline <script>")
        if tag in ("script", "link") and re.match(r"^(https?:)?//", a.get("src") or a.get("href") or ""):
            self.found.append(f"external {a}")
        self.found += [f"{tag} {k}=" for k in a if k == "style" or k.startswith("on")]


def test_the_page_loads_nothing_inline_or_from_elsewhere():
    p = _Inline()
    p.feed((STATIC_DIR / "index.html").read_text())
    assert p.found == []
    js = (STATIC_DIR / "app.js").read_text()
    assert not re.search(r"innerHTML|eval\(|new Function|https?://", js)


# -- envelopes, feed, queues --------------------------------------------------------------------------
def test_envelope_gives_min_max_per_bucket_holds_the_open_one_and_marks_holes():
    env = Envelope(0.01, columns=("a", "b"))
    tick = np.arange(25)
    a = np.sin(tick * 0.7) * tick
    out = env.push(tick * 1e-3, {"a": a, "b": np.full(25, np.nan)})
    assert out["t_s"] == pytest.approx([0.0, 0.01])  # 20..24: still open
    assert out["min"]["a"] == pytest.approx([a[:10].min(), a[10:20].min()])
    assert out["max"]["a"] == pytest.approx([a[:10].max(), a[10:20].max()])
    assert out["min"]["b"] == [None, None] and out["max"]["b"] == [None, None]
    # ticks 25..29, then 30 lost ticks, then 60..70: the open bucket closes with its earlier part,
    # one empty bucket marks the hole, bucket 70.. stays open
    tick2 = np.concatenate([np.arange(25, 30), np.arange(60, 71)])
    a2 = -tick2.astype(float)
    out = env.push(tick2 * 1e-3, {"a": a2})
    assert out["t_s"] == pytest.approx([0.02, 0.03, 0.06])
    assert out["max"]["a"][0] == pytest.approx(max(a[20:].max(), a2[:5].max()))
    assert out["min"]["a"][0] == pytest.approx(min(a[20:].min(), a2[:5].min()))
    assert out["min"]["a"][1] is None and out["max"]["a"][1] is None
    assert out["min"]["a"][2] == pytest.approx(-69) and out["max"]["a"][2] == pytest.approx(-60)


def _frame(tick0: int, n: int, seq: int, dropped: int = 0) -> dict:
    tick = np.arange(tick0, tick0 + n)
    t = tick * 1e-3
    cols = {
        "tick": tick,
        "t_s": t,
        "state": np.full(n, 2, np.uint8),
        "mode": np.full(n, 2, np.uint8),
        "late_us": np.full(n, 50.0, np.float32),
        "compute_us": np.full(n, 120.0, np.float32),
    }
    for c in TRACES:
        cols.setdefault(c, np.sin(2 * np.pi * 3 * t) * 20 + 40)
    return {
        "topic": "state",
        "seq": seq,
        "tick0": tick0,
        "n": n,
        "t_s": float(t[-1]),
        "t_wall0": 1e9 + tick0 * 1e-3,
        "dropped_ticks": dropped,
        "cols": cols,
        "enums": {
            "state": ["idle", "armed", "running", "experiment", "fault", "off"],
            "mode": ["open_loop", "feedforward", "hybrid", "hybrid_feedback"],
        },
    }


class _Counted:  # what a Subscription counted (ssgmt_rt.service.client.Subscription)
    gaps, lost, lost_ticks = 1, 3, 6


def test_feed_sends_a_browser_few_points_per_second_yet_keeps_the_extremes():
    feed = Feed(lambda: None, bucket_s=0.01, history_s=60)
    values = {c: 0 for c in TRACES}
    ups = []
    for i in range(1000):  # 2 s at 1 kHz in 2 ms frames
        feed.ingest(_frame(2 * i, 2, i, dropped=4), _Counted())
        if i % 20 == 19:  # 25 updates a second
            ups.append(feed.take_update())
    for u in ups:
        for c in TRACES:
            if "buckets" in u:
                values[c] += len(u["buckets"]["min"][c]) + len(u["buckets"]["max"][c])
    # 2 s of 1 000 ticks per trace become ≈ 2 × 100 values a second (min and max per 10 ms)
    assert all(v <= 2 * 2 / 0.01 for v in values.values()), values
    assert all(v >= 2 * 2 / 0.01 - 4 for v in values.values()), values
    raw = np.sin(2 * np.pi * 3 * np.arange(2000) * 1e-3) * 20 + 40
    top = max(
        max(x for x in u["buckets"]["max"]["sensed_um"] if x is not None) for u in ups if "buckets" in u
    )
    low = min(
        min(x for x in u["buckets"]["min"]["sensed_um"] if x is not None) for u in ups if "buckets" in u
    )
    assert top == pytest.approx(raw[:-10].max(), abs=1e-9) and low == pytest.approx(raw.min(), abs=1e-9)
    last = ups[-1]
    assert last["state"] == "running" and last["mode"] == "hybrid"
    assert last["losses"] == {
        **last["losses"],
        "seq_gaps": 1,
        "seq_lost": 3,
        "lost_ticks": 6,
        "daemon_dropped_ticks": 4,
    }
    assert len(json.dumps(last)) < 20_000
    data, enums = feed.window(0.5, 0.6)  # the full rate is kept for recordings
    assert len(data["t_s"]) == 101 and enums["state"][2] == "running"


def test_a_browser_queue_is_bounded_drops_the_oldest_and_counts():
    async def main():
        q = BrowserQueue(3)
        for i in range(10):
            q.put(i)
        assert len(q) == 3 and q.dropped == 7
        assert [await q.get() for _ in range(3)] == [7, 8, 9]
        waiter = asyncio.create_task(q.get())
        await asyncio.sleep(0.01)
        assert not waiter.done()
        q.put("next")
        assert await asyncio.wait_for(waiter, 1) == "next"

    asyncio.run(main())


# -- access --------------------------------------------------------------------------------------------
def test_no_token_401_wrong_token_403_token_gives_a_strict_httponly_cookie(tmp_path, request):
    async def check(client, origin):
        seen = {}
        for path in ("/", "/static/app.js", "/api/recording?t0_s=0&t1_s=1"):
            r = await client.get(path, allow_redirects=False)
            seen[path] = r.status
            assert r.headers["Content-Security-Policy"] == CSP
        with pytest.raises(WSServerHandshakeError) as exc:
            await client.ws_connect("/ws", origin=origin)
        seen["/ws"] = exc.value.status
        assert set(seen.values()) == {401}, seen
        r = await client.get("/?token=not-the-token", allow_redirects=False)
        assert r.status == 403
        r = await client.get(f"/?token={TOKEN}", allow_redirects=False)
        assert r.status == 303 and r.headers["Location"] == "/"
        cookie = r.headers["Set-Cookie"]
        assert "HttpOnly" in cookie and "SameSite=Strict" in cookie and "Path=/" in cookie
        assert TOKEN not in cookie
        r = await client.get("/")
        assert r.status == 200 and "<title>ssgmt dashboard</title>" in await r.text()
        h = r.headers
        assert "default-src 'self'" in h["Content-Security-Policy"]
        assert "connect-src 'self'" in h["Content-Security-Policy"]
        assert "'unsafe-inline'" not in h["Content-Security-Policy"]
        assert h["X-Content-Type-Options"] == "nosniff" and h["X-Frame-Options"] == "DENY"
        r = await client.get("/static/uPlot.iife.min.js")
        assert r.status == 200 and r.content_type == "text/javascript"
        assert (await client.get("/static/VENDORED.md")).status == 404
        assert (await client.get("/static/..%2Fserver.py")).status == 404
        return seen

    seen = run(dashboard(tmp_path), check)
    record(
        "dashboard",
        "no token / wrong token",
        nodeid(request),
        f"page, static files, recording and WebSocket without the cookie: {sorted(set(seen.values()))[0]}; "
        f"a wrong token: 403; the token: 303 to / with an HttpOnly, SameSite=Strict cookie",
    )


def test_websocket_refuses_a_foreign_origin_and_a_foreign_host(tmp_path, request):
    async def check(client, origin):
        await login(client)
        for bad in ("http://evil.example", None, origin.replace("http:", "https:")):
            with pytest.raises(WSServerHandshakeError) as exc:
                await client.ws_connect("/ws", origin=bad) if bad else await client.ws_connect("/ws")
            assert exc.value.status == 403, bad
        port = origin.rsplit(":", 1)[1]
        r = await client.get("/", headers={"Host": f"rebound.example:{port}"})
        assert r.status == 403 and "Host" in (await r.json())["error"]["message"]
        ws, h = await hello(client, origin)
        assert h["controls"] is False and h["csrf"] and h["traces"] == list(TRACES)
        await ws.close()

    run(dashboard(tmp_path), check)
    record(
        "dashboard",
        "cross-origin WebSocket, DNS rebinding",
        nodeid(request),
        "WebSocket with a foreign, missing or other-scheme Origin: 403; a foreign Host on a loopback "
        "bind: 403; the page's own origin: the hello snapshot",
    )


def test_commands_need_the_csrf_token_the_origin_and_allow_commands(tmp_path):
    async def check(client, origin):
        await login(client)
        ws, h = await hello(client, origin)
        await ws.close()
        r = await client.post("/api/command/disarm", json={}, headers={"Origin": origin})
        assert r.status == 403 and CSRF_HEADER in (await r.json())["error"]["message"]
        r = await client.post("/api/command/disarm", json={}, headers={CSRF_HEADER: h["csrf"]})
        assert r.status == 403 and "Origin" in (await r.json())["error"]["message"]
        r = await client.post(
            "/api/command/disarm", json={}, headers={"Origin": origin, CSRF_HEADER: h["csrf"]}
        )
        body = await r.json()
        assert r.status == 403 and "dashboard.allow_commands" in body["error"]["message"]
        r = await client.get("/api/recording?t0_s=abc&t1_s=1")
        assert r.status == 400 and (await r.json())["error"]["message"].startswith("t0_s: must be a number")
        r = await client.get("/api/recording?t0_s=2&t1_s=1")
        assert r.status == 400 and "t1_s: must be > t0_s" in (await r.json())["error"]["message"]

    run(dashboard(tmp_path), check)


def test_bind_rules_and_config_errors_name_the_key(tmp_path, request):
    with pytest.raises(ConfigError) as exc:
        check_access(load_settings({"dashboard": {"bind": "0.0.0.0"}}))
    assert exc.value.key == "dashboard.bind" and "TLS" in exc.value.reason
    assert check_access(load_settings({"dashboard": {"bind": "::1"}})) == []
    warn = check_access(load_settings({"dashboard": {"bind": "192.0.2.7", "insecure": True}}))
    assert len(warn) == 1 and "without TLS" in warn[0]
    assert (
        check_access(
            load_settings({"dashboard": {"bind": "0.0.0.0", "certfile": "c.pem", "keyfile": "k.pem"}})
        )
        == []
    )
    for section, key, words in (
        ({"certfile": "c.pem"}, "dashboard.keyfile", "required"),
        ({"update_hz": 100}, "dashboard.update_hz", "<= 30"),
        ({"bucket_s": 0.001}, "dashboard.bucket_s", ">= 0.004"),
        ({"queue_updates": 0}, "dashboard.queue_updates", ">= 1"),
        ({"colour": "red"}, "dashboard.colour", "unknown key"),
    ):
        with pytest.raises(ConfigError) as exc:
            load_settings({"dashboard": section})
        assert exc.value.key == key and words in exc.value.reason, str(exc.value)
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"daemon: {{runtime_dir: {tmp_path / 'run'}}}\n")
    r = run_cli("dashboard", "--config", str(cfg), "--bind", "0.0.0.0", check=False)
    line = r.stderr.strip()
    assert r.returncode == 2 and "\n" not in line and "Traceback" not in line
    assert line.startswith("ssgmt dashboard: error: dashboard.bind: 0.0.0.0 is not loopback")
    record("dashboard", "non-loopback bind without TLS", nodeid(request), f"exit 2: `{line}`")


def test_without_aiohttp_one_line_names_the_extra(tmp_path):
    code = (
        "import sys; sys.modules['aiohttp'] = None; from ssgmt_rt.cli import main; "
        f"sys.exit(main(['dashboard', '--config', {str(tmp_path / 'none.yaml')!r}]))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1
    assert "ssgmt dashboard: error: needs aiohttp" in r.stderr and "ssgmt-rt[dashboard]" in r.stderr


# -- on a real daemon ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("dash-daemon")
    cfg = sim_config(tmp)
    cfg["loop"]["max_consecutive_misses"] = 20000  # a loaded 2-core machine
    d = Running(tmp, config=cfg)
    yield d
    d.stop()


def test_live_updates_actions_and_a_saved_window_on_the_daemon(daemon, tmp_path, caplog):
    d = daemon
    caplog.set_level("INFO", logger="ssgmt_rt.dashboard")
    dash = dashboard(tmp_path, read_yaml(d.cfg_path), allow_commands=True)
    out = {}

    async def post(client, origin, csrf, action, **body):
        r = await client.post(
            f"/api/command/{action}", json=body, headers={"Origin": origin, CSRF_HEADER: csrf}
        )
        return r.status, await r.json()

    async def check(client, origin):
        await login(client)
        ws, h = await hello(client, origin)
        assert h["controls"] is True and "sine3hz_22c" in h["scenarios"]
        await until(ws, lambda m: m["type"] == "update" and m.get("buckets") and m["state"] == "idle")
        st, body = await post(client, origin, h["csrf"], "arm")
        assert st == 400 and body["error"]["message"].startswith("confirm:")
        assert d.client.status()["state"] == "idle"  # nothing was sent
        st, body = await post(client, origin, h["csrf"], "arm", confirm=True)
        assert st == 200 and body["result"]["state"] == "armed", body
        out["arm_id"] = body["request"]
        st, body = await post(client, origin, h["csrf"], "setpoint", um=500, confirm=True)
        assert st == 400 and body["error"]["code"] == "out_of_range" and "stroke" in body["error"]["message"]
        st, body = await post(client, origin, h["csrf"], "setpoint", um="far", confirm=True)
        assert st == 400 and body["error"]["message"].startswith("um: must be a finite number")
        st, body = await post(client, origin, h["csrf"], "track", scenario="../../etc/passwd", confirm=True)
        assert st == 400 and body["error"]["message"].startswith("scenario:")
        st, body = await post(client, origin, h["csrf"], "track", scenario="sine3hz_22c", confirm=True)
        assert st == 200, body
        m = await until(ws, lambda m: m["type"] == "update" and m["state"] == "running")
        t_end = m["buckets"]["t_s"][-1] if m.get("buckets") else None
        m = await until(
            ws,
            lambda m: (
                m["type"] == "update" and m.get("buckets") and m["buckets"]["t_s"][-1] > (t_end or 0) + 1.0
            ),
        )
        t1 = m["buckets"]["t_s"][-1]
        r = await client.get(f"/api/recording?t0_s={t1 - 1.0}&t1_s={t1}&format=npz")
        assert r.status == 200
        (tmp_path / "window.npz").write_bytes(await r.read())
        r = await client.get(f"/api/recording?t0_s={t1 - 0.2}&t1_s={t1}&format=csv")
        assert r.status == 200 and (await r.text()).startswith("# ssgmt telemetry")
        r = await client.get("/api/recording?t0_s=-100&t1_s=-50")
        assert r.status == 404 and "dashboard.history_s" in (await r.json())["error"]["message"]
        assert (await post(client, origin, h["csrf"], "stop"))[0] == 200
        st, body = await post(client, origin, h["csrf"], "disarm")
        assert st == 200, body
        await ws.close()

    run(dash, check)
    from ssgmt_rt.service.recording import load_recording

    data, enums = load_recording(tmp_path / "window.npz")
    assert 900 <= len(data["t_s"]) <= 1001 and np.all(np.diff(data["tick"]) >= 1)
    assert {enums["state"][int(s)] for s in data["state"]} == {"running"}
    assert np.isfinite(data["desired_um"]).all()
    r = run_cli("plot", str(tmp_path / "window.npz"), "--out", str(tmp_path / "window.png"))
    assert r.returncode == 0 and (tmp_path / "window.png").stat().st_size > 1000
    # who did it: the daemon's log names the request id, the dashboard's log the browser behind it
    log = d.log()
    assert f"command arm (id '{out['arm_id']}') from a local (IPC) client" in log
    assert "command track (id 'dashboard:" in log
    assert any(
        "arm by browser 127.0.0.1" in r.getMessage() and out["arm_id"] in r.getMessage()
        for r in caplog.records
    )


@pytest.fixture(scope="module")
def tcp_daemon(tmp_path_factory):
    from ssgmt_rt.service.client import Client
    from ssgmt_rt.service.security import OBSERVER, OPERATOR, generate_keys, load_client_keys

    tmp = tmp_path_factory.mktemp("dash-curve")
    keys = tmp / "keys"
    generate_keys("server", keys, "server")
    generate_keys("alice", keys, OPERATOR)
    generate_keys("dash", keys, OBSERVER)
    cmd, tel = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    cfg = sim_config(tmp, command_endpoint=cmd, telemetry_endpoint=tel)
    cfg["loop"]["max_consecutive_misses"] = 20000
    cfg["security"] = {"keys_dir": str(keys)}
    alice = load_client_keys(keys, "alice")
    d = Running(tmp, config=cfg, client_factory=lambda c: Client(cmd, tel, timeout_s=10, curve=alice))
    d.keys = keys
    yield d
    d.stop()


def test_an_observer_keyed_dashboard_shows_no_controls_and_the_daemon_refuses_it(
    tcp_daemon, tmp_path, request
):
    d = tcp_daemon
    config = read_yaml(d.cfg_path)
    with pytest.raises(ConfigError) as exc:  # TCP and no key: refused, naming the key
        dashboard(tmp_path, config)
    assert exc.value.key == "dashboard.key"
    dash = dashboard(tmp_path, config, key=str(d.keys / "clients" / "dash.key_secret"), allow_commands=True)
    got = {}

    async def check(client, origin):
        await login(client)
        ws, h = await hello(client, origin)
        assert h["role"] == "observer" and h["controls"] is False
        m = await until(ws, lambda m: m["type"] == "update" and m.get("buckets"))  # telemetry flows
        assert m["state"] == "idle"
        r = await client.post(
            "/api/command/arm", json={"confirm": True}, headers={"Origin": origin, CSRF_HEADER: h["csrf"]}
        )
        got["status"], got["body"] = r.status, await r.json()
        await ws.close()

    run(dash, check)
    assert got["status"] == 403 and got["body"]["error"]["code"] == "forbidden", got
    assert "observer" in got["body"]["error"]["message"]
    assert d.client.status()["state"] == "idle"
    record(
        "dashboard",
        "observer-keyed dashboard commands",
        nodeid(request),
        f"the daemon answers `forbidden`: `{got['body']['error']['message']}`; the page shows no "
        f"controls (role observer)",
    )


def test_the_systemd_unit_runs_after_the_daemon_niced_and_off_the_loops_cpu(tmp_path):
    import shutil

    unit = Path(__file__).resolve().parents[2] / "systemd" / "ssgmt-dashboard.service"
    keys: dict[str, list[str]] = {}
    for line in unit.read_text().splitlines():
        if line and not line.startswith(("#", "[")):
            k, _, v = line.partition("=")
            keys.setdefault(k, []).append(v)
    assert keys["After"] == ["ssgmt-rt.service"] and keys["Nice"] == ["10"]
    assert keys["ExecStart"][0].split()[1] == "dashboard" and keys["User"] == ["ssgmt"]
    lo, hi = map(int, keys["CPUAffinity"][0].split("-"))
    assert 3 not in range(lo, hi + 1)  # config/lab.yaml's suggested loop core: loop.cpus [3]
    if shutil.which("systemd-analyze"):
        exe = shutil.which("ssgmt") or sys.executable
        copy = tmp_path / unit.name
        copy.write_text(unit.read_text().replace("/opt/ssgmt-rt/bin/ssgmt", exe))
        r = subprocess.run(["systemd-analyze", "verify", str(copy)], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr


@pytest.fixture(scope="module")
def two_axes(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("dash-axes")
    ds = {}
    try:
        for name in ("x", "z"):
            cfg = sim_config(tmp / name)
            cfg["loop"]["max_consecutive_misses"] = 20000  # two loops on a shared 2-core machine
            cfg["daemon"]["axis"] = name
            ds[name] = Running(tmp / name, config=cfg)
        fleet = tmp / "fleet.yaml"
        fleet.write_text(
            json.dumps({"axes": {n: {"config": str(d.cfg_path)} for n, d in ds.items()}, "dashboard": {}})
        )
        yield ds, fleet
    finally:
        for d in ds.values():
            d.stop()


def test_one_page_several_axes_picked_by_name_each_commanded_alone(two_axes, tmp_path):
    from ssgmt_rt.dashboard.run import axes_of_fleet
    from ssgmt_rt.fleet.file import load_fleet

    ds, fleet_path = two_axes
    fleet = load_fleet(fleet_path)
    cfg = load_settings({"dashboard": {"allow_commands": True}})
    dash, feeds, _ = build({}, cfg, token=TOKEN, status_interval_s=0.2, axes=axes_of_fleet(fleet))
    assert [f.axis for f in feeds] == ["x", "z"]

    async def check(client, origin):
        await login(client)
        ws_x, hx = await hello(client, origin)  # no axis named: the first
        assert hx["axis"] == "x" and set(hx["axes"]) == {"x", "z"} and hx["controls"] is True
        ws_z = await client.ws_connect("/ws?axis=z", origin=origin)
        hz = await until(ws_z, lambda m: m["type"] == "hello")
        assert hz["axis"] == "z"
        with pytest.raises(WSServerHandshakeError) as exc:
            await client.ws_connect("/ws?axis=y", origin=origin)
        assert exc.value.status == 404
        # each socket carries its own axis's frames, and both see every axis's state
        m = await until(ws_z, lambda m: m["type"] == "update" and m.get("buckets"))
        assert m["axis"] == "z" and set(m["axes"]) == {"x", "z"}
        r = await client.post(
            "/api/command/arm?axis=z",
            json={"confirm": True},
            headers={"Origin": origin, CSRF_HEADER: hx["csrf"]},
        )
        assert r.status == 200, await r.text()
        m = await until(ws_x, lambda m: m["type"] == "update" and m["axes"]["z"]["state"] == "armed")
        assert m["axis"] == "x" and m["state"] == "idle" and m["axes"]["x"]["state"] == "idle"
        r = await client.get("/api/recording?t0_s=0&t1_s=1&axis=nope")
        assert r.status == 404 and "axis" in (await r.json())["error"]["message"]
        r = await client.post(
            "/api/command/disarm?axis=z", json={}, headers={"Origin": origin, CSRF_HEADER: hx["csrf"]}
        )
        assert r.status == 200
        await ws_x.close()
        await ws_z.close()

    run(dash, check)
    assert ds["x"].client.status()["state"] == "idle"  # only z was armed
    assert "command arm (id 'dashboard:" in ds["z"].log() and "command arm" not in ds["x"].log()


def test_two_daemons_of_one_axis_name_and_fleet_with_config_are_refused(two_axes, tmp_path):
    ds, fleet_path = two_axes
    args = ["dashboard", "--config", str(ds["x"].cfg_path), "--config", str(ds["x"].cfg_path)]
    r = run_cli(*args, check=False)
    assert r.returncode == 2 and "two daemons name their axis 'x'" in r.stderr, r.stderr
    r = run_cli("dashboard", "--fleet", str(fleet_path), "--config", str(ds["x"].cfg_path), check=False)
    assert r.returncode == 2 and "--fleet and --config" in r.stderr and "\n" not in r.stderr.strip()
