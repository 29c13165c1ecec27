"""The mission state machine over the in-memory link with a kinematic fake bridge and a test clock."""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np
import pytest

from onboard.mission import Mission, MissionSettings
from sewerdrone import messages
from sewerdrone.errors import CommandDenied, SettingsError
from sewerdrone.link import InMemoryLink
from sewerdrone.messages import (
    Command,
    CommandAck,
    CommandName,
    Header,
    Keys,
    MissionStateName as S,
    TargetReply,
    TargetRequest,
    VehicleState,
    key,
)

DRONE = "t1"
DT = 0.05


class FakeBridge:
    """A point mass that moves towards its position target at the given max speed."""

    def __init__(self) -> None:
        self.pos = np.zeros(3)
        self.vel = np.zeros(3)
        self.target = None
        self.max_speed = 1.0
        self.armed = False
        self.mode = "AUTO.LOITER"
        self.connected = True
        self.battery_pct = 90.0
        self.arm_error: Exception | None = None
        self.calls: list[str] = []
        self.lock = threading.Lock()

    def state(self) -> VehicleState:
        with self.lock:
            landed = abs(self.pos[2]) <= 0.02 and not (self.target is not None and self.target[2] > 0.05 and self.armed)
            return VehicleState(
                Header(messages.now_ns(), "map"), tuple(self.pos), tuple(self.vel), (1.0, 0.0, 0.0, 0.0),
                self.armed, self.mode, bool(landed), self.connected, 0.1 if self.connected else 9.0, self.battery_pct,
            )

    def set_offboard(self) -> None:
        self.calls.append("offboard")
        self.mode = "OFFBOARD"

    def arm(self) -> None:
        self.calls.append("arm")
        if self.arm_error is not None:
            raise self.arm_error
        self.armed = True

    def land(self) -> None:
        self.calls.append("land")
        self.mode = "AUTO.LAND"
        self.target = np.array([self.pos[0], self.pos[1], 0.0])
        self.max_speed = 0.5

    def set_position_target(self, position_map_m, yaw_rad=None, *, max_speed_m_s=None) -> None:
        with self.lock:
            if self.mode == "AUTO.LAND":
                return
            self.target = np.asarray(position_map_m, dtype=float)
            self.max_speed = max_speed_m_s or 2.0

    def step(self, dt: float) -> None:
        with self.lock:
            if not self.armed or self.target is None:
                self.vel = np.zeros(3)
                return
            d = self.target - self.pos
            n = float(np.linalg.norm(d))
            # a position controller: speed ∝ distance (gain 2/s) up to the limit
            stepn = min(n, min(self.max_speed, 2.0 * n + 0.05) * dt)
            v = d / n * stepn if n > 1e-9 else np.zeros(3)
            self.pos = self.pos + v
            self.vel = v / dt
            if self.mode == "AUTO.LAND" and self.pos[2] <= 0.0:  # the street (the shaft is open below)
                self.pos[2] = 0.0
                self.armed = False


class FakeDetection:
    def __init__(self, goal=(3.0, 1.0, 0.0), accept=True, reason="") -> None:
        self.goal = goal
        self.accept = accept
        self.reason = reason
        self.selected = None

    def resolve_target(self, request: TargetRequest) -> TargetReply:
        if not self.accept:
            return TargetReply(request.request_id, False, self.reason or "no manhole under that pixel", request.track_id)
        return TargetReply(request.request_id, True, "track 7 confirmed", 7, self.goal)

    def set_selected(self, track_id: int) -> None:
        self.selected = track_id


@dataclass
class Harness:
    link: InMemoryLink
    op: InMemoryLink
    bridge: FakeBridge
    mission: Mission
    states: list
    logs: list
    vstates: list
    t: float = 0.0

    def tick(self, n: int = 1) -> None:
        for _ in range(n):
            self.bridge.step(DT)
            self.t += DT
            self.mission.tick(self.t)

    def run_until(self, state: S, max_s: float = 120.0) -> None:
        steps = int(max_s / DT)
        for _ in range(steps):
            if self.mission.state == state:
                return
            self.mission.jobs.join(2.0)
            self.tick()
        raise AssertionError(f"{state.value} not reached within {max_s} s; in {self.mission.state.value}: {self.mission.reason}")

    def cmd(self, name: str) -> CommandAck:
        return self.op.request(key(DRONE, Keys.COMMAND), Command("r1", "alice", CommandName(name)))

    def target(self, track_id: int = 7) -> TargetReply:
        return self.op.request(key(DRONE, Keys.TARGET), TargetRequest("q1", "alice", track_id=track_id))

    def visited(self) -> list[S]:
        out = []
        for m in self.states:
            if not out or out[-1] != m.state:
                out.append(m.state)
        return out


def make(settings: MissionSettings = MissionSettings(align_dwell_s=0.5, bottom_dwell_s=1.0), **kw) -> Harness:
    link = InMemoryLink()
    op = link.peer()
    bridge = kw.pop("bridge", None) or FakeBridge()
    states, logs, vstates = [], [], []
    op.subscribe(key(DRONE, Keys.MISSION_STATE), lambda k, m: states.append(m))
    op.subscribe(key(DRONE, Keys.LOG), lambda k, m: logs.append(m))
    op.subscribe(key(DRONE, Keys.VEHICLE_STATE), lambda k, m: vstates.append(m))
    mission = Mission(link, DRONE, bridge, settings=settings, **kw)
    mission.start()
    h = Harness(link, op, bridge, mission, states, logs, vstates)
    h.tick()
    return h


