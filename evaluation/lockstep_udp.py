"""Loopback UDP that keeps a lockstep mission repeatable.

In a lockstep evaluation the simulator's autopilot and the onboard MAVLink bridge talk real MAVLink over
UDP on 127.0.0.1, one process, one clock. ``sendto`` on loopback usually queues the datagram on the
receiving socket before it returns, but not always: under load the kernel may finish the delivery a
moment later (in a deferred soft interrupt). A receive polled in that moment finds nothing, and the
message is handled one physics step later than in another run of the same seed.

:class:`DatagramLedger` closes that gap. It stands between each end's pymavlink connection and its
socket, counts the bytes each end sent to the other and the bytes each end read, and makes a receive that
finds the socket empty while the other end has sent more wait for the rest (at most ``timeout_s`` of wall
time; then it logs and counts the shortfall as lost, as UDP may). Every message sent before a receive is
then read by it, whatever the machine's load. The product's code is unchanged: the ledger wraps the
connections' sockets from outside, in the evaluation only.
"""

from __future__ import annotations

import logging
import select
import threading
import time
from typing import Any

log = logging.getLogger(__name__)

__all__ = ["DatagramLedger"]


class _CountingSocket:
    """A socket whose ``sendto`` counts the bytes sent to the other end and whose ``recvfrom`` waits for
    bytes the other end sent that have not arrived yet; everything else goes to the real socket."""

    def __init__(self, sock: Any, ledger: "DatagramLedger", side: str) -> None:
        self._sock, self._ledger, self._side = sock, ledger, side

    def __getattr__(self, name: str) -> Any:
        return getattr(self._sock, name)

    def sendto(self, data: bytes, *args: Any) -> int:
        n = self._sock.sendto(data, *args)
        with self._ledger.lock:  # the bridge's vehicle jobs send from their own threads
            self._ledger.sent[self._side] += len(data)
        return n

    def recvfrom(self, bufsize: int, *args: Any) -> Any:
        ledger, side = self._ledger, self._side
        try:
            out = self._sock.recvfrom(bufsize, *args)
        except BlockingIOError:
            if not ledger.behind(side):
                raise
            out = ledger.wait(self._sock, side, bufsize)
        # bytes sent before the ledger was attached are read first (one socket pair keeps its order):
        # they are not counted against what was sent since
        with ledger.lock:
            ledger.read[side] = min(ledger.read[side] + len(out[0]), ledger.sent[ledger.other(side)])
        return out


class DatagramLedger:
    """The bytes each end of one lockstep loopback link sent and read (see the module's docstring).

    ``attach(sim_conn, bridge_conn)`` wraps two pymavlink UDP connections (``mavudp``: their ``port``);
    ``sim_endpoint``, the simulator's :class:`~sim.px4.link.MavlinkEndpoint`, also has its "nothing
    pending" shortcut answer no while it is behind.
    """

    SIDES = ("sim", "bridge")

    def __init__(self, *, timeout_s: float = 0.5) -> None:
        self.timeout_s = float(timeout_s)
        self.sent = {s: 0 for s in self.SIDES}   # bytes this side sent to the other
        self.read = {s: 0 for s in self.SIDES}   # bytes this side read
        self.waits = 0                           # receives that had to wait for a late datagram
        self.lost_bytes = 0                      # given up on after timeout_s (UDP may lose)
        self.attached = False
        self.lock = threading.Lock()

    @staticmethod
    def other(side: str) -> str:
        return "bridge" if side == "sim" else "sim"

    def behind(self, side: str) -> bool:
        """Has the other end sent ``side`` bytes it has not read yet?"""
        return self.read[side] < self.sent[self.other(side)]

    def wait(self, sock: Any, side: str, bufsize: int) -> Any:
        """The next datagram for ``side``, waited for up to ``timeout_s``; BlockingIOError after that (the
        missing bytes then count as lost)."""
        self.waits += 1
        end = time.monotonic() + self.timeout_s
        while True:
            left = end - time.monotonic()
            if left <= 0:
                missing = self.sent[self.other(side)] - self.read[side]
                self.lost_bytes += missing
                self.read[side] += missing
                log.warning("lockstep UDP: %d bytes for the %s never arrived within %.1f s", missing, side, self.timeout_s)
                raise BlockingIOError("nothing to read")
            ready, _, _ = select.select([sock], [], [], left)
            if ready:
                try:
                    return sock.recvfrom(bufsize)
                except BlockingIOError:
                    continue

    def attach(self, sim_conn: Any, bridge_conn: Any, sim_endpoint: Any = None) -> None:
        """Wrap both connections' sockets (once both exist); counting starts now."""
        if self.attached:
            return
        for side, conn in (("sim", sim_conn), ("bridge", bridge_conn)):
            conn.port = _CountingSocket(conn.port, self, side)
        if sim_endpoint is not None and hasattr(sim_endpoint, "_nothing_pending"):
            nothing = sim_endpoint._nothing_pending
            sim_endpoint._nothing_pending = lambda: (not self.behind("sim")) and nothing()
        self.attached = True
