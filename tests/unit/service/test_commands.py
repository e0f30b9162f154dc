"""The daemon's command table against the protocol's, and the model policy's refusals, in-process."""

from __future__ import annotations

import inspect
import types

import pytest

from ssgmt_rt.config import ConfigError
from ssgmt_rt.service.commands import COMMAND_HANDLERS, dispatch
from ssgmt_rt.service.models import build_controller
from ssgmt_rt.service.protocol import COMMANDS, ProtocolError


def test_every_protocol_command_has_a_handler_taking_its_arguments():
    """The table has the names of protocol.COMMANDS (which docs/PROTOCOL.md is generated from),
    and each handler's keyword parameters are that command's arguments, the optional ones with a
    default (identify and calibrate pass theirs on to the supervisor as given)."""
    assert set(COMMAND_HANDLERS) == set(COMMANDS)
    for name, handler in COMMAND_HANDLERS.items():
        params = list(inspect.signature(handler).parameters.values())[1:]  # after the daemon
        if any(p.kind is p.VAR_KEYWORD for p in params):
            assert name in ("identify", "calibrate"), name
            continue
        assert all(p.kind is p.KEYWORD_ONLY for p in params), name
        assert {p.name for p in params} == set(COMMANDS[name]), name
        for p in params:
            required = COMMANDS[name][p.name][1]
            assert (p.default is p.empty) == required, (name, p.name)


def test_dispatch_calls_the_handler_with_the_arguments_and_refuses_while_stopping():
    submitted = []
    d = types.SimpleNamespace(
        shutdown_started=None,
        dcfg=types.SimpleNamespace(axis="z"),
        _submit=lambda name, **kw: submitted.append((name, kw)) or {"ok": 1},
    )
    assert dispatch(d, "setpoint", {"um": 5.0}) == {"ok": 1}
    dispatch(d, "identify", {"duration_s": 2.0})
    dispatch(d, "arm", {})
    assert submitted == [("setpoint", {"um": 5.0}), ("identify", {"duration_s": 2.0}), ("arm", {})]
    d.shutdown_started = 1.0
    with pytest.raises(ProtocolError) as ei:
        dispatch(d, "arm", {})
    assert ei.value.code == "illegal_state" and "shutting down" in ei.value.message
    pong = dispatch(d, "ping", {})
    assert pong["pong"] is True and pong["axis"] == "z"


def test_models_auto_without_a_calibration_provider_is_refused_naming_the_key():
    """build_controller does not reach the experiments: ``daemon.models: auto`` needs the caller's
    ``auto_models`` (``ssgmt run`` gives it); without it, a one-line error on daemon.models."""
    caps = types.SimpleNamespace(simulated=True, current_limit_a=2.0, stroke_m=60e-6)
    with pytest.raises(ConfigError) as ei:
        build_controller({"daemon": {"models": "auto"}}, 1e-3, caps)
    assert ei.value.key == "daemon.models" and "ssgmt run" in str(ei.value)
    calls = []

    def auto_models(config, path, *, seed, variation, progress):
        calls.append((seed, variation))
        raise ConfigError("calibration", "stop here")

    with pytest.raises(ConfigError, match="stop here"):
        build_controller(
            {"daemon": {"models": "auto"}, "rig": {"seed": 7}}, 1e-3, caps, auto_models=auto_models
        )
    assert calls == [(7, 0.0)]