def test_settings_validated():
    with pytest.raises(SettingsError, match="takeoff_altitude_m"):
        MissionSettings(takeoff_altitude_m=-1)
    with pytest.raises(SettingsError, match="fixed_goal_xy"):
        MissionSettings(fixed_goal_xy=(1.0, float("nan")))


def test_full_mission_with_fallback_descent_publishes_every_transition():
    h = make(detection=FakeDetection())
    assert h.mission.state == S.IDLE
    ack = h.cmd("takeoff")
    assert ack.accepted and ack.state == S.ARMING
    h.run_until(S.SEARCH)
    assert h.bridge.calls[:2] == ["offboard", "arm"]
    assert h.bridge.pos[2] == pytest.approx(2.0, abs=0.16)
    reply = h.target()
    assert reply.accepted and reply.goal_m == pytest.approx((3.0, 1.0, 0.0))
    assert h.mission.detection.selected == 7
    h.run_until(S.ALIGN)
    assert h.cmd("start_descent").accepted
    h.run_until(S.DESCEND)
    h.run_until(S.AT_BOTTOM)
    assert h.bridge.pos[2] == pytest.approx(-3.5, abs=0.16)
    assert h.bridge.pos[:2] == pytest.approx([3.0, 1.0], abs=0.1)
    h.run_until(S.ASCEND)
    h.run_until(S.RETURN)
    assert h.bridge.pos[2] == pytest.approx(2.0, abs=0.16)
    h.run_until(S.LANDED)
    assert h.bridge.pos[:2] == pytest.approx([0.0, 0.0], abs=0.2)
    assert h.visited() == [S.IDLE, S.ARMING, S.TAKEOFF, S.SEARCH, S.APPROACH, S.ALIGN, S.DESCEND, S.AT_BOTTOM, S.ASCEND, S.RETURN, S.LAND, S.LANDED]
    assert all(m.reason for m in h.states)
    transitions = [e for e in h.logs if e.event == "transition"]
    assert len(transitions) == 11
    assert transitions[0].message.startswith("IDLE → ARMING")
    assert len(h.vstates) >= h.mission._tick_count - 1  # one VehicleState per tick (20 Hz in the process)


def test_mission_state_repeats_at_2_hz():
    h = make()
    n0 = len(h.states)
    h.tick(int(2.0 / DT))
    assert 3 <= len(h.states) - n0 <= 5


def test_search_goes_to_await_target_when_a_manhole_is_confirmed():
    h = make(detection=FakeDetection(goal=(2.05, 0.0, 0.0)))
    h.cmd("takeoff")
    h.run_until(S.SEARCH)
    e = messages.Ellipse(320, 240, 50, 30, 0.0, 0.9)
    m = messages.Manhole(4, e, (2.0, 0.0, 0.0), (320.0, 240.0), 0.7, 0.9, confirmed=True, hits=5)
    h.op.publish(key(DRONE, Keys.DETECTIONS), messages.Detections(Header(1), "aamed", (e,), (m,)))
    h.tick()
    assert h.mission.state == S.AWAIT_TARGET
    assert "track 4" in h.mission.reason
    assert h.target().accepted


@pytest.mark.parametrize(
    "state_cmds, cmd, why",
    [
        ([], "start_descent", "needs a target"),
        ([], "hold", "only in the air"),
        ([], "resume", "nothing to resume"),
        ([], "abort", "only in the air"),
        ([], "land", "only in the air"),
        (["takeoff"], "takeoff", "only from IDLE"),
    ],
)
def test_commands_rejected_with_reasons(state_cmds, cmd, why):
    h = make()
    for c in state_cmds:
        assert h.cmd(c).accepted
        h.run_until(S.SEARCH)
    ack = h.cmd(cmd)
    assert not ack.accepted
    assert why in ack.reason
    assert any(e.event == "command" and "rejected" in e.message for e in h.logs)


def test_unknown_command_payload_is_rejected_not_raised():
    h = make()
    ack = h.mission.command("dance")
    assert not ack.accepted and "unknown command" in ack.reason


def test_arming_refused_returns_to_idle_with_reason():
    b = FakeBridge()
    b.arm_error = CommandDenied("DENIED", "arm", "Arming denied: battery level too low")
    h = make(bridge=b)
    h.cmd("takeoff")
    h.run_until(S.IDLE)
    assert "battery level too low" in h.mission.reason
    assert h.states[-1].state == S.IDLE and h.states[-1].previous == S.ARMING


def test_takeoff_refused_below_the_takeoff_battery():
    b = FakeBridge()
    b.battery_pct = 19.0
    h = make(bridge=b)
    h.tick()  # the mission sees the vehicle's state
    ack = h.cmd("takeoff")
    assert not ack.accepted and "battery 19 % is below the 30 %" in ack.reason
    assert h.mission.state == S.IDLE
    b.battery_pct = 80.0
    h.tick()
    assert h.cmd("takeoff").accepted


def test_arming_retries_temporary_refusals():
    b = FakeBridge()
    b.arm_error = CommandDenied("TEMPORARILY_REJECTED", "arm", "Arming denied: estimator not ready")
    h = make(bridge=b)
    h.cmd("takeoff")
    h.tick(5)
    assert h.mission.state == S.ARMING
    b.arm_error = None  # the estimator settled
    h.run_until(S.TAKEOFF)
    assert b.calls.count("arm") >= 2


