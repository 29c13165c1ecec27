"""What the autopilot reports, parsed: heartbeat (armed, mode), local position and velocity, attitude,
landed state, battery, and STATUSTEXT (reassembled from its 50-character chunks).

:class:`TelemetryTracker` keeps the latest values (PX4's NED/FRD as received) and gives them out in
``map`` terms as a :class:`sewerdrone.messages.VehicleState`. Messages are handed to it under the
link's condition (:class:`onboard.bridge.link.MavlinkLink`).
"""

from __future__ import annotations

import copy
import logging
import math
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable

from sewerdrone import messages
from onboard.bridge.frames import ned_to_enu, ned_to_map, quat_ned_frd_to_enu_flu
from onboard.bridge.link import MavlinkLink
from onboard.bridge.px4 import MAV_LANDED_STATE_ON_GROUND, MAV_MODE_FLAG_SAFETY_ARMED, px4_mode_name
from onboard.bridge.settings import StatusText

log = logging.getLogger(__name__)


@dataclass
class Telemetry:
    """The latest reported values (NED / FRD, as PX4 sends them); times by the link's clock (s)."""

    position_ned: tuple[float, float, float] | None = None
    velocity_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    position_time: float = 0.0
    attitude_ned_frd: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = 0
    heartbeat_time: float = 0.0
    landed_state: int | None = None
    battery_pct: float = -1.0
    battery_v: float = 0.0
    last_status_text: str = ""


