#!/usr/bin/env python3
"""Regenerate docs/RELIABILITY.md: every fault class injected into the simulated rig, and what the
supervisor did about it (ticks to the latch and to the safe output, state, event, reset).

    python scripts/reliability_table.py                # writes docs/RELIABILITY.md
    python scripts/reliability_table.py --out -        # prints it

Each row is one ``drivers.sim.faults.run_fault_case`` (the harness tests/test_fault_injection.py
asserts on): the shipped simulated rig (config/sim.yaml) inside FaultInjectingRig, the Loop on a
SimClock at 1 kHz, the Supervisor with its default config, a stand-in controller whose command
wobbles ±0.1 A at 5 Hz around 1.2 A, and the FaultMonitor (default ``faults:``) in front of the
supervisor. Simulated time: the figures are ticks, deterministic, not wall-clock measurements.
Rows for what needs the daemon (process faults, bad input over the protocol) are marked TODO.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from drivers.sim.faults import DEFAULT_CASES, FAULT_KINDS, run_fault_case  # noqa: E402
from ssgmt_rt.faults import FAULT_CLASSES, FaultConfig  # noqa: E402

TEST_FILE = "tests/test_fault_injection.py"
EXTRA_CASES = (
    # over-current as the current monitor reports it
    ({"t_s": 0.2, "kind": "out_of_range", "field": "current_a", "value": 2.9, "duration_s": 0.05},
     "amp.over_current", "test_over_current_seen_by_the_current_monitor"),
)

TODO_ROWS = (
    ("process", "SIGTERM", "graceful: output ramped to safe, amplifier off, exit status 0"),
    ("process", "SIGKILL", "the amplifier's own watchdog (emulated and real) zeroes the output within its time"),
    ("process", "restart", "starts in idle, reloads its saved models, never resumes motion"),
    ("process", "corrupt saved models / parameters", "refused with a clear error (atomic write + checksum)"),
    ("process", "client dies mid-request", "the loop is not disturbed"),
    ("process", "subscriber vanishes or stalls", "the loop is not disturbed; other subscribers lose nothing"),
    ("process", "flood of commands", "the loop is not disturbed"),
    ("bad input", "malformed / oversized frames", "error reply, daemon unaffected (hypothesis over the protocol)"),
    ("bad input", "wrong types, unknown commands and parameters", "error reply naming what was wrong"),
    ("bad input", "values out of range, non-finite numbers", "error reply, nothing moves"),
    ("bad input", "invalid configuration file", "refused at start with the key and the reason"),
    ("bad input", "trajectory file: malformed rows, non-monotonic time, beyond stroke or slew",
     "refused before motion starts"),
)

ACCESS_ROWS = (
    ("unknown CurveZMQ key", "no reply, no telemetry; the client sees HANDSHAKE_FAILED_AUTH",
     "tests/test_security.py::test_unknown_key_gets_nothing"),
    ("observer key sends a command", "error reply `forbidden`, nothing applied; status/ping/telemetry work",
     "tests/test_security.py::test_operator_commands_and_observer_reads_but_cannot_command"),
    ("TCP endpoint without keys", "refused at start (ConfigError naming the key) unless `security.insecure: true`, "
     "then a warning", "tests/test_security.py::test_tcp_without_keys_is_refused_unless_insecure"),
    ("IPC endpoint", "runtime dir 0700 (created or tightened), socket file 0600",
     "tests/test_security.py::test_ipc_socket_is_0600_in_a_0700_dir"),
    ("secret key file readable by others", "refused (ConfigError with the chmod to run); `ssgmt keys list` flags it",
     "tests/test_security.py::test_load_keyset_errors_name_the_file"),
)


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
    early = ("refused" if early and early.startswith("illegal_state") else
             "—" if early is None else "accepted (see the notes)" if early == "ok" else md(early))
    late = md(r.reset_after) if r.reset_after else "—"
    return f"{early} / {late}"


def row_for(case, cls, test) -> str:
    try:
        r = run_fault_case(case)
    except Exception as exc:   # a crash of the simulation is a result too: show it
        from drivers.sim.faults import parse_fault

        spec = parse_fault(case, "case")
        return (f"| `{cls}` | {params_of(spec)} | `{test}` | — | — | — | **the simulation crashed: "
                f"{type(exc).__name__}: {md(exc) or 'see the report'}** | — |")
    ok = r.cause_class == cls
    state = r.state + ("" if not r.output_on_after else " (output on)")
    cause = md(r.cause) if r.cause else "—"
    flag = "" if ok else " **(expected " + cls + ")**"
    return (f"| `{cls}` | {params_of(r.spec)} | `{test}` | {off(r.latch_offset)} | "
            f"{off(r.safe_offset)} | {state}, I = {r.measured_current_a:.3g} A | {cause}{flag} | "
            f"{reset_cell(r)} → {r.state_end} |")


def config_table() -> list[str]:
    out = ["| key | default | meaning |", "| --- | --- | --- |"]
    for f in dataclasses.fields(FaultConfig):
        doc = f.metadata.get("doc", "") if f.metadata else ""
        out.append(f"| `faults.{f.name}` | {f.default!r} | {md(doc)} |")
    return out


def build() -> str:
    t0 = time.perf_counter()
    rows = []
    by_kind = {c["kind"]: c for c in DEFAULT_CASES}
    for kind, (_, cls) in FAULT_KINDS.items():
        test = (f"{TEST_FILE}::test_over_current_runaway_amplifier" if kind == "over_current" else
                f"{TEST_FILE}::test_fault_class_makes_the_output_safe_latches_and_resets_only_when_gone[{kind}]")
        rows.append(row_for(by_kind[kind], cls, test))
    for case, cls, test in EXTRA_CASES:
        rows.append(row_for(case, cls, f"{TEST_FILE}::{test}"))
    elapsed = time.perf_counter() - t0
    covered = {cls for _, cls in FAULT_KINDS.values()}
    assert covered == set(FAULT_CLASSES)

    lines = [
        "# Reliability: faults, bad input, access control",
        "",
        "Generated by `python scripts/reliability_table.py` (do not edit by hand; rerun it). Each fault row",
        "is one `drivers.sim.faults.run_fault_case`: the shipped simulated rig (config/sim.yaml) wrapped in",
        "`FaultInjectingRig`, `Loop` on a `SimClock` at 1 kHz, `Supervisor` (default `supervisor:`), a",
        "stand-in controller whose command wobbles ±0.1 A at 5 Hz around the 1.2 A bias, and",
        "`FaultMonitor` (default `faults:`) checked before the supervisor's tick, as the daemon will wire",
        "it. Arm at 0 s, setpoint 45 µm at 0.1 s (running), the fault at 0.2 s. Simulated time: the",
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
        "## Fault classes (issue 6, part 1)",
        "",
        "| class | injected (drivers/sim/faults.py kind) | test | latch | safe | state | event (latched cause) | reset: while present / after → end |",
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
        "## Process faults and bad input (issue 6, parts 3 and 4)",
        "",
        "| kind | fault | required behaviour | test | observed |",
        "| --- | --- | --- | --- | --- |",
        *[f"| {k} | {md(f)} | {md(b)} | TODO (needs the daemon, issue 4) | TODO |" for k, f, b in TODO_ROWS],
        "",
        "## Access control (issue 6, part 5)",
        "",
        "Asserted with real ZeroMQ sockets over tcp://127.0.0.1 against a stand-in ROUTER/PUB server",
        "that uses `ssgmt_rt.security` (`RoleAuthenticator`, `message_role`, `authorize`); the daemon's",
        "own sockets are not wired yet.",
        "",
        "| case | behaviour asserted | test |",
        "| --- | --- | --- |",
        *[f"| {md(c)} | {md(b)} | `{t}` |" for c, b, t in ACCESS_ROWS],
        "",
        "## Thresholds (`faults:` section defaults)",
        "",
        *config_table(),
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "RELIABILITY.md"),
                    help="output file, '-' for stdout (default docs/RELIABILITY.md)")
    args = ap.parse_args(argv)
    text = build()
    if args.out == "-":
        sys.stdout.write(text)
    else:
        Path(args.out).write_text(text)
        print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
