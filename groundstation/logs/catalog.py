"""The mission list of the ground station: every MCAP log in a directory with its time range and
report."""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

from groundstation.logs.index import LogFormatError, LogIndex

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MissionSummary:
    """One mission log: path, name (file stem), first message time (epoch ns), duration, file size,
    the HTML report beside it (``<stem>.html``, None when not built), whether the log is complete
    (False: being written, or cut — ``sewerdrone logs recover``) and why it could not be read."""

    path: str
    name: str
    start_ns: int
    duration_s: float
    size_bytes: int
    report_path: str | None
    finished: bool = True
    messages: int = 0
    reason: str = ""


def report_path_for(log_path: str | os.PathLike) -> Path:
    """Where the report of a log is written by default: ``<stem>.html`` beside it."""
    p = Path(log_path)
    return p.with_suffix(".html")


def summarize(path: str | os.PathLike) -> MissionSummary:
    """The :class:`MissionSummary` of one log (never raises for a bad file: ``reason`` says why)."""
    p = Path(path)
    size = p.stat().st_size if p.exists() else 0
    rep = report_path_for(p)
    report = str(rep) if rep.is_file() else None
    try:
        with LogIndex(p, accept=lambda ch: False) as idx:  # counts and times only: a finished log's summary
            start, end = idx.time_range_ns
            return MissionSummary(str(p), p.stem, start, (end - start) / 1e9, size, report, idx.finished,
                                  idx.replayable_count())
    except (LogFormatError, OSError, ValueError) as exc:
        return MissionSummary(str(p), p.stem, 0, 0.0, size, report, False, 0, str(exc))


def list_missions(directory: str | os.PathLike) -> list[MissionSummary]:
    """Every ``*.mcap`` in ``directory`` (not recursive), newest first.

    Raises
    ------
    ValueError
        When ``directory`` is not a directory.
    """
    d = Path(directory)
    if not d.is_dir():
        raise ValueError(f"directory must be an existing directory, got {str(d)!r}")
    out = [summarize(p) for p in sorted(d.glob("*.mcap")) if p.is_file()]
    return sorted(out, key=lambda s: (s.start_ns, s.name), reverse=True)
