"""The daemon's model policy: which controller it builds, from which parameter file, and how models
are saved (``save_models``) and swapped in (``load_models``) while it runs.

At start the saved models (``<daemon.state_dir>/models.npz``) are preferred to ``daemon.models``
when they were adapted from that same calibration (its SHA-256, kept in their provenance).
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import logging
import os
import stat
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping

import numpy as np

from ssgmt_rt.config import ConfigError, load_section
from ssgmt_rt.service.protocol import ProtocolError
from ssgmt_rt.service.settings import (
    SAVED_MODELS_NAME,
    DaemonConfig,
    resolve_path,
    saved_models_path,
    state_dir,
)

if TYPE_CHECKING:
    from ssgmt_rt.control.composite import CompositeController
    from ssgmt_rt.control.params import ControlModels

# The control core's models and composite controller pull scipy (about a second to import): they
# are imported where the daemon builds, loads or saves them, not by a daemon with its own controller.

log = logging.getLogger("ssgmt_rt.service.daemon")  # the daemon's one log

#: ``auto_models(config, config_path, *, seed, variation, progress) -> (models, path, cached)``:
#: the simulated rig's cached calibration for ``daemon.models: auto``, given by the caller (the CLI
#: passes ``ssgmt simulate``'s), so the service does not import the experiments
AutoModels = Callable[..., "tuple[ControlModels, Path, bool]"]

CONTROLLER_METHODS = ("step", "set_trajectory", "set_mode", "set_params")  # the supervisor's protocol


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def is_param_file(path: Path) -> bool:
    """A parameter file (``ssgmt-params`` of any version, even one that fails its checksum): an npz
    whose ``meta`` entry says so. Only these may be replaced by ``save_models``."""
    try:
        with np.load(path, allow_pickle=False) as npz:
            if "meta" not in npz.files:
                return False
            meta = json.loads(bytes(npz["meta"]).decode())
    except Exception:
        return False
    from ssgmt_rt.control.params import FORMAT

    return isinstance(meta, dict) and meta.get("format") == FORMAT


def model_snapshot(ctrl: Any) -> dict:
    """The controller's weights as plain lists (the ``model`` telemetry frame); never raises."""
    fn = getattr(ctrl, "weights", None) or getattr(ctrl, "model_snapshot", None)
    if fn is None:
        return {}
    try:
        w = fn() if callable(fn) else fn
    except Exception as exc:  # a snapshot must never take the publisher down
        return {"error": f"{type(exc).__name__}: {exc}"}
    out = {}
    for k, v in dict(w).items():
        if isinstance(v, np.ndarray):
            out[k] = np.array(v, dtype=float).tolist()
        else:
            out[k] = v
    return out


# -------------------------------------------------------------------------------------- at start


def _checked_controller(factory: Any, spec: str, *args: Any) -> Any:
    """``factory(*args)``, refused in one line unless it is callable, returns, and returns a
    controller (the methods the supervisor calls)."""
    key = "daemon.controller_factory"
    if not callable(factory):
        raise ConfigError(key, f"{spec!r} is not callable ({type(factory).__name__})")
    try:
        ctrl = factory(*args)
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(key, f"{spec!r} failed: {type(exc).__name__}: {exc}"[:300]) from None
    missing = [m for m in CONTROLLER_METHODS if not callable(getattr(ctrl, m, None))]
    if missing:
        raise ConfigError(
            key,
            f"{spec!r} returned a {type(ctrl).__name__}, not a controller "
            f"(lacks {', '.join(missing)}; needs {', '.join(CONTROLLER_METHODS)})",
        )
    return ctrl


def _factory_controller(
    spec: str, config: Mapping[str, Any], period_s: float, caps: Any, base_dir: Path | None
) -> Any:
    """``daemon.controller_factory: "module:callable"``, loaded and called."""
    mod, _, attr = spec.partition(":")
    try:
        factory = getattr(importlib.import_module(mod), attr)
    except Exception as exc:  # ImportError, or whatever the module raises on import
        raise ConfigError("daemon.controller_factory", f"cannot load {spec!r}: {exc}") from None
    return _checked_controller(factory, spec, config, period_s, caps, base_dir)


