"""``ssgmt dashboard``: a live view of the daemon in the browser, a process of its own.

    ssgmt dashboard [--config FILE] [--port N] [--bind ADDR] [--certfile F --keyfile F]

It subscribes to the daemon's telemetry like any client (the endpoints and keys of FILE's
``daemon:`` and ``security:`` sections), decimates it to min/max envelopes and serves a page at
``http://127.0.0.1:8750/``; it prints the URL with a one-time token, exchanged for a session
cookie. Settings: the ``dashboard:`` section (:class:`settings.DashboardConfig`). Needs the
``[dashboard]`` extra (aiohttp); the page's scripts ship in ``static/`` (no CDN).
"""

from __future__ import annotations

from pathlib import Path


def register(subparsers, parent) -> None:
    p = subparsers.add_parser(
        "dashboard",
        parents=[parent],
        help="live view in the browser (needs the [dashboard] extra)",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--port", type=int, default=None, help="TCP port (default: dashboard.port, 8750; 0 = any)")
    p.add_argument(
        "--bind", default=None, metavar="ADDR", help="listen address (default: dashboard.bind, 127.0.0.1)"
    )
    p.add_argument("--certfile", default=None, help="TLS certificate (PEM): serve https")
    p.add_argument("--keyfile", default=None, help="TLS private key (PEM)")
    p.set_defaults(func=cmd_dashboard)


def _user_error(msg: str) -> Exception:
    from ssgmt_rt.config import UserError

    return UserError(msg)


def load_settings(config: dict, args=None):
    """The ``dashboard:`` section with the command line's overrides, checked (errors name the key)."""
    from ssgmt_rt.config import load_section
    from ssgmt_rt.dashboard.settings import DashboardConfig

    section = config.get("dashboard")
    if args is not None and (section is None or isinstance(section, dict)):
        section = dict(section or {})
        for opt in ("port", "bind", "certfile", "keyfile"):
            if getattr(args, opt, None) is not None:
                section[opt] = getattr(args, opt)
    return load_section(DashboardConfig, section, "dashboard")


def cmd_dashboard(args) -> int:
    try:
        import aiohttp  # noqa: F401
    except ImportError:
        raise _user_error(
            "needs aiohttp, which is not installed: pip install 'ssgmt-rt[dashboard]'"
        ) from None
    from ssgmt_rt.config import default_config_path, read_yaml
    from ssgmt_rt.dashboard.run import serve

    path = Path(args.config) if args.config else default_config_path()
    config = read_yaml(path)
    cfg = load_settings(config, args)
    return serve(config, cfg, base_dir=path.resolve().parent)
