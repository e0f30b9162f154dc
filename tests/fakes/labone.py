"""A fake LabOne data server with one MFLI, behind the ``zhinst.core.ziDAQServer`` call surface.

No public MFLI emulator exists and the data server's wire protocol is not public, so the fake sits at
the API: ``FakeDAQServer(host, port, api_level)`` has the methods the adapter uses (``connectDevice``,
``set``, ``setDouble``, ``setInt``, ``getDouble``, ``getInt``, ``getString``, ``getSample``,
``subscribe``, ``unsubscribe``, ``poll``, ``sync``, ``disconnectDevice``). Every node path and value
type is checked against ``shared/hardware/mfli-nodedoc.json`` (823 nodes): an unknown path, a write to
a read-only node, a float to an integer node or a value not among an enumeration's options raises, as
a wrong call on the real instrument would. Errors are zhinst's own exception classes when zhinst-core
is installed.

The instrument behaves a little like the real one: ranges round up to the next available range, the
time constant is quantised, demod samples come from a pluggable ``source(frequency_hz, t_s, settings)
-> (x_v, y_v)`` with time advancing by one demod period per sample, and status/flags/binary bit 0
reports input overload. Faults are injected by attributes of :class:`FakeMfli`.

Use: ``inst = install("127.0.0.1", 8004)`` then point the adapter's ``daq_factory`` at
``fakes.labone:FakeDAQServer``.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Callable

import numpy as np

try:  # the real error classes, so the adapter is tested against what it will really catch
    from zhinst.core.errors import CoreError, NotFoundError, ReadOnlyError
    from zhinst.core.errors import TimeoutError as ZiTimeoutError
except ImportError:  # pragma: no cover - zhinst-core not installed

    class CoreError(RuntimeError):
        pass

    class NotFoundError(CoreError):
        pass

    class ReadOnlyError(CoreError):
        pass

    class ZiTimeoutError(CoreError, TimeoutError):
        pass


_REPO = Path(__file__).resolve().parents[2]


def nodedoc_path() -> Path:
    """shared/hardware/mfli-nodedoc.json beside the checkout (CI lays shared/ beside the clone)."""
    for base in (os.environ.get("SSGMT_SHARED"), _REPO.parent / "shared", Path("/work/shared")):
        if base:
            p = Path(base) / "hardware" / "mfli-nodedoc.json"
            if p.exists():
                return p
    raise FileNotFoundError("mfli-nodedoc.json not found (set SSGMT_SHARED to the shared/ folder)")


_NODEDOC: dict[str, dict] | None = None


def nodedoc() -> dict[str, dict]:
    global _NODEDOC
    if _NODEDOC is None:
        _NODEDOC = {k.lower(): v for k, v in json.loads(nodedoc_path().read_text()).items()}
    return _NODEDOC


SIGIN_RANGES_V = (0.001, 0.003, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0)
SIGOUT_RANGES_V = (0.01, 0.1, 1.0, 10.0)


def default_source(frequency_hz: float, t_s: float, nodes: dict) -> tuple[float, float]:
    """A resonance near 950 Hz, proportional to the excitation amplitude on mixer channel 1."""
    amp = nodes.get("sigouts/0/amplitudes/1", 0.0) if nodes.get("sigouts/0/on") else 0.0
    r = (amp / 3.3e-3) * (0.30 + 0.05 / (1.0 + ((frequency_hz - 950.0) / 40.0) ** 2))
    return r * math.cos(0.2), r * math.sin(0.2)


class FakeMfli:
    """The instrument state and its fault knobs."""

    def __init__(
        self,
        serial: str = "dev1234",
        devtype: str = "MFLI",
        source: Callable[[float, float, dict], tuple[float, float]] = default_source,
    ):
        self.serial = serial.lower()
        self.devtype = devtype
        self.source = source
        self.nodes: dict[str, Any] = {}
        for key, doc in nodedoc().items():
            rel = key.split("/", 2)[2]
            t = doc["Type"]
            self.nodes[rel] = (
                0.0 if t == "Double" else "" if t == "String" else 0 if t.startswith("Integer") else None
            )
        self.nodes.update(
            {
                "features/devtype": devtype,
                "features/serial": self.serial[3:],
                "features/options": "F5M",
                "system/fwrevision": 67629,
                "clockbase": 60e6,
                "demods/0/rate": 1674.0,
                "demods/0/order": 3,
                "demods/0/timeconstant": 1e-3,
                "sigins/0/range": 1.0,
                "sigouts/0/range": 1.0,
                "oscs/0/freq": 100e3,
            }
        )
        self.ticks = 0  # clockbase ticks since start (advanced by samples)
        # fault injection
        self.connect_refused = False  # the data server does not answer
        self.timeout_nodes: set[str] = set()  # relative paths whose access times out
        self.freeze_samples = False  # demod timestamps stop advancing (stale data)
        self.readback_override: dict[str, Any] = {}  # relative path -> value read back
        self.calls: list[tuple[str, str]] = []  # (method, relative path), for tests

    # behaviour on set
    def apply(self, rel: str, value: Any) -> None:
        if rel == "sigins/0/range":
            value = next((r for r in SIGIN_RANGES_V if r >= value * (1 - 1e-9)), SIGIN_RANGES_V[-1])
        elif rel == "sigouts/0/range":
            value = next((r for r in SIGOUT_RANGES_V if r >= value * (1 - 1e-9)), SIGOUT_RANGES_V[-1])
        elif rel == "demods/0/timeconstant":
            value = float(f"{value:.3g}")
        self.nodes[rel] = value

    def read(self, rel: str) -> Any:
        if rel in self.readback_override:
            return self.readback_override[rel]
        if rel == "status/flags/binary":
            return int(self._overload())
        return self.nodes[rel]

    def _overload(self) -> bool:
        x, y = self.source(self.nodes["oscs/0/freq"], self.ticks / 60e6, self.nodes)
        return math.hypot(x, y) * math.sqrt(2) > self.nodes["sigins/0/range"]

    def next_samples(self, n: int) -> dict[str, np.ndarray]:
        if not self.nodes["demods/0/enable"]:
            raise ZiTimeoutError("no demodulator samples: demods/0/enable is 0")
        step = int(round(60e6 / self.nodes["demods/0/rate"]))
        if not self.freeze_samples:
            self.ticks += step * n
        ts = self.ticks - step * np.arange(n - 1, -1, -1, dtype=np.int64)
        f = self.nodes["oscs/0/freq"]
        xy = np.array([self.source(f, t / 60e6, self.nodes) for t in ts]).reshape(n, 2)
        return {
            "timestamp": ts,
            "x": xy[:, 0].copy(),
            "y": xy[:, 1].copy(),
            "frequency": np.full(n, f),
            "phase": np.zeros(n),
            "dio": np.zeros(n, np.uint32),
            "trigger": np.zeros(n, np.uint32),
            "auxin0": np.zeros(n),
            "auxin1": np.zeros(n),
        }


SERVERS: dict[tuple[str, int], FakeMfli] = {}


def install(host: str = "127.0.0.1", port: int = 8004, **kw) -> FakeMfli:
    """Put a fake MFLI behind (host, port); returns it for fault injection."""
    inst = FakeMfli(**kw)
    SERVERS[(host, int(port))] = inst
    return inst


def uninstall_all() -> None:
    SERVERS.clear()


class FakeDAQServer:
    """The ziDAQServer call surface over a :class:`FakeMfli`, validated against the node doc."""

    def __init__(self, host: str, port: int, api_level: int = 6, allow_version_mismatch: bool = False):
        inst = SERVERS.get((host, int(port)))
        if inst is None or inst.connect_refused:
            raise CoreError(f"Could not connect to {host}:{port}. Details: connect(): Connection refused")
        if api_level not in (1, 4, 5, 6):
            raise CoreError(f"unsupported API level {api_level}")
        self.inst = inst
        self.connected: str | None = None
        self.subscribed: set[str] = set()

    # --- path and type validation --------------------------------------------------------

    def _doc(self, path: str) -> tuple[str, dict]:
        if not isinstance(path, str):
            raise CoreError(f"path must be a string, got {type(path).__name__}")
        p = path.lower()
        if self.connected is None:
            raise CoreError(f"no device connected (path {path})")
        prefix = f"/{self.connected}/"
        if not p.startswith(prefix):
            raise NotFoundError(f"{path}: not a node of the connected device {self.connected}")
        rel = p[len(prefix) :]
        doc = nodedoc().get("/dev1234/" + rel)
        if doc is None:
            raise NotFoundError(f"{path}: no such node on an MFLI")
        if rel in self.inst.timeout_nodes:
            raise ZiTimeoutError(f"{path}: timeout waiting for the device")
        return rel, doc

    def _check_value(self, path: str, doc: dict, value: Any) -> Any:
        if "Write" not in doc["Properties"]:
            raise ReadOnlyError(f"{path} is read-only")
        t = doc["Type"]
        if t == "Double":
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
                raise CoreError(f"{path}: Double node, got {type(value).__name__} {value!r}")
            value = float(value)
            if not math.isfinite(value):
                raise CoreError(f"{path}: value must be finite, got {value!r}")
            return value
        if t.startswith("Integer"):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise CoreError(f"{path}: {t} node, got {type(value).__name__} {value!r}")
            value = int(value)
            if t == "Integer (enumerated)" and str(value) not in doc.get("Options", {}):
                raise CoreError(
                    f"{path}: {value} is not one of the options {sorted(doc.get('Options', {}), key=int)}"
                )
            return value
        if t == "String":
            if not isinstance(value, str):
                raise CoreError(f"{path}: String node, got {type(value).__name__}")
            return value
        raise CoreError(f"{path}: cannot set a {t} node")

    def _set(self, path: str, value: Any, want: str | None = None) -> None:
        rel, doc = self._doc(path)
        if want == "Double" and doc["Type"] != "Double":
            raise CoreError(f"setDouble on {path}, which is {doc['Type']}")
        if want == "Integer" and not doc["Type"].startswith("Integer"):
            raise CoreError(f"setInt on {path}, which is {doc['Type']}")
        self.inst.apply(rel, self._check_value(path, doc, value))
        self.inst.calls.append(("set", rel))

    def _get(self, path: str, want: str):
        rel, doc = self._doc(path)
        t = doc["Type"]
        if "Read" not in doc["Properties"]:
            raise CoreError(f"{path} is write-only")
        if (
            (want == "Double" and t != "Double")
            or (want == "Integer" and not t.startswith("Integer"))
            or (want == "String" and t != "String")
        ):
            raise CoreError(f"get{want} on {path}, which is {t}")
        self.inst.calls.append(("get", rel))
        return self.inst.read(rel)

    # --- the API -------------------------------------------------------------------------

    def connectDevice(self, dev: str, interface: str, params: str = "") -> None:
        if dev.lower() != self.inst.serial:
            raise CoreError(f"Device {dev} not found (the data server sees {self.inst.serial})")
        if interface not in ("1GbE", "USB"):
            raise CoreError(f"Device {dev} not found on interface {interface}")
        self.connected = dev.lower()

    def disconnectDevice(self, dev: str) -> None:
        if self.connected == dev.lower():
            self.connected = None

    def set(self, items, value=None) -> None:
        if value is not None or isinstance(items, str):
            self._set(items, value)
            return
        for pair in items:
            if not (isinstance(pair, (list, tuple)) and len(pair) == 2):
                raise CoreError(f"set expects [path, value] pairs, got {pair!r}")
            self._set(pair[0], pair[1])

    def setDouble(self, path: str, value: float) -> None:
        self._set(path, value, "Double")

    def setInt(self, path: str, value: int) -> None:
        self._set(path, value, "Integer")

    def getDouble(self, path: str) -> float:
        return float(self._get(path, "Double"))

    def getInt(self, path: str) -> int:
        return int(self._get(path, "Integer"))

    def getString(self, path: str) -> str:
        return str(self._get(path, "String"))

    def sync(self) -> None:
        if self.connected is None:
            raise CoreError("sync: no device connected")

    def getSample(self, path: str) -> dict:
        rel, doc = self._doc(path)
        if doc["Type"] != "ZIDemodSample":
            raise CoreError(f"getSample on {path}, which is {doc['Type']}")
        return self.inst.next_samples(1)

    def subscribe(self, path) -> None:
        for p in [path] if isinstance(path, str) else path:
            rel, doc = self._doc(p)
            if "Stream" not in doc["Properties"]:
                raise CoreError(f"subscribe: {p} is not a streaming node")
            self.subscribed.add(p.lower())

    def unsubscribe(self, path) -> None:
        for p in [path] if isinstance(path, str) else path:
            self.subscribed.discard(p.lower())

    def poll(self, recording_time_s: float, timeout_ms: int, flags: int = 0, flat: bool = False):
        if not flat:
            raise CoreError("this fake only implements poll(..., flat=True)")
        out = {}
        for p in sorted(self.subscribed):
            rel, _doc = self._doc(p)
            n = max(1, int(round(recording_time_s * self.inst.nodes["demods/0/rate"])))
            out[p] = self.inst.next_samples(n)
        return out


class AutoFakeDAQServer(FakeDAQServer):
    """For configuration files: installs a default fake MFLI at (host, port) on first use."""

    def __init__(self, host: str, port: int, api_level: int = 6, allow_version_mismatch: bool = False):
        if (host, int(port)) not in SERVERS:
            install(host, port)
        super().__init__(host, port, api_level, allow_version_mismatch)
