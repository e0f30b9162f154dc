"""Retention of the archive: keep N days and/or N GB, deleting the oldest run files first and never
a protected one (the run in progress). Only files named as the archive names them are touched."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Iterable

from ssgmt_rt.archive.runfile import run_files


def apply_retention(
    folder: str | Path,
    *,
    keep_days: float = 0.0,
    keep_bytes: float = 0.0,
    protect: Iterable[str | Path] = (),
    now: float | None = None,
) -> list[Path]:
    """Delete what the limits say (0: no limit); the deleted paths, oldest first.

    Age and order are by the run id (its UTC start time), which a copy or a touch does not change.
    """
    now = time.time() if now is None else now
    keep = {Path(p).resolve() for p in protect}
    files = []
    for p in run_files(folder):  # sorted by name = by start time
        try:
            files.append((p, p.stat().st_size, _start_wall(p)))
        except OSError:
            continue  # gone meanwhile
    deleted: list[Path] = []

    def delete(p: Path) -> bool:
        if p.resolve() in keep:
            return False
        try:
            p.unlink()
        except FileNotFoundError:
            pass
        except OSError:
            return False
        deleted.append(p)
        return True

    if keep_days > 0:
        cutoff = now - keep_days * 86400.0
        rest = []
        for p, size, start in files:
            if not (start < cutoff and delete(p)):
                rest.append((p, size, start))
        files = rest
    if keep_bytes > 0:
        total = sum(size for _, size, _ in files)
        for p, size, _ in files:
            if total <= keep_bytes:
                break
            if delete(p):
                total -= size
    return deleted


def _start_wall(p: Path) -> float:
    from datetime import datetime, timezone

    stamp = p.stem.split("-", 1)[0]
    return datetime.strptime(stamp, "%Y%m%dT%H%M%S.%fZ").replace(tzinfo=timezone.utc).timestamp()
