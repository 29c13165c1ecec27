"""A scripted operator: flies one mission through the ground station's HTTP API, as a person would.

Used by ``sewerdrone demo --auto`` and the end-to-end tests. It only does what the page does: read
the drone's state, send commands with the operator's token, and click a confirmed manhole (by its
track id). Every step has a deadline; the outcome says how far the mission got and why it stopped.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger(__name__)


@dataclass
class MissionOutcome:
    """How a scripted mission went: the states seen in order, the goal, and the first failure."""

    ok: bool = False
    reason: str = ""
    states: list[str] = field(default_factory=list)
    goal_m: tuple[float, float, float] | None = None
    track_id: int = 0
    reached_bottom: bool = False
    collisions: int | None = None
    duration_s: float = 0.0

    def summary(self) -> str:
        path = " → ".join(self.states) if self.states else "(no state seen)"
        goal = "none" if self.goal_m is None else "(" + ", ".join(f"{v:.2f}" for v in self.goal_m) + ") m"
        verdict = "mission complete" if self.ok else f"mission FAILED: {self.reason}"
        coll = "unknown" if self.collisions is None else str(self.collisions)
        return (f"{verdict}\n  states: {path}\n  target track {self.track_id}, goal {goal}\n"
                f"  reached bottom: {self.reached_bottom}; collisions: {coll}; {self.duration_s:.0f} s")


class _Api:
    def __init__(self, base_url: str, token: str, drone_id: str) -> None:
        import httpx

        self.client = httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {token}"}, timeout=5.0)
        self.drone_id = drone_id

    def state(self) -> dict[str, Any] | None:
        try:
            r = self.client.get(f"/api/drones/{self.drone_id}/state")
        except Exception as exc:  # the server may still be starting
            log.debug("state: %s", exc)
            return None
        return r.json() if r.status_code == 200 else None

    def command(self, name: str) -> dict[str, Any]:
        r = self.client.post(f"/api/drones/{self.drone_id}/commands", json={"command": name})
        return r.json() if r.status_code == 200 else {"accepted": False, "reason": f"HTTP {r.status_code}: {r.text}"}

    def detections(self, stamp: str) -> dict[str, Any] | None:
        r = self.client.get(f"/api/drones/{self.drone_id}/detections/{stamp}")
        return r.json() if r.status_code == 200 else None

    def target(self, track_id: int) -> dict[str, Any]:
        r = self.client.post(f"/api/drones/{self.drone_id}/targets", json={"track_id": track_id})
        return r.json() if r.status_code == 200 else {"accepted": False, "reason": f"HTTP {r.status_code}: {r.text}"}


def _mission_state(st: dict[str, Any] | None) -> str | None:
    if not st or not st.get("mission"):
        return None
    return st["mission"].get("state")


def fly_mission(base_url: str, token: str, drone_id: str, *, timeout_s: float = 600.0,
                stop: threading.Event | None = None, progress: Any = sys.stderr) -> MissionOutcome:
    """Take off, pick the first confirmed manhole, descend to the bottom, climb out and land."""
    api = _Api(base_url, token, drone_id)
    out = MissionOutcome()
    t0 = time.monotonic()
    deadline = t0 + timeout_s
    stop = stop or threading.Event()

    def say(text: str) -> None:
        if progress is not None:
            print(f"[operator {time.monotonic() - t0:6.1f} s] {text}", file=progress, flush=True)

    def poll() -> str | None:
        st = api.state()
        s = _mission_state(st)
        if s and (not out.states or out.states[-1] != s):
            out.states.append(s)
            reason = (st.get("mission") or {}).get("reason", "")
            say(f"mission {s}: {reason}")
        if st and st.get("truth"):
            out.collisions = st["truth"].get("collisions")
        if s == "AT_BOTTOM":
            out.reached_bottom = True
        return s

    def wait_for(states: set[str], what: str, limit_s: float) -> str | None:
        end = min(deadline, time.monotonic() + limit_s)
        while time.monotonic() < end and not stop.is_set():
            s = poll()
            if s in states:
                return s
            if s in ("FAILSAFE",) and "FAILSAFE" not in states:
                out.reason = f"failsafe while waiting for {what}"
                return None
            time.sleep(0.25)
        out.reason = out.reason or f"timed out waiting for {what} (last state {out.states[-1] if out.states else 'none'})"
        return None

    try:
        if wait_for({"IDLE", "LANDED"}, "the drone to be ready (IDLE)", 120) is None:
            return out
        ack = api.command("takeoff")
        say(f"takeoff: {'accepted' if ack.get('accepted') else 'rejected'} {ack.get('reason', '')}")
        if not ack.get("accepted"):
            # the autopilot may not be ready yet right after start: try again for a while
            end = time.monotonic() + 30
            while not ack.get("accepted") and time.monotonic() < end and not stop.is_set():
                time.sleep(1.0)
                ack = api.command("takeoff")
            if not ack.get("accepted"):
                out.reason = f"take-off rejected: {ack.get('reason')}"
                return out
        if wait_for({"SEARCH", "AWAIT_TARGET"}, "take-off to finish", 90) is None:
            return out

        say("looking for a confirmed manhole")
        end = min(deadline, time.monotonic() + 90)
        while time.monotonic() < end and not stop.is_set():
            st = api.state()
            poll()
            det = (st or {}).get("detections")
            if det and det.get("manholes"):
                frame = api.detections(det["stamp"]) or {}
                confirmed = [mh for mh in frame.get("manholes", []) if mh.get("confirmed") and mh.get("track_id")]
                if confirmed:
                    best = max(confirmed, key=lambda mh: mh.get("confidence", 0.0))
                    reply = api.target(int(best["track_id"]))
                    say(f"target track {best['track_id']}: {'accepted' if reply.get('accepted') else 'rejected'} "
                        f"{reply.get('reason', '')}")
                    if reply.get("accepted"):
                        out.track_id = int(best["track_id"])
                        out.goal_m = tuple(reply["goal_m"]) if reply.get("goal_m") else None
                        break
            time.sleep(0.5)
        if not out.track_id:
            out.reason = out.reason or "no confirmed manhole was accepted as a target"
            return out

        if wait_for({"APPROACH", "ALIGN"}, "the approach", 30) is None:
            return out
        end = min(deadline, time.monotonic() + 60)
        while time.monotonic() < end and not stop.is_set():
            ack = api.command("start_descent")
            if ack.get("accepted"):
                say(f"start_descent: {ack.get('reason', '')}")
                break
            time.sleep(1.0)
        else:
            out.reason = "start_descent was never accepted"
            return out
        if wait_for({"DESCEND"}, "the descent to start", 90) is None:
            return out
        s = wait_for({"AT_BOTTOM", "ABORT", "HOLD"}, "the bottom", 180)
        if s != "AT_BOTTOM":
            out.reason = out.reason or f"the descent ended in {s}"
            return out
        if wait_for({"ASCEND", "RETURN"}, "the ascent", 60) is None:
            ack = api.command("resume")
            say(f"resume (ascend): {ack.get('reason', '')}")
        if wait_for({"LANDED", "IDLE"}, "the landing", 240) is None:
            return out
        out.ok = True
        return out
    finally:
        out.duration_s = time.monotonic() - t0
        api.client.close()
