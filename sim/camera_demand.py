"""Who wants the simulator's cameras now, from liveliness tokens on the link.

* standby: while a token under ``Keys.TRACKING_STANDBY`` / ``Keys.TOF_STANDBY`` is alive, that camera
  runs at most at ``standby_rate_hz``; when the last one goes it takes its next frame at once;
* the top ToF camera runs only while enabled (:attr:`CameraDemand.top_enabled`) or asked for by a
  token under ``Keys.TOF_TOP_WANTED``.

The link's callbacks write, the simulator's step reads (single flags and sets: no lock needed).
"""

from __future__ import annotations

import functools
import logging
from typing import Any

from sewerdrone.messages import Keys, key

log = logging.getLogger(__name__)

CAMERAS_WITH_STANDBY = ("tracking", "tof")


class CameraDemand:
    """The tokens that ask the cameras of drone ``drone_id`` to stand by or (the top ToF) to run.

    Parameters
    ----------
    link : Link-like
        Watched with ``watch_liveliness`` when it has it (else nothing is ever in standby or asked for).
    drone_id : str
    has_top_tof : bool
        Whether the vehicle has a top ToF camera (its requests are watched only then).
    """

    def __init__(self, link: Any, drone_id: str, *, has_top_tof: bool) -> None:
        self.top_enabled = False
        self.top_wanted = False  # as of the last :meth:`update_top`
        self._top_requests: set[str] = set()  # alive tokens under Keys.TOF_TOP_WANTED
        self._standby: dict[str, set[str]] = {cam: set() for cam in CAMERAS_WITH_STANDBY}
        self._wake: dict[str, bool] = {cam: False for cam in CAMERAS_WITH_STANDBY}
        self._watches: list = []
        watch = getattr(link, "watch_liveliness", None)
        if watch is not None and has_top_tof:
            self._watches.append(watch(key(drone_id, Keys.TOF_TOP_WANTED) + "/**", self._on_top_tof_request))
        if watch is not None:
            for cam, suffix in (("tracking", Keys.TRACKING_STANDBY), ("tof", Keys.TOF_STANDBY)):
                self._watches.append(watch(key(drone_id, suffix) + "/**", functools.partial(self._on_standby, cam)))

    def _on_top_tof_request(self, token_key: str, alive: bool) -> None:
        """A consumer's token under ``Keys.TOF_TOP_WANTED`` appeared or went (a link callback)."""
        if alive:
            self._top_requests.add(token_key)
        else:
            self._top_requests.discard(token_key)

    def _on_standby(self, cam: str, token_key: str, alive: bool) -> None:
        """A standby token of camera ``cam`` appeared or went (a link callback)."""
        held = self._standby[cam]
        if alive:
            held.add(token_key)
        else:
            held.discard(token_key)
            if not held:
                self._wake[cam] = True

    def in_standby(self, cam: str) -> bool:
        """True while a standby token of camera ``cam`` is alive."""
        return bool(self._standby[cam])

    def woken(self, cam: str) -> bool:
        """True once after camera ``cam``'s last standby token went (it takes its next frame at once)."""
        if self._wake[cam]:
            self._wake[cam] = False
            return True
        return False

    def update_top(self) -> tuple[bool, bool]:
        """``(wanted, started)``: the top ToF camera is enabled or asked for by a live token, and it was
        not at the last call."""
        wanted = self.top_enabled or bool(self._top_requests)
        started = wanted and not self.top_wanted
        self.top_wanted = wanted
        return wanted, started

    def close(self) -> None:
        for h in self._watches:
            try:
                if h is not None:
                    h.close()
            except Exception:
                log.debug("closing a liveliness handle failed", exc_info=True)
