"""Hostile requests whose cost was unbounded (issue class 2), against real daemon processes over the
real protocol (raw ZeroMQ DEALER frames as in docs/PROTOCOL.md).

Each hostile request is sent while a second client asks for ``status``: the daemon must answer it
within 0.5 s (the liveness bound), answer the hostile request with an error naming the argument and
its bound (or, for frames far beyond the size limit, drop the sender), latch no fault and keep its
resident memory under 200 MB. The daemon is ``running`` (armed, setpoint 40 µm) unless the command
needs another state. Model files are loaded into a second daemon with the composite controller
(tiny stand-in models).
"""

from __future__ import annotations

import os
import time
import zipfile
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zmq

from daemon_harness import Running, nodeid, record, sim_config

SECTION = "hostile: cost bounds"
STATUS_WITHIN_S = 0.5
RSS_LIMIT_KB = 200 * 1024


def hostile_config(tmp: Path, **daemon) -> dict:
    """The harness's: a copy of config/sim.yaml with its own runtime and state directories; a run
    of 1 000 missed ticks latches a fault (the stalls of the issue were 1.3 s and longer; the
    shipped 100 is latched by this shared machine's own scheduling gaps)."""
    return sim_config(tmp, **daemon)


class Raw:
    """A DEALER on the daemon's command socket, sending frames as they are given."""

    def __init__(self, endpoint: str, **opts):
        self.ctx = zmq.Context()
        self.sock = self.ctx.socket(zmq.DEALER)
        self.sock.linger = 0
        for k, v in opts.items():
            self.sock.setsockopt(getattr(zmq, k), v)
        self.sock.connect(endpoint)

    def send(self, payload: bytes, envelope: list[bytes] | None = None) -> None:
        self.sock.send_multipart([*(envelope or []), b"", payload])

    def reply(self, timeout_s: float = 10.0) -> dict | None:
        if not self.sock.poll(int(timeout_s * 1000)):
            return None
        return msgpack.unpackb(self.sock.recv_multipart()[-1], raw=False, strict_map_key=False)

    def close(self) -> None:
        self.sock.close()
        self.ctx.term()


def frame(cmd: str, rid: int = 7, **args) -> bytes:
    return msgpack.packb({"v": 1, "id": rid, "cmd": cmd, "args": args}, use_bin_type=True)


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def hostile(
    d: Running, payload: bytes, envelope: list[bytes] | None = None, expect_reply: bool = True
) -> dict | None:
    """Send ``payload`` raw, ask for status meanwhile; check liveness, faults and memory."""
    pid = d.client.status()["daemon"]["pid"]
    raw = Raw(d.client.command_endpoint)
    try:
        raw.send(payload, envelope)
        t0 = time.monotonic()
        st = d.client.call("status", timeout_s=5.0)
        status_s = time.monotonic() - t0
        reply = raw.reply(10.0 if expect_reply else 0.5)
    finally:
        raw.close()
    assert status_s < STATUS_WITHIN_S, f"status took {status_s:.2f} s under the hostile request"
    st = d.client.status()
    assert st["fault"] is None, st["fault"]
    assert st["loop"]["running"]
    rss = rss_kb(pid)
    assert rss < RSS_LIMIT_KB, f"resident memory {rss / 1024:.0f} MB"
    if expect_reply:
        assert reply is not None, "no reply to the hostile request"
    else:
        assert reply is None
    return reply


def refused(reply: dict, code: str, *words: str) -> str:
    assert reply["ok"] is False, reply
    assert reply["error"]["code"] == code, reply["error"]
    msg = reply["error"]["message"]
    for w in words:
        assert w in msg, msg
    return msg


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cost")
    d = Running(tmp, config=hostile_config(tmp))
    yield d
    assert d.stop() == 0


def run_at_40(d: Running) -> None:
    st = d.client.status()["state"]
    if st == "idle":
        d.client.arm()
        d.wait_state("armed")
    d.client.call("setpoint", um=40.0)
    d.wait_state("running")


