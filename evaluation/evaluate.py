"""``sewerdrone evaluate``: full missions headless in the simulator, lockstep and accelerated.

Each mission (one seed): a random shaft (:func:`evaluation.descent_montecarlo.random_scene`: 600–800 mm,
constant or varying diameter, a ladder on most, 4.5–8 m deep, its axis x 1–6 m, y ±3 m from the
take-off spot) placed in a :class:`sim.world.World` with distractors; the simulator
(:class:`sim.runner.SimRunner`: quadrotor, PX4-like autopilot over real UDP MAVLink, tracking and ToF
cameras with noise, ToF frame dropouts, visual-odometry drift with ``--drift``) and the real onboard
process (:class:`onboard.process.OnboardProcess`: bridge, detection node, descent node + controller,
mission) on one :class:`sewerdrone.link.InMemoryLink` bus. Take-off (the operator's TAKEOFF command
over the link once the autopilot's estimator is up, retried if arming fails), detection, the target
chosen by a scripted operator through the same :class:`~sewerdrone.messages.TargetRequest` the ground
station sends (a request to the mission's ``Keys.TARGET`` queryable, the confirmed track nearest the
open shaft), approach, align, descent to the floor, climb out, return, land.

Lockstep: one loop on one thread. Every physics step (100 Hz) ``runner.step()`` → ``onboard.pump(now)``
(the bridge drains its UDP socket and sends due setpoints/heartbeats by the *simulated* clock; the
detection and descent nodes process their newest pending frame synchronously) → every 5th step
``onboard.step(now)`` (``mission.tick``, 20 Hz). All stamps (images, VehicleState) use the simulator's
epoch clock. To save CPU the tracking camera is rendered and detected only in IDLE..ALIGN (and HOLD
before the descent), the ToF camera only in ALIGN, DESCEND, AT_BOTTOM, ASCEND, ABORT (and HOLD or
FAILSAFE after the descent started): the states whose logic reads them. The mission's blocking vehicle
jobs (arm, offboard, land) still run on its worker thread and wait on the simulated clock while the
loop steps on, so runs are reproducible up to when those jobs' acks land (a few physics steps).

Metrics per mission and in total: success (reached the floor, came back and landed, no contact),
collisions (the runner's contact episodes, hard landings included), phase-1 goal error (the accepted
goal vs the true shaft axis, m), lateral deviation of the true body from the safe-zone axis inside the
shaft (RMS, max; the axis as :func:`evaluation.raycast.ladder_safe_zone_center`, as in the
descent Monte Carlo), minimum side clearance to wall and ladder, mission time (simulated s), wall time.
Figures (PNG, Agg) of :mod:`evaluation.plots` into ``--out``.

Faults (``--faults``): each mission gets one fault drawn from ``evaluation.faults.FAULTS`` (name → factory
``factory() -> fault``; a factory that needs arguments gets a ``numpy.random.Generator``). The
harness contract a fault codes against:

``fault.name`` (str), ``fault.trigger_state`` (a :class:`~sewerdrone.messages.MissionStateName` or
None), ``fault.trigger_time_s`` (float: seconds after the mission start when ``trigger_state`` is None,
else seconds after that state is first entered), ``fault.duration_s`` (float; ``math.inf`` = never
stopped), ``fault.start(h)`` and ``fault.stop(h)``, each called once on the loop's thread, where ``h`` is
a :class:`MissionHarness` exposing

* ``h.runner``: the :class:`sim.runner.SimRunner` (``vehicle``, ``autopilot``, ``cameras``, ``settings``,
  ``set_tof_rate``, ``set_tracking_rate``, ...),
* ``h.onboard``: the :class:`onboard.process.OnboardProcess` (``bridge``, ``mission``, ``detection``,
  ``descent``, ``controller``),
* ``h.link``: the onboard side's :class:`~sewerdrone.link.InMemoryLink` (``h.gs_link``: the ground
  station's peer on the same bus),
* ``h.gs_token``: the ground station's liveliness token handle (``alive/groundstation``); a fault may
  ``h.gs_token.close()`` and later ``h.declare_gs_token()`` (which re-declares it and stores the new
  handle in ``h.gs_token``),
* ``h.now_s``: simulated seconds since the mission start, ``h.rng``: the mission's generator,
* ``h.state``: the mission's current :class:`~sewerdrone.messages.MissionStateName`.

Per fault the report gives the final state, contacts, and whether the mission ended landed or
hovering above the street; ``unsafe_outcomes`` counts missions with a contact or ending neither.

Against an external autopilot (``--autopilot URL``, :func:`evaluate_external`,
:class:`ExternalMissionHarness`): PX4 (SITL with SIH) runs on its own clock, so the missions fly in real
time, one after the other, on one MAVLink stream from PX4 for the simulator (``--autopilot-state``,
PX4 SITL's GCS link on UDP 14550 by default; :class:`sim.runner.ExternalPose`, shared by all missions so
``map`` stays PX4's local frame) and the onboard process's own bridge on URL (PX4 SITL's offboard link,
``udpin:0.0.0.0:14540``), threaded as on the drone. Before each mission the vehicle must be landed and
disarmed; the scene is placed at its pose and heading (it starts where the previous mission landed);
the virtual street lies the shaft's depth + 1 m above PX4's flat ground (``--world-offset-z``). Times
are wall-clock seconds. No heartbeat, a refused arming or take-off, or a vehicle that does not settle
raise :class:`ExternalAutopilotError` (the command line prints it and exits 1); Ctrl-C brings the
vehicle down (ABORT in the shaft, else LAND) before it stops. ``sewerdrone sim --autopilot-only``
stands in for PX4 SITL in the tests.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["EvalSettings", "MissionHarness", "MissionResult", "configure", "evaluate", "run", "run_mission", "summarize"]

#: the simulated clock the onboard side sees starts here (a zero telemetry time means "never" there)
CLOCK_OFFSET_S = 1000.0


@dataclass(frozen=True)
class EvalSettings:
    """What every mission shares. ``max_time_s``: simulated seconds before a mission is cut off."""

    drift: bool = False
    dropout_prob: float = 0.05
    wind_sigma_shaft_m_s2: float = 0.15
    tracking_rate_hz: float = 30.0
    tof_rate_hz: float = 15.0
    max_time_s: float = 300.0
    bottom_dwell_s: float = 2.0
    align_dwell_s: float = 1.0
    algorithm: str = "aamed"
    faults: bool = False
    hover_end_s: float = 45.0  # with a fault: end once hovering above the street this long after it started
    depth_range_m: tuple[float, float] = (4.5, 8.0)
    start_x_range_m: tuple[float, float] = (1.0, 6.0)  # the shaft's axis from the take-off spot, ahead
    start_y_range_m: tuple[float, float] = (-3.0, 3.0)  # and sideways

    def __post_init__(self) -> None:
        from sewerdrone.settings import check_range

        # the axis at least 1 m ahead: take-off and landing (through the street, against an external
        # PX4) stay clear of the rim
        for name, lo, hi in (("depth_range_m", 1.0, 30.0), ("start_x_range_m", 1.0, 10.0), ("start_y_range_m", -10.0, 10.0)):
            r = getattr(self, name)
            if len(r) != 2 or not r[0] <= r[1]:
                raise ValueError(f"{name} must be (min, max) with min ≤ max, got {r!r}")
            for v in r:
                check_range(name, v, lo, hi)
        check_range("dropout_prob", self.dropout_prob, 0.0, 1.0)
        check_range("wind_sigma_shaft_m_s2", self.wind_sigma_shaft_m_s2, 0.0, 5.0)
        check_range("tracking_rate_hz", self.tracking_rate_hz, 1.0, 120.0)
        check_range("tof_rate_hz", self.tof_rate_hz, 1.0, 45.0)
        check_range("max_time_s", self.max_time_s, 10.0, 3600.0)


@dataclass(frozen=True)
class MissionResult:
    """One mission's outcome (metres, seconds; ``time_s`` simulated, ``wall_s`` on the wall clock)."""

    seed: int
    success: bool
    reason: str
    final_state: str
    reached_bottom: bool
    landed: bool
    hovering_in_open: bool
    collisions: int
    collision_surfaces: tuple[str, ...]
    goal_error_m: float
    lateral_rms_m: float
    lateral_max_m: float
    min_clearance_m: float
    time_s: float
    wall_s: float
    shaft_depth_m: float
    radius_m: float
    varying: bool
    ladder: bool
    drift: bool
    start_to_shaft_m: tuple[float, float]
    states: tuple[str, ...]
    fault: str = ""
    autopilot: str = ""  # "" = the sim vehicle (lockstep); else which external autopilot flew it
    start_xy_m: tuple[float, float] = (0.0, 0.0)  # the take-off spot in map (external: where the last mission landed)
    world_offset_z_m: float = 0.0
    street_crossings: int = 0  # external autopilot: the virtual street crossed on PX4's way to its own ground
    trajectory: Any = field(default=None, repr=False, compare=False)
    scene: Any = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("trajectory", None)
        d.pop("scene", None)
        return d


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def scene_world(scene: Any, seed: int) -> Any:
    """A :class:`sim.world.World` with ``scene``'s shaft (a ShaftScene) and distractors kept clear of it."""
    from sim.scenario import random_scenario
    from sim.world import Ladder, Shaft, World

    profile: list[tuple[float, float]] = []
    for z, r in scene._nodes:
        d = float(-z)
        if d < scene.depth_m and (not profile or d > profile[-1][0]):
            profile.append((d, float(r)))
    ladder = None
    if scene.ladder_bearing_rad is not None:
        ladder = Ladder(bearing_rad=scene.ladder_bearing_rad, width_m=scene.ladder_width_m, depth_m=scene.ladder_protrusion_m)
    shaft = Shaft(name="target", center_xy_m=tuple(scene.axis_xy_m), depth_m=scene.depth_m, radius_profile=tuple(profile), ladder=ladder)
    base = random_scenario(seed % (2**31), n_shafts=0, n_distractors=4)
    keep = shaft.max_radius_m + shaft.rim_width_m + 0.4
    distractors = tuple(
        d for d in base.distractors
        if math.dist(d.center_xy_m, scene.axis_xy_m) > keep + d.diameter_m / 2 and math.hypot(*d.center_xy_m) > 0.8
    )
    return World(shafts=(shaft,), distractors=distractors, seed=int(seed) % (2**62), ground=base.ground)


