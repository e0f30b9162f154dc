"""The ``archive:`` section of the configuration file: where run files go, how often they are
flushed, how long they are kept, and the black box's window (docs/ARCHIVE.md)."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from ssgmt_rt.config import ConfigError, bounds, load_section


@dataclass(frozen=True)
class ArchiveConfig:
    dir: str = field(
        default="",
        metadata=bounds(
            doc="where run files go; '' = <daemon.state_dir>/archive (relative: to the config file)"
        ),
    )
    flush_s: float = field(
        default=1.0,
        metadata=bounds(
            ge=0.05, le=60, doc="a run file is written and flushed this often: a crash loses at most this"
        ),
    )
    keep_days: float = field(
        default=0.0,
        metadata=bounds(ge=0, le=36500, doc="delete run files older than this many days (0: no age limit)"),
    )
    keep_gb: float = field(
        default=0.0,
        metadata=bounds(
            ge=0, le=1e6, doc="delete the oldest run files while the archive is above this size (0: none)"
        ),
    )
    retention_every_s: float = field(
        default=60.0,
        metadata=bounds(ge=1, le=86400, doc="how often the recorder applies keep_days / keep_gb"),
    )
    runs: bool = field(
        default=True,
        metadata=bounds(
            doc="archive every run (track, setpoints, identify, calibrate); false: the black box only"
        ),
    )
    blackbox_s: float = field(
        default=8.0,
        metadata=bounds(
            ge=1, le=120, doc="full-rate telemetry kept in the recorder's ring (must exceed pre + post + 1 s)"
        ),
    )
    blackbox_pre_s: float = field(
        default=3.0,
        metadata=bounds(gt=0, le=100, doc="black box: seconds before the fault's latch written to its file"),
    )
    blackbox_post_s: float = field(
        default=1.0,
        metadata=bounds(gt=0, le=100, doc="black box: seconds after the latch written to its file"),
    )
    rcvhwm: int = field(
        default=500_000,
        metadata=bounds(
            ge=1000,
            le=10_000_000,
            doc="the recorder's telemetry queue (messages; 500/s at 1 kHz): "
            "what it may fall behind before frames are lost (and counted)",
        ),
    )
    status_file: str = field(
        default="",
        metadata=bounds(
            doc="the recorder's status (JSON, rewritten every second); '' = <runtime dir>/recorder.json"
        ),
    )

    def validate(self) -> None:
        if self.blackbox_pre_s + self.blackbox_post_s + 1.0 > self.blackbox_s:
            raise ConfigError(
                "blackbox_s",
                f"must be >= blackbox_pre_s + blackbox_post_s + 1 s "
                f"({self.blackbox_pre_s + self.blackbox_post_s + 1.0:g} s), "
                f"got {self.blackbox_s:g}",
            )


def load_archive_config(config: dict) -> ArchiveConfig:
    return load_section(ArchiveConfig, config.get("archive"), "archive")


def archive_dir(config: dict, base_dir: Path | None = None, cfg: ArchiveConfig | None = None) -> Path:
    """The archive directory of ``config``: ``archive.dir``, else ``<daemon.state_dir>/archive``."""
    from ssgmt_rt.service.settings import DaemonConfig, state_dir

    cfg = cfg or load_archive_config(config)
    if cfg.dir:
        p = Path(cfg.dir).expanduser()
        return p if p.is_absolute() or base_dir is None else base_dir / p
    return state_dir(load_section(DaemonConfig, config.get("daemon"), "daemon"), base_dir) / "archive"


def status_path(config: dict, base_dir: Path | None = None, cfg: ArchiveConfig | None = None) -> Path:
    from ssgmt_rt.service.settings import DaemonConfig, runtime_dir

    cfg = cfg or load_archive_config(config)
    if cfg.status_file:
        p = Path(cfg.status_file).expanduser()
        return p if p.is_absolute() or base_dir is None else base_dir / p
    return runtime_dir(load_section(DaemonConfig, config.get("daemon"), "daemon")) / "recorder.json"


def writable_dir(path: Path) -> str | None:
    """None if files can be made in ``path`` (created if missing), else the reason. A probe file
    is made and removed: permission bits do not tell for root, nor for a read-only mount."""
    import tempfile

    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return f"{path}: cannot create: {exc.strerror or exc}"
    try:
        with tempfile.TemporaryFile(dir=path, prefix=".probe-"):
            pass
    except OSError as exc:
        return f"{path}: cannot write: {exc.strerror or exc}"
    return None


def free_bytes(path: Path) -> int | None:
    try:
        st = os.statvfs(path)
    except OSError:
        return None
    return st.f_bavail * st.f_frsize
