"""``ssgmt opcua``: the OPC UA server over the axes of a fleet file (``--fleet FILE``, its
``opcua:`` section); ``--add-user NAME --role ROLE`` adds a password user (the password read
from the terminal, or stdin when it is not one) to the users file and exits; ``--trust FILE``
puts a client application's certificate into the trust list and exits."""

from __future__ import annotations

import sys
from pathlib import Path


def _settings(fleet):
    from ssgmt_rt.config import load_section
    from ssgmt_rt.opcua.settings import OpcuaConfig

    return load_section(OpcuaConfig, fleet.raw.get("opcua"), "opcua")


def _path(base: Path, p: str) -> Path:
    q = Path(p).expanduser()
    return q if q.is_absolute() else base / q


def cmd_opcua(args) -> int:
    from ssgmt_rt.cli import UserError
    from ssgmt_rt.fleet.file import load_fleet

    fleet = load_fleet(args.fleet)
    cfg = _settings(fleet)
    base = fleet.path.resolve().parent
    users_path = _path(base, cfg.users_file) if cfg.users_file else None
    try:
        import asyncua  # noqa: F401
    except ImportError:
        raise UserError("needs asyncua: pip install 'ssgmt-rt[opcua]'") from None
    from ssgmt_rt.opcua.users import add_user, load_users

    if args.trust:
        from ssgmt_rt.opcua.trust import trust

        out = trust(cfg.trusted_path(base), Path(args.trust))
        print(f"ssgmt opcua: trusted {out} (a running server reads it at the next session)")
        return 0
    if args.add_user:
        if users_path is None:
            raise UserError("--add-user: the fleet file's opcua.users_file is not set")
        if not args.role:
            raise UserError("--add-user needs --role observer|operator")
        if sys.stdin.isatty():
            import getpass

            pw = getpass.getpass(f"password for {args.add_user}: ")
        else:
            pw = sys.stdin.readline().rstrip("\n")
        if len(pw) < 8:
            raise UserError("--add-user: the password must have at least 8 characters")
        add_user(users_path, args.add_user, args.role, pw)
        print(f"ssgmt opcua: {args.add_user} ({args.role}) in {users_path}")
        return 0
    import asyncio
    import logging
    import signal

    from ssgmt_rt.config import ConfigError, read_file_bytes
    from ssgmt_rt.opcua.server import Bridge

    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(name)s %(levelname)s: %(message)s",
        stream=sys.stderr,
    )
    if not args.verbose:
        logging.getLogger("asyncua").setLevel(logging.ERROR)
    users = load_users(users_path) if users_path is not None else {}
    certs = {}
    for name, entry in cfg.user_certificates.items():
        raw = read_file_bytes(_path(base, entry["certificate"]), f"opcua.user_certificates.{name}", 1 << 20)
        if raw.lstrip().startswith(b"-----BEGIN"):
            from cryptography import x509
            from cryptography.hazmat.primitives.serialization import Encoding

            try:
                raw = x509.load_pem_x509_certificate(raw).public_bytes(Encoding.DER)
            except ValueError as exc:
                raise ConfigError(f"opcua.user_certificates.{name}", f"not a certificate: {exc}") from None
        certs[name] = (entry["role"], raw)
    bridge = Bridge(fleet, cfg, users, certs)

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        await bridge.serve(stop)

    try:
        asyncio.run(main())
    except OSError as exc:
        raise UserError(f"opcua.endpoint {cfg.endpoint}: {exc.strerror or exc}") from None
    return 0


def register(subparsers, parent) -> None:
    from ssgmt_rt.cli import input_file

    p = subparsers.add_parser(
        "opcua",
        help="an OPC UA server over the axes of a fleet file (pip install 'ssgmt-rt[opcua]'; docs/OPCUA.md)",
    )
    p.add_argument(
        "--fleet",
        default=None,
        metavar="FILE",
        type=input_file(1 << 20),
        help="the fleet file with its opcua: section (default: config/fleet.yaml)",
    )
    p.add_argument(
        "--add-user",
        default=None,
        metavar="NAME",
        help="add (or replace) a password user in opcua.users_file, then exit",
    )
    p.add_argument("--role", choices=("observer", "operator"), default=None)
    p.add_argument(
        "--trust",
        default=None,
        metavar="CERT",
        help="trust a client application's certificate (DER or PEM; e.g. one of STATE/pki/rejected), then exit",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    p.set_defaults(func=cmd_opcua)