def test_target_rejections():
    h = make(detection=FakeDetection())
    r = h.target()
    assert not r.accepted and "SEARCH" in r.reason  # still on the ground
    h.cmd("takeoff")
    h.run_until(S.SEARCH)
    h.mission.detection.accept = False
    r = h.target()
    assert not r.accepted and "no manhole" in r.reason
    h.mission.detection.accept = True
    h.mission.detection.goal = (40.0, 0.0, 0.0)
    r = h.target()
    assert not r.accepted and "geofence" in r.reason
    h.mission.detection.goal = (9.0, 0.0, 0.0)
    r = h.target()
    assert not r.accepted and "farther than" in r.reason
    assert h.mission.state == S.SEARCH


def test_a_click_on_a_far_spot_with_no_manhole_flies_closer_to_look():
    class Far(FakeDetection):
        spot = (6.0, 2.0, 0.0)

        def ground_point(self, uv):
            return self.spot

    h = make(detection=Far(accept=False, reason="no ellipse here"))
    h.cmd("takeoff")
    h.run_until(S.SEARCH)

    def click(uv=(320.0, 150.0)):
        return h.op.request(key(DRONE, Keys.TARGET), TargetRequest("q1", "alice", pixel_uv=uv))

    start = h.bridge.pos[:2].copy()
    r = click()
    d = math.hypot(6.0 - start[0], 2.0 - start[1])
    assert not r.accepted and r.reason.startswith("no ellipse here; flying") and f"{d:.1f} m away" in r.reason, r.reason
    assert h.mission.state == S.SEARCH  # still searching, not flying to a target
    h.tick(int(12 / DT))
    left = math.hypot(6.0 - h.bridge.pos[0], 2.0 - h.bridge.pos[1])
    assert left == pytest.approx(h.mission.settings.look_standoff_m, abs=0.15)  # stopped short of the spot
    assert h.bridge.pos[2] == pytest.approx(2.0, abs=0.16)  # at take-off altitude
    assert any("closer to look" in e.message for e in h.logs if e.event == "target")
    # close enough now: a miss here moves nothing
    pos = h.bridge.pos.copy()
    r = click()
    assert not r.accepted and "closer" not in r.reason
    h.tick(int(2 / DT))
    assert h.bridge.pos[:2] == pytest.approx(pos[:2], abs=0.05)
    # never outside the geofence, never for a manhole that is only not confirmed yet, nor past the limit
    h.mission.detection.spot = (pos[0] + 7.9, pos[1], 0.0)
    h.mission.detection.reason = "manhole #3 not confirmed yet (seen 1 times): wait a moment and click again"
    assert "closer" not in click().reason
    h.mission.detection.reason = "no ellipse here"
    h.mission.detection.spot = (pos[0] + 9.0, pos[1], 0.0)
    assert "closer" not in click().reason  # beyond max_target_distance_m
    far = make(settings=MissionSettings(geofence_radius_m=3.0), detection=Far(accept=False, reason="no ellipse here"))
    far.cmd("takeoff")
    far.run_until(S.SEARCH)
    assert "closer" not in far.op.request(key(DRONE, Keys.TARGET), TargetRequest("q2", "alice", pixel_uv=(1.0, 1.0))).reason


def test_the_goal_is_refined_only_by_nearer_sightings_and_a_dropped_track_is_taken_up_again():
    h = make(detection=FakeDetection(goal=(4.0, 0.0, 0.0)))
    h.cmd("takeoff")
    h.run_until(S.SEARCH)
    e = messages.Ellipse(320.0, 240.0, 40.0, 20.0, 0.0, 0.9)

    def seen(track_id, x, y=0.0):
        m = messages.Manhole(track_id, e, (x, y, 0.0), (320.0, 240.0), 0.7, 0.9, confirmed=True, hits=5)
        h.op.publish(key(DRONE, Keys.DETECTIONS), messages.Detections(Header(1), "aamed", (e,), (m,)))
        h.tick()

    assert h.target().accepted and h.mission.state == S.APPROACH
    seen(7, 4.2)  # from where the click's sighting came (4 m): no better, not taken
    assert h.mission.goal_m[:2] == pytest.approx((4.0, 0.0))
    while math.hypot(4.0 - h.bridge.pos[0], h.bridge.pos[1]) > 3.4:
        h.tick()
    seen(7, 4.1)  # nearer than 0.9 × 4 m: the goal follows the track
    assert h.mission.goal_m[:2] == pytest.approx((4.1, 0.0))
    while math.hypot(4.1 - h.bridge.pos[0], h.bridge.pos[1]) > 2.5:
        h.tick()
    seen(9, 4.15)  # track 7 was dropped; 9 lies within track_update_max_m of the goal: taken up
    assert h.mission.goal_m[:2] == pytest.approx((4.15, 0.0)) and h.mission.detection.selected == 9
    while math.hypot(4.15 - h.bridge.pos[0], h.bridge.pos[1]) > 2.0:
        h.tick()
    seen(11, 5.0)  # another manhole 0.85 m away: never the goal
    assert h.mission.goal_m[:2] == pytest.approx((4.15, 0.0))


def test_target_without_detection_node_is_rejected():
    h = make()
    h.cmd("takeoff")
    h.run_until(S.SEARCH)
    r = h.target()
    assert not r.accepted and "--goal" in r.reason


def test_hold_and_resume_return_to_the_held_state():
    h = make(detection=FakeDetection())
    h.cmd("takeoff")
    h.run_until(S.SEARCH)
    h.target()
    h.tick(10)
    assert h.mission.state == S.APPROACH
    assert h.cmd("hold").accepted
    p = h.bridge.pos.copy()
    h.tick(20)
    assert h.bridge.pos == pytest.approx(p, abs=0.06)  # hovering
    assert not h.cmd("hold").accepted
    ack = h.cmd("resume")
    assert ack.accepted and ack.state == S.APPROACH
    h.run_until(S.ALIGN)


