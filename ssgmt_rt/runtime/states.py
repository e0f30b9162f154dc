"""The supervisor's states and its command table: which states allow each command, and the
commands ``Supervisor.submit`` accepts. docs/ARCHITECTURE.md, "The supervisor", has the transitions.
"""

from __future__ import annotations

IDLE, ARMED, RUNNING, EXPERIMENT, FAULT, OFF = "idle", "armed", "running", "experiment", "fault", "off"
STATES = (IDLE, ARMED, RUNNING, EXPERIMENT, FAULT, OFF)

#: the states each command is allowed in (a command not listed: any state)
ALLOWED = {
    "arm": (IDLE,),
    "disarm": (ARMED, RUNNING),
    "reset": (FAULT,),
    "setpoint": (ARMED, RUNNING),
    "track": (ARMED, RUNNING),
    "stop": (RUNNING, EXPERIMENT),
    "mode": (IDLE, ARMED, RUNNING),
    "set_params": (IDLE, ARMED, RUNNING),
    "identify": (ARMED,),
    "calibrate": (ARMED,),
    "load_models": (IDLE, ARMED),
}

#: the commands ``submit`` queues (each applied by the supervisor's ``_apply_<name>``)
COMMANDS = (
    "arm",
    "disarm",
    "reset",
    "setpoint",
    "track",
    "stop",
    "mode",
    "set_params",
    "identify",
    "calibrate",
    "load_models",
    "shutdown",
    "snapshot",
    "debug_stall",
)
