"""``ssgmt keys``: CurveZMQ key pairs and allow-lists for the daemon's TCP endpoints.

    ssgmt keys generate server [--dir DIR]                 the daemon's key pair
    ssgmt keys generate NAME --role observer|operator      a client pair, allow-listed in that role
    ssgmt keys allow FILE.key --role observer|operator     allow-list a public key made elsewhere
    ssgmt keys list [--dir DIR] [--json]

The key directory is ``--dir``, else the ``security.keys_dir`` of ``--config``, else
``$SSGMT_KEYS_DIR`` or ``~/.config/ssgmt-rt/keys``. Layout and roles: ssgmt_rt.service.security.
"""

from __future__ import annotations

import json
from pathlib import Path

from ssgmt_rt.config import ConfigError, load_section, read_yaml
from ssgmt_rt.service.security import (
    OBSERVER,
    ROLES,
    SERVER,
    SecurityConfig,
    allow_key,
    generate_keys,
    list_keys,
)


def keys_dir_of(args) -> Path:
    if getattr(args, "dir", None):
        return Path(args.dir).expanduser()
    if getattr(args, "config", None):
        cfg = read_yaml(args.config)
        sec = load_section(SecurityConfig, cfg.get("security"), "security")
        return sec.keys_path(Path(args.config).resolve().parent)
    return SecurityConfig().keys_path()


def register(subparsers, parent) -> None:
    from ssgmt_rt.cli import input_file

    p = subparsers.add_parser(
        "keys", help="CurveZMQ keys for TCP access (roles)", description=__doc__.split("\n\n")[0]
    )
    sub = p.add_subparsers(dest="keys_command", metavar="ACTION")
    sub.required = True
    dir_help = (
        "key directory (default: security.keys_dir of --config, $SSGMT_KEYS_DIR, ~/.config/ssgmt-rt/keys)"
    )

    g = sub.add_parser(
        "generate", parents=[parent], help="make a key pair (the server's, or a client's in a role)"
    )
    g.add_argument("name", help="'server' (with --role server) or the client's name")
    g.add_argument("--dir", default=None, help=dir_help)
    g.add_argument(
        "--role",
        default=OBSERVER,
        choices=ROLES + (SERVER,),
        help="observer (telemetry, status: the default), operator (commands), or server",
    )
    g.add_argument("--force", action="store_true", help="replace existing files")
    g.set_defaults(func=run_generate)

    a = sub.add_parser("allow", parents=[parent], help="allow-list a client's public key file in a role")
    a.add_argument("file", type=input_file(1 << 16), help="the client's public certificate (NAME.key)")
    a.add_argument("--role", required=True, choices=ROLES)
    a.add_argument("--name", default=None, help="name on the list (default: the file's name)")
    a.add_argument("--dir", default=None, help=dir_help)
    a.add_argument("--force", action="store_true", help="replace an existing entry")
    a.set_defaults(func=run_allow)

    ls = sub.add_parser("list", parents=[parent], help="list the key files and the allow-lists")
    ls.add_argument("--dir", default=None, help=dir_help)
    ls.add_argument("--json", action="store_true", help="one JSON array on stdout")
    ls.set_defaults(func=run_list)


def run_generate(args) -> int:
    d = keys_dir_of(args)
    role = args.role
    if args.name == "server" and role == OBSERVER:
        role = SERVER  # `ssgmt keys generate server`
    k = generate_keys(args.name, d, role, force=args.force)
    if k.role == SERVER:
        print(f"generated the server key pair in {d}")
        print(f"  public key   {k.public_key}")
        print(f"  public file  {k.public_file}  (give it to clients)")
        print(f"  secret file  {k.secret_file}  (0600, stays with the daemon)")
    else:
        print(f"generated {k.role} key '{k.name}' in {d}")
        print(f"  public key   {k.public_key}")
        print(f"  key pair     {k.public_file}, {k.secret_file} (0600): copy both to the client")
        print(f"  allow-list   {k.allow_file}")
    return 0


def run_allow(args) -> int:
    d = keys_dir_of(args)
    dst = allow_key(args.file, args.role, d, args.name, force=args.force)
    print(f"allowed {args.role} '{dst.stem}': {dst}")
    return 0


def run_list(args) -> int:
    d = keys_dir_of(args)
    if not d.is_dir():
        raise ConfigError("--dir", f"{d}: no such key directory (ssgmt keys generate server --dir {d})")
    entries = list_keys(d)
    if args.json:
        print(
            json.dumps(
                [
                    {
                        "role": e.role,
                        "name": e.name,
                        "public_key": e.public_key,
                        "path": str(e.path),
                        "secret": e.secret,
                        "problem": e.problem,
                    }
                    for e in entries
                ]
            )
        )
        return 0
    print(f"keys in {d}")
    if not entries:
        print("  (none)")
    for e in entries:
        kind = "secret" if e.secret else "public"
        extra = f"  !! {e.problem}" if e.problem else ""
        print(f"  {e.role:<9} {e.name:<16} {kind:<6} {e.public_key}  {e.path.relative_to(d)}{extra}")
    return 1 if any(e.problem for e in entries) else 0
