"""Typed configuration: YAML mappings → frozen dataclasses, validated with errors that name the key.

Every parameter block of the project is a dataclass whose fields carry their unit in the name and,
where it matters, bounds in the field metadata::

    @dataclass(frozen=True)
    class AmplifierParams:
        gain_a_per_v: float = field(default=1.0, metadata=bounds(gt=0))

``load_section(AmplifierParams, mapping, "sim.amplifier")`` returns an instance or raises
``ConfigError("sim.amplifier.gain_a_per_v: must be > 0, got -1")``. Unknown keys are errors (a typo
must not silently fall back to a default), and so are wrong types and non-finite numbers.
Integers are bounded to |n| < 2**53 unless the field gives its own bounds.

``read_yaml(path)`` reads every configuration-like file (config, scenario, calibration settings)
through one safe path: regular files only (a FIFO or a device is refused, never opened for a
blocking read), at most ``MAX_YAML_BYTES``, strict UTF-8, and :class:`SafeLoader` (nesting depth,
alias expansion and integer literals capped; duplicate keys refused with their line).
"""

from __future__ import annotations

import dataclasses
import math
import operator
import os
import stat
import types
import typing
from pathlib import Path
from typing import Any, Mapping

import yaml


class UserError(Exception):
    """An error the user can fix; printed as one line, exit status 2."""