def test_auto_descend_and_fixed_goal():
    h = make(MissionSettings(auto_descend=True, fixed_goal_xy=(2.0, -1.0), align_dwell_s=0.2, bottom_dwell_s=0.5))
    h.cmd("takeoff")
    h.run_until(S.DESCEND, max_s=60)
    assert h.mission.goal_m == pytest.approx((2.0, -1.0, 0.0))
    h.run_until(S.LANDED)


def test_abort_in_the_shaft_climbs_along_the_flown_path():
    h = make(detection=FakeDetection(goal=(2.0, 0.0, 0.0)))
    h.cmd("takeoff")
    h.run_until(S.SEARCH)
    h.target()
    h.run_until(S.ALIGN)
    h.cmd("start_descent")
    h.run_until(S.DESCEND)
    h.tick(int(6.0 / DT))  # 0.3 m/s for 6 s: ~1.8 m down from 2 m
    z_abort = h.bridge.pos[2]
    assert z_abort < 0.5
    path = np.array(h.mission.flown_path)
    ack = h.cmd("abort")
    assert ack.accepted and ack.state == S.ABORT
    trace = []
    while h.mission.state == S.ABORT:
        h.tick()
        trace.append(h.bridge.pos.copy())
        assert len(trace) < 2000
    assert h.mission.state == S.RETURN
    trace = np.array(trace)
    # while climbing out of the shaft (below the street + 1 m) the drone stays on the flown path
    low = trace[trace[:, 2] < 1.0]
    assert len(low) > 10
    d = np.min(np.linalg.norm(low[:, None, :] - path[None, :, :], axis=2), axis=1)
    assert d.max() < 0.1
    assert trace[:, 2].min() >= z_abort - 0.05  # never deeper than where it aborted
    h.run_until(S.LANDED)


def test_abort_above_the_street_returns_directly():
    h = make(detection=FakeDetection())
    h.cmd("takeoff")
    h.run_until(S.SEARCH)
    assert h.cmd("abort").accepted
    h.run_until(S.LANDED)
    assert h.visited()[-5:] == [S.SEARCH, S.ABORT, S.RETURN, S.LAND, S.LANDED]


def test_land_refused_inside_the_shaft():
    h = make(detection=FakeDetection(goal=(1.0, 0.0, 0.0)))
    h.cmd("takeoff")
    h.run_until(S.SEARCH)
    h.target()
    h.run_until(S.ALIGN)
    h.cmd("start_descent")
    h.run_until(S.DESCEND)
    h.tick(int(8.0 / DT))
    ack = h.cmd("land")
    assert not ack.accepted and "inside the shaft" in ack.reason


def test_at_bottom_waits_for_resume_when_auto_ascend_is_off():
    h = make(MissionSettings(auto_ascend=False, auto_descend=True, fixed_goal_xy=(1.0, 0.0), align_dwell_s=0.1, bottom_dwell_s=0.1))
    h.cmd("takeoff")
    h.run_until(S.AT_BOTTOM)
    h.tick(100)
    assert h.mission.state == S.AT_BOTTOM
    assert h.cmd("resume").accepted
    assert h.mission.state == S.ASCEND


def test_heartbeat_loss_failsafe_then_hold():
    h = make()
    h.cmd("takeoff")
    h.run_until(S.SEARCH)
    h.bridge.connected = False
    h.tick()
    assert h.mission.state == S.FAILSAFE and "heartbeat" in h.mission.reason
    h.bridge.connected = True
    h.tick()
    assert h.mission.state == S.HOLD
    assert h.cmd("resume").state == S.SEARCH


def test_ground_station_loss_holds_then_aborts():
    h = make(MissionSettings(gs_loss_abort_s=2.0))
    gs_token = h.op.declare_token(key(DRONE, Keys.ALIVE + "/groundstation"))
    h.cmd("takeoff")
    h.run_until(S.SEARCH)
    gs_token.close()
    h.tick()
    assert h.mission.state == S.HOLD and "ground station" in h.mission.reason
    h.tick(int(2.5 / DT))
    assert S.ABORT in h.visited() and "lost for 2 s" in [m.reason for m in h.states if m.state == S.ABORT][0]


def test_battery_reserve_aborts():
    h = make()
    h.cmd("takeoff")
    h.run_until(S.SEARCH)
    need, why = h.mission.battery_reserve_pct()
    assert 10.0 < need < 20.0 and "from home" in why  # the floor + the way home from 2 m over it
    h.bridge.battery_pct = need + 1.0
    h.tick()
    assert h.mission.state == S.SEARCH
    h.bridge.battery_pct = need - 1.0
    h.tick()
    assert h.mission.state in (S.ABORT, S.RETURN, S.LAND)
    assert any(m.state == S.ABORT and "battery at" in m.reason and "needed" in m.reason for m in h.states)


def test_onboard_liveliness_token():
    h = make()
    seen = []
    h.op.watch_liveliness(key(DRONE, Keys.ALIVE + "/**"), lambda k, alive: seen.append((k, alive)))
    assert (key(DRONE, Keys.ALIVE + "/onboard"), True) in seen
    h.mission.close()
    assert (key(DRONE, Keys.ALIVE + "/onboard"), False) in seen


def test_health_published():
    h = make()
    health = []
    h.op.subscribe(key(DRONE, Keys.HEALTH + "/mission"), lambda k, m: health.append(m))
    h.tick(int(1.5 / DT))
    assert health and health[-1].node == "mission" and health[-1].ok