class TelemetryTracker:
    """The autopilot's reports over one link.

    Parameters
    ----------
    link : MavlinkLink
        Its lock guards :attr:`data`; its clock times the reports.
    stamp_clock_ns : callable
        Nanoseconds for the VehicleState header.
    """

    def __init__(self, link: MavlinkLink, stamp_clock_ns: Callable[[], int]) -> None:
        self._link = link
        self._stamp_clock_ns = stamp_clock_ns
        self.data = Telemetry()
        self._chunks: dict[tuple[int, int, int], list[str]] = {}
        self._texts: deque[StatusText] = deque(maxlen=64)
        self._new_texts: deque[StatusText] = deque(maxlen=256)

    # -- parsing (called under the link's condition) -------------------------------------------

    def on_heartbeat(self, msg: Any, now: float) -> None:
        """The autopilot's HEARTBEAT: armed flag, mode, status, and when it came."""
        tel = self.data
        tel.base_mode = int(msg.base_mode)
        tel.custom_mode = int(msg.custom_mode)
        tel.system_status = int(msg.system_status)
        tel.heartbeat_time = now

    def handle(self, mtype: str, msg: Any, src: int, now: float) -> bool:
        """Take a telemetry message other than HEARTBEAT; False when ``mtype`` is not one."""
        tel = self.data
        if mtype == "LOCAL_POSITION_NED":
            tel.position_ned = (float(msg.x), float(msg.y), float(msg.z))
            tel.velocity_ned = (float(msg.vx), float(msg.vy), float(msg.vz))
            tel.position_time = now
        elif mtype == "ATTITUDE_QUATERNION":
            q = (float(msg.q1), float(msg.q2), float(msg.q3), float(msg.q4))
            if all(math.isfinite(c) for c in q) and sum(c * c for c in q) > 1e-6:
                tel.attitude_ned_frd = q
        elif mtype == "EXTENDED_SYS_STATE":
            tel.landed_state = int(msg.landed_state)
        elif mtype == "BATTERY_STATUS":
            if msg.battery_remaining >= 0:
                tel.battery_pct = float(msg.battery_remaining)
            v = [c for c in msg.voltages if c != 65535]
            if v:
                tel.battery_v = sum(v) / 1000.0
        elif mtype == "SYS_STATUS":
            if msg.voltage_battery not in (0, 65535) and tel.battery_v == 0.0:
                tel.battery_v = msg.voltage_battery / 1000.0
            if msg.battery_remaining >= 0 and tel.battery_pct < 0:
                tel.battery_pct = float(msg.battery_remaining)
        elif mtype == "STATUSTEXT":
            self.statustext(msg, src, now)
        else:
            return False
        return True

    def statustext(self, msg: Any, src: int, now: float) -> None:
        """One STATUSTEXT (or chunk of one, MAVLink 2 ``id``/``chunk_seq``): a whole text is kept."""
        text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
        text = text.split("\x00", 1)[0]
        ident = int(getattr(msg, "id", 0) or 0)
        if ident == 0:
            full = text
        else:
            k = (src, msg.get_srcComponent(), ident)
            parts = self._chunks.setdefault(k, [])
            seq = int(getattr(msg, "chunk_seq", 0) or 0)
            while len(parts) <= seq:
                parts.append("")
            parts[seq] = text
            if len(text) >= 50:
                if len(self._chunks) > 32:  # drop abandoned partial texts
                    self._chunks.pop(next(iter(self._chunks)))
                return
            full = "".join(self._chunks.pop(k))
        st = StatusText(int(msg.severity), full, now)
        self._texts.append(st)
        self._new_texts.append(st)
        self.data.last_status_text = full
        log.info("autopilot says: %s", full)

    # -- reading ------------------------------------------------------------------------------

    @property
    def heard(self) -> bool:
        """A heartbeat of the autopilot has come."""
        return self.data.heartbeat_time > 0.0

    @property
    def armed(self) -> bool:
        return bool(self.data.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)

    def mode(self) -> str:
        """The autopilot's flight mode ("OFFBOARD", "AUTO.LAND", ...), "" before the first heartbeat."""
        if self.data.heartbeat_time == 0.0:
            return ""
        return px4_mode_name(self.data.custom_mode)

    def heartbeat_age_s(self) -> float:
        """Seconds since the autopilot's last heartbeat (inf before the first)."""
        t = self.data.heartbeat_time
        return math.inf if t == 0.0 else self._link.clock() - t

    def position_age_s(self) -> float:
        """Seconds since the last LOCAL_POSITION_NED (inf before the first)."""
        t = self.data.position_time
        return math.inf if t == 0.0 else self._link.clock() - t

    def texts_since(self, since: float) -> list[StatusText]:
        """The STATUSTEXTs kept that came at or after ``since`` − 50 ms (link clock, s), oldest first."""
        with self._link.lock:
            return [t for t in self._texts if t.received_monotonic_s >= since - 0.05]

    def pop_status_texts(self) -> list[StatusText]:
        """The STATUSTEXTs that arrived since the last call (oldest first)."""
        with self._link.lock:
            out = list(self._new_texts)
            self._new_texts.clear()
        return out

    def state(self, *, ready: bool) -> messages.VehicleState:
        """The vehicle in ``map`` (ENU, FLU body); ``connected`` needs ``ready``, a fresh heartbeat and
        an open link."""
        with self._link.lock:
            tel = copy.copy(self.data)
        settings = self._link.settings
        hb_age = math.inf if tel.heartbeat_time == 0.0 else self._link.clock() - tel.heartbeat_time
        pos = ned_to_map(tel.position_ned, settings.map_z_offset_m) if tel.position_ned is not None else (0.0, 0.0, 0.0)
        armed = bool(tel.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        landed = (tel.landed_state == MAV_LANDED_STATE_ON_GROUND) if tel.landed_state is not None else not armed
        return messages.VehicleState(
            header=messages.Header(stamp_ns=int(self._stamp_clock_ns()), frame_id="map"),
            position_m=pos,
            velocity_m_s=ned_to_enu(tel.velocity_ned),
            orientation_wxyz=quat_ned_frd_to_enu_flu(tel.attitude_ned_frd),
            armed=armed,
            mode=px4_mode_name(tel.custom_mode) if tel.heartbeat_time else "",
            landed=landed,
            connected=ready and hb_age < settings.heartbeat_timeout_s and not self._link.closed.is_set(),
            heartbeat_age_s=hb_age if math.isfinite(hb_age) else 1e9,
            battery_pct=tel.battery_pct,
            battery_v=tel.battery_v,
            status_text=tel.last_status_text,
        )