def mission_scene(rng: np.random.Generator, seed: int, settings: EvalSettings) -> Any:
    """The mission's shaft (:func:`evaluation.descent_montecarlo.random_scene`) relative to the take-off
    spot; with other ``start_*_range_m`` than the defaults its axis is drawn again from those."""
    from evaluation.descent_montecarlo import random_scene

    scene = random_scene(rng, depth_range_m=tuple(settings.depth_range_m))
    defaults = EvalSettings.__dataclass_fields__
    if (tuple(settings.start_x_range_m) != defaults["start_x_range_m"].default
            or tuple(settings.start_y_range_m) != defaults["start_y_range_m"].default):
        r2 = np.random.default_rng(int(seed) + 104729)
        axis = (float(r2.uniform(*settings.start_x_range_m)), float(r2.uniform(*settings.start_y_range_m)))
        scene = dataclasses.replace(scene, axis_xy_m=axis)
    return scene


class MissionHarness:
    """One mission's simulator and onboard process on one lockstep loop (see the module docstring)."""

    DRONE_ID = "eval"
    # what the external-autopilot harness changes (see ExternalMissionHarness)
    autopilot_name = ""
    last_takeoff_ack: Any = None
    street_crossings: tuple = ()
    _ground_z = 0.0
    _start_xy = (0.0, 0.0)
    _world_offset_z = 0.0

    def _collisions(self) -> list:
        return list(self.runner.collisions)

    def __init__(self, seed: int, settings: EvalSettings = EvalSettings(), *, fault: Any = None) -> None:
        from onboard.mission import MissionSettings
        from onboard.process import OnboardProcess, OnboardSettings
        from sewerdrone.link import InMemoryLink
        from sewerdrone.settings import LinkSettings
        from sim.runner import SimRunner, SimSettings
        from sim.vehicle import VehicleParams

        self.seed = int(seed)
        self.settings = settings
        self.rng = np.random.default_rng(self.seed)
        self.scene = mission_scene(self.rng, self.seed, settings)
        self.world = scene_world(self.scene, self.seed)
        self.fault = fault
        port = _free_udp_port()
        vp = dataclasses.replace(VehicleParams(), wind_sigma_shaft_m_s2=settings.wind_sigma_shaft_m_s2)
        if not settings.drift:
            vp = dataclasses.replace(
                vp, drift_xy_m_per_sqrt_s=0.0, drift_xy_featureless_m_per_sqrt_s=0.0, drift_xy_m_per_sqrt_m=0.0,
                drift_z_m_per_sqrt_s=0.0, drift_yaw_rad_per_sqrt_s=0.0,
            )
        self.link = InMemoryLink()
        self.gs_link = self.link.peer()
        self.sim_link = self.link.peer()
        sim_settings = SimSettings(
            mavlink_url=f"udpout:127.0.0.1:{port}",
            tracking_rate_hz=settings.tracking_rate_hz,
            tof_rate_hz=settings.tof_rate_hz,
            seed=self.seed % (2**31),
            tof_dropout_prob=settings.dropout_prob,
            estimator_init_s=1.0,
            epoch_start_ns=1_700_000_000_000_000_000,
            vehicle=vp,
        )
        self.runner = SimRunner(self.world, self.sim_link, self.DRONE_ID, settings=sim_settings)
        self.runner.set_realtime(False)
        self._t0 = self.runner.sim_time_s
        mission = MissionSettings(
            auto_descend=True, bottom_dwell_s=settings.bottom_dwell_s, align_dwell_s=settings.align_dwell_s,
        )
        onboard_settings = OnboardSettings(
            mavlink_url=f"udpin:127.0.0.1:{port}", algorithm=settings.algorithm, auto=False, detection=True,
            descent=True, mission=mission,
        )
        self.onboard = OnboardProcess(
            LinkSettings(drone_id=self.DRONE_ID), onboard_settings, link=self.link,
            clock=self.clock_s, stamp_clock_ns=self.runner.stamp_ns, lockstep=True,
        )
        self.gs_token = None
        self.declare_gs_token()
        self.target_reply: Any = None
        self._requested_at = -math.inf
        self._takeoff_at = -math.inf
        self.takeoff_attempts = 0
        self._flown = False

    # -- the interface faults use ----------------------------------------------------------------

    def clock_s(self) -> float:
        """The onboard side's monotonic clock: simulated seconds (plus a constant offset)."""
        return CLOCK_OFFSET_S + self.runner.sim_time_s

    @property
    def now_s(self) -> float:
        """Simulated seconds since the mission started."""
        return self.runner.sim_time_s - self._t0

    @property
    def state(self) -> Any:
        return self.onboard.mission.state if self.onboard.mission is not None else None

    def declare_gs_token(self) -> Any:
        """(Re-)declare the ground station's liveliness token; the handle is also kept in ``gs_token``."""
        from sewerdrone.messages import Keys, key

        self.gs_token = self.gs_link.declare_token(key(self.DRONE_ID, Keys.ALIVE + "/groundstation"))
        return self.gs_token

    # -- the operator --------------------------------------------------------------------------------

    def _operator(self) -> None:
        """In AWAIT_TARGET: choose the confirmed track nearest the open shaft, as the operator would,
        and send the ground station's TargetRequest over the link (retried every 2 s while refused)."""
        from sewerdrone.messages import Keys, MissionStateName as S, TargetRequest, key

        st = self.state
        if st not in (S.IDLE, S.ARMING):
            self._flown = True
        if st == S.IDLE and not self._flown:
            self._request_takeoff()
            return
        if st != S.AWAIT_TARGET or self.now_s - self._requested_at < 2.0:
            return
        self._requested_at = self.now_s
        det = self.onboard.detection
        tracks = det.tracks(confirmed_only=True) if det is not None else ()
        if not tracks:
            return
        axis = np.asarray(self.scene.axis_xy_m)

        def dist(tr: Any) -> float:
            c = getattr(tr, "center_map_m", (1e9, 1e9))
            return float(np.hypot(*(np.asarray(c, dtype=float)[:2] - axis)))

        best = min(tracks, key=dist)
        req = TargetRequest(request_id=f"eval-{self.seed}-{int(self.now_s * 10)}", operator="evaluate", track_id=int(best.track_id))
        try:
            reply = self.gs_link.request(key(self.DRONE_ID, Keys.TARGET), req, timeout_s=2.0)
        except Exception as exc:
            log.warning("target request failed: %s", exc)
            return
        if getattr(reply, "accepted", False):
            self.target_reply = reply

    def _request_takeoff(self) -> None:
        """The operator's take-off (the ground station's Command over the link) once the autopilot
        answers and its estimator is up; again 3 s after the mission fell back to IDLE (the mission's
        arming retry runs on the wall clock, which a loaded machine can exhaust), at most 5 times."""
        from sewerdrone.messages import Command, CommandName, Keys, key

        bridge = self.onboard.bridge
        ready = bridge is not None and bridge.connected and self.now_s >= self.runner.settings.estimator_init_s + 1.0
        if not ready or self.now_s - self._takeoff_at < 3.0 or self.takeoff_attempts >= 5:
            return
        self._takeoff_at = self.now_s
        self.takeoff_attempts += 1
        cmd = Command(f"eval-takeoff-{self.takeoff_attempts}", "evaluate", CommandName.TAKEOFF)
        try:
            ack = self.gs_link.request(key(self.DRONE_ID, Keys.COMMAND), cmd, timeout_s=2.0)
        except Exception as exc:
            log.warning("take-off request failed: %s", exc)
            return
        self.last_takeoff_ack = ack
        log.info("take-off request %d: %s", self.takeoff_attempts, getattr(ack, "reason", ack))

    # -- running -----------------------------------------------------------------------------------------

    def run(self) -> MissionResult:
        from evaluation.descent_montecarlo import _clearance
        from evaluation.raycast import ladder_safe_zone_center
        from sewerdrone.messages import MissionStateName as S

        wall0 = time.perf_counter()
        s = self.settings
        runner, onboard = self.runner, self.onboard
        detect_states = {S.IDLE, S.ARMING, S.TAKEOFF, S.SEARCH, S.AWAIT_TARGET, S.APPROACH, S.ALIGN}
        tof_states = {S.ALIGN, S.DESCEND, S.AT_BOTTOM, S.ASCEND, S.ABORT}
        onboard.start()
        mission = onboard.mission
        steps_per_tick = max(1, round(runner.settings.physics_hz / onboard.settings.tick_rate_hz))
        axis = np.asarray(self.scene.axis_xy_m, dtype=float)
        safe_xy = ladder_safe_zone_center(self.scene)
        top_r = float(self.scene.top_radius_m)
        dev: list[float] = []
        clear: list[float] = []
        traj: list[tuple[float, ...]] = []
        states: list[str] = []
        reached_bottom = False
        descent_started = False
        fault = self.fault
        fault_started_at: float | None = None
        fault_stopped_at: float | None = None
        state_entered: dict[Any, float] = {}
        hover_since: float | None = None
        step = 0
        try:
            while self.now_s < s.max_time_s:
                runner.step()
                step += 1
                now = self.clock_s()
                st = mission.state
                detect = st in detect_states or (st == S.HOLD and not descent_started)
                if detect != (runner.settings.tracking_rate_hz > 0):
                    runner.set_tracking_rate(s.tracking_rate_hz if detect else 0.0)
                tof = st in tof_states or (st in (S.HOLD, S.FAILSAFE) and descent_started)
                runner.set_tof_enabled(tof)
                onboard.pump(now, detection=detect)
                if step % steps_per_tick == 0:
                    onboard.step(now)
                    st = mission.state
                    if not states or states[-1] != st.value:
                        states.append(st.value)
                        state_entered.setdefault(st, self.now_s)
                    if st == S.DESCEND:
                        descent_started = True
                    if st == S.AT_BOTTOM:
                        reached_bottom = True
                    self._operator()
                    p, _, _ = runner.true_pose()
                    est = onboard.bridge.state().position_m if onboard.bridge is not None else (math.nan,) * 3
                    if math.hypot(p[0] - axis[0], p[1] - axis[1]) < top_r + 0.6:
                        traj.append((self.now_s, float(p[0]), float(p[1]), float(p[2]), *map(float, est)))
                    if fault is not None:
                        fault_started_at, fault_stopped_at = self._drive_fault(fault, state_entered, fault_started_at, fault_stopped_at)
                    if st == S.LANDED:
                        break
                    if fault is not None and fault_started_at is not None:
                        hovering = st in (S.HOLD, S.FAILSAFE) and p[2] > 0.3
                        hover_since = (hover_since if hover_since is not None else self.now_s) if hovering else None
                        if hover_since is not None and self.now_s - hover_since >= s.hover_end_s:
                            break
                p, _, _ = runner.true_pose()
                if p[2] < 0.0 and math.hypot(p[0] - axis[0], p[1] - axis[1]) < top_r + 0.2:
                    dev.append(math.hypot(p[0] - safe_xy[0], p[1] - safe_xy[1]))
                    clear.append(_clearance(self.scene, p))
        finally:
            if fault is not None and fault_started_at is not None and fault_stopped_at is None:
                try:
                    fault.stop(self)
                except Exception:
                    log.exception("stopping fault %s failed", getattr(fault, "name", fault))
            final = mission.state
            p, _, _ = runner.true_pose()
            vs = onboard.bridge.state() if onboard.bridge is not None else None
            onboard.close()
            runner.close()
            try:
                self.gs_token.close()
            except Exception:
                pass
        return self._make_result(
            final=final, p=p, vs=vs, reached_bottom=reached_bottom, dev=dev, clear=clear, traj=traj, states=states,
            wall0=wall0, fault=fault, axis=axis, top_r=top_r,
        )

    def _make_result(
        self, *, final: Any, p: np.ndarray, vs: Any, reached_bottom: bool, dev: list, clear: list, traj: list,
        states: list, wall0: float, fault: Any, axis: np.ndarray, top_r: float,
    ) -> MissionResult:
        """The mission's :class:`MissionResult` from what :meth:`run` gathered."""
        from sewerdrone.messages import MissionStateName as S

        s, mission = self.settings, self.onboard.mission
        ground_z = self._ground_z
        collisions = self._collisions()
        landed = final == S.LANDED or bool(vs is not None and vs.landed and not vs.armed and p[2] < ground_z + 0.3 + 0.11 and p[2] > ground_z - 0.1)
        in_shaft = math.hypot(p[0] - axis[0], p[1] - axis[1]) < top_r + 0.3
        hovering_open = (not landed) and p[2] > 0.3 and not in_shaft
        goal_err = math.nan
        if self.target_reply is not None and self.target_reply.goal_m is not None:
            g = np.asarray(self.target_reply.goal_m, dtype=float)
            goal_err = float(np.hypot(*(g[:2] - axis)))
        success = reached_bottom and final == S.LANDED and not collisions
        if success:
            reason = "ok"
        elif collisions:
            reason = f"{len(collisions)} contact(s): " + ", ".join(sorted({c.surface for c in collisions}))
        elif not reached_bottom:
            reason = f"did not reach the floor; ended in {final.value}: {mission.reason}"
        else:
            reason = f"did not land; ended in {final.value}: {mission.reason}"
        dev_a = np.asarray(dev)
        return MissionResult(
            seed=self.seed,
            success=success,
            reason=reason,
            final_state=final.value,
            reached_bottom=reached_bottom,
            landed=landed,
            hovering_in_open=hovering_open,
            collisions=len(collisions),
            collision_surfaces=tuple(c.surface for c in collisions),
            goal_error_m=goal_err,
            lateral_rms_m=float(np.sqrt(np.mean(dev_a**2))) if len(dev_a) else math.nan,
            lateral_max_m=float(dev_a.max()) if len(dev_a) else math.nan,
            min_clearance_m=float(min(clear)) if clear else math.inf,
            time_s=self.now_s,
            wall_s=time.perf_counter() - wall0,
            shaft_depth_m=float(self.scene.depth_m),
            radius_m=float(self.scene.min_radius_m),
            varying=len({r for _, r in self.scene.radius_nodes}) > 1,
            ladder=self.scene.ladder_bearing_rad is not None,
            drift=s.drift,
            start_to_shaft_m=(float(axis[0] - self._start_xy[0]), float(axis[1] - self._start_xy[1])),
            states=tuple(states),
            fault=getattr(fault, "name", "") if fault is not None else "",
            trajectory=np.asarray(traj) if traj else np.zeros((0, 7)),
            scene=self.scene,
            autopilot=self.autopilot_name,
            start_xy_m=(float(self._start_xy[0]), float(self._start_xy[1])),
            world_offset_z_m=self._world_offset_z,
            street_crossings=len(self.street_crossings),
        )

    def _drive_fault(self, fault: Any, entered: dict, started: float | None, stopped: float | None) -> tuple[float | None, float | None]:
        if started is None:
            trig = getattr(fault, "trigger_state", None)
            t_trig = float(getattr(fault, "trigger_time_s", 0.0) or 0.0)
            base = 0.0 if trig is None else entered.get(trig)
            if base is not None and self.now_s >= base + t_trig:
                log.info("fault %s starts at %.1f s in %s", fault.name, self.now_s, self.state.value)
                try:
                    fault.start(self)
                except Exception:
                    log.exception("starting fault %s failed", fault.name)
                return self.now_s, None
            return None, None
        if stopped is None and self.now_s - started >= float(getattr(fault, "duration_s", math.inf)):
            try:
                fault.stop(self)
            except Exception:
                log.exception("stopping fault %s failed", fault.name)
            return started, self.now_s
        return started, stopped


