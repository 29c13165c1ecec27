"""Tracking manholes across frames by their position in ``map`` (thesis §4.2.2.3 with ref. [31]'s
confirmation over consecutive frames): a manhole is confirmed after it was seen in ``confirm_hits`` of
the last ``window`` frames at the same place, keeps a stable id through small motions and a few missed
frames, and reports a smoothed centre."""

from __future__ import annotations

import itertools
import math
import threading
from collections import deque
from dataclasses import dataclass, replace
from typing import Iterator, Sequence

from sewerdrone.messages import Ellipse, Manhole


@dataclass(frozen=True)
class TrackerParams:
    """Tunables of :class:`ManholeTracker`.

    Attributes
    ----------
    gate_m : float
        Largest distance on the ground between a detection and a track's centre to associate them.
    confirm_hits, window : int
        Confirmed after ``confirm_hits`` detections in the last ``window`` frames (N of M).
    max_misses : int
        A track is dropped after this many consecutive frames without a detection.
    min_alpha : float
        Smallest weight of a new measurement in the smoothed centre (the first ones are averaged).
    """

    gate_m: float = 0.3
    confirm_hits: int = 3
    window: int = 5
    max_misses: int = 10
    min_alpha: float = 0.15

    def __post_init__(self) -> None:
        if self.gate_m <= 0:
            raise ValueError(f"gate_m must be positive, got {self.gate_m}")
        if not (1 <= self.confirm_hits <= self.window):
            raise ValueError(f"need 1 ≤ confirm_hits ≤ window, got {self.confirm_hits} of {self.window}")
        if self.max_misses < 0:
            raise ValueError(f"max_misses must be ≥ 0, got {self.max_misses}")
        if not (0 < self.min_alpha <= 1):
            raise ValueError(f"min_alpha must be in (0, 1], got {self.min_alpha}")


@dataclass(frozen=True)
class Track:
    """A snapshot of one track: the latest ellipse and image centre, the smoothed map centre.

    It has the attributes of :class:`sewerdrone.messages.Manhole` (``track_id``, ``ellipse``,
    ``center_map_m``, ``center_px``, ``diameter_m``, ``confidence``, ``confirmed``, ``hits``) plus
    ``misses`` (consecutive frames unseen) and ``last_stamp_ns``.
    """

    track_id: int
    ellipse: Ellipse
    center_map_m: tuple[float, float, float]
    center_px: tuple[float, float]
    diameter_m: float
    confidence: float
    confirmed: bool
    hits: int
    misses: int
    last_stamp_ns: int

    def to_manhole(self) -> Manhole:
        return Manhole(
            track_id=self.track_id,
            ellipse=self.ellipse,
            center_map_m=self.center_map_m,
            center_px=self.center_px,
            diameter_m=self.diameter_m,
            confidence=self.confidence,
            confirmed=self.confirmed,
            hits=self.hits,
        )


def _vec3(v) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def _vec2(v) -> tuple[float, float]:
    return (float(v[0]), float(v[1]))


class _State:
    __slots__ = ("track", "seen", "n")

    def __init__(self, track: Track, window: int) -> None:
        self.track = track
        self.seen: deque[bool] = deque([True], maxlen=window)
        self.n = 1


class ManholeTracker:
    """Associates each frame's manholes with tracks (greedy nearest neighbour on the ground, gated).

    Thread-safe: :meth:`update` (the detection worker) and :meth:`tracks` (a target request) may run on
    different threads.
    """

    def __init__(self, params: TrackerParams = TrackerParams(), *, ids: Iterator[int] | None = None) -> None:
        """``ids``: where new track ids come from (default 1, 2, …); trackers that share one never
        give two tracks the same id."""
        self.params = params
        self._states: dict[int, _State] = {}
        self._ids = ids if ids is not None else itertools.count(1)
        self._lock = threading.Lock()

    def update(self, manholes: Sequence[Manhole], stamp_ns: int) -> tuple[Manhole, ...]:
        """Feed one frame's manholes (``track_id`` ignored); returns them with their track ids and
        confirmation (in the input's order). A frame with no manholes still counts as a miss."""
        p = self.params
        with self._lock:
            states = list(self._states.values())
            pairs = []
            for di, m in enumerate(manholes):
                for st in states:
                    c = st.track.center_map_m
                    d = math.hypot(m.center_map_m[0] - c[0], m.center_map_m[1] - c[1])
                    if d <= p.gate_m:
                        pairs.append((d, di, st.track.track_id))
            pairs.sort()
            assigned: dict[int, int] = {}
            used: set[int] = set()
            for _, di, tid in pairs:
                if di in assigned or tid in used:
                    continue
                assigned[di] = tid
                used.add(tid)
            out: list[Manhole] = []
            touched: set[int] = set()
            for di, m in enumerate(manholes):
                tid = assigned.get(di)
                if tid is None:
                    tid = next(self._ids)
                    track = Track(tid, m.ellipse, _vec3(m.center_map_m), _vec2(m.center_px), float(m.diameter_m),
                                  float(m.confidence), p.confirm_hits <= 1, 1, 0, int(stamp_ns))
                    self._states[tid] = _State(track, p.window)
                else:
                    st = self._states[tid]
                    st.seen.append(True)
                    st.n += 1
                    old = st.track
                    alpha = max(1.0 / st.n, p.min_alpha)
                    c = tuple(float((1 - alpha) * o + alpha * v) for o, v in zip(old.center_map_m, m.center_map_m))
                    confirmed = old.confirmed or sum(st.seen) >= p.confirm_hits
                    st.track = Track(tid, m.ellipse, c, _vec2(m.center_px),
                                     float((1 - alpha) * old.diameter_m + alpha * m.diameter_m),
                                     float(m.confidence), confirmed, old.hits + 1, 0, int(stamp_ns))
                touched.add(tid)
                out.append(self._states[tid].track.to_manhole())
            for tid, st in list(self._states.items()):
                if tid in touched:
                    continue
                st.seen.append(False)
                st.track = replace(st.track, misses=st.track.misses + 1)
                if st.track.misses > p.max_misses:
                    del self._states[tid]
            return tuple(out)

    def tracks(self, *, confirmed_only: bool = False) -> tuple[Track, ...]:
        """Live tracks by id."""
        with self._lock:
            ts = [s.track for s in self._states.values()]
        return tuple(sorted((t for t in ts if t.confirmed or not confirmed_only), key=lambda t: t.track_id))

    def get(self, track_id: int) -> Track | None:
        with self._lock:
            st = self._states.get(int(track_id))
            return st.track if st is not None else None

    def take(self, track_id: int) -> Track | None:
        """Remove the track ``track_id`` and return it (None when there is none)."""
        with self._lock:
            st = self._states.pop(int(track_id), None)
            return st.track if st is not None else None

    def adopt(self, track: Track) -> None:
        """Keep ``track`` (another tracker's, with its id) as one of these tracks from now on."""
        with self._lock:
            st = _State(track, self.params.window)
            st.n = max(1, int(track.hits))
            self._states[int(track.track_id)] = st

    def reset(self) -> None:
        with self._lock:
            self._states.clear()