def armed(d: Running) -> None:
    st = d.client.status()["state"]
    if st in ("running", "experiment"):
        d.client.call("stop")
    elif st == "idle":
        d.client.arm()
    d.wait_state("armed")


# -- multisine terms ------------------------------------------------------------------------------


def test_multisine_term_count_is_bounded_before_it_is_built(daemon, request):
    run_at_40(daemon)
    n = 200_000
    big = {"kind": "multisine", "amplitudes_um": [1e-3] * n, "frequencies_hz": [1.0] * n, "offset_um": 40.0}
    msg = refused(hostile(daemon, frame("track", trajectory=big)), "bad_request", "more than 16384 values")
    for n in (3000, 65):  # under the request's value bound: the term bound
        spec = {**big, "amplitudes_um": [1e-3] * n, "frequencies_hz": [1.0] * n}
        m = refused(
            hostile(daemon, frame("track", trajectory=spec)),
            "bad_argument",
            "trajectory.amplitudes_um",
            f"has {n} terms",
            "at most 64",
        )
    # at the bound: accepted, tracked, no fault
    spec = {**big, "amplitudes_um": [1e-3] * 64, "frequencies_hz": [float(k) for k in range(1, 65)]}
    r = hostile(daemon, frame("track", trajectory=spec))
    assert r["ok"] is True, r
    time.sleep(1.0)
    st = daemon.client.status()
    assert st["state"] == "running" and st["fault"] is None
    record(
        SECTION,
        "track: multisine of 200 000 / 3 000 / 65 terms",
        nodeid(request),
        f"refused before anything is built (`{msg}`; `{m}`); 64 terms tracked; status "
        f"< 0.5 s, no fault, RSS < 200 MB",
    )


# -- samples --------------------------------------------------------------------------------------


def _samples(n: int) -> dict:
    t = np.arange(n) * 1e-3
    d = 40.0 + 5.0 * np.sin(2 * np.pi * 0.5 * t)
    return {"kind": "samples", "t_s": t.astype("<f8").tobytes(), "d_um": d.astype("<f8").tobytes()}


def test_a_large_samples_track_is_bounded_and_at_the_bound_tracks_without_a_fault(daemon, request):
    run_at_40(daemon)
    m1 = refused(
        hostile(daemon, frame("track", trajectory=_samples(200_001))),
        "out_of_range",
        "trajectory.t_s",
        "200001 samples",
        "at most 200000",
    )
    m2 = refused(
        hostile(daemon, frame("track", trajectory=_samples(300_000))),
        "bad_request",
        "exceeds the limit of 4194304 bytes",
    )
    r = hostile(daemon, frame("track", trajectory=_samples(200_000)))
    assert r["ok"] is True, r
    time.sleep(1.0)
    st = daemon.client.status()
    assert st["state"] == "running" and st["fault"] is None
    record(
        SECTION,
        "track: samples of 200 001 / 300 000 (4.8 MB) / 200 000 values",
        nodeid(request),
        f"refused: `{m1}`; `{m2}`; 200 000 samples tracked with status < 0.5 s, no fault, RSS < 200 MB",
    )


# -- big and deep requests ------------------------------------------------------------------------