# ---------------------------------------------------------------------------------------------
# With a descent node and controller (stand-ins for the descent issue's real ones)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _SP:
    position_m: tuple | None
    yaw_rad: float | None
    max_descent_speed_m_s: float
    hold: bool
    done: bool
    climb_out: bool
    reason: str


class FakeDescent:
    def __init__(self) -> None:
        self.stamp = 1  # a good plan over the opening already in ALIGN (the descent waits for one)
        self.shaft = None

    def latest_plan(self):
        if self.stamp == 0:
            return None
        return messages.DescentPlan(Header(self.stamp), True, "", ((1.0, 0.0, -1.0),), (), (0, 0, 0), 0.0)

    def latest_shaft(self):
        return self.shaft


class FakeController:
    def __init__(self, bottom_z=-2.0) -> None:
        self.bottom_z = bottom_z
        self.calls = 0
        self.climb_out_at = None

    def update(self, plan, shaft, state, now_s):
        self.calls += 1
        if self.climb_out_at is not None and state.position_m[2] <= self.climb_out_at:
            return _SP(None, None, 0.0, False, False, True, "wall too close")
        if state.position_m[2] <= self.bottom_z + 0.05:
            return _SP(None, None, 0.0, False, True, False, "floor at 1.0 m")
        return _SP((1.0, 0.0, self.bottom_z), 0.0, 0.4, False, False, False, "following")


def _descent_harness(**kw):
    desc = FakeDescent()
    ctl = FakeController(**kw)
    h = make(MissionSettings(auto_descend=True, fixed_goal_xy=(1.0, 0.0), align_dwell_s=0.1, bottom_dwell_s=0.5, tof_stale_s=0.5, tof_stale_abort_s=1.0), descent=desc, controller=ctl)
    return h, desc, ctl


def test_descend_feeds_the_controller_and_reaches_the_bottom():
    h, desc, ctl = _descent_harness()
    h.cmd("takeoff")
    h.run_until(S.DESCEND)
    for _ in range(int(20 / DT)):
        desc.stamp += 1  # a fresh plan every tick
        h.tick()
        if h.mission.state != S.DESCEND:
            break
    assert h.mission.state == S.AT_BOTTOM
    assert ctl.calls > 10
    assert h.bridge.pos[2] == pytest.approx(-2.0, abs=0.06)
    assert "floor" in h.mission.reason


def test_stale_depth_in_descend_holds_then_climbs_out():
    h, desc, ctl = _descent_harness()
    h.cmd("takeoff")
    h.run_until(S.DESCEND)
    for _ in range(40):
        desc.stamp += 1
        h.tick()
    assert h.mission.state == S.DESCEND
    h.tick(int(0.7 / DT))  # no new plan
    assert h.mission.state == S.HOLD and "stale" in h.mission.reason
    h.tick(int(1.2 / DT))
    assert h.mission.state == S.ABORT and "depth" in h.mission.reason
    h.run_until(S.LANDED)


def test_controller_climb_out_aborts():
    h, desc, ctl = _descent_harness()
    ctl.climb_out_at = 0.5
    h.cmd("takeoff")
    h.run_until(S.DESCEND)
    for _ in range(int(20 / DT)):
        desc.stamp += 1
        h.tick()
        if h.mission.state != S.DESCEND:
            break
    assert h.mission.state == S.ABORT and "wall too close" in h.mission.reason


def test_shaft_estimate_corrects_the_goal_in_align():
    h, desc, ctl = _descent_harness()
    h.mission.settings = MissionSettings(fixed_goal_xy=(1.0, 0.0), align_dwell_s=5.0)
    h.cmd("takeoff")
    h.run_until(S.ALIGN)
    # the shaft's axis is 0.2 m further east than the detector thought
    for _ in range(60):
        pos = h.bridge.pos
        desc.shaft = messages.ShaftEstimate(Header(1), True, "", (1.2, 0.0), (1.2 - pos[0], -pos[1]), 0.3, 0.9)
        h.tick()
    assert h.mission.goal_m[0] == pytest.approx(1.2, abs=0.03)


def test_align_uses_each_sighting_once_and_comes_down_over_the_opening():
    """A sighting moves the goal once (by the gain), however many ticks it stays the newest; after
    ``align_sightings`` of them ALIGN holds ``align_height_m`` above the street."""
    h, desc, ctl = _descent_harness()
    h.mission.settings = MissionSettings(fixed_goal_xy=(1.0, 0.0), align_dwell_s=30.0, shaft_correction_gain=0.5, align_sightings=3)
    h.cmd("takeoff")
    h.run_until(S.ALIGN)
    desc.shaft = messages.ShaftEstimate(Header(1), True, "opening: test", (1.1, 0.0), (0.1, 0.0), 0.3, 0.9)
    h.tick(20)
    assert h.mission.goal_m[0] == pytest.approx(1.05, abs=1e-9)  # half the 0.1 m, once
    assert h.bridge.pos[2] == pytest.approx(2.0, abs=0.1)  # one sighting: still at the approach altitude
    for k in range(2, 4):
        desc.shaft = messages.ShaftEstimate(Header(k), True, "opening: test", (1.1, 0.0), (0.1, 0.0), 0.3, 0.9)
        h.tick()
    h.tick(int(6 / DT))
    assert h.bridge.pos[2] == pytest.approx(0.8, abs=0.05)
    assert h.mission.state == S.ALIGN