def load_faults() -> dict | None:
    """``evaluation.faults.FAULTS`` (name → factory), or None when that module is not there."""
    try:
        from evaluation.faults import FAULTS
    except ImportError as exc:
        log.warning("evaluation.faults is not available (%s): no faults", exc)
        return None
    return dict(FAULTS)


def run_mission(seed: int, settings: EvalSettings = EvalSettings(), fault_name: str = "") -> MissionResult:
    """One mission (with the named fault of ``evaluation.faults.FAULTS`` when given)."""
    fault = None
    if fault_name:
        faults = load_faults()
        if faults is None or fault_name not in faults:
            raise ValueError(f"fault_name {fault_name!r} is not in evaluation.faults.FAULTS")
        factory = faults[fault_name]
        try:
            fault = factory()
        except TypeError:  # a factory that wants the mission's generator
            fault = factory(np.random.default_rng(seed + 7919))
    return MissionHarness(seed, settings, fault=fault).run()


# ---------------------------------------------------------------------------------------------
# Against an external autopilot (PX4 SITL): real time, one mission after the other
# ---------------------------------------------------------------------------------------------


class ExternalAutopilotError(RuntimeError):
    """The external autopilot cannot fly the evaluation: no heartbeat, arming refused (with PX4's
    reason), not landed and disarmed between missions. The evaluation stops with this message."""


