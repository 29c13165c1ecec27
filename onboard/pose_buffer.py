"""A short history of the vehicle's pose, to look up ``T_map_base`` at a camera frame's capture time."""

from __future__ import annotations

import bisect
import threading
from dataclasses import dataclass

import numpy as np

from sewerdrone.geometry import T_map_base, matrix_to_quat_wxyz, quat_wxyz_to_matrix


@dataclass(frozen=True)
class PoseLookup:
    """``T_map_base`` at a stamp; falsy (with a reason) when the buffer cannot answer."""

    T_map_base: np.ndarray | None
    reason: str = ""

    def __bool__(self) -> bool:
        return self.T_map_base is not None


class PoseBuffer:
    """Thread-safe ring of ``(stamp_ns, position_m, orientation_wxyz)``, interpolated on lookup.

    Positions interpolate linearly, orientations by normalised linear quaternion blend (adequate for
    the few tens of milliseconds between autopilot samples).
    """

    def __init__(self, maxlen: int = 400) -> None:
        self._stamps: list[int] = []
        self._poses: list[tuple[np.ndarray, np.ndarray]] = []
        self._maxlen = maxlen
        self._lock = threading.Lock()

    def add(self, stamp_ns: int, position_m, orientation_wxyz) -> None:
        p = np.asarray(position_m, dtype=float)
        q = np.asarray(orientation_wxyz, dtype=float)
        with self._lock:
            i = bisect.bisect_right(self._stamps, stamp_ns)
            self._stamps.insert(i, int(stamp_ns))
            self._poses.insert(i, (p, q))
            if len(self._stamps) > self._maxlen:
                del self._stamps[0], self._poses[0]

    def latest(self) -> PoseLookup:
        with self._lock:
            if not self._stamps:
                return PoseLookup(None, "no vehicle pose received yet")
            p, q = self._poses[-1]
        return PoseLookup(T_map_base(p, q))

    def at(self, stamp_ns: int, *, max_gap_ns: int = 200_000_000) -> PoseLookup:
        """Pose at ``stamp_ns``; extrapolation beyond the newest sample is a hold, up to ``max_gap_ns``."""
        with self._lock:
            if not self._stamps:
                return PoseLookup(None, "no vehicle pose received yet")
            i = bisect.bisect_left(self._stamps, stamp_ns)
            if i == 0:
                gap = self._stamps[0] - stamp_ns
                if gap > max_gap_ns:
                    return PoseLookup(None, f"frame is {gap / 1e6:.0f} ms older than the oldest pose")
                p, q = self._poses[0]
                return PoseLookup(T_map_base(p, q))
            if i == len(self._stamps):
                gap = stamp_ns - self._stamps[-1]
                if gap > max_gap_ns:
                    return PoseLookup(None, f"newest pose is {gap / 1e6:.0f} ms older than the frame")
                p, q = self._poses[-1]
                return PoseLookup(T_map_base(p, q))
            t0, t1 = self._stamps[i - 1], self._stamps[i]
            (p0, q0), (p1, q1) = self._poses[i - 1], self._poses[i]
        w = 0.0 if t1 == t0 else (stamp_ns - t0) / (t1 - t0)
        if np.dot(q0, q1) < 0:
            q1 = -q1
        q = (1 - w) * q0 + w * q1
        return PoseLookup(T_map_base((1 - w) * p0 + w * p1, q / np.linalg.norm(q)))