def test_large_request_values_are_refused_without_decoding_or_formatting_them(daemon, request):
    run_at_40(daemon)
    # 3.6 MB under the byte limit: the value count refuses it before it is decoded
    m1 = refused(
        hostile(daemon, frame("setpoint", um=[40.0] * 400_000)), "bad_request", "more than 16384 values"
    )
    # within the value count: decoded, and refused without formatting the whole list
    m2 = refused(
        hostile(daemon, frame("setpoint", um=[40.0] * 10_000)),
        "bad_argument",
        "um must be a number",
        "list of 10000 items",
    )
    assert len(m2) < 200
    # 12 MiB: over the byte limit, not decoded
    m3 = refused(
        hostile(daemon, frame("setpoint", um=[40.0] * ((12 << 20) // 9))),
        "bad_request",
        "exceeds the limit of 4194304 bytes",
    )
    # many small maps
    m4 = refused(
        hostile(daemon, frame("set_params", params={f"k{i}": {"a": 1} for i in range(10_000)})),
        "bad_request",
        "more than 16384 values",
    )
    assert daemon.client.status()["state"] == "running"
    record(
        SECTION,
        "a list as `um` (3.6 MB, 12 MiB, 10 000 values); 10 000 nested maps",
        nodeid(request),
        f"`{m1}`; `{m2}`; `{m3}`; `{m4}`; status < 0.5 s, no fault, RSS < 200 MB",
    )


def test_envelope_frames_are_bounded(daemon, request):
    run_at_40(daemon)
    # frames far beyond the limit: ZeroMQ drops the sender before buffering them (no reply)
    big = b"\x00" * (50 << 20)
    hostile(daemon, frame("ping"), envelope=[big, big, big], expect_reply=False)
    # many frames, or one over 255 bytes: refused, the envelope not echoed
    m1 = refused(
        hostile(daemon, frame("ping"), envelope=[b"x" * 10] * 20),
        "bad_request",
        "envelope of 22 frames",
        "8 frames of at most 255 bytes",
    )
    m2 = refused(
        hostile(daemon, frame("ping"), envelope=[b"x" * 100_000]),
        "bad_request",
        "100000 bytes",
        "at most 255 bytes",
    )
    # a sane envelope is still echoed
    raw = Raw(daemon.client.command_endpoint)
    try:
        raw.sock.send_multipart([b"hop", b"", frame("ping")])
        assert raw.sock.poll(5000)
        back = raw.sock.recv_multipart()
        assert back[:2] == [b"hop", b""] and msgpack.unpackb(back[-1])["ok"] is True
    finally:
        raw.close()
    record(
        SECTION,
        "envelope frames: 3 x 50 MiB, 20 frames, one of 100 kB",
        nodeid(request),
        f"50 MiB frames: the peer dropped by ZeroMQ (4 x daemon.max_request_bytes), nothing "
        f"buffered; `{m1}`; `{m2}`; status < 0.5 s, no fault, RSS < 200 MB",
    )


def test_a_peer_that_never_reads_holds_a_bounded_reply_queue(daemon, request):
    run_at_40(daemon)
    pid = daemon.client.status()["daemon"]["pid"]
    st0 = daemon.client.status()["daemon"]
    dropped0, req0 = st0["replies_dropped"], st0["requests"]
    rss0 = rss_kb(pid)
    raw = Raw(daemon.client.command_endpoint, RCVHWM=1, RCVBUF=4096)
    try:
        for i in range(2500):
            raw.send(frame("status", i))
        deadline = time.monotonic() + 20
        while daemon.client.status()["daemon"]["requests"] < req0 + 2500 and time.monotonic() < deadline:
            time.sleep(0.1)
        t0 = time.monotonic()
        st = daemon.client.status()
        assert time.monotonic() - t0 < STATUS_WITHIN_S
        dropped = st["daemon"]["replies_dropped"] - dropped0
        rss = rss_kb(pid)
        assert st["fault"] is None and st["state"] == "running"
        assert dropped > 0, "the peer's replies were all queued"
        assert rss < RSS_LIMIT_KB and rss - rss0 < 32 * 1024, (rss0, rss)
    finally:
        raw.close()
    record(
        SECTION,
        "a DEALER that sends 2 500 status requests and never reads",
        nodeid(request),
        f"{dropped} replies dropped (its queue: daemon.reply_queue_bytes / 64 KiB replies, "
        f"1000); "
        f"RSS {rss0 // 1024} → {rss // 1024} MB; status < 0.5 s, no fault",
    )


# -- experiments ----------------------------------------------------------------------------------


def test_experiment_length_is_checked_before_the_programme_is_built(daemon, request):
    daemon.client.call("disarm")
    daemon.wait_state("idle")
    m1 = refused(
        hostile(daemon, frame("identify", duration_s=1e5)),
        "illegal_state",
        "identify is allowed in state armed",
    )
    armed(daemon)
    m2 = refused(
        hostile(daemon, frame("identify", duration_s=1e5)),
        "out_of_range",
        "duration_s must be <= 120 s",
        "supervisor.experiment_max_s",
    )
    m3 = refused(
        hostile(daemon, frame("calibrate", duration_s=3600.0)),
        "out_of_range",
        "calibrate: duration_s must be <= 120 s",
    )
    st = daemon.client.status()
    assert st["state"] == "armed" and st["fault"] is None
    record(
        SECTION,
        "identify duration_s 1e5 (idle, armed); calibrate 3600 s",
        nodeid(request),
        f"`{m1}`; `{m2}`; `{m3}`: at once, nothing built; status < 0.5 s, no fault, RSS < 200 MB",
    )


# -- model files ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def composite(tmp_path_factory):
    from ssgmt_rt.control.params import save_models
    from standins_models import tiny_models

    tmp = tmp_path_factory.mktemp("cost-models")
    models = tmp / "cal.npz"
    fitted = tiny_models()
    save_models(fitted, models)
    _tiny_arrays(fitted)
    files = _model_files(tmp / "files")  # made before the daemon starts: the 10^7 taps and the
    cfg = hostile_config(tmp, models=str(models), controller_factory="")  # bomb take CPU time
    d = Running(tmp, config=cfg)
    d.models_file = models
    d.files = files
    yield d
    assert d.stop() == 0  # SIGTERM still works after every hostile load


def test_load_models_reads_regular_files_only_with_a_size_cap(composite, tmp_path, request):
    d = composite
    fifo = tmp_path / "models.fifo"
    os.mkfifo(fifo)
    big = tmp_path / "big.npz"
    with open(big, "wb") as fh:
        fh.truncate(20 << 20)  # sparse: 20 MiB of zeros
    msgs = {}
    for name, path, words in (
        ("/dev/zero", "/dev/zero", ("not a regular file",)),
        ("a FIFO", str(fifo), ("not a regular file",)),
        ("a directory", str(tmp_path), ("not a regular file",)),
        ("a 20 MiB file", str(big), ("exceeds the limit of 16777216 bytes", "daemon.max_models_bytes")),
    ):
        msgs[name] = refused(
            hostile(d, frame("load_models", path=path)), "bad_argument", "load_models", path, *words
        )
    st = d.client.status()
    assert st["models"]["path"] == str(d.models_file) and st["state"] == "idle"
    record(
        SECTION,
        "load-models /dev/zero, a FIFO, a directory, a 20 MiB file",
        nodeid(request),
        "refused at once (opened without blocking, fstat: regular files only, size cap "
        "daemon.max_models_bytes): "
        + "; ".join(f"`{m.replace(str(tmp_path), '<tmp>')}`" for m in msgs.values())
        + "; status < 0.5 s, RSS < 200 MB, SIGTERM afterwards exits 0",
    )


def _model_files(folder: Path) -> dict[str, Path]:
    """The hostile parameter files: a zip bomb, a lying array header, checksummed files with bad
    contents, and the unedited tiny models."""
    folder.mkdir(parents=True, exist_ok=True)
    bomb = folder / "bomb.npz"
    with zipfile.ZipFile(bomb, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        with zf.open("g_fir.npy", "w", force_zip64=True) as fh:
            chunk = b"\x00" * (1 << 20)
            for _ in range(64):  # 64 MiB of zeros, ~64 kB compressed
                fh.write(chunk)
    liar = folder / "liar.npz"  # a small entry whose header claims 10^10 values
    with zipfile.ZipFile(liar, "w") as zf:
        zf.writestr("g_fir.npy", io_header((10**10,)) + b"\x00" * 64)
    files = {"bomb": bomb, "liar": liar}
    for name, edit, compressed in (
        ("NaN taps", lambda a: a["g_fir"].__setitem__(3, np.nan), False),
        ("an inf GRNN centre", lambda a: a["level0.sensor.centres"].__setitem__(0, np.inf), False),
        ("10^7 taps", lambda a: a.__setitem__("g_fir", np.zeros(10**7)), True),
        ("2 000 taps", lambda a: a.__setitem__("g_fir", np.zeros(2000)), False),
        ("fine", lambda a: None, False),
    ):
        files[name] = _checksummed(folder / f"{name.replace(' ', '_')}.npz", edit, compressed)
    return files


def test_load_models_checks_entry_sizes_before_decompressing(composite, request):
    d = composite
    bomb, liar = d.files["bomb"], d.files["liar"]
    tmp_path = bomb.parent
    assert bomb.stat().st_size < 256 << 10
    m1 = refused(
        hostile(d, frame("load_models", path=str(bomb))),
        "bad_argument",
        "once decompressed exceed the limit of 16777216 bytes",
    )
    # refused before the array is allocated
    m2 = refused(hostile(d, frame("load_models", path=str(liar))), "bad_argument", "entry 'g_fir'", "claims")
    assert d.client.status()["models"]["path"] == str(d.models_file)
    record(
        SECTION,
        "load-models: a 64 kB zip bomb (a 64 MiB entry); an entry whose header claims 10^10 values",
        nodeid(request),
        f"`{m1.replace(str(tmp_path), '<tmp>')}`; `{m2.replace(str(tmp_path), '<tmp>')}`; "
        f"status < 0.5 s, RSS < 200 MB",
    )


def io_header(shape: tuple) -> bytes:
    import io

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False, "shape": shape})
    return buf.getvalue()


_ARRAYS: dict = {}


def _tiny_arrays(models=None) -> dict:
    """The tiny models' file entries, fitted once: fitting them again while the daemon runs takes
    this shared machine's CPUs from its loop."""
    if not _ARRAYS:
        from ssgmt_rt.control import params
        from standins_models import tiny_models

        _ARRAYS.update(params._to_arrays(models or tiny_models()))
    return _ARRAYS


def _checksummed(path: Path, edit, compressed: bool = False) -> Path:
    """A parameter file of the tiny models with ``edit(arrays)`` applied, its checksum made anew
    (the file is intact as far as the checksum goes; only its contents are bad)."""
    from ssgmt_rt.control import params

    arrays = {k: v.copy() for k, v in _tiny_arrays().items()}
    edit(arrays)
    arrays["checksum"] = np.frombuffer(params._checksum(arrays).encode(), dtype=np.uint8)
    (np.savez_compressed if compressed else np.savez)(path, **arrays)
    return path


def test_model_contents_are_checked_argument_by_argument(composite, request):
    d = composite
    tmp_path = d.files["fine"].parent
    cases = {
        "NaN taps": ("entry 'g_fir' holds non-finite values",),
        "an inf GRNN centre": ("entry 'level0.sensor.centres' holds non-finite values",),
        "10^7 taps": ("once decompressed exceed the limit of 16777216 bytes",),
        "2 000 taps": ("g_fir has 2000 taps, at most 1024 allowed",),
    }
    msgs = {}
    for name, words in cases.items():
        path = d.files[name]
        msgs[name] = refused(
            hostile(d, frame("load_models", path=str(path))), "bad_argument", "load_models", str(path), *words
        )
    assert d.client.status()["models"]["path"] == str(d.models_file)
    # the same file unedited loads
    ok = d.files["fine"]
    r = hostile(d, frame("load_models", path=str(ok)))
    assert r["ok"] is True, r
    assert d.client.status()["models"]["path"] == str(ok)
    record(
        "hostile: argument checks",
        "load-models: checksummed files with NaN taps, an inf "
        "GRNN centre, 10^7 taps (compressed), 2 000 taps",
        nodeid(request),
        "`bad_argument`, the model kept: "
        + "; ".join(f"`{m.replace(str(tmp_path), '<tmp>')}`" for m in msgs.values())
        + "; the unedited file loads",
    )