def _auto_models(
    config: Mapping[str, Any], caps: Any, base_dir: Path | None, auto_models: AutoModels | None
) -> tuple[ControlModels, Path]:
    """``daemon.models: auto``: the simulated rig's cached calibration (made now if missing)."""
    if not caps.simulated:
        raise ConfigError(
            "daemon.models",
            "'auto' is for the simulated rig only: give the parameter file of `ssgmt calibrate` for this rig",
        )
    if auto_models is None:
        raise ConfigError(
            "daemon.models",
            "'auto' needs the simulated rig's calibration, which "
            "`ssgmt run` provides: give the parameter file of "
            "`ssgmt calibrate` here",
        )
    rig = config.get("rig") or {}
    path = (base_dir / "config.yaml") if base_dir is not None else Path("config.yaml")

    def progress(what: str, frac: float) -> None:
        print(
            f"\rcalibrating (once, cached): {what} {100 * frac:3.0f} %", end="", file=sys.stderr, flush=True
        )

    models, cal_path, cached = auto_models(
        dict(config),
        path,
        seed=int(rig.get("seed", 1)),
        variation=float(rig.get("variation", 0.0)),
        progress=progress,
    )
    if not cached:
        print(f"\ncalibration saved to {cal_path}", file=sys.stderr)
    log.info("models: %s (%s)", cal_path, "cached" if cached else "calibrated now")
    return models, Path(cal_path)


def _prefer_saved(
    models: ControlModels, configured: Path, sha: str, dcfg: DaemonConfig, base_dir: Path | None, info: dict
) -> ControlModels:
    """The saved models instead of ``models`` when they were adapted from the same calibration
    (``sha``); a corrupt saved file is refused, one from another calibration left alone."""
    from ssgmt_rt.control.params import ParamFileError, load_models

    saved = saved_models_path(dcfg, base_dir)
    if not (dcfg.load_saved_models and saved.exists()):
        return models
    try:
        saved_models = load_models(saved)
    except ParamFileError as exc:
        raise ConfigError(
            "daemon.state_dir",
            f"{saved}: the saved models are refused: {exc.reason}. Move the file "
            f"away (or delete it) to start from daemon.models ({configured}), or "
            f"set daemon.load_saved_models: false",
        ) from None
    based = (saved_models.provenance.get("saved_by_daemon") or {}).get("based_on_sha256")
    if based == sha:
        info.update(source="saved", path=str(saved), sha256=file_sha256(saved))
        log.info("models: the saved models %s (adapted from %s)", saved, configured)
        return saved_models
    info["warning"] = (
        f"saved models {saved} were adapted from another calibration than "
        f"daemon.models ({configured}): starting from daemon.models"
    )
    log.warning(info["warning"])
    return models


def build_controller(
    config: Mapping[str, Any],
    period_s: float,
    caps: Any,
    base_dir: Path | None = None,
    info: dict | None = None,
    auto_models: AutoModels | None = None,
) -> Any:
    """The controller the configuration names.

    Default: the composite controller (ssgmt_rt.control.composite) with the models of
    ``daemon.models`` — or of the daemon's saved models (``<daemon.state_dir>/models.npz``) when
    they were adapted from that same file — and the ``control:`` section; ``daemon.models: auto``
    takes them from ``auto_models`` (:data:`AutoModels`).
    ``daemon.controller_factory: "module:callable"`` plugs in another one, called as
    ``callable(config, period_s, caps, base_dir)``. ``info`` (a dict) receives what was loaded:
    ``source`` (config | saved | factory), ``path``, ``sha256``, ``configured_path``,
    ``based_on_sha256`` (the calibration the models descend from), ``warning``.
    """
    from ssgmt_rt.control.composite import CompositeController
    from ssgmt_rt.control.params import ParamFileError, load_models

    info = {} if info is None else info
    dcfg = load_section(DaemonConfig, config.get("daemon"), "daemon")
    if dcfg.controller_factory:
        info.update(source="factory", path=None, factory=dcfg.controller_factory)
        return _factory_controller(dcfg.controller_factory, config, period_s, caps, base_dir)
    if not dcfg.models:
        raise ConfigError(
            "daemon.models", "is required: the parameter file written by `ssgmt calibrate --out FILE`"
        )
    if dcfg.models == "auto":
        models, configured = _auto_models(config, caps, base_dir, auto_models)
    else:
        configured = resolve_path(dcfg.models, base_dir)
        try:
            models = load_models(configured)
        except ParamFileError as exc:
            raise ConfigError("daemon.models", f"{exc.key}: {exc.reason}") from None
    sha = file_sha256(configured)
    info.update(
        source="config",
        path=str(configured),
        sha256=sha,
        configured_path=str(configured),
        based_on_sha256=sha,
    )
    models = _prefer_saved(models, configured, sha, dcfg, base_dir, info)
    return CompositeController.from_config(
        models,
        config.get("control"),
        period_s,
        rig_current_limit_a=caps.current_limit_a,
        rig_stroke_um=caps.stroke_m * 1e6,
    )


# ------------------------------------------------------------------------------ save_models, load_models


