"""Starting the dashboard: the daemon's client and keys, the access rules, the aiohttp server."""

from __future__ import annotations

import asyncio
import logging
import secrets
import signal
import ssl
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from aiohttp import web

from ssgmt_rt.config import CONFIG_DIR, ConfigError, load_section
from ssgmt_rt.dashboard.feed import Feed
from ssgmt_rt.dashboard.server import AxisView, Commander, Dashboard, DashboardClient
from ssgmt_rt.dashboard.settings import DashboardConfig, check_access, resolve

log = logging.getLogger("ssgmt_rt.dashboard")


def scenarios_of(cfg: DashboardConfig, base_dir: Path | None) -> dict[str, Path]:
    folder = resolve(cfg.scenarios_dir, base_dir) if cfg.scenarios_dir else CONFIG_DIR / "scenarios"
    if cfg.scenarios_dir and not folder.is_dir():
        raise ConfigError("dashboard.scenarios_dir", f"no such directory: {folder}")
    return {p.stem: p for p in sorted(folder.glob("*.yaml"))} if folder.is_dir() else {}


def connection(config: dict, cfg: DashboardConfig, base_dir: Path | None):
    """(client factory, role): the daemon's endpoints; on TCP the dashboard's CurveZMQ key
    (``dashboard.key``, else ``security.client_key``) and, where the key directory is readable,
    the role the daemon gives it."""
    from ssgmt_rt.service.settings import DaemonConfig, endpoints
    from ssgmt_rt.service.security import SecurityConfig, any_tcp, load_keyset

    cmd, tel = endpoints(load_section(DaemonConfig, config.get("daemon"), "daemon"))
    sec = load_section(SecurityConfig, config.get("security"), "security")
    curve = None
    role = "operator (IPC: the socket's permissions decide)"
    if any_tcp([cmd, tel]):
        key = str(resolve(cfg.key, base_dir)) if cfg.key else None
        curve = sec.client_keys(base_dir, key)
        if curve is None and not sec.insecure:
            raise ConfigError(
                "dashboard.key",
                "the daemon's endpoints are TCP (CurveZMQ): give the "
                "dashboard a key pair file (`ssgmt keys generate "
                "dashboard --role observer`), or set security.client_key",
            )
        role = None
        if curve is not None:
            try:
                role = load_keyset(sec.keys_path(base_dir)).role_of(curve.public)
            except (ConfigError, OSError, ValueError):
                role = None  # the daemon's key directory is not ours to read: it decides
        elif sec.insecure:
            role = "operator (TCP without CurveZMQ: security.insecure)"

    def factory() -> DashboardClient:
        return DashboardClient(cmd, tel, timeout_s=5.0, curve=curve)

    return factory, role


def ssl_context(cfg: DashboardConfig, base_dir: Path | None) -> ssl.SSLContext | None:
    if not cfg.tls:
        return None
    ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    try:
        ctx.load_cert_chain(resolve(cfg.certfile, base_dir), resolve(cfg.keyfile, base_dir))
    except (OSError, ssl.SSLError) as exc:
        raise ConfigError("dashboard.certfile", f"cannot load the TLS certificate and key: {exc}") from None
    return ctx


@dataclass
class AxisSource:
    """Where one axis's daemon is: client factories for its telemetry and its commands, the role."""

    name: str
    telemetry: Callable[[], DashboardClient]
    commands: Callable[[], DashboardClient]
    role: str | None


def axis_of_config(config: dict, cfg: DashboardConfig, base_dir: Path | None) -> AxisSource:
    from ssgmt_rt.service.settings import DaemonConfig

    name = load_section(DaemonConfig, config.get("daemon"), "daemon").axis
    factory, role = connection(config, cfg, base_dir)
    return AxisSource(name, factory, factory, role)


