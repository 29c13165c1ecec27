"""Fixtures: a synthetic mission written to an MCAP log, with what was written."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

from sewerdrone import messages as m

from evaluation.synth_logs import SynthParams, synthetic_mission
from groundstation.logs.writer import LogWriter


@dataclass
class WrittenLog:
    path: Path
    items: list[tuple[str, bytes, int]]  # (key, payload, log time ns) in write order
    params: SynthParams


def write_mission(path: Path, params: SynthParams, *, finish: bool = True, foxglove: bool = True) -> WrittenLog:
    items = []
    w = LogWriter(path, foxglove=foxglove)
    for key, msg, t in synthetic_mission(params):
        payload = m.encode(msg)
        t_log = w.write(key, payload, receive_ns=t, msg=msg)
        items.append((key, payload, t_log))
    if finish:
        w.close()
    else:
        w.flush()
    return WrittenLog(path, items, params)


@pytest.fixture(scope="session")
def mission_log(tmp_path_factory) -> WrittenLog:
    """A 12-second scripted mission with a hold and a collision (shared: read it, don't change it)."""
    return write_mission(tmp_path_factory.mktemp("logs") / "mission.mcap", SynthParams(duration_s=12.0, hold_at=0.6, collision_at=0.7, seed=1))


@pytest.fixture
def make_log():
    """``make_log(path, params, finish=True, foxglove=True) -> WrittenLog``."""
    return write_mission