@dataclass(frozen=True)
class ExternalSettings:
    """How the evaluation reaches an external PX4 (SITL with SIH).

    ``autopilot_url``: the onboard bridge's pymavlink URL (PX4 SITL's offboard API link sends to UDP
    14540). ``state_url``: the simulator's own MAVLink stream from PX4, from which it renders the
    cameras at PX4's pose and checks contacts (PX4 SITL's GCS link sends to UDP 14550); two different
    ports, since one UDP port serves one listener. ``world_offset_z_m``: the virtual street's height above
    PX4's flat ground (None: per mission, the shaft's depth + ``floor_clearance_m``, so PX4's ground
    stays below the shaft's floor). ``connect_timeout_s``: for the first heartbeat and pose;
    ``settle_timeout_s``: for landed and disarmed before a mission; ``land_timeout_s``: for landing
    when a mission is cut off or interrupted.
    """

    autopilot_url: str = "udpin:0.0.0.0:14540"
    state_url: str = "udpin:0.0.0.0:14550"
    world_offset_z_m: float | None = None
    floor_clearance_m: float = 1.0
    connect_timeout_s: float = 15.0
    settle_timeout_s: float = 30.0
    land_timeout_s: float = 120.0

    def __post_init__(self) -> None:
        from sewerdrone.settings import check_range

        for name in ("autopilot_url", "state_url"):
            v = getattr(self, name)
            if not isinstance(v, str) or ":" not in v:
                raise ValueError(f"{name} must be a pymavlink URL such as 'udpin:0.0.0.0:14540', got {v!r}")
        if self.autopilot_url == self.state_url:
            raise ValueError(
                f"autopilot_url and state_url are both {self.autopilot_url!r}: the bridge and the simulator each need "
                "their own MAVLink stream from PX4 (e.g. udpin:0.0.0.0:14540 and udpin:0.0.0.0:14550)"
            )
        if self.world_offset_z_m is not None:
            check_range("world_offset_z_m", self.world_offset_z_m, 0.5, 100.0)
        check_range("floor_clearance_m", self.floor_clearance_m, 0.3, 20.0)
        check_range("connect_timeout_s", self.connect_timeout_s, 0.1, 600.0)
        check_range("settle_timeout_s", self.settle_timeout_s, 0.1, 600.0)
        check_range("land_timeout_s", self.land_timeout_s, 1.0, 3600.0)


def _yaw_of(q_wxyz: np.ndarray) -> float:
    w, x, y, z = (float(c) for c in q_wxyz)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def placed_world(world: Any, origin_xy: tuple[float, float], yaw_rad: float) -> Any:
    """``world`` (built relative to the take-off spot, +x ahead) rotated by ``yaw_rad`` and moved to
    ``origin_xy``: against a real autopilot the vehicle starts wherever the previous mission landed."""
    c, s_ = math.cos(yaw_rad), math.sin(yaw_rad)

    def move(xy: tuple[float, float]) -> tuple[float, float]:
        return (origin_xy[0] + c * xy[0] - s_ * xy[1], origin_xy[1] + s_ * xy[0] + c * xy[1])

    shafts = []
    for sh in world.shafts:
        ladder = sh.ladder
        if ladder is not None:
            ladder = dataclasses.replace(ladder, bearing_rad=math.remainder(ladder.bearing_rad + yaw_rad, 2 * math.pi))
        shafts.append(dataclasses.replace(sh, center_xy_m=move(sh.center_xy_m), ladder=ladder))
    distractors = [dataclasses.replace(d, center_xy_m=move(d.center_xy_m)) for d in world.distractors]
    return dataclasses.replace(world, shafts=tuple(shafts), distractors=tuple(distractors))


