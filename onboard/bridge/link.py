"""The MAVLink connection under the bridge: opening it, sending, the receive and transmit loops, and the
heartbeat the bridge sends as a ground station.

:class:`MavlinkLink` owns the pymavlink connection, the one condition every part of the bridge waits on
(replies are handled under it), the closed flag, the threads, and which system/component is the
autopilot. Threaded (the default), a receive thread hands every message to ``on_message`` and a
transmit thread sends the GCS heartbeat at ``heartbeat_rate_hz`` and the setpoint stream at
``setpoint_rate_hz``; in lockstep (``threaded=False``) the caller drives both with :meth:`pump` on an
injected clock.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any, Callable, Protocol

from sewerdrone.errors import LinkNotOpen, VehicleError
from onboard.bridge.px4 import MAV_AUTOPILOT_INVALID, MAV_STATE_ACTIVE, MAV_TYPE_GCS, import_mavutil
from onboard.bridge.settings import BridgeSettings

log = logging.getLogger(__name__)


class Stream(Protocol):
    """What the transmit loop sends at the setpoint rate (:class:`onboard.bridge.setpoints.SetpointStreamer`)."""

    streaming: bool

    def send(self, dt_s: float) -> None: ...


class MavlinkLink:
    """One pymavlink connection to the autopilot and the loops that serve it.

    Parameters
    ----------
    url : str
        A pymavlink connection string (checked by the bridge).
    settings : BridgeSettings
        Identity, baud, heartbeat and setpoint rates.
    clock : callable
        Seconds, monotonic: every deadline and the lockstep cadence.
    threaded : bool
        Receive and transmit threads (True) or :meth:`pump` driven by the caller (False).
    on_message : callable
        Called with each received pymavlink message (on the receive thread, or in :meth:`pump`).
    """

    def __init__(self, url: str, settings: BridgeSettings, *, clock: Callable[[], float], threaded: bool,
                 on_message: Callable[[Any], None]) -> None:
        self.url = url
        self.settings = settings
        self.clock = clock
        self.threaded = bool(threaded)
        self.lock = threading.Lock()
        self.cond = threading.Condition(self.lock)
        self.closed = threading.Event()
        self.threads: list[threading.Thread] = []
        self.conn: Any = None
        self.target_system = 1
        self.target_component = 1
        self._on_message = on_message
        self._send_lock = threading.Lock()
        self._next_pump_hb = 0.0
        self._next_pump_sp = 0.0
        self._last_pump_sp: float | None = None
        # lockstep: the caller's pumps so far, and each worker thread's last pump seen while parked
        # (-1: running); see :meth:`spawn` and :meth:`settle`
        self._tick = 0
        self._workers: dict[threading.Thread, int] = {}

    # -- opening and closing ------------------------------------------------------------------

    def open(self) -> None:
        """Open the connection (once) and, threaded, start the receive thread. VehicleError when the
        link cannot be opened."""
        if self.conn is not None:
            return
        mavutil = import_mavutil()
        try:
            self.conn = mavutil.mavlink_connection(
                self.url,
                baud=self.settings.baud,
                source_system=self.settings.source_system,
                source_component=self.settings.source_component,
                dialect="common",
                autoreconnect=False,
            )
        except Exception as exc:  # pymavlink raises OSError, ValueError or bare exceptions for bad URLs
            raise VehicleError(f"could not open the MAVLink link {self.url!r}: {exc}") from exc
        if self.threaded:
            self._start_thread(self._rx_loop, "mavlink-rx")

    def start_transmit(self, stream: Stream) -> None:
        """Threaded: start sending the heartbeat and ``stream`` (lockstep: :meth:`pump` does it)."""
        if self.threaded:
            self._start_thread(lambda: self._tx_loop(stream), "mavlink-tx")

    def _start_thread(self, fn: Any, name: str) -> None:
        t = threading.Thread(target=fn, name=name, daemon=True)
        t.start()
        self.threads.append(t)

    def close(self) -> None:
        """Stop the threads and close the connection (idempotent; a dead socket does not raise)."""
        self.closed.set()
        for t in self.threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        self.threads.clear()
        conn, self.conn = self.conn, None
        if conn is not None:
            try:
                conn.close()
            except Exception:  # closing a dead socket must not raise into shutdown
                log.debug("closing the MAVLink link failed", exc_info=True)

    # -- waiting ------------------------------------------------------------------------------

    def wait_step(self, deadline: float, step_s: float = 0.05) -> bool:
        """Hold :attr:`cond`; wait for a notification at most ``step_s`` (s). False, without waiting, once
        ``deadline`` (by :attr:`clock`) has passed or the link is closed.

        Lockstep, on a thread of :meth:`spawn`: park until the caller's next :meth:`pump` instead (the
        simulated clock moves only there), so what the thread does next happens at a step of the
        simulation that does not depend on how the threads were scheduled."""
        left = deadline - self.clock()
        if left <= 0 or self.closed.is_set():
            return False
        me = threading.current_thread()
        if not self.threaded and me in self._workers:
            tick = self._tick
            self._workers[me] = tick
            self.cond.notify_all()  # wakes settle()
            while self._tick == tick and not self.closed.is_set():
                self.cond.wait(0.5)  # a guard only: the next pump ends the wait
            return True
        self.cond.wait(min(left, step_s))
        return True

    def sleep(self, seconds: float, stop: threading.Event | None = None) -> None:
        """Wait ``seconds`` of :attr:`clock` (the simulated clock in lockstep), or until the link closes
        or ``stop`` is set."""
        deadline = self.clock() + float(seconds)
        with self.cond:
            while not (stop is not None and stop.is_set()) and self.wait_step(deadline):
                pass

    # -- worker threads (blocking vehicle work) ---------------------------------------------------

    def spawn(self, target: Callable[[], None], name: str) -> threading.Thread:
        """Start ``target`` on a daemon thread: blocking work that waits on this link (connecting,
        commands and their acks). Lockstep, the thread is one of the link's workers: every wait of it
        in :meth:`wait_step` parks until the next :meth:`pump`, and :meth:`settle` waits for it to park,
        so a seeded lockstep run repeats exactly whatever the machine's load."""
        def run() -> None:
            try:
                target()
            finally:
                if not self.threaded:
                    with self.cond:
                        self._workers.pop(threading.current_thread(), None)
                        self.cond.notify_all()

        t = threading.Thread(target=run, name=name, daemon=True)
        if not self.threaded:
            with self.cond:
                self._workers[t] = -1
        t.start()
        return t

    def settle(self, timeout_s: float = 10.0) -> bool:
        """Lockstep: return once every worker thread has ended or parked in :meth:`wait_step` after the
        latest :meth:`pump` (True), or after ``timeout_s`` of wall time with a warning (False: a worker
        is blocked outside the link). Threaded: True at once."""
        if self.threaded:
            return True
        t_end = time.monotonic() + timeout_s
        with self.cond:
            while any(parked != self._tick and t.is_alive() for t, parked in self._workers.items()):
                left = t_end - time.monotonic()
                if left <= 0:
                    log.warning("a MAVLink worker thread did not settle within %.0f s: %s", timeout_s,
                                ", ".join(t.name for t, p in self._workers.items() if p != self._tick))
                    return False
                self.cond.wait(min(left, 0.05))
        return True

    # -- sending ------------------------------------------------------------------------------

    def send(self, fn_name: str, *args: Any) -> None:
        """Call pymavlink's ``mav.<fn_name>(*args)`` (one sender at a time). LinkNotOpen (a VehicleError) when not open."""
        conn = self.conn
        if conn is None:
            raise LinkNotOpen("the MAVLink link is not open (call connect())")
        with self._send_lock:
            getattr(conn.mav, fn_name)(*args)

    def send_heartbeat(self) -> None:
        """One HEARTBEAT as a ground station (PX4 sends STATUSTEXT only on a link that has seen one)."""
        self.send("heartbeat_send", MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE)

    # -- the loops ----------------------------------------------------------------------------

    def _dispatch(self, msg: Any) -> None:
        try:
            self._on_message(msg)
        except Exception:  # never let one odd message kill telemetry
            log.exception("handling %s failed", msg.get_type())

    def _rx_loop(self) -> None:
        conn = self.conn
        while not self.closed.is_set():
            try:
                msg = conn.recv_match(blocking=True, timeout=0.1)
            except Exception as exc:  # a closed socket or a garbled packet
                if self.closed.is_set():
                    return
                log.warning("MAVLink receive failed: %s", exc)
                time.sleep(0.05)
                continue
            if msg is not None:
                self._dispatch(msg)

    def _tx_loop(self, stream: Stream) -> None:
        period = 1.0 / self.settings.setpoint_rate_hz
        hb_period = 1.0 / self.settings.heartbeat_rate_hz
        next_hb = 0.0
        next_t = time.monotonic()
        last = next_t
        while not self.closed.is_set():
            now = time.monotonic()
            try:
                if now >= next_hb:
                    self.send_heartbeat()
                    next_hb = now + hb_period
                if stream.streaming:
                    stream.send(now - last)
            except Exception:
                if self.closed.is_set():
                    return
                log.exception("sending to the autopilot failed")
            last = now
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:  # fell behind (a stall): do not burst to catch up
                next_t = time.monotonic()
                delay = 0.0
            self.closed.wait(max(delay, 0.0))

    def pump(self, stream: Stream | None, now_s: float | None = None, *, max_messages: int = 1000) -> int:
        """Lockstep: hand every waiting message to ``on_message``; then, unless ``stream`` is None (not
        connected yet), send the heartbeat and ``stream`` when due by the clock. Returns how many
        messages were handled (0 when the link is not open). Then the parked workers go on (:meth:`spawn`)."""
        try:
            return self._pump(stream, now_s, max_messages)
        finally:
            with self.cond:
                self._tick += 1
                self.cond.notify_all()

    def _pump(self, stream: Stream | None, now_s: float | None, max_messages: int) -> int:
        conn = self.conn
        if conn is None or self.closed.is_set():
            return 0
        n = 0
        for _ in range(max_messages):
            try:
                msg = conn.recv_match(blocking=False)
            except Exception as exc:  # a garbled packet
                log.warning("MAVLink receive failed: %s", exc)
                break
            if msg is None:
                break
            n += 1
            self._dispatch(msg)
        if stream is None:
            return n
        now = self.clock() if now_s is None else float(now_s)
        try:
            if now >= self._next_pump_hb:
                self.send_heartbeat()
                self._next_pump_hb = now + 1.0 / self.settings.heartbeat_rate_hz
            if stream.streaming and now >= self._next_pump_sp:
                period = 1.0 / self.settings.setpoint_rate_hz
                last = self._last_pump_sp
                stream.send(0.0 if last is None else now - last)
                self._last_pump_sp = now
                self._next_pump_sp = now + period if now - self._next_pump_sp > period else self._next_pump_sp + period
        except Exception:
            if not self.closed.is_set():
                log.exception("sending to the autopilot failed")
        return n