def save_target(dcfg: DaemonConfig, base_dir: Path | None, path: str | None) -> Path:
    """Where ``save_models`` writes: the saved-models file (its state directory made if
    missing), or ``path`` — relative: in the state directory; its directory must exist; an
    existing file is replaced only if it is a parameter file (``ssgmt-params``)."""
    sdir = state_dir(dcfg, base_dir)
    if not path:
        target = Path(os.path.abspath(sdir / SAVED_MODELS_NAME))
    else:
        p = Path(path).expanduser()
        if not p.is_absolute():
            try:  # the daemon's own directory (as for the default)
                sdir.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise ProtocolError(
                    "io_error", f"save_models: the state directory {sdir}: {exc.strerror or exc}"
                ) from None
        target = Path(os.path.abspath(p if p.is_absolute() else sdir / p))
        if not target.parent.is_dir():
            raise ProtocolError(
                "bad_argument",
                f"save_models: path: the directory "
                f"{target.parent} does not exist (not created; a "
                f"relative path is in the state directory {sdir})",
            )
    try:
        st = os.lstat(target)
    except FileNotFoundError:
        return target
    except OSError as exc:
        raise ProtocolError("io_error", f"save_models: {target}: {exc.strerror or exc}") from None
    if stat.S_ISLNK(st.st_mode) or not stat.S_ISREG(st.st_mode):
        raise ProtocolError(
            "bad_argument",
            f"save_models: path: {target} exists and is not a regular file; refusing to replace it",
        )
    if not is_param_file(target):
        raise ProtocolError(
            "bad_argument",
            f"save_models: path: {target} exists and is not a "
            f"parameter file of this daemon; refusing to "
            f"overwrite it (choose another name)",
        )
    return target


def models_to_save(
    controller: Any, submit: Callable[..., Any], models_info: Mapping[str, Any]
) -> ControlModels:
    """The controller's models with the adapted Ĝ as the new starting point, copied in the loop's
    thread (``submit("snapshot", fn=...)``), their provenance naming the calibration they descend from."""
    ctrl = getattr(controller, "wrapped", controller)
    if getattr(ctrl, "models", None) is None:
        raise ProtocolError("not_supported", "save_models: this controller has no models")

    def snapshot():  # in the loop's thread: a consistent copy
        w = ctrl.weights()
        return ctrl.models, np.array(w["g"], dtype=float)

    models, g = submit("snapshot", fn=snapshot)
    prov = dict(models.provenance)
    prov["saved_by_daemon"] = {
        "wall": time.time(),
        "g_fir": "adapted online",
        "based_on_sha256": models_info.get("based_on_sha256"),
        "based_on_path": models_info.get("configured_path"),
    }
    return dataclasses.replace(
        models, provenance=prov, **({"g_fir": g} if g.shape == models.g_fir.shape else {})
    )


def write_models(models: ControlModels, target: Path) -> tuple[Path, str]:
    """``models`` written atomically with a checksum to ``target``: (the path, its SHA-256)."""
    from ssgmt_rt.control.params import save_models

    try:
        out = save_models(models, target)
    except OSError as exc:
        raise ProtocolError("io_error", f"save_models: {target}: {exc.strerror or exc}") from None
    return out, file_sha256(out)


def controller_from_file(
    path: str, max_bytes: int, old: Any, caps: Any, period_s: float
) -> tuple[CompositeController, ControlModels, str]:
    """A new composite controller from the parameter file ``path`` (a regular file within
    ``max_bytes``: daemon.max_models_bytes), with the running controller ``old``'s parameters:
    (controller, models, SHA-256 of the bytes read). Built here, off the loop."""
    from ssgmt_rt.control.composite import CompositeController
    from ssgmt_rt.control.params import ParamFileError, load_models_bytes, read_param_file

    try:
        raw = read_param_file(path, max_bytes)
    except ParamFileError as exc:
        where = " (daemon.max_models_bytes)" if "limit" in exc.reason else ""
        raise ProtocolError("bad_argument", f"load_models: {exc}{where}") from None
    if not isinstance(getattr(old, "wrapped", old), CompositeController):
        raise ProtocolError("not_supported", "load_models: only the composite controller loads models")
    try:
        models = load_models_bytes(raw, str(path), max_bytes)
        new = CompositeController.from_models(
            models, period_s, rig_current_limit_a=caps.current_limit_a, rig_stroke_um=caps.stroke_m * 1e6
        )
        params = {k: v for k, v in old.params().items() if k != "effective"}
        new.set_params(**params)
    except ConfigError as exc:
        raise ProtocolError("bad_argument", f"load_models: {exc}") from None
    return new, models, hashlib.sha256(raw).hexdigest()  # of what was loaded (the path may change)


def note_loaded(models_info: dict, models: ControlModels, sha: str, path: str) -> None:
    """``models_info`` (status.models) after ``load_models``: the calibration the loaded models
    descend from; the configured path kept when it is the same calibration."""
    based = (models.provenance.get("saved_by_daemon") or {}).get("based_on_sha256") or sha
    models_info.update(
        source="loaded",
        path=str(path),
        sha256=sha,
        based_on_sha256=based,
        configured_path=(
            models_info.get("configured_path") if based == models_info.get("based_on_sha256") else str(path)
        ),
    )
