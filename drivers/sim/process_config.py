"""``rig.process``: whether the simulated rig runs in a process of its own, and that process's
settings. Read by the rig (which sets the entry aside) and by drivers.registry (which decides);
the hosting itself is drivers/sim/process.py.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

from ssgmt_rt.config import bounds, load_section


@dataclass(frozen=True)
class ProcessConfig:
    """``rig.process``: the simulated rig in a process of its own (drivers/sim/process.py)."""

    enabled: bool = False
    cpus: list[int] = field(
        default_factory=list,
        metadata=bounds(  # 8192: Linux's largest NR_CPUS
            ge=0, lt=8192, doc="CPU affinity of the rig's process; [] = any CPU"
        ),
    )
    priority: int = field(
        default=0,
        metadata=bounds(
            ge=0,
            le=99,
            doc="SCHED_FIFO priority of the rig's process where permitted (it only ever "
            "blocks on its socket, never spins); 0 = normal scheduling",
        ),
    )
    cpu_latency_us: int = field(
        default=-1,
        metadata=bounds(
            ge=-1,
            le=1_000_000,
            doc="PM QoS request for the CPUs in `cpus` while it runs, as loop.cpu_latency_us; -1 makes none",
        ),
    )
    timeout_s: float = field(
        default=1.0, metadata=bounds(gt=0, le=60, doc="a sample or reply later than this is a rig I/O error")
    )
    start_timeout_s: float = field(
        default=60.0, metadata=bounds(gt=0, le=600, doc="time for the process to start and open the rig")
    )
    gc_every: int = field(
        default=1000,
        metadata=bounds(
            ge=1,
            doc="the process collects garbage after every this many periods, right after "
            "sending a sample (young generation; older ones every 10th / 100th time)",
        ),
    )


def split_process_section(
    section: Mapping[str, Any] | None, prefix: str = "rig"
) -> tuple[dict, ProcessConfig]:
    """The rig section without its ``process`` entry, and that entry validated."""
    rest = dict(section or {})
    proc = rest.pop("process", None)
    return rest, load_section(ProcessConfig, proc, f"{prefix}.process")