class ConfigError(ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range.

    ``key`` is the dotted path of the offending entry (``sim.lockin.order``), ``reason`` the why.
    """

    def __init__(self, key: str, reason: str):
        self.key = key
        self.reason = reason
        super().__init__(f"{key}: {reason}" if key else reason)


def bounds(*, gt=None, ge=None, lt=None, le=None, choices=None, doc: str = "") -> dict:
    """Field metadata for validation: numeric bounds or a set of allowed values."""
    return {"gt": gt, "ge": ge, "lt": lt, "le": le, "choices": choices, "doc": doc}


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


#: Integers of a configuration are bounded by this magnitude unless the key gives its own bounds
#: (an integer past it is a typo or an attack, and would overflow a float or a C call later).
INT_LIMIT = 2**53


def short_repr(value: Any, limit: int = 80) -> str:
    """``repr(value)`` cut to ``limit`` characters: an error message stays one short line."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 10**30:
        return f"an integer of {len(str(abs(value)))} digits"
    if isinstance(value, (list, tuple, dict)) and len(value) > 20:
        return f"a {type(value).__name__} of {len(value)} entries"
    r = repr(value)
    return r if len(r) <= limit else r[: limit - 3] + "..."


def _check_number(value: Any, key: str, want_int: bool, meta: Mapping[str, Any] | None = None) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(key, f"must be a number, got {type(value).__name__} {short_repr(value)}")
    if want_int:
        if isinstance(value, float):
            if not math.isfinite(value) or not value.is_integer():
                raise ConfigError(key, f"must be an integer, got {value!r}")
            value = int(value)
        own = meta and any(meta.get(b) is not None for b in ("le", "lt", "choices"))
        if not own and abs(value) >= INT_LIMIT:
            raise ConfigError(key, f"must be an integer of magnitude < 2**53, got {short_repr(value)}")
        return value
    try:
        value = float(value)
    except OverflowError:
        raise ConfigError(key, f"must be a finite number, got {short_repr(value)}") from None
    if not math.isfinite(value):
        raise ConfigError(key, f"must be finite, got {value!r}")
    return value


def _check_bounds(value: Any, meta: Mapping[str, Any], key: str) -> None:
    if not meta:
        return
    if meta.get("choices") is not None and value not in meta["choices"]:
        allowed = ", ".join(repr(c) for c in meta["choices"])
        raise ConfigError(key, f"must be one of {allowed}, got {short_repr(value)}")
    # int and float compare exactly in Python: no float() of a huge integer (OverflowError)
    for name, op, word in (
        ("gt", operator.gt, ">"),
        ("ge", operator.ge, ">="),
        ("lt", operator.lt, "<"),
        ("le", operator.le, "<="),
    ):
        limit = meta.get(name)
        if limit is not None and not op(value, limit):
            raise ConfigError(key, f"must be {word} {limit}, got {short_repr(value)}")


def _coerce(value: Any, tp: Any, key: str, meta: Mapping[str, Any]) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        non_none = [a for a in args if a is not type(None)]
        errors = []
        for a in non_none:
            try:
                return _coerce(value, a, key, meta)
            except ConfigError as exc:
                errors.append(exc.reason)
        raise ConfigError(key, " or ".join(errors))
    if dataclasses.is_dataclass(tp):
        return load_section(tp, value, key)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, f"must be true or false, got {short_repr(value)}")
        return value
    if tp is int or tp is float:
        v = _check_number(value, key, tp is int, meta)
        _check_bounds(v, meta, key)
        return v
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"must be a string, got {type(value).__name__} {short_repr(value)}")
        if "\x00" in value:  # no path, endpoint or name holds one; os calls raise on it
            raise ConfigError(key, f"must not contain a NUL character, got {short_repr(value)}")
        _check_bounds(value, meta, key)
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(key, f"must be a list, got {type(value).__name__} {short_repr(value)}")
        item_tp = args[0] if args else Any
        items = [_coerce(v, item_tp, f"{key}[{i}]", meta) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict or tp is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(key, f"must be a mapping, got {type(value).__name__}")
        return dict(value)
    return value


def load_section(cls: type, data: Mapping[str, Any] | None, prefix: str = ""):
    """Build dataclass ``cls`` from ``data``; missing keys take defaults, unknown keys are errors."""
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(prefix, f"must be a mapping, got {type(data).__name__} {short_repr(data)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields), key=str)
    if unknown:
        known = ", ".join(sorted(fields))
        raise ConfigError(
            _join(prefix, short_repr(unknown[0], 60) if not isinstance(unknown[0], str) else unknown[0][:60]),
            f"unknown key (known keys: {known})",
        )
    kwargs = {}
    for name, f in fields.items():
        key = _join(prefix, name)
        if name in data:
            kwargs[name] = _coerce(data[name], hints[name], key, f.metadata)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(key, "is required")
    obj = cls(**kwargs)
    check = getattr(obj, "validate", None)
    if check is not None:
        try:
            check()
        except ConfigError as exc:
            raise ConfigError(_join(prefix, exc.key), exc.reason) from None
    return obj


#: Bounds of a configuration-like file (config, scenario, calibration settings): a real one is a
#: few kB; these keep a hostile one from taking minutes, gigabytes or the interpreter's stack.
MAX_YAML_BYTES = 1024 * 1024  # parsing takes ~5 s a MiB: a real config is ~10 kB
MAX_YAML_DEPTH = 64  # nesting of lists/mappings
MAX_YAML_ALIAS_NODES = 10_000  # nodes reached again through aliases (*name), all uses together
_YAML_INT_LIMIT = 2**63  # any integer literal (keys bound theirs further: INT_LIMIT)


@dataclasses.dataclass(frozen=True)
class FileWords:
    """How :func:`read_file_bytes` words a refusal (``{where}``: the file, when the key is not the
    file itself; ``{reason}``, ``{kind}``, ``{size}``, ``{limit}``). The default: a file that a
    configuration names; ssgmt_rt.control.params has the parameter file's words."""

    missing: str = "{where}cannot read: no such file"
    unreadable: str = "{where}cannot read: {reason}"
    not_regular: str = "{where}is {kind}, not a regular file"
    too_large: str = "{where}{size} bytes, above the limit of {limit} bytes"
    grew: str = "{where}larger than the limit of {limit} bytes"


def read_file_bytes(
    path: str | Path,
    key: str,
    max_bytes: int,
    *,
    error: type[ConfigError] = ConfigError,
    words: FileWords = FileWords(),
) -> bytes:
    """The bytes of a regular file of at most ``max_bytes``, else ``error`` (a ConfigError) naming
    ``key`` (and the file, when ``key`` is not the file itself), worded by ``words``.

    FIFOs, devices and directories are refused by ``stat`` before opening, and the file is opened
    non-blocking (a FIFO swapped in meanwhile cannot hang the read), so ``/dev/zero`` or a named
    pipe give an error at once instead of a hang; the read stops at the cap even if the file grows."""
    path = Path(path)
    where = "" if key == str(path) else f"{path}: "
    if "\x00" in str(path):
        raise error(key, f"{short_repr(str(path))}: not a valid path (NUL character)")

    def refuse(template: str, **kw: object) -> ConfigError:
        return error(key, template.format(where=where, limit=max_bytes, **kw))

    try:
        _check_regular(os.stat(path), refuse, words, max_bytes)
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError as exc:
        raise refuse(words.missing, reason=exc.strerror or exc) from None
    except OSError as exc:
        raise refuse(words.unreadable, reason=exc.strerror or exc) from None
    try:
        _check_regular(os.fstat(fd), refuse, words, max_bytes)
        chunks, n = [], 0
        while n <= max_bytes:
            b = os.read(fd, min(1 << 20, max_bytes + 1 - n))
            if not b:
                break
            chunks.append(b)
            n += len(b)
    except OSError as exc:
        raise refuse(words.unreadable, reason=exc.strerror or exc) from None
    finally:
        os.close(fd)
    if n > max_bytes:
        raise refuse(words.grew)
    return b"".join(chunks)


def _check_regular(
    st: os.stat_result, refuse: typing.Callable[..., ConfigError], words: FileWords, max_bytes: int
) -> None:
    if not stat.S_ISREG(st.st_mode):
        kind = (
            "a directory"
            if stat.S_ISDIR(st.st_mode)
            else "a FIFO"
            if stat.S_ISFIFO(st.st_mode)
            else "a device"
            if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode)
            else "a socket"
            if stat.S_ISSOCK(st.st_mode)
            else "not a file"
        )
        raise refuse(words.not_regular, kind=kind)
    if st.st_size > max_bytes:
        raise refuse(words.too_large, size=st.st_size)


_BOMS = (
    (b"\xff\xfe\x00\x00", "UTF-32"),
    (b"\x00\x00\xfe\xff", "UTF-32"),
    (b"\xff\xfe", "UTF-16"),
    (b"\xfe\xff", "UTF-16"),
)


def decode_text(data: bytes, path: str | Path, key: str) -> str:
    """``data`` as UTF-8 text (a UTF-8 byte-order mark is dropped); binary, UTF-16/32 or Latin-1
    content is a ConfigError saying which and where."""
    where = "" if key == str(path) else f"{path}: "
    for bom, name in _BOMS:
        if data.startswith(bom):
            raise ConfigError(key, f"{where}is {name} text (byte-order mark); save it as UTF-8")
    if data.startswith(b"\xef\xbb\xbf"):
        data = data[3:]
    nul = data.find(b"\x00")
    if nul >= 0:
        raise ConfigError(key, f"{where}is binary, not UTF-8 text (a NUL byte at offset {nul})")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise ConfigError(
            key,
            f"{where}is not UTF-8 text (byte 0x{data[exc.start]:02x} at line "
            f"{line}; Latin-1 or binary?): save it as UTF-8",
        ) from None


class _YamlLimit(Exception):
    def __init__(self, message: str, mark: Any = None):
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        super().__init__(where + message)


class SafeLoader(yaml.SafeLoader):
    """PyYAML's safe loader with limits: nesting depth, alias expansion (a "billion laughs" file
    is refused while composing, before anything is built from it), integer magnitude, and
    duplicate keys refused (YAML says a key is unique; PyYAML silently keeps the last)."""

    def __init__(self, stream):
        super().__init__(stream)
        self._depth = 0
        self._sizes: dict[int, int] = {}  # id(node) -> nodes in it, aliases expanded
        self._alias_nodes = 0

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            node = super().compose_node(parent, index)
            size = self._sizes.get(id(node))
            if size is None:
                raise _YamlLimit(f"alias *{event.anchor} refers to a node that contains it", event.start_mark)
            self._alias_nodes += size
            if self._alias_nodes > MAX_YAML_ALIAS_NODES:
                raise _YamlLimit(
                    f"aliases expand to more than {MAX_YAML_ALIAS_NODES} nodes", event.start_mark
                )
            return node
        self._depth += 1
        if self._depth > MAX_YAML_DEPTH:
            raise _YamlLimit(f"nested deeper than {MAX_YAML_DEPTH} levels", self.peek_event().start_mark)
        try:
            node = super().compose_node(parent, index)
        finally:
            self._depth -= 1
        if isinstance(node, yaml.ScalarNode):
            self._sizes[id(node)] = 1
        elif isinstance(node, yaml.SequenceNode):
            self._sizes[id(node)] = 1 + sum(self._sizes.get(id(v), 1) for v in node.value)
        else:
            self._sizes[id(node)] = 1 + sum(
                self._sizes.get(id(k), 1) + self._sizes.get(id(v), 1) for k, v in node.value
            )
        return node

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen: dict[Any, Any] = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge" or not isinstance(key_node, yaml.ScalarNode):
                    continue
                k = self.construct_object(key_node)
                try:
                    first = seen.setdefault(k, key_node)
                except TypeError:
                    continue
                if first is not key_node:
                    raise _YamlLimit(
                        f"duplicate key {short_repr(k, 60)} (first at line {first.start_mark.line + 1})",
                        key_node.start_mark,
                    )
        return super().construct_mapping(node, deep=deep)

    def construct_yaml_int(self, node):
        text = str(node.value).replace("_", "").lstrip("+-")
        if len(text) > 40:  # int() of thousands of digits is slow, and past 4300 an error
            raise _YamlLimit(f"integer of {len(text)} digits: out of range", node.start_mark)
        value = super().construct_yaml_int(node)
        if abs(value) >= _YAML_INT_LIMIT:
            raise _YamlLimit(f"integer {value} out of range (magnitude must be < 2**63)", node.start_mark)
        return value


SafeLoader.add_constructor("tag:yaml.org,2002:int", SafeLoader.construct_yaml_int)


def parse_yaml(text: str, name: str = "<text>", key: str | None = None) -> Any:
    """YAML ``text`` through :class:`SafeLoader`; any error is one ConfigError line naming
    ``key`` (default: ``name``) and the line."""
    key = name if key is None else key
    loader = SafeLoader(text)
    loader.name = name
    try:
        return loader.get_single_data()
    except _YamlLimit as exc:
        raise ConfigError(key, f"refused: {exc}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(key, "not valid YAML: " + " ".join(str(exc).split())) from None
    except RecursionError:
        raise ConfigError(key, "refused: nested too deeply") from None
    finally:
        loader.dispose()


def read_yaml(path: str | Path, max_bytes: int = MAX_YAML_BYTES) -> dict:
    """Read a YAML mapping from a regular UTF-8 file of at most ``max_bytes``; a missing, special,
    oversized, binary or not-UTF-8 file and bad or hostile YAML become a ConfigError naming the
    file (see :class:`SafeLoader`)."""
    path = Path(path)
    text = decode_text(read_file_bytes(path, str(path), max_bytes), path, str(path))
    data = parse_yaml(text, str(path))
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(str(path), "top level must be a mapping")
    return data


def to_mapping(obj: Any) -> Any:
    """The inverse of load_section: a dataclass tree as plain dicts/lists (for YAML or JSON)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_mapping(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_mapping(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_mapping(v) for k, v in obj.items()}
    return obj


CONFIG_DIR = Path(__file__).resolve().parent.parent / "config"


def default_config_path(name: str = "sim.yaml") -> Path:
    """The shipped configuration file ``name`` (config/ beside the package)."""
    return CONFIG_DIR / name


# --------------------------------------------------------------------------------------------------
# Endpoints (daemon.command_endpoint, daemon.telemetry_endpoint)
# --------------------------------------------------------------------------------------------------

_WILDCARD_HOSTS = ("*", "0.0.0.0", "::", "[::]")


def _endpoint_key(endpoint: str) -> tuple:
    """What two bound endpoints would collide on: the socket file, the TCP port and host (a
    wildcard host collides with every host), the inproc name."""
    scheme, _, rest = endpoint.partition("://")
    if scheme == "ipc":
        return ("ipc", os.path.normpath(rest))
    if scheme == "tcp":
        host, _, port = rest.rpartition(":")
        return ("tcp", port, host.lower())
    return (scheme, rest)


def endpoints_collide(a: str, b: str) -> bool:
    """True if binding ``a`` and ``b`` in one process would be the same socket (or fail)."""
    ka, kb = _endpoint_key(a), _endpoint_key(b)
    if ka[0] != kb[0]:
        return False
    if ka[0] == "tcp":
        if ka[1] != kb[1] or ka[1] in ("*", "0", ""):  # an ephemeral port never collides
            return False
        return ka[2] == kb[2] or ka[2] in _WILDCARD_HOSTS or kb[2] in _WILDCARD_HOSTS
    return ka == kb


def check_ipc_endpoint(endpoint: str, key: str) -> None:
    """An ``ipc://`` endpoint must name an absolute path: a relative one would mean the daemon's
    working directory to the daemon and each client's own to the client."""
    path = endpoint[len("ipc://") :]
    if path and not path.startswith(("/", "@")):
        raise ConfigError(
            key,
            f"{endpoint}: the socket path must be absolute (a relative one is "
            f"resolved against each process's working directory)",
        )