def test_align_without_sightings_stays_at_the_approach_altitude_and_descends_from_there():
    h, desc, ctl = _descent_harness()
    h.cmd("takeoff")
    h.run_until(S.DESCEND)
    assert h.bridge.pos[2] == pytest.approx(2.0, abs=0.1)
    assert h.mission._goal_sightings == 0


def test_align_measures_the_cameras_tilt_from_two_heights():
    """A camera tilted by 2° (its calibration) sees the axis 2 m × tan 2° = 70 mm off from the approach
    altitude and 28 mm off from 0.8 m; the sightings on the way down measure the tilt as parallax and
    the goal becomes the line's value at the street: the true axis."""
    h, desc, ctl = _descent_harness()
    h.mission.settings = MissionSettings(fixed_goal_xy=(1.0, 0.0), align_dwell_s=30.0)
    true_axis = np.array([1.1, -0.05])
    tilt = math.tan(math.radians(2.0))
    h.cmd("takeoff")
    h.run_until(S.ALIGN)
    raw = None
    for k in range(int(12 / DT)):
        pos = h.bridge.pos
        if k % 3 == 0:  # a ToF frame every third tick
            raw = true_axis + np.array([tilt, 0.0]) * (pos[2] - 0.0)
            desc.shaft = messages.ShaftEstimate(Header(k + 1), True, "opening: test", tuple(raw), tuple(raw - pos[:2]), 0.3, 0.9)
        h.tick()
    assert h.bridge.pos[2] == pytest.approx(0.8, abs=0.05)
    assert np.hypot(*(raw - true_axis)) == pytest.approx(0.8 * tilt, abs=0.005)
    np.testing.assert_allclose(h.mission.goal_m[:2], true_axis, atol=0.005)
    assert h.mission._tof_tilt_rad == pytest.approx(math.radians(2.0), abs=math.radians(0.2))
    said = [g for g in h.logs if getattr(g, "event", "") == "tof_tilt"]
    assert len(said) == 1 and "2.0" in said[0].message, [g.message for g in said]


def test_the_tilt_line_needs_its_span_and_believes_no_steep_line():
    from onboard.mission.flight import _tilt_free_axis

    s = MissionSettings()
    flat = [(2.0 - 0.01 * k, 1.0 + 0.001 * k, 0.0) for k in range(10)]  # 0.09 m of heights
    assert _tilt_free_axis(flat, s) is None
    tilt = math.tan(math.radians(1.5))
    obs = [(h, 1.0 + h * tilt, -0.5) for h in np.linspace(2.0, 0.8, 13)]
    obs[4] = (obs[4][0], obs[4][1] + 0.2, obs[4][2])  # one frame whose pose was off
    axis, slope = _tilt_free_axis(obs, s)
    np.testing.assert_allclose(axis, (1.0, -0.5), atol=1e-6)
    np.testing.assert_allclose(slope, (tilt, 0.0), atol=1e-6)
    steep = [(h, 1.0 + h * math.tan(math.radians(8.0)), 0.0) for h in np.linspace(2.0, 0.8, 13)]
    assert _tilt_free_axis(steep, s) is None
    # all from the top and one from below: no line through a single low sighting
    lopsided = [(2.0, 1.0, 0.0)] * 9 + [(0.8, 1.05, 0.0)]
    assert _tilt_free_axis(lopsided, s) is None


class AxisPlans:
    """Plans as the descent node would publish them for a straight shaft under (1, 0), floor at −4 m."""

    def __init__(self, bridge: FakeBridge) -> None:
        self.bridge = bridge
        self.stamp = 0
        self.frozen = False

    def latest_plan(self):
        if not self.frozen:
            self.stamp += 1
        z = float(self.bridge.pos[2])
        floor_dist = z + 4.0
        wps = tuple((1.0, 0.0, z - d) for d in (0.3, 0.6, 0.9, 1.2) if z - d > -3.6)
        return messages.DescentPlan(
            Header(self.stamp), True, "", wps or ((1.0, 0.0, z),), (), tuple(self.bridge.pos), 0.0,
            floor_distance_m=floor_dist, at_bottom=floor_dist <= 1.0,
        )

    def latest_shaft(self):
        return None


def test_with_the_real_descent_controller():
    ctl_mod = pytest.importorskip("onboard.descent.controller")
    b = FakeBridge()
    plans = AxisPlans(b)
    h = make(
        MissionSettings(auto_descend=True, fixed_goal_xy=(1.0, 0.0), align_dwell_s=0.1, bottom_dwell_s=0.5),
        bridge=b, descent=plans, controller=ctl_mod.DescentController(),
    )
    h.cmd("takeoff")
    h.run_until(S.DESCEND)
    h.run_until(S.AT_BOTTOM, max_s=60)
    assert b.pos[2] == pytest.approx(-3.0, abs=0.15)  # 1 m above the floor
    assert b.pos[:2] == pytest.approx([1.0, 0.0], abs=0.06)
    assert "bottom" in h.mission.reason
    h.run_until(S.LANDED)


def test_real_controller_hold_on_frozen_plans_then_abort():
    ctl_mod = pytest.importorskip("onboard.descent.controller")
    b = FakeBridge()
    plans = AxisPlans(b)
    h = make(
        MissionSettings(auto_descend=True, fixed_goal_xy=(1.0, 0.0), align_dwell_s=0.1, tof_stale_s=1.0, tof_stale_abort_s=2.0),
        bridge=b, descent=plans, controller=ctl_mod.DescentController(),
    )
    h.cmd("takeoff")
    h.run_until(S.DESCEND)
    h.tick(int(3.0 / DT))
    plans.frozen = True  # the ToF camera stopped
    h.tick(int(0.7 / DT))  # the controller's plan timeout (0.5 s) has passed
    z = b.pos[2]
    h.tick(int(0.25 / DT))
    assert b.pos[2] == pytest.approx(z, abs=0.06)  # holding, not descending blind
    h.run_until(S.HOLD)
    assert "stale" in h.mission.reason
    h.run_until(S.ABORT)
    h.run_until(S.LANDED)


