"""The PX4 stand-in's MAVLink endpoint: one pymavlink connection and what PX4 does on every link.

* Sends through pymavlink's ``mav.*_send`` (a send that fails because nobody listens yet is logged
  once and retried with the next message) and counts what went out and came in.
* COMMAND_ACK, optionally once more after ``duplicate_ack_delay_s`` (PX4 acknowledges an accepted mode
  change twice); the late copies go out with :meth:`MavlinkEndpoint.send_pending_acks`.
* STATUSTEXT only after a GCS-type heartbeat was seen, in chunks of at most 50 bytes (``id``/
  ``chunk_seq`` set when there are several; an empty chunk ends a text whose last chunk is full).
* The receive loop: at most ``max_messages_per_update`` messages an update; malformed input and a
  failing handler are logged, never raised; any message marks the peer as seen, a GCS heartbeat the GCS.
"""

from __future__ import annotations

import logging
import select
import struct
from typing import Any, Callable

from sim.px4.clock import Clock
from sim.px4.conventions import mavlink_module

log = logging.getLogger(__name__)

__all__ = ["MavlinkEndpoint"]

#: ``handler(msg_type, msg, (src_system, src_component))`` of every message but BAD_DATA and HEARTBEAT.
Handler = Callable[[str, Any, "tuple[int, int]"], None]


class FastPack:
    """``mav.<name>_send(*args)`` of one MAVLink 2 message type without pymavlink's message and header
    objects: the payload packed by the message class's own struct in its field order, trailing zero
    bytes cut (at least one kept), the header, the CRC (pymavlink's ``x25crc`` with the crc extra), then
    the connection's ``write`` and ``mav``'s sequence and counters advanced as ``MAVLink.send`` does:
    the same bytes (tests/sim/test_autopilot_parts.py compares them). Only for argument lists of
    scalars, unsigned, without a send callback; anything else goes to pymavlink (``send`` returns False)."""

    #: the messages streamed at 50 Hz, by the name of their send function
    MESSAGES = ("local_position_ned_send", "attitude_quaternion_send")

    def __init__(self, ml: Any, msg_cls: Any, nargs: int, flat_extra: int) -> None:
        self._header = struct.Struct("<BBBBBBBHB")
        self._struct = msg_cls.unpacker
        self._id = int(msg_cls.id)
        self._extra = struct.pack("B", msg_cls.crc_extra)
        self._crc = ml.x25crc
        # pymavlink's fast x25crc is this function over its bytes (one call instead of an object and two)
        self._crc16 = getattr(ml, "mcrf4xx", None) if ml.x25crc.__name__ == "_x25crc_fast" else None
        self._crc_tail = struct.Struct("<H")
        self._nargs = nargs  # scalars first, then (flat_extra > 0) one sequence of flat_extra floats last
        self._flat_extra = flat_extra

    @classmethod
    def for_dialect(cls, ml: Any) -> dict[str, "FastPack"]:
        """The packers of :data:`MESSAGES` for pymavlink's dialect module ``ml`` (none if it is not
        MAVLink 2 or lacks what they use)."""
        if getattr(ml, "WIRE_PROTOCOL_VERSION", "") != "2.0" or not hasattr(ml, "x25crc"):
            return {}
        try:
            return {
                "local_position_ned_send": cls(ml, ml.MAVLink_local_position_ned_message, 7, 0),
                "attitude_quaternion_send": cls(ml, ml.MAVLink_attitude_quaternion_message, 8, 4),
            }
        except AttributeError:
            return {}

    def send(self, mav: Any, args: tuple) -> bool:
        """Pack and write ``args`` (as given to ``mav.<name>_send``); False: not done, use pymavlink."""
        if mav.send_callback is not None or mav.signing.sign_outgoing:
            return False
        n = len(args)
        if self._flat_extra:
            if n == self._nargs:
                values = (*args, *(0,) * self._flat_extra)  # the default repr_offset_q (0, 0, 0, 0)
            elif n == self._nargs + 1 and len(args[-1]) == self._flat_extra:
                values = (*args[:-1], *args[-1])
            else:
                return False
        elif n == self._nargs:
            values = args
        else:
            return False
        payload = self._struct.pack(*values)
        body = payload.rstrip(b"\0") or payload[:1]
        i = self._id
        head = self._header.pack(253, len(body), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent, i & 0xFFFF, i >> 16)
        if self._crc16 is not None:
            crc = self._crc16(head[1:] + body + self._extra, 0xFFFF)
        else:
            c = self._crc(head[1:] + body)
            c.accumulate(self._extra)
            crc = c.crc
        buf = head + body + self._crc_tail.pack(crc)
        mav.file.write(buf)
        mav.seq = (mav.seq + 1) % 256
        mav.total_packets_sent += 1
        mav.total_bytes_sent += len(buf)
        return True