class ExternalMissionHarness(MissionHarness):
    """One mission against an external autopilot, in real time (wall clock).

    The simulator (:class:`sim.runner.SimRunner` with ``external``) runs only the world and the cameras,
    rendered at PX4's pose from ``pose`` (shared by all missions of an evaluation, so ``map`` stays
    PX4's local frame), and records contacts; the onboard process (threaded, as on the drone) flies PX4
    through ``ext.autopilot_url``. The scene is placed relative to where the vehicle stands now (it
    starts where the previous mission landed), turned to its heading. The loop steps the simulator at
    its physics rate against the wall clock and ticks the mission at 20 Hz; the operator is scripted as
    in the lockstep harness.
    """

    def __init__(self, seed: int, settings: EvalSettings, ext: ExternalSettings, pose: Any, *, status: Any = None) -> None:
        from onboard.mavlink_bridge import BridgeSettings
        from onboard.mission import MissionSettings
        from onboard.process import OnboardProcess, OnboardSettings
        from sewerdrone.link import InMemoryLink
        from sewerdrone.settings import LinkSettings
        from sim.runner import SimRunner, SimSettings

        self.seed = int(seed)
        self.settings = settings
        self.ext = ext
        self.pose = pose
        self.fault = None
        self._status = status
        self.rng = np.random.default_rng(self.seed)
        local = mission_scene(self.rng, self.seed, settings)
        offset = ext.world_offset_z_m if ext.world_offset_z_m is not None else local.depth_m + ext.floor_clearance_m
        if offset < local.depth_m + 0.3:
            raise ValueError(
                f"world_offset_z_m {offset:.2f} m leaves PX4's ground above the floor of a {local.depth_m:.2f} m shaft "
                f"(needs ≥ depth + 0.3 m); raise --world-offset-z or lower --depth-range"
            )
        self._world_offset_z = float(offset)
        self._ground_z = -float(offset)
        pose.set_world_offset(offset)
        p0, q0, _ = pose.position_m.copy(), np.asarray(pose.orientation_wxyz, dtype=float), None
        yaw0 = _yaw_of(q0)
        self._start_xy = (float(p0[0]), float(p0[1]))
        self.start_yaw_rad = yaw0
        c, s_ = math.cos(yaw0), math.sin(yaw0)
        ax, ay = local.axis_xy_m
        axis = (p0[0] + c * ax - s_ * ay, p0[1] + s_ * ax + c * ay)
        ladder = None if local.ladder_bearing_rad is None else math.remainder(local.ladder_bearing_rad + yaw0, 2 * math.pi)
        self.scene = dataclasses.replace(local, axis_xy_m=(float(axis[0]), float(axis[1])), ladder_bearing_rad=ladder)
        self.world = placed_world(scene_world(local, self.seed), self._start_xy, yaw0)
        self.autopilot_name = f"{pose.describe()} (bridge: {ext.autopilot_url})"
        self.street_crossings = []
        self._excluded = 0
        self._excluded_idx: set[int] = set()
        self.link = InMemoryLink()
        self.gs_link = self.link.peer()
        self.sim_link = self.link.peer()
        sim_settings = SimSettings(
            external_autopilot=ext.state_url,
            world_offset_z_m=float(offset),
            tracking_rate_hz=settings.tracking_rate_hz,
            tof_rate_hz=settings.tof_rate_hz,
            seed=self.seed % (2**31),
            tof_dropout_prob=settings.dropout_prob,
        )
        self.runner = SimRunner(self.world, self.sim_link, self.DRONE_ID, settings=sim_settings, external=pose)
        self.runner.set_realtime(True)
        climb = MissionSettings().climb_speed_m_s
        mission = MissionSettings(
            auto_descend=True, bottom_dwell_s=settings.bottom_dwell_s, align_dwell_s=settings.align_dwell_s,
            street_z_m=0.0,
            # from PX4's ground below the virtual street up to 2 m above it
            takeoff_timeout_s=max(30.0, min(600.0, 1.5 * (offset + MissionSettings().takeoff_altitude_m) / climb + 10.0)),
        )
        onboard_settings = OnboardSettings(
            mavlink_url=ext.autopilot_url, algorithm=settings.algorithm, auto=False, detection=True, descent=True,
            mission=mission, bridge=dataclasses.replace(BridgeSettings(), map_z_offset_m=float(offset)),
        )
        self.onboard = OnboardProcess(LinkSettings(drone_id=self.DRONE_ID), onboard_settings, link=self.link)
        self.gs_token = None
        self.declare_gs_token()
        self.target_reply = None
        self._requested_at = -math.inf
        self._takeoff_at = -math.inf
        self.takeoff_attempts = 0
        self._flown = False
        self._t0 = time.monotonic()

    # the clocks: the wall clock (PX4 runs on its own)
    def clock_s(self) -> float:
        return time.monotonic()

    @property
    def now_s(self) -> float:
        return time.monotonic() - self._t0

    def _collisions(self) -> list:
        return [c for i, c in enumerate(self.runner.collisions) if i not in self._excluded_idx]

    def _sort_contacts(self, st: Any) -> None:
        """Ground contacts that start while PX4 lands (LAND, LANDED) are its way through the virtual
        street down to its own ground, not collisions: kept apart as ``street_crossings``."""
        from sewerdrone.messages import MissionStateName as S

        cols = self.runner.collisions
        while self._excluded < len(cols):
            c = cols[self._excluded]
            if st in (S.LAND, S.LANDED) and c.surface.split(":", 1)[0] == "ground":
                self.street_crossings.append(c)
                self._excluded_idx.add(self._excluded)
            self._excluded += 1

    def _say(self, text: str) -> None:
        if self._status is not None:
            self._status(text)

    def _wait_connected(self) -> None:
        """The bridge's autopilot heartbeat within ``connect_timeout_s`` (polling the simulator meanwhile)."""
        deadline = time.monotonic() + self.ext.connect_timeout_s
        bridge = self.onboard.bridge
        while not bridge.connected:
            if self.onboard.error:
                raise ExternalAutopilotError(f"the autopilot on {self.ext.autopilot_url}: {self.onboard.error}")
            if time.monotonic() > deadline:
                raise ExternalAutopilotError(
                    f"no autopilot heartbeat on {self.ext.autopilot_url} within {self.ext.connect_timeout_s:.0f} s "
                    "(PX4 SITL's offboard link sends to UDP 14540 on localhost)"
                )
            self.runner.step()
            time.sleep(0.01)

    def run(self) -> MissionResult:
        from evaluation.descent_montecarlo import _clearance
        from evaluation.raycast import ladder_safe_zone_center
        from sewerdrone.messages import MissionStateName as S

        wall0 = time.perf_counter()
        s = self.settings
        runner, onboard = self.runner, self.onboard
        detect_states = {S.IDLE, S.ARMING, S.TAKEOFF, S.SEARCH, S.AWAIT_TARGET, S.APPROACH, S.ALIGN}
        tof_states = {S.ALIGN, S.DESCEND, S.AT_BOTTOM, S.ASCEND, S.ABORT}
        axis = np.asarray(self.scene.axis_xy_m, dtype=float)
        safe_xy = ladder_safe_zone_center(self.scene)
        top_r = float(self.scene.top_radius_m)
        dev: list[float] = []
        clear: list[float] = []
        traj: list[tuple[float, ...]] = []
        states: list[str] = []
        self._states = states  # _step_for adds the states of bringing the vehicle down
        reached_bottom = False
        descent_started = False
        dt = 1.0 / runner.settings.physics_hz
        steps_per_tick = max(1, round(runner.settings.physics_hz / onboard.settings.tick_rate_hz))
        mission = None
        interrupted: BaseException | None = None
        try:
            onboard.start()
            mission = onboard.mission
            self._wait_connected()
            self._t0 = time.monotonic()
            next_t = time.monotonic()
            step = 0
            last_say = -math.inf
            while self.now_s < s.max_time_s:
                runner.step()
                step += 1
                st = mission.state
                detect = st in detect_states or (st == S.HOLD and not descent_started)
                if detect != (runner.settings.tracking_rate_hz > 0):
                    runner.set_tracking_rate(s.tracking_rate_hz if detect else 0.0)
                runner.set_tof_enabled(st in tof_states or (st in (S.HOLD, S.FAILSAFE) and descent_started))
                if step % steps_per_tick == 0:
                    onboard.step(time.monotonic())
                    st = mission.state
                    self._sort_contacts(st)
                    if not states or states[-1] != st.value:
                        states.append(st.value)
                    if st == S.DESCEND:
                        descent_started = True
                    if st == S.AT_BOTTOM:
                        reached_bottom = True
                    self._operator()
                    self._check_arming(st)
                    if not onboard.bridge.connected and self.now_s > 5.0:
                        raise ExternalAutopilotError(
                            f"lost the autopilot's heartbeat on {self.ext.autopilot_url} in {st.value}"
                        )
                    p, _, _ = runner.true_pose()
                    est = onboard.bridge.state().position_m
                    if math.hypot(p[0] - axis[0], p[1] - axis[1]) < top_r + 0.6:
                        traj.append((self.now_s, float(p[0]), float(p[1]), float(p[2]), *map(float, est)))
                    if self.now_s - last_say >= 1.0:
                        last_say = self.now_s
                        self._say(f"{st.value} {self.now_s:.0f} s, z {p[2]:+.1f} m ({self.pose.source or 'no pose'})")
                    if st == S.LANDED:
                        break
                p, _, _ = runner.true_pose()
                if p[2] < 0.0 and math.hypot(p[0] - axis[0], p[1] - axis[1]) < top_r + 0.2:
                    dev.append(math.hypot(p[0] - safe_xy[0], p[1] - safe_xy[1]))
                    clear.append(_clearance(self.scene, p))
                next_t += dt
                delay = next_t - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                elif delay < -0.5:
                    next_t = time.monotonic()  # fell behind: do not burst to catch up
        except KeyboardInterrupt as exc:
            interrupted = exc
            self._say("interrupted: bringing the vehicle down")
        finally:
            try:
                if mission is not None:
                    self._bring_down(interrupted is not None)
            except KeyboardInterrupt as exc:  # a second Ctrl-C: land where it is, now
                interrupted = exc
                self._land_now()
            finally:
                final = mission.state if mission is not None else S.IDLE
                p, _, _ = runner.true_pose()
                vs = onboard.bridge.state() if onboard.bridge is not None else None
                onboard.close()
                runner.close()
                try:
                    self.gs_token.close()
                except Exception:
                    pass
        result = self._make_result(
            final=final, p=p, vs=vs, reached_bottom=reached_bottom, dev=dev, clear=clear, traj=traj, states=states,
            wall0=wall0, fault=None, axis=axis, top_r=top_r,
        )
        if interrupted is not None:  # the report keeps the interrupted mission (how it ended)
            self.result = dataclasses.replace(result, success=False, reason=f"interrupted (Ctrl-C); ended {final.value}, landed {result.landed}")
            raise interrupted
        self.result = result
        return result

    def _check_arming(self, st: Any) -> None:
        """Arming refused (back in IDLE with the reason, PX4's STATUSTEXT included), or the take-off
        refused by the mission (e.g. the battery below ``min_takeoff_battery_pct``): stop the evaluation.
        In real time the mission already retried PX4's temporary refusals for ``arm_retry_s``."""
        from sewerdrone.messages import MissionStateName as S

        reason = self.onboard.mission.reason or ""
        if st == S.IDLE and self.takeoff_attempts >= 1 and reason.startswith("arming failed"):
            raise ExternalAutopilotError(f"the autopilot on {self.ext.autopilot_url} refused to arm: {reason}")
        ack = self.last_takeoff_ack
        if st == S.IDLE and ack is not None and not getattr(ack, "accepted", True):
            raise ExternalAutopilotError(f"the mission refused the take-off: {getattr(ack, 'reason', ack)}")

    def _step_for(self, seconds: float, until: Any) -> bool:
        """Keep the simulator, the mission and the contact sorting going in real time for up to
        ``seconds`` or until ``until()``; True when it came."""
        deadline = time.monotonic() + seconds
        step = 0
        while time.monotonic() < deadline:
            self.runner.step()
            step += 1
            if step % 5 == 0:
                self.onboard.step(time.monotonic())
                st = self.onboard.mission.state
                self._sort_contacts(st)
                if self._states and self._states[-1] != st.value:
                    self._states.append(st.value)
                if until():
                    return True
                if step % 100 == 0:
                    self._say(f"bringing down: {st.value}, z {self.runner.true_pose()[0][2]:+.1f} m")
            time.sleep(0.01)
        return bool(until())

    def _bring_down(self, interrupted: bool) -> None:
        """After the loop: a mission that did not end LANDED is brought down (ABORT inside the shaft:
        climb out along the flown path, return and land; else LAND), waiting up to ``land_timeout_s``
        for landed and disarmed (PX4 disarms itself 2 s after landing)."""
        from sewerdrone.messages import Command, CommandName, Keys, MissionStateName as S, key
        from onboard.mission import AIRBORNE

        mission = self.onboard.mission
        bridge = self.onboard.bridge
        if mission.state == S.LANDED or bridge is None or not bridge.connected:
            return
        if mission.state not in AIRBORNE and not bridge.armed:
            return
        p, _, _ = self.runner.true_pose()
        in_shaft = p[2] < 0.0 and math.hypot(p[0] - self.scene.axis_xy_m[0], p[1] - self.scene.axis_xy_m[1]) < self.scene.top_radius_m + 0.3
        name = CommandName.ABORT if in_shaft else CommandName.LAND
        if mission.state in (S.LAND, S.ABORT, S.ASCEND, S.RETURN):
            name = None  # already on its way down
        if name is not None:
            why = "interrupted" if interrupted else f"cut off after {self.settings.max_time_s:.0f} s"
            self._say(f"{why}: {name.value}")
            try:
                self.gs_link.request(key(self.DRONE_ID, Keys.COMMAND), Command(f"eval-stop-{self.seed}", "evaluate", name), timeout_s=2.0)
            except Exception as exc:
                log.warning("%s request failed: %s", name.value, exc)
        if not self._step_for(self.ext.land_timeout_s, lambda: mission.state == S.LANDED or (not bridge.armed and bridge.state().landed)):
            log.error("the vehicle did not land within %.0f s", self.ext.land_timeout_s)

    def _land_now(self) -> None:
        """Second interrupt: PX4's own landing where the vehicle is (MAV_CMD_NAV_LAND)."""
        try:
            self.onboard.bridge.land()
        except Exception as exc:
            log.error("land command failed: %s", exc)