def test_ascent_follows_the_shaft_axis_seen_by_the_tof_not_the_drifted_path():
    h, desc, ctl = _descent_harness()
    h.mission.settings = MissionSettings(auto_descend=True, fixed_goal_xy=(1.0, 0.0), align_dwell_s=0.1, bottom_dwell_s=0.5, auto_ascend=False)
    h.cmd("takeoff")
    h.run_until(S.DESCEND)
    for _ in range(int(20 / DT)):
        desc.stamp += 1
        h.tick()
        if h.mission.state != S.DESCEND:
            break
    assert h.mission.state == S.AT_BOTTOM
    # the estimate has drifted: the ToF sees the shaft's axis 0.12 m east of where the drone thinks it is,
    # with the ladder on the north side (bearing +90°)
    def shaft():
        pos = h.bridge.pos
        return messages.ShaftEstimate(Header(desc.stamp), True, "", (1.12, 0.0), (1.12 - pos[0], -pos[1]), 0.3, 0.9, ladder_bearing_rad=math.pi / 2)

    assert h.cmd("resume").accepted and h.mission.state == S.ASCEND
    xs = []
    for _ in range(int(30 / DT)):
        desc.stamp += 1
        desc.shaft = shaft()
        h.tick()
        if h.bridge.pos[2] < -0.2:
            xs.append(h.bridge.target[:2].copy())
            # slow inside the shaft: the height setpoint leads the drone by at most 0.3 m/s × 1 s
            assert h.bridge.target[2] - h.bridge.pos[2] <= 0.3 + 1e-6
        if h.mission.state != S.ASCEND:
            break
    assert h.mission.state == S.RETURN
    xs = np.array(xs)
    assert len(xs) > 5
    # laterally on the free centre: the axis, 5 cm away from the ladder
    np.testing.assert_allclose(xs[-1], [1.12, -0.05], atol=0.02)


def test_altitudes_refer_to_the_street_when_it_is_above_the_autopilots_ground():
    b = FakeBridge()
    b.pos = np.array([0.0, 0.0, -8.0])  # an external PX4's ground, 8 m below the virtual street
    h = make(MissionSettings(street_z_m=0.0), bridge=b)
    h.cmd("takeoff")
    h.run_until(S.SEARCH)
    assert b.pos[2] == pytest.approx(2.0, abs=0.16)


def test_abort_during_take_off_climbs_straight_up_not_back_down_the_path():
    h = make(detection=FakeDetection())
    h.cmd("takeoff")
    h.run_until(S.TAKEOFF)
    while h.bridge.pos[2] < 0.8:
        h.tick()
    assert h.cmd("abort").accepted
    zs = []
    while h.mission.state == S.ABORT:
        h.tick()
        zs.append(h.bridge.pos[2])
        assert len(zs) < 400
    assert min(zs) >= 0.75  # never back towards the ground
    assert h.mission.state == S.RETURN
    h.run_until(S.LANDED)


# ---------------------------------------------------------------------------------------------
# The parts: transition table, command decisions
# ---------------------------------------------------------------------------------------------


def test_the_transition_table_covers_every_state_and_refuses_the_rest():
    from onboard.mission.states import INTERRUPTIBLE, TRANSITIONS, check_transition

    assert set(TRANSITIONS) == set(S)
    for st in INTERRUPTIBLE:
        assert {S.HOLD, S.ABORT} - {st} <= TRANSITIONS[st]
    assert TRANSITIONS[S.IDLE] == {S.ARMING}
    check_transition(S.ALIGN, S.DESCEND)
    with pytest.raises(ValueError, match="IDLE → DESCEND"):
        check_transition(S.IDLE, S.DESCEND)
    with pytest.raises(ValueError, match="LANDED → ABORT"):
        check_transition(S.LANDED, S.ABORT)


def test_a_whole_mission_only_takes_transitions_of_the_table():
    from onboard.mission.states import TRANSITIONS

    h = make(MissionSettings(auto_descend=True, fixed_goal_xy=(2.0, -1.0), align_dwell_s=0.2, bottom_dwell_s=0.5))
    h.cmd("takeoff")
    h.run_until(S.LANDED)
    seen = h.visited()
    assert seen[:3] == [S.IDLE, S.ARMING, S.TAKEOFF] and seen[-1] == S.LANDED
    for a, b in zip(seen, seen[1:]):
        assert b in TRANSITIONS[a], (a, b)


def test_command_decisions_are_pure_and_say_why():
    from onboard.mission.states import Action, CommandContext, decide_command

    ctx = CommandContext(S.IDLE, S.IDLE, "", True, 80.0, 30.0, False)
    assert decide_command(CommandName.TAKEOFF, ctx).action == Action.ARM
    low = decide_command(CommandName.TAKEOFF, CommandContext(S.IDLE, S.IDLE, "", True, 20.0, 30.0, False))
    assert not low and "battery 20 %" in low.reason
    busy = decide_command(CommandName.TAKEOFF, CommandContext(S.LANDED, S.IDLE, "land", True, 80.0, 30.0, False))
    assert not busy and "busy (land)" in busy.reason
    inside = decide_command(CommandName.LAND, CommandContext(S.DESCEND, S.IDLE, "", True, 80.0, 30.0, True))
    assert not inside and "abort first" in inside.reason
    assert decide_command(CommandName.RESUME, CommandContext(S.HOLD, S.ALIGN, "", True, 80.0, 30.0, False)).reason == "resuming ALIGN"