class MavlinkEndpoint:
    """The autopilot's side of one MAVLink link.

    Parameters
    ----------
    url : str
        pymavlink connection string (``udpout:HOST:PORT`` as PX4 SITL's offboard link).
    sysid, compid : int
        This system's and component's id.
    clock : Clock
        The simulated clock (for the delayed duplicate acks).
    duplicate_ack_delay_s : float
        How long after an ack its duplicate goes out (s).
    max_messages_per_update : int
        How many messages one :meth:`receive` handles at most.
    """

    def __init__(self, url: str, *, sysid: int, compid: int, clock: Clock, duplicate_ack_delay_s: float,
                 max_messages_per_update: int) -> None:
        self.sysid = sysid
        self.compid = compid
        self._clock = clock
        self._duplicate_ack_delay_s = duplicate_ack_delay_s
        self._max_messages = max_messages_per_update
        self.mavutil = mavlink_module()
        self.ml = self.mavutil.mavlink
        try:
            self._conn = self.mavutil.mavlink_connection(url, source_system=sysid, source_component=compid, dialect="common")
        except Exception as exc:  # pymavlink raises bare exceptions for bad URLs / sockets
            raise ValueError(f"url: cannot open MAVLink connection {url!r}: {exc}") from exc
        self.gcs_seen = False
        self.peer_seen = False
        self.messages_in = 0
        self.messages_out = 0
        self.closed = False
        self._statustext_id = 0
        self._pending: list[tuple[float, tuple]] = []
        self._send_warned = False
        self._fast = FastPack.for_dialect(self.ml)
        self._poller = None  # readiness of a UDP connection's socket (see _nothing_pending)
        if isinstance(self._conn, getattr(self.mavutil, "mavudp", ())) and hasattr(select, "poll"):
            self._poller = select.poll()
            self._poller.register(self._conn.port, select.POLLIN | select.POLLERR)

    # ------------------------------------------------------------------------------- output

    def send(self, fn_name: str, *args: Any, **kwargs: Any) -> None:
        """Call pymavlink's ``mav.<fn_name>(*args)``; a failing socket is logged once, not raised.

        The streamed messages (:data:`FastPack.MESSAGES`) are packed by :class:`FastPack`: the bytes
        pymavlink would send, without its message objects."""
        try:
            fast = self._fast.get(fn_name) if not kwargs else None
            if fast is None or not fast.send(self._conn.mav, args):
                getattr(self._conn.mav, fn_name)(*args, **kwargs)
            self.messages_out += 1
        except OSError as exc:  # nobody listening yet, or the socket went away
            if not self._send_warned:
                self._send_warned = True
                log.warning("MAVLink send failed (%s); will keep trying", exc)

    def statustext(self, severity: int, text: str) -> None:
        """STATUSTEXT in ≤ 50-character chunks, only on a link that has seen a GCS heartbeat (as PX4)."""
        log.info("statustext: %s", text)
        if not self.gcs_seen:
            return
        raw = text.encode("utf-8", "replace")
        chunks = [raw[i : i + 50] for i in range(0, len(raw), 50)] or [b""]
        if len(chunks) > 1:
            self._statustext_id = self._statustext_id % 65535 + 1
            msg_id = self._statustext_id
        else:
            msg_id = 0
        for seq, chunk in enumerate(chunks):
            self.send("statustext_send", severity, chunk, msg_id, seq)
        # a chunked text whose last chunk is exactly 50 long needs a terminating empty chunk
        if len(chunks) > 1 and len(chunks[-1]) == 50:
            self.send("statustext_send", severity, b"", msg_id, len(chunks))

    def ack(self, command: int, result: int, src: tuple[int, int], *, duplicate: bool = False) -> None:
        """COMMAND_ACK of ``command`` to ``src``; ``duplicate``: once more after ``duplicate_ack_delay_s``."""
        self.send("command_ack_send", command, result, 0, 0, src[0], src[1])
        if duplicate:
            self._pending.append((self._clock.now_s + self._duplicate_ack_delay_s, (command, result, 0, 0, src[0], src[1])))

    def refuse(self, command: int, result: int, src: tuple[int, int], severity: int, text: str) -> None:
        """A refused command: its COMMAND_ACK with ``result``, then the reason as STATUSTEXT (as PX4)."""
        self.ack(command, result, src)
        self.statustext(severity, text)

    def send_pending_acks(self) -> None:
        """The duplicate acks that are due."""
        if not self._pending:
            return
        now = self._clock.now_s
        for tm in [p for p in self._pending if p[0] <= now]:
            self.send("command_ack_send", *tm[1])
        self._pending = [p for p in self._pending if p[0] > now]

    # ------------------------------------------------------------------------------- input

    def for_us(self, msg: Any) -> bool:
        """Addressed to this system (or broadcast) and to the autopilot component (or all)."""
        return getattr(msg, "target_system", 0) in (0, self.sysid) and getattr(msg, "target_component", 0) in (0, self.compid)

    def receive(self, handler: Handler) -> None:
        """Handle the pending input: every message but BAD_DATA and HEARTBEAT goes to ``handler``."""
        errors = 0
        for _ in range(self._max_messages):
            if self._nothing_pending():
                break
            try:
                msg = self._conn.recv_match(blocking=False)
            except OSError as exc:  # the socket is gone (closing) or broken: try again next update
                if not self.closed:
                    log.warning("MAVLink receive failed: %s", exc)
                break
            except Exception as exc:  # malformed input must never stop the vehicle
                errors += 1
                if errors == 1:
                    log.warning("MAVLink receive error: %s", exc)
                continue
            if msg is None:
                break
            try:
                self._handle(msg, handler)
            except Exception:
                log.exception("handling %s failed", msg.get_type())

    def _nothing_pending(self) -> bool:
        """True when a poll would find nothing: a UDP socket with no datagram or error waiting and an
        empty parse buffer. Then what an empty ``recv_match`` does (its ``recvfrom`` raising EAGAIN, an
        empty parse that clears ``have_prefix_error``) is done here without the call; most physics steps
        have no input. False (poll) for other connection types, when unsure, or with input waiting."""
        poller = self._poller
        if poller is None:
            return False
        mav = self._conn.mav
        if mav.buf_len() != 0:
            return False
        try:
            if poller.poll(0):
                return False
        except (OSError, ValueError):
            return False
        mav.have_prefix_error = False
        return True

    def _handle(self, msg: Any, handler: Handler) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            return
        self.messages_in += 1
        self.peer_seen = True
        if mtype == "HEARTBEAT":
            if msg.type == self.ml.MAV_TYPE_GCS:
                self.gcs_seen = True
            return
        handler(mtype, msg, (msg.get_srcSystem(), msg.get_srcComponent()))

    def close(self) -> None:
        """Close the socket; idempotent."""
        if self.closed:
            return
        self.closed = True
        try:
            self._conn.close()
        except Exception:
            log.debug("closing the MAVLink connection failed", exc_info=True)
