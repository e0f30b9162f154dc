"""``ssgmt dashboard``: a live view of the daemon in the browser, a process of its own.

    ssgmt dashboard [--config FILE]... | --fleet FILE  [--port N] [--bind ADDR] [--certfile F --keyfile F]

It subscribes to the daemon's telemetry like any client (the endpoints and keys of FILE's
``daemon:`` and ``security:`` sections), decimates it to min/max envelopes and serves a page at
``http://127.0.0.1:8750/``; it prints the URL with a one-time token, exchanged for a session
cookie. Several daemons (axes): ``--config`` repeated, or ``--fleet FILE`` (every axis of a fleet
file); the page's axis picker chooses the one plotted and shows every axis's state. Settings: the
``dashboard:`` section of the first FILE (or of the fleet file) (:class:`settings.DashboardConfig`).
Needs the ``[dashboard]`` extra (aiohttp); the page's scripts ship in ``static/`` (no CDN).
"""

from __future__ import annotations

from pathlib import Path


def register(subparsers, parent) -> None:
    p = subparsers.add_parser(
        "dashboard",
        help="live view in the browser (needs the [dashboard] extra)",
        description=__doc__.split("\n\n")[0],
    )
    # not the shared --config: here it may be repeated, one daemon (axis) each
    p.add_argument(
        "--config",
        metavar="FILE",
        action="append",
        default=None,
        help="a daemon's configuration file (default: config/sim.yaml); repeat for several axes",
    )
    p.add_argument(
        "--fleet",
        metavar="FILE",
        default=None,
        help="watch every axis of this fleet file (config/fleet.yaml)",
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
    from ssgmt_rt.dashboard.run import axes_of_fleet, axis_of_config, serve

    if args.fleet and args.config:
        raise _user_error("--fleet and --config: give one (the fleet file names each axis's config)")
    if args.fleet:
        from ssgmt_rt.fleet.file import load_fleet

        fleet = load_fleet(args.fleet)
        cfg = load_settings({"dashboard": fleet.raw.get("dashboard")}, args)
        return serve({}, cfg, base_dir=fleet.path.resolve().parent, axes=axes_of_fleet(fleet))
    paths = [Path(c) for c in args.config] if args.config else [default_config_path()]
    configs = [read_yaml(p) for p in paths]
    cfg = load_settings(configs[0], args)
    axes = [axis_of_config(c, cfg, p.resolve().parent) for c, p in zip(configs, paths)]
    return serve(configs[0], cfg, base_dir=paths[0].resolve().parent, axes=axes)
