#!/usr/bin/env python3
"""Regenerate docs/RELIABILITY.md: every fault class injected into the simulated rig, and what the
supervisor did about it (ticks to the latch and to the safe output, state, event, reset); then the
same classes, the process faults, bad input and access control on real daemon processes.

    python scripts/reliability_table.py                # writes docs/RELIABILITY.md (~1-2 min)
    python scripts/reliability_table.py --out -        # prints it
    python scripts/reliability_table.py --no-daemon    # the harness rows only (seconds)
    python scripts/reliability_table.py --observations F.jsonl   # the daemon rows from a record

Each row is one ``drivers.injection.run_fault_case`` (the harness tests/unit/drivers/test_fault_injection.py
asserts on): the shipped simulated rig (config/sim.yaml) inside FaultInjectingRig, the Loop on a
SimClock at 1 kHz, the Supervisor with its default config, a stand-in controller whose command
wobbles ±0.1 A at 5 Hz around 1.2 A, and the FaultMonitor (default ``faults:``) in front of the
supervisor. Simulated time: the figures are ticks, deterministic, not wall-clock measurements.

The daemon-level rows come from running the daemon tests (:data:`DAEMON_TESTS`, slow ones
included) with ``SSGMT_RELIABILITY_OUT`` set: each test that injects a fault appends what it
observed (ssgmt_rt/testing/daemon.py ``record``); a test that failed is shown as FAILED.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
import xml.etree.ElementTree as ET
from pathlib import Path

from drivers.injection import FAULT_KINDS
from ssgmt_rt.experiments.fault_cases import DEFAULT_CASES, run_fault_case
from ssgmt_rt.runtime.fault_detection import FAULT_CLASSES, FaultConfig

ROOT = Path(__file__).resolve().parent.parent

TEST_FILE = "tests/unit/drivers/test_fault_injection.py"
EXTRA_CASES = (
    # over-current as the current monitor reports it
    (
        {"t_s": 0.2, "kind": "out_of_range", "field": "current_a", "value": 2.9, "duration_s": 0.05},
        "amp.over_current",
        "test_over_current_seen_by_the_current_monitor",
    ),
)

#: the daemon-level tests that record observations (run by main(), slow ones included); the
#: hostile-pass files (tests/system/test_hostile_*.py) are found by name
DAEMON_TESTS = (
    "tests/system/test_daemon_faults.py",
    "tests/system/test_daemon_process.py",
    "tests/system/test_bad_input.py",
    "tests/system/test_daemon_security.py",
    "tests/system/test_daemon.py::test_sigterm_ramps_to_safe_disables_the_amplifier_and_exits_0",
    *sorted(p.relative_to(ROOT).as_posix() for p in ROOT.glob("tests/system/test_hostile_*.py")),
)

#: the hostile test pass (issue 8): one section per class, what the daemon now does, then the rows
#: its tests record under that section name
#: the spindle's faults (written, with the figures of the command it names)
SPINDLE_SECTION = [
    "## The spindle (angle-indexed trajectories)",
    "",
    "While the tool tracks an angle-indexed kind (`profile`, `profile_table`, `surface`) the supervisor",
    "feeds each sample's encoder reading to the trajectory's angle estimator before the tick's desired",
    "value is taken, and latches a fault the same tick the estimator gives a cause (classes in",
    "`SUPERVISOR_FAULT_CLASSES`):",
    "",
    "- `spindle.stopped` — the fitted speed below the trajectory's `min_speed_hz` (0.5 rev/s): a run-down",
    "  is followed, angle-indexed, until then;",
    "- `spindle.reversed` — turning against the trajectory's `direction` (a spindle already reversing",
    "  is refused at `track`; a reversal during the cut passes through a stop and latches",
    "  `spindle.stopped` there);",
    "- `spindle.encoder` — no angle in the sample (NaN), no index pulse for 1.5 revolutions, a reading",
    "  more than 64 counts from the prediction (a jump of the counter), or an index count that jumps.",
    "",
    "The output goes safe as for any fault: the current ramps to the safe value at",
    "`supervisor.fault_slew_a_per_s` (2000 A/s: from the ≤ 2.5 A window in at most 2 ticks, 1 tick from",
    "the oval's ≈ 1 A), the amplifier off once there. `reset` is refused while the latest sample shows",
    "no usable spindle (no angle, or a speed stopped or reversed) and accepted once it runs again.",
    "",
    "How far and how fast the tool retracts: to its rest position at the safe current, 19.2 µm above",
    "the tared zero on the simulated rig; from the 20 µm oval about 40 µm that is 11–31 µm depending on",
    "where in the revolution the fault comes. Measured: 16.0 µm (35.3 → 19.2 µm), 90 % of it within",
    "2 ms, peak 14.7 mm/s (`ssgmt simulate config/scenarios/oval20_600rpm_spindle_stop.yaml --json`,",
    "`form_error.retract`: the spindle runs down from 600 rpm in 0.5 s, the fault latches at",
    "0.499 rev/s). The retraction is the actuator's own response to the current step, not a controlled",
    "move.",
    "",
    "| case | test | observed |",
    "| --- | --- | --- |",
    "| stop (600 → 0 rpm in 0.2 s), reversal through zero, index lost, counter jump of 500 counts | `tests/unit/runtime/test_supervisor_spindle.py::test_a_spindle_fault_latches_with_its_cause_goes_safe_and_reset_waits_for_the_spindle` | `spindle.stopped` / `spindle.stopped` / `spindle.encoder` / `spindle.encoder` latched; the current 0 A within ⌈\\|u\\| / (2000 A/s × 1 ms)⌉ + 1 ticks; reset refused while stopped, accepted once the spindle runs (index back) |",
    "| no angle from the encoder | `tests/unit/runtime/test_supervisor_spindle.py::test_reset_is_refused_while_the_encoder_gives_no_angle` | `spindle.encoder: no angle …`; reset refused until the angle comes back |",
    "| spindle turning the wrong way at `track` | `tests/unit/runtime/test_supervisor_spindle.py::test_a_spindle_turning_the_wrong_way_is_refused_before_motion` | refused out_of_range `spindle reversed …`, still armed; with `direction: -1` accepted |",
    "| a rig without a spindle; a profile infeasible at the speed (daemon process, CLI as typed) | `tests/system/test_daemon_spindle.py` | one line: `… the rig has no spindle …` / `… feasible up to N rpm …`; nothing moves, the daemon keeps running |",
    "",
]

HOSTILE_SECTIONS = (
    (
        "hostile: motion checks",
        "Motion checks",
        "A setpoint or a trajectory is checked before anything moves against the stroke and the slew "
        "limit that apply (the supervisor's intersected with the controller's): every built-in kind from "
        "its analytic bounds over all time (a multisine by its worst case), at a cost that grows with "
        "its terms or samples only; a trajectory object of no built-in kind sampled at a quarter of the "
        "loop period over the whole plan. At run time the supervisor holds every desired value it hands the "
        "controller, previews included, to the stroke and to the slew limit per tick; a trajectory that "
        "breaks what it promised latches `trajectory.limit` instead of driving the tool there. Steps "
        "and staircases, jumps by intent, are followed at the slew limit.",
    ),
    (
        "hostile: cost bounds",
        "Cost bounds",
        "Every request has a bounded cost, and the bound is checked before any work is done: the size "
        "of a request and of each sample array, the span and number of points a trajectory check may "
        "take, the length of an experiment. A request beyond a bound is refused at once, naming the "
        "argument and the bound; none can hold the daemon's command thread or the loop for long.",
    ),
    (
        "hostile: argument checks",
        "Argument checks",
        "Every argument of every command is checked for its type and its bounds before it reaches the "
        "supervisor (the tables of docs/PROTOCOL.md are generated from the same tables the checks use): "
        "a value outside them is refused with `bad_argument` or `out_of_range` naming the argument and "
        "the bound, and nothing changes.",
    ),
    (
        "hostile: one daemon per configuration",
        "One daemon per configuration",
        "A daemon holds an exclusive `flock` on a lock file of its configuration from before it opens "
        "the rig or binds a socket until it exits; a second daemon on the same configuration is refused "
        "at start with one line naming the lock and the holder. The kernel drops the lock with the "
        "process, so a daemon killed with SIGKILL does not keep its successor out.",
    ),
    (
        "hostile: files and paths",
        "Files and paths",
        "The daemon never deletes, replaces or changes the mode of a file or directory it did not "
        "create: a socket path or runtime directory that is not its own is refused with the path and "
        "the reason, not taken over; the paths of `save_models` / `load_models` are checked before any "
        "file is touched.",
    ),
    (
        "hostile: roles per socket",
        "Roles per socket",
        "A request is authorized by the role of the socket (and, over CurveZMQ, the key) it came in on: "
        "a command the role does not allow is answered `forbidden` and changes nothing, and a role is "
        "never widened by the transport.",
    ),
    (
        "hostile: one-line errors",
        "One-line errors",
        "Every refusal, of a configuration, a command, a file, a scenario or a sensor value, is one line "
        "naming the argument or key and the bound it broke: no traceback reaches a user, bad input is "
        "never answered `internal`, and the daemon keeps running with the output safe.",
    ),
)

#: the rows every run must fill (section, fault, required behaviour); more rows come as recorded
REQUIRED = (
    ("process", "SIGTERM", "graceful: output ramped to safe, amplifier off, exit status 0"),
    ("process", "SIGKILL", "the drive's own watchdog takes the output to its safe value within its time"),
    ("process", "restart after SIGKILL", "starts in idle, output off; never resumes motion"),
    ("process", "restart", "starts in idle and reloads its saved models"),
    ("process", "corrupt saved models", "refused with a clear error (atomic write + checksum)"),
    ("process", "client dies mid-request", "the loop is not disturbed"),
    (
        "process",
        "subscriber vanishes or stalls",
        "the loop is not disturbed; a subscriber that keeps up loses nothing",
    ),
    ("process", "flood of commands", "the loop is not disturbed"),
    (
        "bad input",
        "malformed / oversized frames, wrong types, unknown commands and arguments, "
        "non-finite numbers (hypothesis)",
        "an error reply each, the daemon unaffected",
    ),
    ("bad input", "values out of range, non-finite numbers", "error reply, nothing moves"),
    (
        "bad input",
        "trajectory files: malformed rows, wrong columns, one sample, non-monotonic time, "
        "NaN, missing file, beyond stroke, beyond slew",
        "refused before motion starts",
    ),
    ("access", "unknown CurveZMQ key / no CURVE at all", "gets nothing"),
    ("access", "observer key sends a command", "refused; observers get telemetry and status"),
    ("access", "TCP endpoint without keys", "refused at start unless `security.insecure: true`"),
    ("access", "TCP with `security.insecure: true`", "allowed, with a warning"),
    ("access", "IPC endpoints (the default)", "in the runtime directory with restrictive permissions"),
)

ACCESS_UNIT_ROWS = (
    (
        "unknown key against a stand-in server",
        "HANDSHAKE_FAILED_AUTH on the client's monitor socket",
        "tests/unit/service/test_security.py::test_unknown_key_gets_nothing",
    ),
    (
        "secret key file readable by others",
        "refused (ConfigError with the chmod to run); `ssgmt keys list` flags it",
        "tests/unit/service/test_security.py::test_load_keyset_errors_name_the_file",
    ),
    (
        "runtime directory modes",
        "created 0700; an existing one is never chmodded (a group- or world-writable one without the sticky bit, or another user's, is refused)",
        "tests/unit/service/test_security.py::test_runtime_dir_is_created_0700_and_an_existing_one_is_never_chmodded",
    ),
)


def run_daemon_tests(tests=DAEMON_TESTS) -> tuple[list[dict], dict[str, str], float]:
    """Run the daemon tests (slow ones too); (observations, failed test id → message, seconds)."""
    tmp = Path(tempfile.mkdtemp(prefix="ssgmt-reliability-"))
    out, junit = tmp / "observations.jsonl", tmp / "junit.xml"
    env = dict(os.environ, SSGMT_RELIABILITY_OUT=str(out))
    t0 = time.perf_counter()
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-q",
            "-p",
            "no:cacheprovider",
            "-m",
            "not hardware",
            f"--junitxml={junit}",
            *tests,
        ],
        cwd=ROOT,
        env=env,
    )
    elapsed = time.perf_counter() - t0
    rows = [json.loads(line) for line in out.read_text().splitlines()] if out.exists() else []
    failed: dict[str, str] = {}
    if junit.exists():
        for case in ET.parse(junit).getroot().iter("testcase"):
            bad = case.find("failure")
            if bad is None:
                bad = case.find("error")
            if bad is not None:
                path = case.get("classname", "").replace(".", "/") + ".py"
                failed[f"{path}::{case.get('name')}"] = (bad.get("message") or "")[:200]
    return rows, failed, elapsed


def md(text: object) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def params_of(spec) -> str:
    p = {k: v for k, v in spec.params().items()}
    bits = [f"{k}={v}" for k, v in p.items()]
    if spec.duration_s is not None:
        bits.append(f"for {spec.duration_s * 1e3:g} ms")
    return f"`{spec.kind}`" + (f" ({', '.join(bits)})" if bits else "")


def off(x) -> str:
    return "—" if x is None else f"+{x}"


def reset_cell(r) -> str:
    early = r.reset_while_present
    early = (
        "refused"
        if early and early.startswith("illegal_state")
        else "—"
        if early is None
        else "accepted (see the notes)"
        if early == "ok"
        else md(early)
    )
    late = md(r.reset_after) if r.reset_after else "—"
    return f"{early} / {late}"


def row_for(case, cls, test) -> str:
    try:
        r = run_fault_case(case)
    except Exception as exc:  # a crash of the simulation is a result too: show it
        from drivers.injection import parse_fault

        spec = parse_fault(case, "case")
        return (
            f"| `{cls}` | {params_of(spec)} | `{test}` | — | — | — | **the simulation crashed: "
            f"{type(exc).__name__}: {md(exc) or 'see the report'}** | — |"
        )
    ok = r.cause_class == cls
    state = r.state + ("" if not r.output_on_after else " (output on)")
    cause = md(r.cause) if r.cause else "—"
    flag = "" if ok else " **(expected " + cls + ")**"
    return (
        f"| `{cls}` | {params_of(r.spec)} | `{test}` | {off(r.latch_offset)} | "
        f"{off(r.safe_offset)} | {state}, I = {r.measured_current_a:.3g} A | {cause}{flag} | "
        f"{reset_cell(r)} → {r.state_end} |"
    )


def config_table() -> list[str]:
    out = ["| key | default | meaning |", "| --- | --- | --- |"]
    for f in dataclasses.fields(FaultConfig):
        doc = f.metadata.get("doc", "") if f.metadata else ""
        out.append(f"| `faults.{f.name}` | {f.default!r} | {md(doc)} |")
    return out


_FAULT_CLASSES_INTRO = [
    "## Fault classes in a real daemon process",
    "",
    "`ssgmt run` on the simulated rig with the tests' stand-in PI controller, running (setpoint",
    "45 µm; a 5 µm / 5 Hz sine for `sensor.stuck`); each fault injected with the test-only",
    "`debug_fault` command (`daemon.allow_debug: true`: the rig is wrapped in",
    "`ssgmt_rt.service.debug_commands.DebugFaultRig`, which plays one `drivers.injection` entry from the next",
    "tick). Observed through what a user sees: the `state` telemetry (the command written each",
    "tick, the state, the amplifier's measured current), the `fault` event and `status`. `+N` counts",
    "ticks from the first tick whose read the fault touched. Wall-clock time at 1 kHz on a shared",
    "machine, not simulated; `loop.max_consecutive_misses` is 1000 in these tests, so the stall",
    "(1.3 s) latches after 1000 misses. `controller.diverged` needs live weights: its daemon runs",
    "the composite controller on a small synthetic parameter file (ssgmt_rt/testing/standin_models.py, no",
    "calibration), and `controller_diverge` multiplies its Ĝ and C taps by 10⁶ after one step.",
    "",
    "| class | kind | test | observed |",
    "| --- | --- | --- | --- |",
]

#: (section, title, introduction) of the daemon-level tables after the fault classes
_DAEMON_SECTIONS = (
    (
        "process",
        "Process faults (issue 6, part 3)",
        "SIGKILL leaves nothing in the daemon to react: the drive's own watchdog must. The simulated "
        "rig runs inside the daemon's process and dies with it, so it cannot show this; the lab rig "
        "can: it runs on the fake cRIO target (tests/fakes/crio_server.py, another process), which "
        "implements docs/CRIO-FRAMES.md's watchdog rule on a timer of its own (no frame needed) and "
        "logs each trip (--trip-log): the time from the daemon's last frame to the trip is measured "
        "and asserted within the watchdog time + 20 ms (wall clock on a shared machine). That the "
        "real target does the same on its own clock (rule 2) is a property of the LabVIEW side, "
        "to be checked on the hardware.",
    ),
    ("bad input", "Bad input (issue 6, part 4)", ""),
    (
        "access",
        "Access control on the real daemon (issue 6, part 5)",
        "CurveZMQ over tcp://127.0.0.1 with keys made by `ssgmt_rt.service.security.generate_keys` (what "
        "`ssgmt keys generate` runs); the CLI used as typed with `--key FILE`.",
    ),
)


def _cell_test(t: str, failed: dict[str, str]) -> str:
    return f"`{t}`" + (" **FAILED**" if t in failed else "")


def _fill(
    obs: list[dict], not_run: bool, failed: dict[str, str], section: str, fault: str
) -> tuple[str, str]:
    """The test and observed cells of one required row."""
    hits = [o for o in obs if o["section"] == section and o["fault"] == fault]
    if not hits:
        return (
            "—",
            "not run (`python scripts/reliability_table.py` runs the daemon tests)"
            if not_run
            else "**no observation: the test failed or did not run**",
        )
    return (
        ", ".join(_cell_test(h["test"], failed) for h in hits),
        " / ".join(md(h["observed"]) for h in hits),
    )


def _fault_class_rows(obs: list[dict], not_run: bool, failed: dict[str, str]) -> list[str]:
    """One row per observed fault in the daemon process, then the classes without one."""
    out: list[str] = []
    seen = set()
    for o in obs:
        if o["section"] == "daemon fault":
            seen.add(o["fault"])
            out.append(
                f"| `{o['fault']}` | `{o.get('kind', '')}` | {_cell_test(o['test'], failed)} | {md(o['observed'])} |"
            )
    for cls in FAULT_CLASSES:
        if cls not in seen:
            why = "not run" if not_run else "**no observation**"
            out.append(f"| `{cls}` | — | — | {why} |")
    out.append("")
    return out


def _daemon_section(
    section: str, title: str, intro: str, obs: list[dict], not_run: bool, failed: dict[str, str]
) -> list[str]:
    """One daemon-level table: its required rows (REQUIRED), then the other observed ones."""
    out = [f"## {title}", ""]
    if intro:
        out += [*textwrap.wrap(intro, 100), ""]
    out += ["| fault | required behaviour | test | observed |", "| --- | --- | --- | --- |"]
    required = [(f, b) for sec, f, b in REQUIRED if sec == section]
    names = [f for f, _ in required]
    extra = []
    for o in obs:
        if o["section"] == section and o["fault"] not in names and o["fault"] not in extra:
            extra.append(o["fault"])
    for f, b in required + [
        (
            f,
            "refused at start with the key and the reason" if f.startswith("invalid configuration") else "",
        )
        for f in extra
    ]:
        test, seen_text = _fill(obs, not_run, failed, section, f)
        out.append(f"| {md(f)} | {md(b)} | {test} | {seen_text} |")
    if section == "access":
        out += [
            "",
            "Unit level (tests/unit/service/test_security.py, a stand-in server over real sockets):",
            "",
            "| case | behaviour asserted | test |",
            "| --- | --- | --- |",
            *[f"| {md(c)} | {md(b)} | `{t}` |" for c, b, t in ACCESS_UNIT_ROWS],
        ]
    out.append("")
    return out


def daemon_sections(
    observations: list[dict] | None, failed: dict[str, str] | None, elapsed_s: float | None
) -> list[str]:
    """The daemon-level tables from the recorded observations (None: the tests were not run)."""
    failed = failed or {}
    obs = observations or []
    not_run = observations is None
    out = list(_FAULT_CLASSES_INTRO)
    out += _fault_class_rows(obs, not_run, failed)
    for section, title, intro in _DAEMON_SECTIONS:
        out += _daemon_section(section, title, intro, obs, not_run, failed)
    out += hostile_sections(observations, failed)
    if elapsed_s is not None:
        out += [
            f"(The daemon tests ran in {elapsed_s:.0f} s wall time on a shared 2-core machine; "
            f"{len(failed)} failed.)",
            "",
        ]
    return out


def hostile_sections(observations: list[dict] | None, failed: dict[str, str] | None) -> list[str]:
    """One section per class of the hostile test pass: its fixed paragraph, then the rows recorded
    under its name (in the order recorded; None: the tests were not run)."""
    failed = failed or {}
    out: list[str] = []
    for section, title, text in HOSTILE_SECTIONS:
        out += [
            f"## Hostile input: {title.lower()}",
            "",
            *textwrap.wrap(text, 100),
            "",
            "| case | test | observed |",
            "| --- | --- | --- |",
        ]
        hits = [o for o in observations or () if o.get("section") == section]
        for o in hits:
            test = f"`{o['test']}`" + (" **FAILED**" if o["test"] in failed else "")
            out.append(f"| {md(o['fault'])} | {test} | {md(o['observed'])} |")
        if not hits:
            out.append(
                "| — | — | "
                + (
                    "not run (`python scripts/reliability_table.py` runs the daemon tests)"
                    if observations is None
                    else "**no observation: its tests failed or did not run**"
                )
                + " |"
            )
        out.append("")
    return out


def build(
    observations: list[dict] | None = None,
    failed: dict[str, str] | None = None,
    daemon_elapsed_s: float | None = None,
) -> str:
    """The whole RELIABILITY.md text.

    Kept as one: most of its length is the document's fixed prose, read top to bottom as the page.
    """
    t0 = time.perf_counter()
    rows = []
    by_kind = {c["kind"]: c for c in DEFAULT_CASES}
    for kind, (_, cls) in FAULT_KINDS.items():
        test = (
            f"{TEST_FILE}::test_over_current_runaway_amplifier"
            if kind == "over_current"
            else f"{TEST_FILE}::test_fault_class_makes_the_output_safe_latches_and_resets_only_when_gone[{kind}]"
        )
        rows.append(row_for(by_kind[kind], cls, test))
    for case, cls, test in EXTRA_CASES:
        rows.append(row_for(case, cls, f"{TEST_FILE}::{test}"))
    elapsed = time.perf_counter() - t0
    covered = {cls for _, cls in FAULT_KINDS.values()}
    assert covered == set(FAULT_CLASSES)

    lines = [
        "# Reliability: faults, bad input, access control",
        "",
        "Generated by `python scripts/reliability_table.py` (do not edit by hand; rerun it: about a",
        "minute, it runs the daemon tests). The first table goes through the shared harness in",
        "simulated time; the tables after it are real daemon processes (`ssgmt run`), each row filled",
        "by the test named in it with what it observed.",
        "",
        "In the first table each fault row",
        "is one `drivers.injection.run_fault_case`: the shipped simulated rig (config/sim.yaml) wrapped in",
        "`FaultInjectingRig`, `Loop` on a `SimClock` at 1 kHz, `Supervisor` (default `supervisor:`), a",
        "stand-in controller whose command wobbles ±0.1 A at 5 Hz around the 1.2 A bias, and",
        "`FaultMonitor` (default `faults:`) checked before the supervisor's tick, as the daemon wires",
        "it (`ssgmt_rt.runtime.fault_detection.monitored_tick`). Arm at 0 s, setpoint 45 µm at 0.1 s (running), the fault at 0.2 s. Simulated time: the",
        "figures are loop ticks (1 ms), deterministic, not wall-clock measurements.",
        "",
        "Columns: **latch** and **safe** count ticks from the first tick whose sample (or read) the fault",
        "touched: `+0` means the supervisor latched on that very sample and the command written in reply",
        "to it was already the safe current (the fault ramp, 2000 A/s, covers the 1.2 A bias in one",
        "tick); the amplifier is switched off in the same tick. **state** is the supervisor's right after",
        "the latch, with the amplifier's output current 5 ticks later. **event** is the latched cause",
        "(the `fault` event's `cause`, what `status` shows). **reset** is a `reset` tried 5 ticks after the",
        "latch while the fault was still injected / another 20 ticks after it ended → the state at the",
        "end of the run (it never goes back into motion by itself).",
        "",
        "## Fault classes through the shared harness (issue 6, part 1)",
        "",
        "| class | injected (drivers/injection.py kind) | test | latch | safe | state | event (latched cause) | reset: while present / after → end |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
        *rows,
        "",
        f"({len(rows)} runs in {elapsed:.1f} s wall time on a shared 2-core machine when this file was generated.)",
        "",
        "Notes:",
        "",
        "- `sensor.stuck` needs its window (`faults.stuck_window_ticks`, 50 ticks) of frozen R while the",
        "  command moves; `rig.stale` needs `faults.stale_ticks` (3) stale samples; `loop.deadline_misses`",
        "  is the Loop's `max_consecutive_misses` (10): a 20 ms stall, then the overdue ticks run back to",
        "  back, the 10th miss latches, and the next tick's command is safe. `controller.diverged`: the",
        "  stand-in's weights double every tick from norm 1.15 until the norm passes",
        "  `faults.max_weight_norm` (1000).",
        "- `rig.io_error`: the Loop makes the rig safe (`rig.safe()`) on the failing read itself and",
        "  latches through `on_fault`; `reset` is applied in a tick, i.e. only once reads succeed again.",
        "- `amp.over_current` (runaway amplifier: it ignores its command and drives to 3 A): at the",
        "  60 V compliance the coil current rises towards 60 V / 22.4 Ω = 2.68 A with L/R ≈ 4.5 ms, so",
        "  it passes `faults.max_current_a` (2.6 A) 13 ticks later; the safe action is the output switch",
        "  (the current is 0 A five ticks after the latch). The extra row is the same class seen through",
        "  the current monitor (`out_of_range` on `current_a`).",
        "- Causes that cannot be observed with the output off (R below its minimum: no excitation;",
        "  over-current: no current) count as gone once the output is off: `reset` is then accepted and",
        "  the next `arm` finds the fault again within `faults.lockin_settle_s` or at once.",
        "",
        *daemon_sections(observations, failed, daemon_elapsed_s),
        *SPINDLE_SECTION,
        "## Thresholds (`faults:` section defaults)",
        "",
        *config_table(),
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--out",
        default=str(ROOT / "docs" / "RELIABILITY.md"),
        help="output file, '-' for stdout (default docs/RELIABILITY.md)",
    )
    ap.add_argument(
        "--no-daemon", action="store_true", help="only the harness rows (the daemon-level rows say 'not run')"
    )
    ap.add_argument(
        "--observations",
        metavar="FILE.jsonl",
        help="render the daemon-level rows from this record (one JSON object a line, as "
        "ssgmt_rt/testing/daemon.py record writes) instead of running the tests",
    )
    args = ap.parse_args(argv)
    if args.observations:
        try:
            lines = Path(args.observations).read_text().splitlines()
            obs = [json.loads(line) for line in lines if line.strip()]
        except (OSError, ValueError) as exc:
            print(f"--observations: cannot read {args.observations}: {exc}", file=sys.stderr)
            return 2
        text = build(obs, {}, None)
    elif args.no_daemon:
        text = build()
    else:
        obs, failed, elapsed = run_daemon_tests()
        text = build(obs, failed, elapsed)
        if failed:
            print(f"{len(failed)} daemon tests failed: {', '.join(failed)}", file=sys.stderr)
    if args.out == "-":
        sys.stdout.write(text)
    else:
        Path(args.out).write_text(text)
        print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