# ---------------------------------------------------------------------------------------------
# Never the wrong shaft
# ---------------------------------------------------------------------------------------------


def _confirmed(h, *centres):
    e = messages.Ellipse(320, 240, 50, 30, 0.0, 0.9)
    ms = tuple(messages.Manhole(i + 1, e, c, (320.0, 240.0), 0.7, 0.9, confirmed=True, hits=5) for i, c in enumerate(centres))
    h.op.publish(key(DRONE, Keys.DETECTIONS), messages.Detections(Header(1), "aamed", (e,), ms))


def test_a_goal_far_from_every_confirmed_manhole_is_refused_and_the_operator_asked_again():
    h = make(detection=FakeDetection(goal=(3.0, 1.0, 0.0)))
    h.cmd("takeoff")
    h.run_until(S.SEARCH)
    _confirmed(h, (2.0, 0.0, 0.0), (-1.0, 2.0, 0.0))
    h.tick()
    assert h.mission.state == S.AWAIT_TARGET
    r = h.target(7)
    assert not r.accepted and "1.41 m from the nearest confirmed manhole (track 1)" in r.reason and "not a manhole" in r.reason
    h.tick(5)
    assert h.mission.state == S.AWAIT_TARGET  # still asking, not flying anywhere
    assert h.mission.incidents[-1].cause == "not_a_manhole"
    h.mission.detection.goal = (2.1, 0.05, 0.0)  # the operator picks the real one
    assert h.target(1).accepted and h.mission.state == S.APPROACH


class _NoOpening:
    """Plans as the descent node makes them over solid ground: no free area."""

    def __init__(self) -> None:
        self.stamp = 0
        self.ok = False

    def latest_plan(self):
        self.stamp += 1
        return messages.DescentPlan(Header(self.stamp), self.ok, "no valid centre in any depth interval: beyond the gate; more",
                                    (), (), (0.0, 0.0, 0.0), 0.0)

    def latest_shaft(self):
        return None


def test_no_opening_under_the_goal_goes_back_to_await_target_instead_of_descending():
    desc = _NoOpening()
    h = make(MissionSettings(auto_descend=True, fixed_goal_xy=(1.0, 0.0), align_dwell_s=0.2, no_opening_s=1.5),
             descent=desc, controller=FakeController())
    h.cmd("takeoff")
    h.run_until(S.ALIGN)
    h.run_until(S.AWAIT_TARGET, max_s=10.0)
    assert S.DESCEND not in h.visited()
    assert "finds no opening under the goal for 2 s (no valid centre in any depth interval: beyond the gate)" in h.mission.reason
    assert "choose the target again" in h.mission.reason
    assert h.mission.goal_m is None and h.mission.incidents[-1].cause == "no_opening"
    # back where the goal was chosen (the take-off spot here, at take-off altitude), so that the tracking
    # camera shows the operator the scene they chose from, then hovering there
    assert "where it was chosen" in h.mission.reason
    assert h.bridge.pos[0] > 0.8
    h.tick(int(8.0 / DT))
    assert h.mission.state == S.AWAIT_TARGET  # hovering, waiting for the operator
    assert abs(h.bridge.pos[0]) < 0.1 and abs(h.bridge.pos[1]) < 0.1 and h.bridge.pos[2] > 1.5
    desc.ok = True  # the operator's next goal is over an opening: the descent starts
    assert h.mission.fly_to_goal((1.0, 0.0)).accepted
    h.run_until(S.DESCEND, max_s=20.0)


def test_what_the_mission_publishes_is_stamped_by_the_process_clock():
    """A lockstep run gives the simulated epoch clock: mission state, logs and health share the cameras' time
    base (one log, one timeline), not the wall clock."""
    t0 = 1_700_000_000_000_000_000
    sim_t = [0.0]
    h = make(detection=FakeDetection(), clock_ns=lambda: t0 + int(round(sim_t[0] * 1e9)))
    assert h.cmd("takeoff").accepted
    for _ in range(20):
        sim_t[0] = h.t
        h.tick()
    assert h.states and h.logs
    stamps = [m.header.stamp_ns for m in h.states] + [e.header.stamp_ns for e in h.logs]
    assert all(t0 <= s <= t0 + 60 * 10**9 for s in stamps), stamps[:5]


def test_the_failsafes_see_the_shaft_history_as_it_is_now_whatever_changed_it():
    # the plain tuples the failsafe monitor reads are made again only when the history changed
    h = make()
    m = h.mission
    sh = m.shaft
    assert m._shaft_sightings() == ()
    sh.history.append((1.0, np.array([0.1, 0.2])))
    first = m._shaft_sightings()
    assert first == ((1.0, (0.1, 0.2)),) and m._shaft_sightings() is first  # unchanged: the same tuple
    sh.history.append((1.1, np.array([0.3, 0.4])))
    assert m._shaft_sightings() == ((1.0, (0.1, 0.2)), (1.1, (0.3, 0.4)))
    del sh.history[:1]  # the old sightings dropped
    assert m._shaft_sightings() == ((1.1, (0.3, 0.4)),)
    sh.history = [(t, a + 1.0) for t, a in sh.history]  # a correction replaces the list, same times
    assert m._shaft_sightings() == ((1.1, (1.3, 1.4)),)
    sh.history = []
    assert m._shaft_sightings() == ()
