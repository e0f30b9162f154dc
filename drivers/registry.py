"""Pick a rig by name: the ``ssgmt_rt.rigs`` entry-point group.

A third party adds a rig by declaring, in its own package::

    [project.entry-points."ssgmt_rt.rigs"]
    myrig = "mypkg.rig:MyRig"

where ``MyRig`` subclasses :class:`drivers.interface.Rig` and has a classmethod
``from_config(mapping: dict, prefix: str) -> MyRig`` that validates its own section (raising
:class:`ssgmt_rt.config.ConfigError` naming the key).
"""

from __future__ import annotations

from importlib.metadata import entry_points
from typing import Any, Mapping

from ssgmt_rt.config import ConfigError

from .interface import Rig

GROUP = "ssgmt_rt.rigs"

# Built-in rigs, so a source checkout works even before `pip install -e .` registered entry points.
_BUILTIN = {
    "sim": "drivers.sim.rig:SimRig",
    "lab": "drivers.lab.rig:LabRig",
}


def available() -> dict[str, str]:
    """Rig name → 'module:Class' for every registered rig."""
    found = dict(_BUILTIN)
    for ep in entry_points(group=GROUP):
        found[ep.name] = ep.value
    return found


def rig_class(name: str) -> type[Rig]:
    table = available()
    if name not in table:
        raise ConfigError("rig.driver", f"unknown rig {name!r} (available: {', '.join(sorted(table))})")
    target = table[name]
    for ep in entry_points(group=GROUP):
        if ep.name == name:
            return ep.load()
    module_name, _, attr = target.partition(":")
    import importlib

    return getattr(importlib.import_module(module_name), attr)


def rig_from_config(config: Mapping[str, Any], prefix: str = "rig", *, realtime: bool = False) -> Rig:
    """Build (not open) the rig described by the ``rig:`` section of a configuration.

    ``realtime=True`` (the daemon) builds it with the class's ``from_config_realtime`` where it has
    one: the simulated rig then honours ``rig.process`` (its physics in a process of its own,
    drivers/sim/process.py), which tools that drive simulated time themselves have no use for."""
    if not isinstance(config, Mapping):
        raise ConfigError(prefix, "must be a mapping with at least 'driver'")
    if "driver" not in config:
        raise ConfigError(f"{prefix}.driver", f"is required (available: {', '.join(sorted(available()))})")
    section = dict(config)
    name = section.pop("driver")
    if not isinstance(name, str):
        raise ConfigError(f"{prefix}.driver", f"must be a string, got {name!r}")
    cls = rig_class(name)
    factory = getattr(cls, "from_config_realtime", None) if realtime else None
    return (factory or cls.from_config)(section, prefix)
