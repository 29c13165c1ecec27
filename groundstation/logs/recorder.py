"""The mission recorder: every Zenoh message into one MCAP file, crash-safe.

The link callback only appends ``(key, payload, receive_ns)`` to a queue (it never blocks); a writer
thread decodes, writes and, at least every ``flush_interval_s``, closes the open chunk and flushes the
file. After a ``kill -9`` at most the last ``flush_interval_s`` is lost and
:func:`groundstation.logs.recover.recover` turns the unfinished file into a complete one.

Example
-------
>>> rec = MissionRecorder("missions/2026-12-14T05-00.mcap")   # doctest: +SKIP
>>> rec.attach(link)                                          # doctest: +SKIP
>>> ...
>>> rec.close()                                               # doctest: +SKIP
"""

from __future__ import annotations

import collections
import logging
import os
import threading
import time
from typing import Any

from sewerdrone import messages as m

from groundstation.logs.writer import LogWriter, WriterStats

log = logging.getLogger(__name__)

#: JPEG quality of the raw mono8 tracking frames in the ground station's mission log. Measured on
#: the simulator's 640×480 frames at 2 m over the street: q90 77 kB, q50 22 kB a frame; the mean
#: pixel error against the raw frame 2.3 (q90) against 4.0 grey levels (q50), i.e. about the
#: camera's own noise; a detection re-run on q50 frames finds the same manholes as on the raw ones
#: (centre within 0.04 px, diameter within 0.3 mm, 40 frames); on the 2743 frames of a demo mission,
#: re-run at q50 against q90: a manhole in 698 against 707 frames (37 marginal frames differ), the
#: centre within 0.02 px median, 0.21 px p95. At 30 Hz a quality of 90 alone is ~80 MB a minute,
#: far past the log budget (600 MB for a 15-minute mission).
RECORD_JPEG_QUALITY = 50


