"""Replay a mission log into the ground station: a Link-like source and its transport controls.

:class:`ReplayLink` looks like a :class:`sewerdrone.link.Link` to the ground station: ``subscribe``,
``subscribe_raw`` and ``watch_liveliness`` deliver the recorded messages (the codec bytes exactly as
recorded); ``publish``, ``request`` and ``declare_queryable`` raise :class:`LinkError` (commands are
disabled while replaying); ``declare_token`` is a no-op.

:class:`Replayer` implements :class:`groundstation.replay_api.ReplayControl` over a
:class:`~groundstation.logs.index.LogIndex`: play/pause, speed 0.25–16×, seek (a snapshot of the
latest message of every channel at that time, then playback from there), step frame by frame on the
tracking camera, and the event timeline. A log still being written is tailed: the index grows and
playback follows it.

Timing: a background thread calls :meth:`Replayer.pump`, which delivers every message whose log time
is due at ``position = anchor + (clock() − wall anchor) · speed``. Tests pass their own ``clock`` and
call :meth:`Replayer.pump` themselves (``start_thread=False``).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from typing import Any, Callable

import numpy as np

from sewerdrone import messages as m
from sewerdrone.errors import DecodeError, LinkError
from sewerdrone.link import key_matches

from groundstation.logs.events import EVENT_TYPES, EventExtractor
from groundstation.logs.index import ChannelInfo, LogIndex

log = logging.getLogger(__name__)

MIN_SPEED = 0.25
MAX_SPEED = 16.0
#: Types delivered on seek whatever their age (the state they describe lasts).
STICKY_TYPES = ("CameraInfo", "MissionState", "ShaftEstimate", "DescentPlan", "Health")
#: Types never re-delivered on seek (they are events, not state).
EVENT_ONLY_TYPES = ("LogEvent", "Command", "CommandAck", "TargetRequest", "TargetReply")
#: Other types are delivered on seek only when at most this old.
SEEK_MAX_AGE_S = 5.0


class _Handle:
    def __init__(self, registry: list, entry: tuple, lock: threading.RLock) -> None:
        self._registry, self._entry, self._lock = registry, entry, lock

    def close(self) -> None:
        with self._lock:
            if self._entry in self._registry:
                self._registry.remove(self._entry)


class _NoopHandle:
    def close(self) -> None:
        pass


class ReplayLink:
    """A read-only Link fed by a replay (or by a re-run publishing its new results).

    Parameters
    ----------
    drone_ids : iterable of str
        Drones whose liveliness is reported as alive (``sewerdrone/<id>/alive/replay``).
    """

    def __init__(self, drone_ids: tuple[str, ...] = ()) -> None:
        self.decode_errors = 0
        self._lock = threading.RLock()
        self._subs: list[tuple[str, Callable]] = []
        self._raw_subs: list[tuple[str, Callable]] = []
        self._watchers: list[tuple[str, Callable]] = []
        self._alive: set[str] = set()
        self.delivered = 0
        for d in drone_ids:
            self.set_alive(d, True)

    # -- the Link surface -----------------------------------------------------------------------

    def subscribe(self, key_expr: str, callback: Callable[[str, Any], None]) -> _Handle:
        entry = (key_expr, callback)
        with self._lock:
            self._subs.append(entry)
        return _Handle(self._subs, entry, self._lock)

    def subscribe_raw(self, key_expr: str, callback: Callable[[str, bytes], None]) -> _Handle:
        entry = (key_expr, callback)
        with self._lock:
            self._raw_subs.append(entry)
        return _Handle(self._raw_subs, entry, self._lock)

    def watch_liveliness(self, key_expr: str, callback: Callable[[str, bool], None]) -> _Handle:
        entry = (key_expr, callback)
        with self._lock:
            self._watchers.append(entry)
            alive = [k for k in self._alive if key_matches(key_expr, k)]
        for k in sorted(alive):
            _safe(callback, k, True)
        return _Handle(self._watchers, entry, self._lock)

    def declare_token(self, key_expr: str) -> _NoopHandle:
        return _NoopHandle()

    def publish(self, key_expr: str, msg: Any, *, video: bool = False) -> None:
        raise LinkError(f"replay is read-only: cannot publish on {key_expr}")

    def publish_raw(self, key_expr: str, payload: bytes) -> None:
        raise LinkError(f"replay is read-only: cannot publish on {key_expr}")

    def declare_queryable(self, key_expr: str, handler: Any) -> Any:
        raise LinkError(f"replay is read-only: cannot answer requests on {key_expr}")

    def request(self, key_expr: str, msg: Any, *, timeout_s: float = 1.0) -> Any:
        raise LinkError(f"commands are disabled while replaying (request on {key_expr})")

    def close(self) -> None:
        with self._lock:
            self._subs.clear()
            self._raw_subs.clear()
            self._watchers.clear()

    # -- feeding --------------------------------------------------------------------------------

    def set_alive(self, drone_id: str, alive: bool) -> None:
        """Report ``sewerdrone/<drone_id>/alive/replay`` as alive or gone."""
        k = m.key(drone_id, f"{m.Keys.ALIVE}/replay")
        with self._lock:
            if (k in self._alive) == alive:
                return
            (self._alive.add if alive else self._alive.discard)(k)
            watchers = [cb for pat, cb in self._watchers if key_matches(pat, k)]
        for cb in watchers:
            _safe(cb, k, alive)

    def deliver(self, key: str, payload: bytes, msg: Any = None) -> None:
        """Hand one recorded payload to the subscribers of ``key`` (decoded once for the decoded
        ones; ``msg`` when the caller has decoded it already)."""
        with self._lock:
            raws = [cb for pat, cb in self._raw_subs if key_matches(pat, key)]
            subs = [cb for pat, cb in self._subs if key_matches(pat, key)]
        for cb in raws:
            _safe(cb, key, payload)
        if subs:
            if msg is None:
                try:
                    msg = m.decode(payload)
                except DecodeError as exc:
                    self.decode_errors += 1
                    log.warning("replay: dropped a payload on %s: %s", key, exc)
                    return
            for cb in subs:
                _safe(cb, key, msg)
        self.delivered += 1

    def inject(self, key: str, msg: Any) -> None:
        """Deliver a new message (a re-run's result) as if it had been recorded."""
        self.deliver(key, m.encode(msg), msg)


def _safe(fn: Callable, *args: Any) -> None:
    try:
        fn(*args)
    except Exception:
        log.exception("replay subscriber %r failed", getattr(fn, "__qualname__", fn))


class Replayer:
    """Transport controls over one mission log (:class:`groundstation.replay_api.ReplayControl`).

    Parameters
    ----------
    path : str or os.PathLike
        The MCAP log (finished, unfinished or still being written).
    link : ReplayLink, optional
        Where to deliver; one is made (``.link``) when omitted.
    clock : callable
        Monotonic seconds (tests pass a fake one).
    start_thread : bool
        Run the background thread that calls :meth:`pump` (tests drive :meth:`pump` themselves).
    poll_s : float
        How often a growing log is re-indexed.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        link: ReplayLink | None = None,
        clock: Callable[[], float] = time.monotonic,
        start_thread: bool = True,
        poll_s: float = 0.25,
    ) -> None:
        self.path = os.fspath(path)
        self.index = LogIndex(self.path)
        self.link = link if link is not None else ReplayLink()
        self._clock = clock
        self._lock = threading.RLock()
        self._wake = threading.Condition(self._lock)
        self._poll_s = float(poll_s)
        self._playing = False
        self._speed = 1.0
        self._position_ns = self.index.start_ns
        self._anchor_pos = self._position_ns
        self._anchor_wall = clock()
        self._cursor = 0
        self._last_refresh = clock()
        self._events = EventExtractor()
        self._events_upto = 0  # index position up to which events were extracted (in sorted order)
        self._events_t = -1  # ... and the log time of that position
        self._event_channels: set[int] = set()
        self._closed = False
        self._drones: set[str] = set()
        self._seek_listeners: list[Callable[[int], None]] = []
        self._update_channels()
        self._thread: threading.Thread | None = None
        if start_thread:
            self._thread = threading.Thread(target=self._run, name="replay", daemon=True)
            self._thread.start()

    # -- channels and drones --------------------------------------------------------------------

    def _update_channels(self) -> None:
        for ch in self.index.channels.values():
            if ch.type_name in EVENT_TYPES:
                self._event_channels.add(ch.id)
            try:
                d = m.drone_id_of(ch.topic)
            except ValueError:
                continue
            if d not in self._drones and not d.endswith("-rerun"):
                self._drones.add(d)
                self.link.set_alive(d, True)

    @property
    def drone_ids(self) -> tuple[str, ...]:
        """Drones seen in the log."""
        return tuple(sorted(self._drones))

    def frame_channel(self) -> ChannelInfo | None:
        """The channel :meth:`step` counts frames on: the tracking camera (the busiest one when
        several drones are in the log), else the busiest image channel."""
        images = [ch for ch in self.index.channels.values() if ch.type_name == "Image" and ch.id in self.index.counts]
        tracking = [ch for ch in images if ch.topic.endswith("/" + m.Keys.TRACKING_IMAGE)]
        pool = tracking or images
        if not pool:
            return None
        return max(pool, key=lambda ch: self.index.counts[ch.id])

    def log_time_s(self) -> float:
        """The replay position in seconds of log time (lock-free: a clock for the ground station's
        ages, which then stand still while paused)."""
        return self._position_ns / 1e9

    def add_seek_listener(self, fn: Callable[[int], None]) -> None:
        """Call ``fn(t_ns)`` on every jump (a seek back, or forward by more than a second), before the
        state at ``t_ns`` is delivered: the ground station forgets what it learnt later than that."""
        with self._lock:
            self._seek_listeners.append(fn)

    def path_until(self, drone_id: str, t_ns: int, *, max_points: int = 2000) -> np.ndarray:
        """(N, 3) positions in ``map`` the drone flew up to ``t_ns`` (its VehicleState messages,
        evenly thinned to at most ``max_points``)."""
        topic = m.key(drone_id, m.Keys.VEHICLE_STATE)
        with self._lock:
            ch = next((c for c in self.index.channels.values() if c.topic == topic), None)
            if ch is None or ch.id not in self.index.counts:
                return np.zeros((0, 3))
            pos = self.index.channel_positions(ch.id)
            pos = pos[self.index.times_ns[pos] <= int(t_ns)]
            if len(pos) > max_points:
                pos = pos[np.unique(np.linspace(0, len(pos) - 1, max_points).round().astype(int))]
            out = []
            for i in pos:
                try:
                    msg = m.decode(self.index.read(int(i))[2])
                except DecodeError:
                    continue
                p = getattr(msg, "position_m", None)
                if p is not None and all(np.isfinite(p)):
                    out.append(p)
        return np.asarray(out, float).reshape(-1, 3)

    # -- ReplayControl --------------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        """``position_ns, start_ns, end_ns, playing, speed, live`` (+ ``following``: the log is still
        being written, ``messages``, ``path``)."""
        with self._lock:
            return {
                "position_ns": int(self._position_ns),
                "start_ns": self.index.start_ns,
                "end_ns": self.index.end_ns,
                "playing": self._playing,
                "speed": self._speed,
                "live": False,
                "following": not self.index.finished,
                "messages": len(self.index),
                "path": self.path,
                "drone_ids": list(self.drone_ids),
            }

    def play(self) -> None:
        """Play from the current position (from the start when at the end of a finished log)."""
        with self._lock:
            if self.index.finished and self._cursor >= len(self.index) and len(self.index):
                self._seek_locked(self.index.start_ns)
            self._playing = True
            self._reanchor()
            self._wake.notify_all()

    def pause(self) -> None:
        with self._lock:
            if self._playing:
                self._advance(self._clock())
            self._playing = False
            self._wake.notify_all()

    def set_speed(self, x: float) -> None:
        """Playback speed, 0.25–16× (ValueError naming ``x`` otherwise)."""
        try:
            x = float(x)
        except (TypeError, ValueError):
            raise ValueError(f"x (speed) must be a number, got {x!r}") from None
        if not MIN_SPEED <= x <= MAX_SPEED:
            raise ValueError(f"x (speed) must be within {MIN_SPEED}–{MAX_SPEED}, got {x}")
        with self._lock:
            if self._playing:
                self._advance(self._clock())
            self._speed = x
            self._reanchor()
            self._wake.notify_all()

    def seek(self, t_ns: int) -> None:
        """Jump to ``t_ns`` (clamped to the log): deliver the latest message of every channel at that
        time (state, not events), then play on from there if playing."""
        try:
            t = int(t_ns)
        except (TypeError, ValueError):
            raise ValueError(f"t_ns must be an integer time in ns, got {t_ns!r}") from None
        with self._lock:
            self._seek_locked(t)
            self._wake.notify_all()

    def step(self, n_frames: int) -> None:
        """Pause and move ``n_frames`` tracking frames forward (negative: back), showing that frame."""
        try:
            n = int(n_frames)
        except (TypeError, ValueError):
            raise ValueError(f"n_frames must be an integer, got {n_frames!r}") from None
        with self._lock:
            if self._playing:
                self._advance(self._clock())
            self._playing = False
            ch = self.frame_channel()
            if ch is None or n == 0:
                self._seek_locked(self._position_ns)
                return
            pos = self.index.channel_positions(ch.id)
            times = self.index.times_ns[pos]
            cur = int(np.searchsorted(times, self._position_ns, side="right")) - 1  # the frame shown now
            j = int(np.clip(cur + n, 0, len(times) - 1))
            self._seek_locked(int(times[j]))

    def events(self) -> list[dict[str, Any]]:
        """The timeline's events so far (target selected, descent started, hold, abort, collision,
        other transitions, errors) as ``{t_ns, kind, text, drone_id}``."""
        with self._lock:
            self._extract_events()
            return [e.as_dict() for e in sorted(self._events.events, key=lambda e: e.t_ns)]

    # -- internals ------------------------------------------------------------------------------

    def _reanchor(self) -> None:
        self._anchor_pos = self._position_ns
        self._anchor_wall = self._clock()

    def _seek_locked(self, t: int) -> None:
        idx = self.index
        if len(idx):
            t = int(np.clip(t, idx.start_ns, idx.end_ns))
        if t < self._position_ns or t - self._position_ns > 1_000_000_000:
            for fn in list(self._seek_listeners):
                try:
                    fn(t)
                except Exception:
                    log.exception("a seek listener failed")
        latest = idx.latest_at(t)
        snapshot = []
        for cid, i in latest.items():
            ch = idx.channels.get(cid)
            if ch is None or ch.type_name in EVENT_ONLY_TYPES:
                continue
            age_s = (t - int(idx.times_ns[i])) / 1e9
            if ch.type_name in STICKY_TYPES or age_s <= SEEK_MAX_AGE_S:
                snapshot.append(i)
        for i in sorted(snapshot):
            ch, _t, data = idx.read(i)
            self.link.deliver(ch.topic, data)
        self._position_ns = t
        self._cursor = idx.position_at(t)
        self._reanchor()

    def _advance(self, now: float) -> int:
        """Deliver what is due at ``now``; returns how many messages were delivered."""
        idx = self.index
        target = self._anchor_pos + int((now - self._anchor_wall) * self._speed * 1e9)
        n = len(idx)
        if self._cursor >= n:
            if idx.finished:
                self._position_ns = max(self._position_ns, idx.end_ns) if n else self._position_ns
                self._playing = False
            else:  # following a growing log: wait for new data at real time
                self._position_ns = max(self._position_ns, min(target, idx.end_ns))
                self._reanchor()
            return 0
        stop = int(np.searchsorted(idx.times_ns, target, side="right"))
        # The position moves first, so a subscriber asking for it sees the time of what it is handed.
        self._position_ns = max(self._position_ns, min(target, idx.end_ns))
        delivered = 0
        if stop > self._cursor:
            batch = range(self._cursor, stop)
            # Latest frame wins: of several frames of one image channel due at once, show the newest.
            newest_image: dict[int, int] = {}
            chans = idx.channel_ids[self._cursor : stop]
            for cid in np.unique(chans):
                ch = idx.channels.get(int(cid))
                if ch is not None and ch.type_name == "Image":
                    newest_image[int(cid)] = self._cursor + int(np.flatnonzero(chans == cid)[-1])
            for i in batch:
                cid = int(idx.channel_ids[i])
                if cid in newest_image and newest_image[cid] != i:
                    continue
                ch, _t, data = idx.read(i)
                self.link.deliver(ch.topic, data)
                delivered += 1
            self._cursor = stop
        if self._cursor >= n and idx.finished:
            self._position_ns = idx.end_ns
            self._playing = False
        return delivered

    def _extract_events(self) -> None:
        idx = self.index
        n = len(idx)
        if self._events_upto >= n:
            return
        chans = idx.channel_ids[self._events_upto : n]
        mask = np.isin(chans, list(self._event_channels)) if self._event_channels else np.zeros(len(chans), bool)
        for j in np.flatnonzero(mask):
            i = self._events_upto + int(j)
            ch, t, data = idx.read(i)
            try:
                msg = m.decode(data)
            except DecodeError:
                continue
            self._events.feed(t, ch.topic, msg)
        self._events_upto = n
        self._events_t = int(idx.times_ns[n - 1])

    def refresh(self) -> int:
        """Re-index a growing log now; returns how many messages were added."""
        with self._lock:
            before_pos = self._position_ns
            added = self.index.refresh()
            if added:
                # Positions shift when messages with older stamps arrive: re-find the cursor by time.
                self._cursor = self.index.position_at(before_pos)
                # Events continue from the time extracted so far (a late message with an older stamp
                # than that is not seen as an event: rare, and never a state change of note).
                self._events_upto = self.index.position_at(self._events_t)
                self._update_channels()
                if self._position_ns == 0:
                    self._position_ns = self.index.start_ns
                    self._reanchor()
            self._last_refresh = self._clock()
            return added

    def pump(self) -> int:
        """One step of playback at ``clock()``: re-index a growing log when due, deliver what is
        due. Returns how many messages were delivered."""
        with self._lock:
            now = self._clock()
            if not self.index.finished and now - self._last_refresh >= self._poll_s:
                self.refresh()
            if not self._playing:
                return 0
            return self._advance(now)

    def _run(self) -> None:
        while True:
            with self._lock:
                if self._closed:
                    return
                try:
                    self.pump()
                except Exception:
                    log.exception("replay of %s failed; pausing", self.path)
                    self._playing = False
                wait = 0.1
                if self._playing and self._cursor < len(self.index):
                    due = (int(self.index.times_ns[self._cursor]) - self._position_ns) / 1e9 / self._speed
                    wait = min(max(due, 0.001), 0.05)
                elif not self.index.finished:
                    wait = self._poll_s
                self._wake.wait(wait)

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._playing = False
            self._wake.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.index.close()

    def __enter__(self) -> "Replayer":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
