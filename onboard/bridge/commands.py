"""Commands to the autopilot and their acknowledgements: arm, disarm, OFFBOARD, Hold, land.

Each is a COMMAND_LONG sent until a COMMAND_ACK answers (``command_timeout_s`` × ``command_retries``;
IN_PROGRESS extends the wait, an ack left from an earlier command is dropped), then, where the vehicle
reports it, confirmed from the HEARTBEAT within ``mode_confirm_timeout_s``. A refusal raises
:class:`CommandDenied` with the autopilot's STATUSTEXT explaining it; no answer raises
:class:`VehicleTimeout`.
"""

from __future__ import annotations

import logging
from collections import deque
from typing import Any, Callable

from sewerdrone.errors import CommandDenied, VehicleTimeout
from onboard.bridge.link import MavlinkLink
from onboard.bridge.px4 import (
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_NAV_LAND,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_IN_PROGRESS,
    MAV_RESULT_NAMES,
    PX4_AUTO_SUB_MODE_LOITER,
    PX4_MAIN_MODE_AUTO,
    PX4_MAIN_MODE_OFFBOARD,
)
from onboard.bridge.telemetry import TelemetryTracker

log = logging.getLogger(__name__)


class CommandClient:
    """COMMAND_LONG / COMMAND_ACK over one link, confirmed from ``telemetry``."""

    def __init__(self, link: MavlinkLink, telemetry: TelemetryTracker) -> None:
        self._link = link
        self._telemetry = telemetry
        self._acks: dict[int, deque] = {}

    def on_ack(self, msg: Any, now: float) -> None:
        """A COMMAND_ACK (called under the link's condition)."""
        self._acks.setdefault(int(msg.command), deque(maxlen=8)).append((int(msg.result), now))

    def command(self, name: str, command: int, *params: float) -> int:
        """Send COMMAND_LONG until acknowledged; return the result, raise CommandDenied/VehicleTimeout."""
        link, s = self._link, self._link.settings
        p = list(params) + [0.0] * (7 - len(params))
        sent_at = link.clock()
        with link.cond:
            self._acks.pop(command, None)  # a late duplicate ack of an earlier command is stale
        denied: int | None = None
        for attempt in range(s.command_retries):
            link.send("command_long_send", link.target_system, link.target_component, command, attempt, *p)
            deadline = link.clock() + s.command_timeout_s
            with link.cond:
                while denied is None:
                    q = self._acks.get(command)
                    while q and denied is None:
                        result, _ = q.popleft()
                        if result == MAV_RESULT_IN_PROGRESS:
                            deadline = link.clock() + s.command_timeout_s
                        elif result == MAV_RESULT_ACCEPTED:
                            return result
                        else:
                            denied = result
                    if denied is not None or not link.wait_step(deadline):
                        break
            if denied is not None:
                raise CommandDenied(MAV_RESULT_NAMES.get(denied, str(denied)), name, self._denial_reason(sent_at))
            if link.closed.is_set():
                break
            log.debug("no ack for %s (attempt %d)", name, attempt + 1)
        raise VehicleTimeout(f"{name}: no COMMAND_ACK within {s.command_timeout_s * s.command_retries:.1f} s")

    def _denial_reason(self, since: float) -> str:
        """The autopilot's STATUSTEXT explaining a refusal (PX4 sends it around the ack): wait briefly."""
        link = self._link
        deadline = link.clock() + 0.3
        while True:
            texts = self._telemetry.texts_since(since)  # takes the link's lock itself
            warn = [t for t in texts if t.severity <= 4] or texts
            if warn:
                return warn[-1].text
            with link.cond:
                if not link.wait_step(deadline, 0.02):
                    return ""

    def wait_for(self, pred: Callable[[], bool], what: str) -> None:
        """Wait until ``pred()`` holds (checked on every message); VehicleTimeout ``what`` after
        ``mode_confirm_timeout_s`` or when the link closes."""
        link = self._link
        timeout_s = link.settings.mode_confirm_timeout_s
        deadline = link.clock() + timeout_s
        with link.cond:
            while not pred():
                if not link.wait_step(deadline):
                    raise VehicleTimeout(f"{what} within {timeout_s:.1f} s")

    # -- the commands -------------------------------------------------------------------------

    def arm(self) -> None:
        """Arm and confirm it from HEARTBEAT."""
        self.command("arm", MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        self.wait_for(lambda: self._telemetry.armed, "arm: the vehicle did not report armed")

    def disarm(self, *, force: bool = False) -> None:
        """Disarm (``force``: PX4's 21196, in flight) and confirm it from HEARTBEAT."""
        self.command("disarm", MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 21196.0 if force else 0.0)
        self.wait_for(lambda: not self._telemetry.armed, "disarm: the vehicle still reports armed")

    def set_offboard(self) -> None:
        """DO_SET_MODE 1, 6 and confirm OFFBOARD from HEARTBEAT.custom_mode."""
        self.command("set_offboard", MAV_CMD_DO_SET_MODE, float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(PX4_MAIN_MODE_OFFBOARD))
        self.wait_for(lambda: self._telemetry.mode() == "OFFBOARD", "set_offboard: the vehicle did not report OFFBOARD")

    def set_hold_mode(self) -> None:
        """DO_SET_MODE to AUTO.LOITER and confirm it."""
        self.command(
            "set_hold", MAV_CMD_DO_SET_MODE, float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
            float(PX4_MAIN_MODE_AUTO), float(PX4_AUTO_SUB_MODE_LOITER),
        )
        self.wait_for(lambda: self._telemetry.mode() == "AUTO.LOITER", "set_hold: the vehicle did not report AUTO.LOITER")

    def land(self) -> None:
        """MAV_CMD_NAV_LAND where the vehicle is."""
        nan = float("nan")
        self.command("land", MAV_CMD_NAV_LAND, 0.0, 0.0, 0.0, nan, nan, nan, nan)
