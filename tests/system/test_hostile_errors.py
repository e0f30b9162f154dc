"""Hostile input gets a one-line error, never a traceback or a hang (issue class 7), with the CLI
run as a user types it: ``python -m ssgmt_rt ...`` in a new interpreter, its exit status and
stderr checked.

- configuration files (``ssgmt run --config BAD``): huge integers, integers past 2**53, binary /
  Latin-1 / UTF-16 files, deep nesting, alias bombs, oversized files, duplicate keys, FIFOs and
  devices, CPU numbers the machine lacks, a controller factory that is no controller;
- ``ssgmt simulate``: trajectories beyond the stroke or slew limit (refused before any
  calibration), binary scenario files, a sweep taking the scenario's ``duration_s``, a relative
  samples file read from the scenario's folder;
- the CLI's own inputs: ``--file``/``--key``/``--config`` given a FIFO or a device, a public key as
  ``--key``, ``telemetry --record`` into a missing directory, ``--timeout nan``, ``--count -5``,
  and an oversized upload (refused by the CLI, or by the daemon with an error reply the client
  shows instead of "is the daemon running?").

Each subprocess has a 20 s timeout: a hang fails the test instead of blocking the run.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from daemon_harness import REPO, TESTS, Running, nodeid, record, sim_config

SECTION = "hostile: one-line errors"
TIMEOUT_S = 20.0


def _env(extra: dict | None = None) -> dict:
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join([str(TESTS), str(REPO), e.get("PYTHONPATH", "")])
    e.pop("SSGMT_TRACEBACK", None)
    e.update(extra or {})
    return e


def ssgmt(*argv: str, cwd: Path | None = None, env: dict | None = None) -> subprocess.CompletedProcess:
    try:
        return subprocess.run(
            [sys.executable, "-m", "ssgmt_rt", *argv],
            capture_output=True,
            text=True,
            timeout=TIMEOUT_S,
            env=_env(env),
            cwd=cwd,
        )
    except subprocess.TimeoutExpired:
        pytest.fail(f"ssgmt {' '.join(argv)[:200]} did not return within {TIMEOUT_S:g} s (a hang)")


def refused(r: subprocess.CompletedProcess, *needles: str) -> str:
    """Exit status non-zero, no traceback, a short stderr whose error line names ``needles``."""
    err = r.stderr.strip()
    assert r.returncode not in (0, None), (r.stdout[-500:], err[-2000:])
    assert "Traceback" not in err, err[-3000:]
    lines = err.splitlines()
    # one line; argparse's usage errors put the (wrapped) usage above it
    assert lines and len(lines) <= 6 and len(err) < 1200, err[:3000]
    line = lines[-1]
    assert "error:" in line, err
    for n in needles:
        assert n in line, (n, line)
    return line


def observed(line: str, tmp: Path) -> str:
    return "refused, one line: `" + line.replace(str(tmp), "<tmp>")[:200] + "`"


# -- configuration files: `ssgmt run --config BAD` -----------------------------------------------


def _yaml(cfg: dict) -> str:
    return yaml.safe_dump(cfg, sort_keys=False)


def _set(cfg: dict, dotted: str, value) -> dict:
    node = cfg
    keys = dotted.split(".")
    for k in keys[:-1]:
        if not isinstance(node.get(k), dict):
            node[k] = {}
        node = node[k]
    node[keys[-1]] = value
    return cfg


def _text_with(cfg: dict, dotted: str, literal: str) -> str:
    """The config as YAML with ``dotted`` set to the raw YAML ``literal`` (e.g. a 400-digit int)."""
    return _yaml(_set(cfg, dotted, "@@LITERAL@@")).replace("'@@LITERAL@@'", literal)


def _bomb(levels: int) -> str:
    """A "billion laughs" document: 10**levels leaves from a few hundred bytes."""
    lines = ["l0: &l0 [x, x, x, x, x, x, x, x, x, x]"]
    for i in range(1, levels):
        lines.append(f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 10) + "]")
    lines.append(f"loop: {{rate_hz: *l{levels - 1}}}")
    return "\n".join(lines) + "\n"


def _write(path: Path, how) -> None:
    if isinstance(how, bytes):
        path.write_bytes(how)
    else:
        path.write_text(how)


N_CPUS = os.cpu_count() or 1

# (id, make(cfg) -> str | bytes file content, needles the error line must hold ("FILE": the path))
CONFIGS = [
    # huge integers: refused while reading (no int() of thousands of digits, no float overflow)
    (
        "400-digit integer",
        lambda c: _text_with(c, "loop.max_consecutive_misses", "9" * 400),
        ["FILE", "line ", "integer of 400 digits: out of range"],
    ),
    (
        "5000-digit integer (past int()'s limit)",
        lambda c: _text_with(c, "loop.rate_hz", "1" * 5000),
        ["FILE", "integer of 5000 digits"],
    ),
    # integers past 2**53 in keys without a bound of their own
    (
        "max_request_bytes 2**62",
        lambda c: _yaml(_set(c, "daemon.max_request_bytes", 2**62)),
        ["daemon.max_request_bytes", "must be <=", str(2**62)],
    ),  # the key's own bound
    (
        "gc_every_ticks 2**60",
        lambda c: _yaml(_set(c, "loop.gc_every_ticks", 2**60)),
        ["loop.gc_every_ticks", "< 2**53"],
    ),
    (
        "integer past int64",
        lambda c: _text_with(c, "daemon.telemetry_buffers", str(2**64)),
        ["FILE", "out of range", "2**63"],
    ),
    # encodings
    ("binary file", lambda c: bytes(range(256)) * 20, ["FILE", "is binary, not UTF-8 text"]),
    (
        "Latin-1 file",
        lambda c: ("# caf\u00e9 calibr\u00e9\n" + _yaml(c)).encode("latin-1"),
        ["FILE", "is not UTF-8 text", "0xe9", "line 1"],
    ),
    ("UTF-16 file with a BOM", lambda c: _yaml(c).encode("utf-16"), ["FILE", "is UTF-16 text"]),
    ("UTF-16 without a BOM", lambda c: _yaml(c).encode("utf-16-le"), ["FILE", "is binary"]),
    # structure
    (
        "5000-deep list",
        lambda c: "loop: " + "[" * 5000 + "]" * 5000 + "\n",
        ["FILE", "nested deeper than 64 levels"],
    ),
    (
        "5000-deep mapping",
        lambda c: "loop: " + "{a: " * 5000 + "1" + "}" * 5000 + "\n",
        ["FILE", "nested deeper than 64 levels"],
    ),
    ("alias bomb, 10**6 leaves", lambda c: _bomb(6), ["FILE", "aliases expand to more than 10000 nodes"]),
    ("alias bomb, 10**9 leaves", lambda c: _bomb(9), ["FILE", "aliases expand to more than 10000 nodes"]),
    (
        "recursive alias",
        lambda c: "loop: &a {rate_hz: [*a]}\n",
        ["FILE", "refers to a node that contains it"],
    ),
    (
        "duplicate key",
        lambda c: _yaml(c).replace("daemon:\n", "daemon:\n  models: a.npz\n  models: b.npz\n", 1),
        ["FILE", "duplicate key 'models'", "first at line"],
    ),
    ("duplicate section", lambda c: _yaml(c) + "loop:\n  rate_hz: 5000\n", ["FILE", "duplicate key 'loop'"]),
    # CPU numbers: checked against this machine when the config is read, not in the loop thread
    (
        "loop.cpus [2**40]",
        lambda c: _yaml(_set(c, "loop.cpus", [2**40])),
        ["loop.cpus[0]", f"must be < {N_CPUS}", str(2**40)],
    ),
    (
        "loop.cpus one past the machine",
        lambda c: _yaml(_set(c, "loop.cpus", [0, N_CPUS])),
        ["loop.cpus[1]", f"must be < {N_CPUS}"],
    ),
    (
        "daemon.cpus [2**40]",
        lambda c: _yaml(_set(c, "daemon.cpus", [2**40])),
        ["daemon.cpus[0]", "must be < 8192"],
    ),
    (
        "rig.process.cpus [2**40]",
        lambda c: _yaml(_set(c, "rig.process", {"enabled": False, "cpus": [2**40]})),
        ["rig.process.cpus[0]", "must be < 8192"],
    ),
    # a controller factory that returns no controller
    (
        "controller_factory os:getcwd",
        lambda c: _yaml(_set(c, "daemon.controller_factory", "os:getcwd")),
        ["daemon.controller_factory", "'os:getcwd' failed: TypeError"],
    ),
    (
        "controller_factory builtins:print (returns None)",
        lambda c: _yaml(_set(c, "daemon.controller_factory", "builtins:print")),
        [
            "daemon.controller_factory",
            "returned a NoneType, not a controller",
            "step, set_trajectory, set_mode, set_params",
        ],
    ),
    (
        "controller_factory os:sep",
        lambda c: _yaml(_set(c, "daemon.controller_factory", "os:sep")),
        ["daemon.controller_factory", "is not callable"],
    ),
    (
        "controller_factory ..:x",
        lambda c: _yaml(_set(c, "daemon.controller_factory", "..:x")),
        ["daemon.controller_factory", "cannot load '..:x'"],
    ),
    # paths: a NUL character, a device as the models file (was read for ever)
    (
        "NUL in a path",
        lambda c: _yaml(_set(c, "daemon.models", "cal\x00.npz")),
        ["daemon.models", "must not contain a NUL character"],
    ),
    (
        "daemon.models /dev/zero",
        lambda c: _yaml({**c, "daemon": {**c["daemon"], "controller_factory": "", "models": "/dev/zero"}}),
        ["daemon.models", "/dev/zero", "not a regular file"],
    ),
]


@pytest.mark.parametrize("name,make,needles", CONFIGS, ids=[c[0] for c in CONFIGS])
def test_a_hostile_config_file_gets_one_line_naming_the_key(tmp_path, name, make, needles, request):
    path = tmp_path / "bad.yaml"
    _write(path, make(sim_config(tmp_path)))
    r = ssgmt("run", "--config", str(path))
    line = refused(r, *[str(path) if n == "FILE" else n for n in needles])
    assert r.returncode == 2
    assert not (tmp_path / "run" / "command.sock").exists()  # nothing was bound
    assert len(r.stderr) < 600  # not the bomb's 722 kB
    record(SECTION, f"ssgmt run: {name}", nodeid(request), observed(line, tmp_path))


def test_an_oversized_config_file_is_refused_by_its_size_before_reading(tmp_path, request):
    big = tmp_path / "big.yaml"
    with open(big, "wb") as fh:  # 100 MB (sparse): reading it would take minutes
        fh.write(_yaml(sim_config(tmp_path)).encode())
        fh.truncate(100 * 1024 * 1024)
    line = refused(
        ssgmt("run", "--config", str(big)), str(big), "104857600 bytes", "above the limit of 1048576 bytes"
    )
    just_over = tmp_path / "over.yaml"  # real text, one byte past the cap
    text = _yaml(sim_config(tmp_path))
    just_over.write_text(text + "#" * (1024 * 1024 + 1 - len(text.encode()) - 1) + "\n")
    refused(ssgmt("run", "--config", str(just_over)), str(just_over), "above the limit of 1048576 bytes")
    record(SECTION, "ssgmt run: a 100 MB config file", nodeid(request), observed(line, tmp_path))


@pytest.mark.parametrize("kind", ["fifo", "/dev/zero", "directory"])
def test_a_config_that_is_no_regular_file_is_refused_at_once(tmp_path, kind, request):
    if kind == "fifo":
        path = tmp_path / "cfg.yaml"
        os.mkfifo(path)  # opening it for reading would block for ever
    elif kind == "directory":
        path = tmp_path
    else:
        path = Path(kind)
    what = {"fifo": "is a FIFO", "/dev/zero": "is a device", "directory": "is a directory"}[kind]
    line = refused(ssgmt("run", "--config", str(path)), str(path), what, "not a regular file")
    refused(ssgmt("status", "--config", str(path)), str(path), what)
    record(SECTION, f"--config given {kind}", nodeid(request), observed(line, tmp_path))


# -- ssgmt simulate ------------------------------------------------------------------------------

SCEN_TAIL = "loop_hz: 100\nduration_s: 1.5\nscore_after_s: 0.5\nsettle_s: 0.1\n"


@pytest.fixture(scope="module")
def tiny_models_file(tmp_path_factory) -> Path:
    from standins_models import tiny_models

    from ssgmt_rt.control.params import save_models

    path = tmp_path_factory.mktemp("models") / "tiny.npz"
    save_models(tiny_models(period_s=0.01), path)  # for a 100 Hz loop: a quicker fit and run
    return path


def _simulate(scen: Path, tmp: Path, *extra: str, cwd: Path | None = None):
    # an empty cache: a scenario that reached the calibration would run for minutes and time out
    return ssgmt(
        "simulate", str(scen), "-q", *extra, cwd=cwd or tmp, env={"SSGMT_CACHE_DIR": str(tmp / "empty-cache")}
    )


SIM_REFUSED = [
    (
        "sine beyond the stroke",
        "trajectory: {kind: sine, amplitude_um: 80, frequency_hz: 3, offset_um: 40}\n",
        ["trajectory:", "outside the stroke 0..90 µm"],
    ),
    (
        "ramp beyond the stroke",
        "trajectory: {kind: ramp, start_um: 10, end_um: 200, duration_s: 1}\n",
        ["trajectory:", "outside the stroke 0..90 µm"],
    ),
    (
        "sine beyond the slew limit",
        "trajectory: {kind: sine, amplitude_um: 20, frequency_hz: 400, offset_um: 40}\n",
        ["trajectory:", "above the limit 20000 µm/s"],
    ),
    (
        "multisine of 1e308 µm (a short message)",
        "trajectory: {kind: multisine, amplitudes_um: [1.0e+308], frequencies_hz: [1], offset_um: 40}\n",
        ["trajectory:", "spans -1e+308..1e+308 µm", "outside the stroke"],
    ),
    (
        "triangle beyond the slew limit",
        "trajectory: {kind: triangle, amplitude_um: 30, frequency_hz: 200, offset_um: 40}\n",
        ["trajectory:", "above the limit 20000 µm/s"],
    ),
    # a sweep without duration_s takes the scenario's (else: "duration_s is required"); over those
    # 1.5 s this one leaves the stroke, so the refusal shows the fallback was passed
    (
        "sweep without duration_s, beyond the stroke",
        "trajectory: {kind: sweep, amplitude_um: 60, f0_hz: 1, f1_hz: 3, offset_um: 40}\n",
        ["trajectory:", "sweep trajectory spans", "outside the stroke"],
    ),
]


@pytest.mark.parametrize("name,traj,needles", SIM_REFUSED, ids=[s[0] for s in SIM_REFUSED])
def test_simulate_refuses_a_bad_trajectory_before_calibrating(tmp_path, name, traj, needles, request):
    scen = tmp_path / "s.yaml"
    scen.write_text("calibration: auto\n" + traj + SCEN_TAIL)
    line = refused(_simulate(scen, tmp_path), *needles)
    assert not (tmp_path / "empty-cache").exists()  # no calibration was started
    record(SECTION, f"ssgmt simulate: {name}", nodeid(request), observed(line, tmp_path))


@pytest.mark.parametrize(
    "name,content,needles",
    [
        ("binary scenario", bytes(range(256)) * 8, ["is binary, not UTF-8 text"]),
        (
            "UTF-16 scenario",
            ("trajectory: {kind: hold, value_um: 40}\n" + SCEN_TAIL).encode("utf-16"),
            ["is UTF-16 text"],
        ),
        ("random bytes", np.random.default_rng(7).bytes(3000), ["not UTF-8 text"]),
        (
            "duplicate key",
            "trajectory: {kind: hold, value_um: 40}\nduration_s: 2\n" + SCEN_TAIL,
            ["duplicate key 'duration_s'"],
        ),
    ],
    ids=["binary", "utf-16", "random-bytes", "duplicate-key"],
)
def test_simulate_refuses_a_bad_scenario_file_in_one_line(tmp_path, name, content, needles, request):
    scen = tmp_path / "s.yaml"
    _write(scen, content)
    line = refused(_simulate(scen, tmp_path), str(scen), *needles)
    record(SECTION, f"ssgmt simulate: {name}", nodeid(request), observed(line, tmp_path))


def test_simulate_reads_a_relative_samples_file_from_the_scenario_folder(tmp_path, tiny_models_file, request):
    folder, elsewhere = tmp_path / "scenarios", tmp_path / "elsewhere"
    (folder / "data").mkdir(parents=True)
    elsewhere.mkdir()
    (folder / "data" / "path.txt").write_text("0 40\n0.5 42\n1.0 40\n")
    (elsewhere / "data").mkdir()  # the same name beside the working directory:
    (elsewhere / "data" / "path.txt").write_text("0 40\n1.0 300\n")  # beyond the stroke
    scen = folder / "s.yaml"
    scen.write_text("trajectory: {kind: samples, file: data/path.txt}\n" + SCEN_TAIL)
    r = _simulate(scen, tmp_path, "--calibration", str(tiny_models_file), "--json", cwd=elsewhere)
    assert r.returncode == 0, r.stderr[-2000:]
    report = json.loads(r.stdout)
    assert report["trajectory"]["file"] == str((folder / "data" / "path.txt").resolve())
    assert report["state_at_end"] == "running"
    # variants, refused before calibrating: a file only in the scenario's folder beyond the stroke,
    # and a missing one, both named by their place beside the scenario
    (folder / "far.txt").write_text("0 40\n1.0 250\n")
    far = folder / "far.yaml"
    far.write_text("trajectory: {kind: samples, file: far.txt}\n" + SCEN_TAIL)
    line = refused(_simulate(far, tmp_path, cwd=elsewhere), "outside the stroke")
    gone = folder / "gone.yaml"
    gone.write_text("trajectory: {kind: samples, file: nothere.txt}\n" + SCEN_TAIL)
    refused(
        _simulate(gone, tmp_path, cwd=elsewhere),
        "trajectory.file",
        str((folder / "nothere.txt").resolve()),
        "no such file",
    )
    record(
        SECTION,
        "ssgmt simulate: relative samples file",
        nodeid(request),
        "read from the scenario's folder, not the working directory; " + observed(line, tmp_path),
    )


def test_simulate_gives_a_sweep_without_duration_the_scenarios(tmp_path, tiny_models_file):
    scen = tmp_path / "sweep.yaml"
    scen.write_text(
        "trajectory: {kind: sweep, amplitude_um: 5, f0_hz: 1, f1_hz: 3, offset_um: 40}\n" + SCEN_TAIL
    )
    r = _simulate(scen, tmp_path, "--calibration", str(tiny_models_file), "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    report = json.loads(r.stdout)
    assert report["trajectory"]["kind"] == "sweep" and report["duration_s"] == 1.5
    assert report["state_at_end"] == "running"


# -- the CLI's own inputs ------------------------------------------------------------------------


@pytest.fixture()
def fifo(tmp_path) -> Path:
    p = tmp_path / "pipe"
    os.mkfifo(p)
    return p


def _cfg(tmp: Path) -> Path:
    p = tmp / "client.yaml"
    p.write_text(_yaml({"daemon": {"runtime_dir": str(tmp / "run")}}))
    return p


@pytest.mark.parametrize(
    "argv,needles",
    [
        (["track", "samples", "--file", "FIFO"], ["argument --file", "is a FIFO"]),
        (["track", "samples", "--file", "/dev/zero"], ["argument --file", "/dev/zero: is a device"]),
        (["status", "--key", "/dev/zero"], ["argument --key", "is a device"]),
        (["status", "--key", "FIFO"], ["argument --key", "is a FIFO"]),
        (["plot", "FIFO"], ["argument file", "is a FIFO"]),
        (["keys", "allow", "FIFO", "--role", "observer"], ["argument file", "is a FIFO"]),
    ],
    ids=[
        "track-file-fifo",
        "track-file-dev-zero",
        "key-dev-zero",
        "key-fifo",
        "plot-fifo",
        "keys-allow-fifo",
    ],
)
def test_special_files_given_to_the_cli_are_refused_promptly(tmp_path, fifo, argv, needles, request):
    argv = [str(fifo) if a == "FIFO" else a for a in argv]
    extra = [] if argv[0] in ("plot", "keys") else ["--config", str(_cfg(tmp_path))]
    if argv[0] == "keys":
        extra = ["--dir", str(tmp_path / "keys")]
    line = refused(ssgmt(*argv, *extra), *needles)
    record(
        SECTION, f"ssgmt {' '.join(argv[:2])} given a FIFO/device", nodeid(request), observed(line, tmp_path)
    )


@pytest.mark.parametrize(
    "argv,needles",
    [
        (["status", "--timeout", "nan"], ["argument --timeout", "must be finite", "nan"]),
        (["status", "--timeout", "inf"], ["argument --timeout", "must be finite"]),
        (["status", "--timeout", "0"], ["argument --timeout", "must be in (0, 3600]"]),
        (["telemetry", "--count", "-5"], ["argument --count", "must be in [1, 1000000000]", "-5"]),
        (["telemetry", "--count", "0"], ["argument --count", "must be in [1, 1000000000]"]),
        (["telemetry", "--every", "-1"], ["argument --every", "must be in [1,"]),
        (["telemetry", "--duration", "nan", "--record", "x.csv"], ["argument --duration", "must be finite"]),
        (
            ["telemetry", "--count", "5", "--record", "MISSING/rec.csv"],
            ["argument --record", "no such directory"],
        ),
        (
            ["telemetry", "--count", "5", "--record", "MISSING/deeper/rec.npz"],
            ["argument --record", "no such directory"],
        ),
        (["telemetry", "--count", "5", "--record", "TMP"], ["argument --record", "must end in .csv or .npz"]),
        (
            ["telemetry", "--count", "5", "--record", "rec.txt"],
            ["argument --record", "must end in .csv or .npz"],
        ),
        (["setpoint", "nan"], ["argument um", "must be finite"]),
        (["simulate", "s.yaml", "--plot", "MISSING/p.png"], ["argument --plot", "no such directory"]),
    ],
    ids=[
        "timeout-nan",
        "timeout-inf",
        "timeout-0",
        "count-minus-5",
        "count-0",
        "every-minus-1",
        "duration-nan",
        "record-missing-dir",
        "record-missing-dirs",
        "record-a-directory",
        "record-wrong-suffix",
        "setpoint-nan",
        "plot-missing-dir",
    ],
)
def test_bad_cli_arguments_are_refused_before_any_work(tmp_path, argv, needles, request):
    argv = [a.replace("MISSING", str(tmp_path / "missing")).replace("TMP", str(tmp_path)) for a in argv]
    r = ssgmt(*argv, "--config", str(_cfg(tmp_path)), cwd=tmp_path)
    line = refused(r, *needles)
    assert r.returncode == 2 and "ticks=" not in r.stderr
    record(
        SECTION,
        f"ssgmt {' '.join(argv)[:60]}".replace(str(tmp_path), "<tmp>"),
        nodeid(request),
        observed(line, tmp_path),
    )


def test_a_public_key_as_key_is_named_as_such(tmp_path, request):
    keys = tmp_path / "keys"
    for argv in (
        ["keys", "generate", "server", "--dir", str(keys)],
        ["keys", "generate", "alice", "--dir", str(keys)],
    ):
        assert ssgmt(*argv).returncode == 0
    cfg = _cfg(tmp_path)
    for public in (keys / "clients" / "alice.key", keys / "server.key"):
        line = refused(
            ssgmt("status", "--config", str(cfg), "--key", str(public)),
            "argument --key",
            str(public),
            "it is a public key",
            "NAME.key_secret",
        )
        assert "too open" not in line
    not_a_key = tmp_path / "notes.txt"
    not_a_key.write_text("hello\n")
    refused(ssgmt("status", "--config", str(cfg), "--key", str(not_a_key)), "not a CurveZMQ certificate")
    # the same public key as the configuration's security.client_key (a TCP endpoint)
    tcp = tmp_path / "tcp.yaml"
    tcp.write_text(
        _yaml(
            {
                "daemon": {
                    "command_endpoint": "tcp://127.0.0.1:1",
                    "telemetry_endpoint": "tcp://127.0.0.1:2",
                },
                "security": {"keys_dir": str(keys), "client_key": str(keys / "clients" / "alice.key")},
            }
        )
    )
    line2 = refused(
        ssgmt("status", "--config", str(tcp), "--timeout", "1"), "security.client_key", "no secret key in it"
    )
    assert "too open" not in line2
    record(SECTION, "a public key given as --key", nodeid(request), observed(line, tmp_path))


# -- an oversized upload, against a running daemon ----------------------------------------------

MAX_BYTES = 4096


@pytest.fixture(scope="module")
def small_daemon(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hostile")
    cfg = sim_config(tmp, max_request_bytes=MAX_BYTES)
    cfg["loop"]["max_consecutive_misses"] = 60_000  # a host stalled for seconds is not the test
    d = Running(tmp, config=cfg)
    yield d
    d.stop()


def test_an_oversized_upload_is_an_error_that_names_the_limit(small_daemon, tmp_path, request):
    d = small_daemon
    st0 = d.client.status()
    samples = tmp_path / "long.csv"  # 400 samples: 12.8 kB of float64, under ZeroMQ's 4x cut-off
    t = np.arange(400) * 0.01
    np.savetxt(samples, np.column_stack([t, 40 + np.sin(t)]), delimiter=",")
    # the daemon's own configuration: the CLI refuses it before sending
    r = ssgmt("track", "samples", "--file", str(samples), "--config", str(d.cfg_path))
    line = refused(r, "track --file", str(samples), "above daemon.max_request_bytes = 4096")
    # a client configuration that does not know the daemon's limit: the daemon's error reply is
    # shown as it is (it has no id: the daemon did not parse the oversized request)
    client_cfg = tmp_path / "client.yaml"
    client_cfg.write_text(_yaml({"daemon": {"runtime_dir": d.config["daemon"]["runtime_dir"]}}))
    r2 = ssgmt("track", "samples", "--file", str(samples), "--config", str(client_cfg))
    line2 = refused(r2, "bad_request", "exceeds the limit of 4096 bytes")
    assert "is the daemon running" not in r2.stderr
    # the same through the Python client, with another oversized argument
    from ssgmt_rt.service.client import DaemonError

    with pytest.raises(DaemonError) as info:
        d.client.call("setpoint", um=40.0, pad="x" * (2 * MAX_BYTES))
    assert info.value.code == "bad_request" and "4096" in info.value.message
    st = d.client.status()  # and the daemon is unaffected
    assert st["state"] == st0["state"] == "idle" and st["fault"] is None
    assert st["loop"]["ticks"] > st0["loop"]["ticks"]
    record(
        SECTION,
        "an upload above daemon.max_request_bytes",
        nodeid(request),
        observed(line, tmp_path) + "; with a client config unaware of the limit, the daemon's "
        "reply is shown: " + observed(line2, tmp_path),
    )