class MissionRecorder:
    """Record payloads into an MCAP file from a writer thread.

    Parameters
    ----------
    path : str or os.PathLike
        The MCAP file to create.
    chunk_size : int
        Chunk size in bytes (uncompressed; 1 MiB). The flush closes the open chunk at least every
        ``flush_interval_s`` whatever its size, so a crash loses at most that long.
    flush_interval_s : float
        Longest time between flushes (0.05–10 s).
    foxglove : bool
        Write Foxglove well-known messages beside the project's own.
    max_queue_bytes : int
        Backlog above which new payloads are dropped (and counted in ``dropped``) instead of
        growing memory without bound.
    metadata : dict, optional
        Extra metadata written at the start (drone id, operator, ...).
    jpeg_quality : int, optional
        Raw mono8 frames are stored as JPEG at this quality (10–100); None: lossless PNG (see
        :class:`~groundstation.logs.writer.LogWriter`).

    Attributes
    ----------
    dropped : int
        Payloads refused because the backlog was over ``max_queue_bytes`` (0 in a healthy run).
    max_backlog_bytes : int
        The largest backlog seen (bytes waiting for the writer thread).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        chunk_size: int = 1024 * 1024,
        flush_interval_s: float = 1.0,
        foxglove: bool = True,
        max_queue_bytes: int = 512 * 1024 * 1024,
        metadata: dict[str, str] | None = None,
        jpeg_quality: int | None = None,
    ) -> None:
        if not 0.05 <= float(flush_interval_s) <= 10.0:
            raise ValueError(f"flush_interval_s must be within 0.05–10 s, got {flush_interval_s}")
        meta = {"started_ns": str(time.time_ns()), "schema_version": str(m.SCHEMA_VERSION)}
        meta.update(metadata or {})
        self.path = os.fspath(path)
        self.flush_interval_s = float(flush_interval_s)
        self.max_queue_bytes = int(max_queue_bytes)
        # raw mono8 camera frames are ~9 MB/s at 30 Hz: with a quality, they are stored as JPEG
        self._writer = LogWriter(self.path, chunk_size=chunk_size, foxglove=foxglove, metadata=meta,
                                 jpeg_quality=jpeg_quality)
        self.jpeg_quality = self._writer.jpeg_quality
        self._queue: collections.deque = collections.deque()
        self._queued_bytes = 0
        self._cond = threading.Condition()
        self._closing = False
        self._handles: list[Any] = []
        self._flush_waiters: list[threading.Event] = []
        self.dropped = 0
        self.write_errors = 0
        self.max_backlog_bytes = 0
        self._thread = threading.Thread(target=self._run, name="mission-recorder", daemon=True)
        self._thread.start()

    @property
    def stats(self) -> WriterStats:
        """What has been written so far (messages, bytes, per topic, time range)."""
        return self._writer.stats

    @property
    def backlog(self) -> int:
        """Payloads waiting for the writer thread."""
        return len(self._queue)

    def write(self, key: str, payload: bytes, *, receive_ns: int | None = None) -> None:
        """Queue one payload as it came on ``key`` (never blocks; safe from link callbacks)."""
        t = time.time_ns() if receive_ns is None else int(receive_ns)
        n = len(payload)
        with self._cond:
            if self._closing:
                return
            if self._queued_bytes + n > self.max_queue_bytes:
                self.dropped += 1
                return
            self._queue.append((str(key), bytes(payload), t))
            self._queued_bytes += n
            if self._queued_bytes > self.max_backlog_bytes:
                self.max_backlog_bytes = self._queued_bytes
            self._cond.notify()

    def write_message(self, key: str, msg: Any, *, receive_ns: int | None = None) -> None:
        """Queue a message (encoded here): for operator actions and replies that never cross a
        subscription (requests/replies), which the ground station logs itself."""
        self.write(key, m.encode(msg), receive_ns=receive_ns)

    def attach(self, link: Any, key_expr: str = "sewerdrone/**") -> Any:
        """Record every payload on ``key_expr`` from ``link`` (``link.subscribe_raw``); returns the
        subscription handle (closed by :meth:`close`)."""
        handle = link.subscribe_raw(key_expr, lambda k, p: self.write(k, p))
        self._handles.append(handle)
        return handle

    def _run(self) -> None:
        next_flush = time.monotonic() + self.flush_interval_s
        dirty = False
        while True:
            with self._cond:
                while not self._queue and not self._closing and not self._flush_waiters:
                    remaining = next_flush - time.monotonic()
                    if remaining <= 0:
                        break
                    self._cond.wait(remaining)
                batch = list(self._queue)
                self._queue.clear()
                self._queued_bytes = 0
                closing = self._closing
                waiters, self._flush_waiters = self._flush_waiters, []
            for key, payload, t in batch:
                try:
                    self._writer.write(key, payload, receive_ns=t)
                    dirty = True
                except Exception:
                    self.write_errors += 1
                    log.exception("recording a payload on %s failed", key)
                if dirty and time.monotonic() >= next_flush:  # a long backlog must not delay the flush
                    self._flush_now()
                    dirty = False
                    next_flush = time.monotonic() + self.flush_interval_s
            now = time.monotonic()
            if closing:
                return
            if now >= next_flush or waiters:
                if dirty:
                    self._flush_now()
                    dirty = False
                next_flush = now + self.flush_interval_s
                for w in waiters:
                    w.set()

    def _flush_now(self) -> None:
        try:
            self._writer.flush()
        except Exception:
            self.write_errors += 1
            log.exception("flushing %s failed", self.path)

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Have the writer thread write what is queued and flush the file; True when it did within
        ``timeout_s``."""
        done = threading.Event()
        with self._cond:
            if self._closing:
                return False
            self._flush_waiters.append(done)
            self._cond.notify()
        return done.wait(timeout_s)

    def close(self) -> None:
        """Stop recording, write what is queued, the summary and the footer (idempotent)."""
        for h in self._handles:
            try:
                h.close()
            except Exception:
                log.exception("closing a recorder subscription failed")
        self._handles.clear()
        with self._cond:
            if self._closing and not self._thread.is_alive():
                return
            self._closing = True
            self._cond.notify()
        self._thread.join()
        self._writer.close()
        log.info(
            "recorded %d messages (%d Foxglove, %d dropped) into %s",
            self._writer.stats.messages,
            self._writer.stats.foxglove_messages,
            self.dropped,
            self.path,
        )

    def __enter__(self) -> "MissionRecorder":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