def _settle(pose: Any, ext: ExternalSettings, *, first: bool) -> None:
    """Wait for the state link's heartbeat and pose (``connect_timeout_s``, first mission) and for the
    vehicle landed and disarmed (``settle_timeout_s``); ExternalAutopilotError when they do not come."""
    pose.reset_clock()
    t0 = time.monotonic()
    deadline = t0 + (ext.connect_timeout_s if first else ext.settle_timeout_s)
    while True:
        now = time.monotonic()
        pose.poll(now - t0)
        if pose.connected and pose.has_pose and pose.heartbeat_age_s() < 3.0 and not pose.armed and pose.landed_state in (0, 1):
            return
        if now > deadline:
            if not pose.connected or pose.heartbeat_age_s() >= 3.0:
                raise ExternalAutopilotError(
                    f"no autopilot heartbeat on {ext.state_url} within {deadline - t0:.0f} s "
                    "(PX4 SITL's GCS link sends to UDP 14550 on localhost)"
                )
            if not pose.has_pose:
                raise ExternalAutopilotError(
                    f"no pose from the autopilot on {ext.state_url} (neither HIL_STATE_QUATERNION nor LOCAL_POSITION_NED) "
                    f"within {deadline - t0:.0f} s"
                )
            raise ExternalAutopilotError(
                f"the vehicle is not landed and disarmed (armed {pose.armed}, landed state {pose.landed_state}) "
                f"within {deadline - t0:.0f} s: land and disarm it before the next mission"
            )
        time.sleep(0.01)