def axes_of_fleet(fleet) -> list[AxisSource]:
    """The fleet file's axes: telemetry and status with the observer pair where one is given,
    commands with ``key`` (the daemon refuses them to an observer key)."""

    def client(ax, observer: bool) -> Callable[[], DashboardClient]:
        def make() -> DashboardClient:
            curve = (ax.observer_curve or ax.curve) if observer else ax.curve
            return DashboardClient(ax.command_endpoint, ax.telemetry_endpoint, timeout_s=5.0, curve=curve)

        return make

    out = []
    for ax in fleet.axes.values():
        role = "observer" if ax.curve is None and ax.observer_curve is not None else None
        out.append(AxisSource(ax.name, client(ax, True), client(ax, False), role))
    return out


def build(
    config: dict,
    cfg: DashboardConfig,
    base_dir: Path | None = None,
    token: str | None = None,
    status_interval_s: float = 1.0,
    axes: list[AxisSource] | None = None,
) -> tuple[Dashboard, list[Feed], list[Commander]]:
    """Everything but the listening socket (tests use aiohttp's test server on ``.app``).
    ``axes``: the daemons to watch (default: the one of ``config``)."""
    warnings = check_access(cfg)
    if axes is None:
        axes = [axis_of_config(config, cfg, base_dir)]
    seen: set[str] = set()
    for a in axes:
        if a.name in seen:
            raise ConfigError("daemon.axis", f"two daemons name their axis {a.name!r}: give each its own")
        seen.add(a.name)
    scenarios = scenarios_of(cfg, base_dir)

    def subscriber(factory):
        def subscribe():
            client = factory()
            sub = client.subscribe(["state", "stats", "event", "model"])
            sub.owner = client  # closed with the subscription
            return sub

        return subscribe

    views = []
    for a in axes:
        feed = Feed(subscriber(a.telemetry), bucket_s=cfg.bucket_s, history_s=cfg.history_s, axis=a.name)
        views.append(AxisView(a.name, feed, Commander(a.commands), a.role))
    dash = Dashboard(
        cfg,
        views,
        token or secrets.token_urlsafe(24),
        scenarios=scenarios,
        warnings=warnings,
        status_interval_s=status_interval_s,
    )
    return dash, [v.feed for v in views], [v.commander for v in views]


def url_of(cfg: DashboardConfig, port: int, token: str) -> str:
    host = cfg.bind if cfg.bind not in ("0.0.0.0", "::", "") else "HOST"
    if ":" in host and not host.startswith("["):
        host = f"[{host}]"
    return f"{'https' if cfg.tls else 'http'}://{host}:{port}/?token={token}"


def serve(
    config: dict, cfg: DashboardConfig, base_dir: Path | None = None, axes: list[AxisSource] | None = None
) -> int:
    logging.basicConfig(
        level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    ctx = ssl_context(cfg, base_dir)
    dash, _, _ = build(config, cfg, base_dir, axes=axes)
    for w in dash.warnings:
        log.warning(w)
    return asyncio.run(_serve(dash, cfg, ctx))


async def _serve(dash: Dashboard, cfg: DashboardConfig, ctx: ssl.SSLContext | None) -> int:
    runner = web.AppRunner(dash.app, access_log=None)  # an access log would record the token
    await runner.setup()
    site = web.TCPSite(runner, cfg.bind, cfg.port, ssl_context=ctx)
    try:
        await site.start()
    except OSError as exc:
        await runner.cleanup()
        raise ConfigError(
            "dashboard.port", f"cannot listen on {cfg.bind}:{cfg.port}: {exc.strerror or exc}"
        ) from None
    port = site._server.sockets[0].getsockname()[1]
    print(f"ssgmt dashboard: {url_of(cfg, port, dash.token)}", flush=True)
    log.info(
        "serving on %s:%d (%s, commands %s; axes %s)",
        cfg.bind,
        port,
        "https" if ctx else "http",
        "allowed" if cfg.allow_commands else "off",
        ", ".join(f"{a.name} (role {a.role})" for a in dash.axes.values()),
    )
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    log.info("stopping")
    await runner.cleanup()
    return 0