def evaluate_external(
    n: int, seed: int = 0, settings: EvalSettings = EvalSettings(), ext: ExternalSettings = ExternalSettings(), *,
    progress: Any = None, status: Any = None, results: list | None = None,
) -> list[MissionResult]:
    """``n`` missions (seeds as :func:`evaluate`) against the external autopilot of ``ext``, one after
    the other in real time, each starting where the previous one landed. ``results`` (optional) is
    filled as missions finish, so an interrupted run keeps what it has; ``status(text)`` gets a line
    about the running mission every second."""
    from sim.runner import ExternalPose

    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if settings.faults:
        raise ValueError("faults are injected into the sim vehicle; against an external autopilot there is none")
    seeds = [int(s) for s in np.random.SeedSequence(seed).generate_state(n, dtype=np.uint32)]
    results = [] if results is None else results
    try:
        pose = ExternalPose(ext.state_url)
    except Exception as exc:
        raise ExternalAutopilotError(f"cannot listen on {ext.state_url}: {exc}") from exc
    try:
        for i, sd in enumerate(seeds):
            if status:
                status(f"mission {i + 1}/{n}: waiting for the vehicle landed and disarmed")
            _settle(pose, ext, first=(i == 0))
            say = (lambda text, i=i: status(f"mission {i + 1}/{n}: {text}")) if status else None
            harness = ExternalMissionHarness(sd, settings, ext, pose, status=say)
            try:
                results.append(harness.run())
            except KeyboardInterrupt:
                if getattr(harness, "result", None) is not None:
                    results.append(harness.result)
                raise
            if progress:
                progress(i + 1, n, results[-1])
    finally:
        pose.close()
    return results


def _run_job(job: tuple[int, EvalSettings, str]) -> MissionResult:
    logging.getLogger().setLevel(logging.ERROR)
    return run_mission(*job)


def _finite(values: list[float]) -> np.ndarray:
    a = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    return a


def summarize(results: list[MissionResult]) -> dict:
    """The totals over ``results`` (the JSON's top level)."""
    n = len(results)
    goal = _finite([r.goal_error_m for r in results])
    rms = _finite([r.lateral_rms_m for r in results])
    mx = _finite([r.lateral_max_m for r in results])
    clear = _finite([r.min_clearance_m for r in results])
    # overall in-shaft RMS: the RMS of the per-mission RMS (missions weigh equally)
    out = {
        "missions": n,
        "success_rate": (sum(r.success for r in results) / n) if n else 0.0,
        "successes": sum(r.success for r in results),
        "collisions": sum(r.collisions for r in results),
        "missions_with_contact": sum(r.collisions > 0 for r in results),
        "goal_error_p95_m": float(np.percentile(goal, 95)) if len(goal) else math.nan,
        "goal_error_median_m": float(np.median(goal)) if len(goal) else math.nan,
        "lateral_rms_m": float(np.sqrt(np.mean(rms**2))) if len(rms) else math.nan,
        "lateral_max_m": float(mx.max()) if len(mx) else math.nan,
        "min_clearance_m": float(clear.min()) if len(clear) else math.nan,
        "mission_time_mean_s": float(np.mean([r.time_s for r in results])) if n else math.nan,
        "wall_s_per_mission": float(np.mean([r.wall_s for r in results])) if n else math.nan,
        "drift": bool(results[0].drift) if n else False,
    }
    faulted = [r for r in results if r.fault]
    if faulted:
        per: dict[str, dict] = {}
        for r in faulted:
            d = per.setdefault(r.fault, {"missions": 0, "contacts": 0, "landed": 0, "hovering_in_open": 0, "unsafe": 0, "final_states": {}})
            d["missions"] += 1
            d["contacts"] += r.collisions
            d["landed"] += int(r.landed)
            d["hovering_in_open"] += int(r.hovering_in_open)
            d["unsafe"] += int(_unsafe(r))
            d["final_states"][r.final_state] = d["final_states"].get(r.final_state, 0) + 1
        out["faults"] = per
    out["unsafe_outcomes"] = sum(_unsafe(r) for r in results)
    flown = [r for r in results if r.autopilot]
    if flown:  # which missions ran against which external autopilot
        per_ap: dict[str, list[int]] = {}
        for r in flown:
            per_ap.setdefault(r.autopilot, []).append(r.seed)
        out["autopilots"] = per_ap
        out["street_crossings"] = sum(r.street_crossings for r in flown)
    return out


def _unsafe(r: MissionResult) -> bool:
    return r.collisions > 0 or not (r.landed or r.hovering_in_open)


def _as_run_result(r: MissionResult) -> Any:
    """The descent Monte Carlo's RunResult for :mod:`evaluation.plots`."""
    from evaluation.descent_montecarlo import RunResult

    return RunResult(
        seed=r.seed, success=r.success, reason=r.reason, reached_bottom=r.reached_bottom, climbed_out=r.landed,
        contacts=r.collisions, lateral_max_m=r.lateral_max_m, lateral_rms_m=r.lateral_rms_m,
        min_clearance_m=r.min_clearance_m, time_s=r.time_s, shaft_depth_m=r.shaft_depth_m, radius_m=r.radius_m,
        varying=r.varying, ladder=r.ladder, drift=r.drift, renderer="sim/mission", trajectory=r.trajectory, scene=r.scene,
    )


def write_figures(results: list[MissionResult], out_dir: str | Path, *, plot_runs: int = 3) -> list[str]:
    """The thesis's figures (3D path with shaft and safe zone, x and y against depth, summary) as PNG."""
    from evaluation import plots

    runs = [_as_run_result(r) for r in results if r.trajectory is not None and len(r.trajectory)]
    if not runs:
        return []
    return plots.write_figures(runs, Path(out_dir), plot_runs=plot_runs)


def evaluate(n: int, seed: int = 0, settings: EvalSettings = EvalSettings(), *, jobs: int = 1, progress: Any = None) -> list[MissionResult]:
    """``n`` missions with seeds derived from ``seed`` (in ``jobs`` processes); with
    ``settings.faults`` each gets one fault of ``evaluation.faults.FAULTS`` drawn by its seed."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    seeds = [int(s) for s in np.random.SeedSequence(seed).generate_state(n, dtype=np.uint32)]
    names = [""] * n
    if settings.faults:
        faults = load_faults()
        if faults:
            keys = sorted(faults)
            names = [keys[int(np.random.default_rng(s).integers(len(keys)))] for s in seeds]
    job_list = [(s, settings, f) for s, f in zip(seeds, names)]
    results: list[MissionResult] = []
    if jobs <= 1:
        for i, job in enumerate(job_list):
            results.append(run_mission(*job))
            if progress:
                progress(i + 1, n, results[-1])
        return results
    from concurrent.futures import ProcessPoolExecutor
    import multiprocessing as mp

    with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as ex:
        for i, r in enumerate(ex.map(_run_job, job_list)):
            results.append(r)
            if progress:
                progress(i + 1, n, r)
    return results


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--missions", type=int, default=10, help="number of missions (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--drift", action="store_true", help="visual-odometry drift model on")
    parser.add_argument("--faults", action="store_true", help="inject one random fault of evaluation.faults.FAULTS per mission")
    parser.add_argument("--jobs", type=int, default=1, help="missions in parallel processes (default 1)")
    parser.add_argument("--wind", type=float, default=0.15, help="gusts in the shaft, σ m/s² (default 0.15)")
    parser.add_argument("--dropout", type=float, default=0.05, help="ToF frame dropout probability (default 0.05)")
    parser.add_argument("--max-time", type=float, default=300.0, help="simulated seconds per mission at most (default 300)")
    parser.add_argument("--algorithm", choices=("aamed", "contour"), default="aamed", help="manhole detector (default aamed)")
    parser.add_argument("--out", default="evaluation", help="directory for the PNG figures (default ./evaluation)")
    parser.add_argument("--plots", type=int, default=3, help="missions to draw path figures for (default 3)")
    parser.add_argument("--depth-range", type=float, nargs=2, default=(4.5, 8.0), metavar=("MIN", "MAX"),
                        help="shaft depths in metres (default 4.5 8)")
    parser.add_argument("--start-x-range", type=float, nargs=2, default=(1.0, 6.0), metavar=("MIN", "MAX"),
                        help="the shaft's axis this far ahead of the take-off spot, m (default 1 6)")
    parser.add_argument("--start-y-range", type=float, nargs=2, default=(-3.0, 3.0), metavar=("MIN", "MAX"),
                        help="and this far sideways, m (default -3 3)")
    ext = parser.add_argument_group("against an external autopilot (PX4 SITL; real time, one mission after the other)")
    ext.add_argument("--autopilot", default="", metavar="URL",
                     help="fly against an external PX4: the onboard bridge's pymavlink URL, e.g. udpin:0.0.0.0:14540 "
                          "(PX4 SITL's offboard API link)")
    ext.add_argument("--autopilot-state", default="udpin:0.0.0.0:14550", metavar="URL",
                     help="the simulator's own MAVLink stream from that PX4, for its pose and contacts "
                          "(default %(default)s: PX4 SITL's GCS link)")
    ext.add_argument("--world-offset-z", type=float, default=None, metavar="M",
                     help="the virtual street M metres above PX4's flat ground (default: per mission the shaft's depth + 1 m)")
    ext.add_argument("--connect-timeout", type=float, default=15.0, metavar="S",
                     help="seconds to wait for the autopilot's heartbeat (default 15)")
    if not any(a.dest == "json" for a in parser._actions):
        parser.add_argument("--json", action="store_true", help="print one JSON object with the figures")


def run(args: argparse.Namespace) -> int:
    if args.missions < 1:
        print("--missions must be at least 1", file=sys.stderr)
        return 2
    if args.jobs < 1:
        print("--jobs must be at least 1", file=sys.stderr)
        return 2
    external = bool(getattr(args, "autopilot", ""))
    ext = None
    if external:
        if args.jobs != 1:
            print(f"--autopilot: missions against an external autopilot fly one after the other in real time; "
                  f"--jobs must be 1, got {args.jobs}", file=sys.stderr)
            return 2
        if args.faults:
            print("--autopilot: --faults are injected into the sim vehicle; against an external autopilot there is none", file=sys.stderr)
            return 2
        if args.drift:
            print("--autopilot: --drift is the sim vehicle's model; the external autopilot has its own estimator", file=sys.stderr)
            return 2
        try:
            ext = ExternalSettings(autopilot_url=args.autopilot, state_url=args.autopilot_state,
                                   world_offset_z_m=args.world_offset_z, connect_timeout_s=args.connect_timeout)
        except Exception as exc:
            print(f"--autopilot: {exc}", file=sys.stderr)
            return 2
    try:
        settings = EvalSettings(drift=args.drift, faults=args.faults, wind_sigma_shaft_m_s2=args.wind,
                                dropout_prob=args.dropout, max_time_s=args.max_time, algorithm=args.algorithm,
                                depth_range_m=tuple(getattr(args, "depth_range", (4.5, 8.0))),
                                start_x_range_m=tuple(getattr(args, "start_x_range", (1.0, 6.0))),
                                start_y_range_m=tuple(getattr(args, "start_y_range", (-3.0, 3.0))))
    except Exception as exc:
        print(f"bad setting: {exc}", file=sys.stderr)
        return 2
    if ext is not None and ext.world_offset_z_m is not None and ext.world_offset_z_m < settings.depth_range_m[1] + 0.3:
        print(f"--world-offset-z {ext.world_offset_z_m:g} m: PX4's ground must lie below the deepest floor "
              f"({settings.depth_range_m[1]:g} m + 0.3 m); raise it or lower --depth-range", file=sys.stderr)
        return 2
    if args.faults and load_faults() is None:
        print("--faults: evaluation.faults is not available; running without faults", file=sys.stderr)
    logging.getLogger("onboard").setLevel(logging.ERROR)
    logging.getLogger("sim").setLevel(logging.ERROR)
    t0 = time.monotonic()
    fails = [0]

    def progress(i: int, n: int, r: MissionResult) -> None:
        fails[0] += 0 if r.success else 1
        bar = "#" * int(30 * i / n)
        print(f"\r[{bar:<30}] {i}/{n} {fails[0]} failed, {time.monotonic() - t0:.0f} s", end="", file=sys.stderr, flush=True)

    exit_code = None
    if ext is not None:
        results: list[MissionResult] = []

        def status(text: str) -> None:
            print(f"\r{text[:100]:<100}", end="", file=sys.stderr, flush=True)

        try:
            evaluate_external(args.missions, args.seed, settings, ext, progress=progress, status=status, results=results)
        except ExternalAutopilotError as exc:
            print(f"\n--autopilot: {exc}", file=sys.stderr)
            exit_code = 1
        except KeyboardInterrupt:
            print(f"\ninterrupted after {len(results)} mission(s)", file=sys.stderr)
            exit_code = 130
        if not results:
            return exit_code if exit_code is not None else 1
    else:
        results = evaluate(args.missions, args.seed, settings, jobs=args.jobs, progress=progress)
    print("", file=sys.stderr)
    summary = summarize(results)
    summary["wall_s_total"] = time.monotonic() - t0
    try:
        summary["figures"] = write_figures(results, args.out, plot_runs=args.plots)
    except Exception as exc:  # plots must not lose the numbers
        log.exception("writing the figures failed")
        summary["figures"] = []
        summary["figures_error"] = str(exc)
    summary["runs"] = [r.to_dict() for r in results]
    if getattr(args, "json", False):
        print(json.dumps(summary, default=_json_default))
    else:
        for k, v in summary.items():
            if k != "runs":
                print(f"{k:22s} {v}")
        for r in results:
            if not r.success:
                print(f"mission {r.seed}{' [' + r.fault + ']' if r.fault else ''}: {r.reason}")
    if exit_code is not None:
        return exit_code
    return 0 if summary["success_rate"] == 1.0 else 1


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)
