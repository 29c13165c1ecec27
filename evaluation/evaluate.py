"""``sewerdrone evaluate``: full missions headless in the simulator, in the world the drone will meet.

Each mission (one seed): a random shaft (:func:`evaluation.descent_montecarlo.random_scene`: 600–800 mm,
constant or varying diameter, a ladder on most, 4.5–8 m deep, its axis x 1–6 m, y ±3 m from the
take-off spot) placed in a :class:`sim.world.World` with distractors; the simulator
(:class:`sim.runner.SimRunner`: quadrotor, PX4-like autopilot over real UDP MAVLink, tracking and ToF
cameras) and the real onboard process (:class:`onboard.process.OnboardProcess`: bridge, detection node,
descent node + controller, mission) on one :class:`sewerdrone.link.InMemoryLink` bus.

The world is a *profile* (``--profile``, :mod:`evaluation.profiles`): ``field`` (the default) turns on
visual-odometry drift, the prop wash of a confined shaft (:mod:`sim.propwash`), late node outputs (each
node's work takes simulated time equal to its measured CPU time), per-mission calibration error
(the onboard's camera infos differ from the rendering ones), motion blur and exposure steps, ToF
multipath and a wet floor, ladders 0.10–0.20 m wide reaching 0.05–0.15 m from the wall, distractors
1–3 m from the target; ``ideal`` is the gentle world of before.

The operator is a person (:class:`evaluation.operator.PersonOperator`): they press take-off, then,
knowing where the manhole of their work order is, click its centre in the frame the page shows (the
true centre projected, plus the hand's error, after a reaction time) with the page's pixel
:class:`~sewerdrone.messages.TargetRequest`; rejected, they click again on a later frame, up to five
times, then give up and land. Nothing chooses among tracks by truth.

One mission loop (:meth:`MissionHarness.run`) serves the lockstep runs and the runs against an external
autopilot (:class:`ExternalMissionHarness` changes its clock, pacing and node threading). Lockstep: every
physics step (100 Hz) ``runner.step()`` → the bridge's MAVLink pump on the simulated clock → the
detection and descent nodes' newest pending frame (through :class:`evaluation.profiles.NodeLatency`) →
every 5th step ``onboard.step(now)`` (``mission.tick``, 20 Hz). The tracking camera is rendered only in
IDLE..ALIGN (and HOLD before the descent), the ToF camera only from ALIGN on: the states whose logic
reads them. The mission's blocking vehicle jobs (arm, offboard, land) run on its worker thread and
wait on the simulated clock, so runs are reproducible up to when those jobs' acks land; with the field
profile's measured node latency, up to the CPU time each frame took.

Outcome (:mod:`evaluation.outcomes`): success = reached the floor, climbed out, landed within 0.5 m
of the take-off point, no contact, no operator give-up; else aborted safely, operator gave up,
contact, timeout or error. Metrics (one definition in :mod:`sewerdrone.metrics`): phase-1 goal error
(the accepted goal vs the true axis), in-shaft lateral deviation of the true body from the true axis
of the free space (:func:`evaluation.metrics.ladder_safe_zone_center`; RMS and max per mission),
minimum side clearance, mission time (simulated s), wall time and CPU time; what the loop measures and
the :class:`MissionResult` made of it are :mod:`evaluation.mission_result`'s. ``--seed S --missions 1
--record FILE`` reproduces one mission alone and writes its log (``replay``, ``report``). ``--jobs N``
runs the missions as Ray tasks (the ``ray`` extra; a process pool without it), ``--ray-address`` on a
cluster; results are ordered by seed, whatever the worker count. ``--shard K/N`` runs every N-th
mission; ``--merge`` sums per-mission tables (CSV) into one summary.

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
stands in for PX4 SITL in the tests. The field profile's drift and prop wash are the sim vehicle's
models (PX4 flies its own); its cameras, calibration error and scenes apply.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import logging
import math
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evaluation.mission_result import MissionRecord, MissionResult
from evaluation.operator import OperatorParams
from evaluation.outcomes import Outcome

log = logging.getLogger(__name__)

__all__ = [
    "EvalSettings", "MissionHarness", "MissionResult", "configure", "cpu_model", "evaluate", "merge_tables", "read_table",
    "run", "run_mission", "summarize", "write_table",
]

#: the simulated clock the onboard side sees starts here (a zero telemetry time means "never" there)
CLOCK_OFFSET_S = 1000.0


@dataclass(frozen=True)
class EvalSettings:
    """What every mission shares. ``max_time_s``: simulated seconds before a mission is cut off.
    ``profile``: ``field`` or ``ideal`` (:mod:`evaluation.profiles`); ``drift`` turns drift on in a
    profile that has it off."""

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
    profile: str = "field"
    operator: OperatorParams = OperatorParams()
    latency: str = "model"  # the nodes' work time: "model" (seeded draws, repeatable) or "measured"
    # VehicleParams fields over the simulator's defaults, e.g. an identification's fit of PX4 SITL
    # (evaluation.identify.vehicle_overrides; evaluate --vehicle-params identify.json)
    vehicle: tuple[tuple[str, float], ...] = ()
    # the profile's prop wash (sim.propwash); off only to compare with PX4 SITL, whose SIH has no shaft
    prop_wash: bool = True

    def __post_init__(self) -> None:
        from evaluation.profiles import profile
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
        profile(self.profile)  # ValueError naming the choices
        from evaluation.profiles import LATENCIES

        if self.latency not in LATENCIES:
            raise ValueError(f"latency must be one of {', '.join(LATENCIES)}, got {self.latency!r}")
        if not isinstance(self.operator, OperatorParams):
            raise ValueError(f"operator must be OperatorParams, got {type(self.operator).__name__}")
        from sim.vehicle import VehicleParams

        fields = VehicleParams.__dataclass_fields__
        for item in self.vehicle:
            if len(item) != 2 or item[0] not in fields:
                raise ValueError(f"vehicle must be (VehicleParams field, value) pairs, got {item!r}")
        dataclasses.replace(VehicleParams(), **dict(self.vehicle))  # ValueError naming a bad value

    @property
    def drift_on(self) -> bool:
        from evaluation.profiles import profile

        return bool(self.drift or profile(self.profile).drift)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


#: the distractors a field scene puts near its target: kind → diameters (m). Puddles are drawn as
#: dark patches (the world's ``shadow`` kind: a dark disc on the street).
NEAR_DISTRACTORS = (("closed_cover", (0.6, 0.8)), ("drain_grate", (0.25, 0.35)), ("planter", (1.0, 1.4)),
                    ("shadow", (0.5, 1.2)), ("shadow", (0.4, 0.9)))


def scene_world(scene: Any, seed: int, *, near_distractors: bool = False) -> Any:
    """A :class:`sim.world.World` with ``scene``'s shaft (a ShaftScene) and distractors kept clear of it;
    with ``near_distractors`` also 2–4 of :data:`NEAR_DISTRACTORS` with their centres 1–3 m from the target."""
    from sim.scenario import random_scenario
    from sim.world import Distractor, Ladder, Shaft, World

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
    distractors = [
        d for d in base.distractors
        if math.dist(d.center_xy_m, scene.axis_xy_m) > keep + d.diameter_m / 2 and math.hypot(*d.center_xy_m) > 0.8
    ]
    if near_distractors:
        rng = np.random.default_rng([int(seed) % (2**63), 31])
        ax, ay = (float(v) for v in scene.axis_xy_m)
        rim = shaft.max_radius_m + shaft.rim_width_m
        for i in rng.permutation(len(NEAR_DISTRACTORS))[: int(rng.integers(2, 5))]:
            kind, (lo, hi) = NEAR_DISTRACTORS[int(i)]
            dia = float(rng.uniform(lo, hi))
            for _ in range(50):
                r = float(rng.uniform(1.0, 3.0))
                a = float(rng.uniform(-math.pi, math.pi))
                x, y = ax + r * math.cos(a), ay + r * math.sin(a)
                clear_target = r > rim + dia / 2 + 0.15
                clear_start = math.hypot(x, y) > dia / 2 + 0.6
                clear_others = all(math.dist((x, y), o.center_xy_m) > (dia + o.diameter_m) / 2 + 0.1 for o in distractors)
                if clear_target and clear_start and clear_others:
                    distractors.append(Distractor(kind, (x, y), dia))
                    break
    return World(shafts=(shaft,), distractors=tuple(distractors), seed=int(seed) % (2**62), ground=base.ground)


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


def profile_scene(scene: Any, seed: int, prof: Any) -> Any:
    """``scene`` with the profile's ladder: width and reach from the wall drawn in its ranges (their
    own random stream, so the shaft is the same in every profile)."""
    if scene.ladder_bearing_rad is None:
        return scene
    rng = np.random.default_rng([int(seed) % (2**63), 23])
    w = float(rng.uniform(*prof.ladder_width_range_m))
    p = float(rng.uniform(*prof.ladder_protrusion_range_m))
    return dataclasses.replace(scene, ladder_width_m=w, ladder_protrusion_m=p)


class MissionHarness:
    """One mission's simulator and onboard process on one loop (see the module docstring)."""

    udp: Any = None  # the lockstep link's DatagramLedger (own autopilot only)

    DRONE_ID = "eval"
    # what the external-autopilot harness changes (see ExternalMissionHarness)
    autopilot_name = ""
    last_takeoff_ack: Any = None
    street_crossings: tuple = ()
    _ground_z = 0.0
    _start_xy = (0.0, 0.0)
    _world_offset_z = 0.0
    operator: Any = None
    recorder: Any = None
    _cams: Any = None

    def _collisions(self) -> list:
        return list(self.runner.collisions)

    def __init__(self, seed: int, settings: EvalSettings = EvalSettings(), *, fault: Any = None, record: str = "") -> None:
        from evaluation.profiles import draw_calibration, profile
        from onboard.mission import MissionSettings
        from onboard.process import OnboardProcess, OnboardSettings
        from sewerdrone.link import InMemoryLink
        from sewerdrone.settings import LinkSettings
        from sim.runner import SimRunner, SimSettings
        from sim.vehicle import VehicleParams

        self.seed = int(seed)
        self.settings = settings
        self.profile = profile(settings.profile)
        self.rng = np.random.default_rng(self.seed)
        self.scene = profile_scene(mission_scene(self.rng, self.seed, settings), self.seed, self.profile)
        self.world = scene_world(self.scene, self.seed, near_distractors=self.profile.near_distractors)
        self.fault = fault
        port = _free_udp_port()
        vp = dataclasses.replace(VehicleParams(), **{"wind_sigma_shaft_m_s2": settings.wind_sigma_shaft_m_s2, **dict(settings.vehicle)})
        if not settings.drift_on:
            vp = vp.without_drift()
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
        fx_rng = np.random.default_rng([self.seed, 13])
        self.calibration = draw_calibration(fx_rng, self.profile)
        self._make_cameras(sim_settings, fx_rng)
        self.runner = SimRunner(self.world, self.sim_link, self.DRONE_ID, settings=sim_settings,
                                cameras=self._cams.cameras if self._cams is not None else None)
        self.runner.set_realtime(False)
        if self.profile.prop_wash and settings.prop_wash and self.runner.vehicle is not None:
            from sim.propwash import PropWash

            self.propwash = PropWash(self.world, seed=(self.seed + 7) % (2**31))
            self.runner.vehicle.set_wind(self.propwash)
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
        self._setup_people(record)
        from evaluation.lockstep_udp import DatagramLedger

        self.udp = DatagramLedger()  # every datagram sent before a receive is read by it (repeatable seeds)

    def _await_bridge_socket(self, timeout_s: float = 10.0) -> None:
        """Lockstep: the simulation's first step waits (up to ``timeout_s`` of wall time) for the bridge's
        connect thread to open its MAVLink socket. The simulated autopilot sends its first HEARTBEAT at
        the first step; sent before the bridge listens, it was lost, the bridge connected a second of
        simulated time later, and a seed's mission then depended on how fast the thread started (the
        first mission in a process more often than the others)."""
        if self.udp is None:
            return
        t_end = time.monotonic() + timeout_s
        while not self.udp.attached:
            self._attach_udp()
            if self.udp.attached:
                return
            if time.monotonic() >= t_end:
                log.warning("the bridge opened no MAVLink socket within %.0f s: the simulation starts without it", timeout_s)
                return
            time.sleep(0.002)

    def _attach_udp(self) -> None:
        """Once the bridge has opened its MAVLink socket, put the ledger between both ends' sockets."""
        ap = getattr(self.runner, "autopilot", None)
        endpoint = getattr(ap, "_link", None)
        sim_conn = getattr(endpoint, "_conn", None)
        bridge = self.onboard.bridge
        bridge_conn = getattr(getattr(bridge, "_link", None), "conn", None) if bridge is not None else None
        if sim_conn is None or bridge_conn is None or not hasattr(sim_conn, "port") or not hasattr(bridge_conn, "port"):
            return
        self.udp.attach(sim_conn, bridge_conn, endpoint)

    def _make_cameras(self, sim_settings: Any, fx_rng: np.random.Generator) -> None:
        p = self.profile
        if p.calibration_error or p.tracking_effects or p.tof_effects:
            from evaluation.profiles import FieldCameras

            self._cams = FieldCameras(self.world, sim_settings, p, self.calibration, fx_rng, self._body_motion)

    def _body_motion(self) -> tuple[float, float, float]:
        """(t_s, angular rate rad/s, speed m/s) of the true body, for the motion blur."""
        veh = getattr(self.runner, "vehicle", None)
        _, _, v = self.runner.true_pose()
        w = float(np.linalg.norm(veh.true_state.angular_velocity_rad_s)) if veh is not None else 0.0
        return self.runner.sim_time_s, w, float(np.linalg.norm(v))

    def _setup_people(self, record: str) -> None:
        """The ground station's side: its liveliness token, the person at the page, the recorder."""
        from evaluation.operator import PersonOperator, PoseHistory

        self.gs_token = None
        self.declare_gs_token()
        self.target_reply: Any = None
        self.goal_frame_offset = np.zeros(2)          # see _estimate_offset
        self.descent_goal_frame_offset = np.zeros(2)
        self._takeoff_at = -math.inf
        self.takeoff_attempts = 0
        self._flown = False
        self._gave_up_sent = False
        self.poses = PoseHistory()
        true_info = self._cams.true_tracking_info if self._cams is not None else self.runner.cameras.tracking_info
        self.operator = PersonOperator(self.gs_link, self.DRONE_ID, tuple(self.scene.axis_xy_m), true_info, self.poses.at,
                                       np.random.default_rng([self.seed, 17]), self.settings.operator)
        self.recorder = None
        if record:
            from evaluation.metrics import ladder_safe_zone_center
            from groundstation.logs.recorder import MissionRecorder

            safe = ladder_safe_zone_center(self.scene)
            meta = {
                "drone_id": self.DRONE_ID, "source": "sewerdrone evaluate", "seed": str(self.seed),
                "profile": self.profile.name, "sim_axis_xy_m": json.dumps([float(v) for v in self.scene.axis_xy_m]),
                "sim_safe_axis_xy_m": json.dumps([float(v) for v in safe]),
                "sim_shaft_depth_m": f"{self.scene.depth_m:.3f}", "sim_top_radius_m": f"{self.scene.top_radius_m:.3f}",
                "calibration": json.dumps(self.calibration.to_dict()),
            }
            self.recorder = MissionRecorder(record, metadata=meta)
            self._rec_handle = self.gs_link.subscribe_raw("sewerdrone/**", lambda k, p: self.recorder.write(k, p, receive_ns=self.runner.stamp_ns()))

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

    def _estimate_offset(self) -> np.ndarray:
        """Where the drone's own frame puts the world now: its position estimate less its true position
        (x, y; m). A goal is a point of the drone's frame, so it is scored against the true axis moved by
        this (the drift of the estimate is the in-shaft deviation's to show, not the goal's). Zero when
        either is unknown."""
        try:
            p, _, _ = self.runner.true_pose()
            est = self.onboard.bridge.state().position_m if self.onboard.bridge is not None else None
        except Exception:
            return np.zeros(2)
        if est is None:
            return np.zeros(2)
        d = np.asarray(est, dtype=float)[:2] - np.asarray(p, dtype=float)[:2]
        return d if np.all(np.isfinite(d)) else np.zeros(2)

    # -- the person at the page ----------------------------------------------------------------------

    def _people(self, st: Any) -> None:
        """The operator: take-off once the autopilot answers, the click when the mission waits for a
        target, LAND after giving up."""
        from sewerdrone.messages import Command, CommandName, Keys, MissionStateName as S, key

        if st not in (S.IDLE, S.ARMING):
            self._flown = True
        if st == S.IDLE and not self._flown:
            self._request_takeoff()
            return
        op = self.operator
        if op is None:
            return
        had = len(op.clicks)
        if st != S.SEARCH:
            self._search_since = None
        elif getattr(self, "_search_since", None) is None:
            self._search_since = self.now_s
        # the mission waits for a target, or it has searched so long that they click the one they came for
        waiting = st == S.AWAIT_TARGET or (st == S.SEARCH and self.now_s - self._search_since >= op.params.search_patience_s)
        op.step(self.now_s, waiting)
        if len(op.clicks) > had and self.recorder is not None:
            self._record_click(op.clicks[-1])
        if op.accepted is not None:
            if self.target_reply is not op.accepted:
                self.goal_frame_offset = self._estimate_offset()
            self.target_reply = op.accepted
        if op.gave_up and not self._gave_up_sent:
            self._gave_up_sent = True
            try:
                self.gs_link.request(key(self.DRONE_ID, Keys.COMMAND), Command(f"eval-giveup-{self.seed}", "evaluate", CommandName.LAND), timeout_s=2.0)
            except Exception as exc:
                log.warning("land after giving up failed: %s", exc)

    def _record_click(self, click: dict) -> None:
        from sewerdrone import messages as m

        req = m.TargetRequest(request_id=f"op-{len(self.operator.clicks)}", operator="evaluate", pixel_uv=tuple(click["pixel_uv"]),
                              image_stamp_ns=int(click["image_stamp_ns"]))
        self.recorder.write_message(m.key(self.DRONE_ID, m.Keys.OPERATOR_TARGET), req, receive_ns=self.runner.stamp_ns())

    def _request_takeoff(self) -> None:
        """The operator's take-off (the ground station's Command over the link) once the autopilot
        answers and its estimator is up; again 3 s after the mission fell back to IDLE (the mission's
        arming retry runs on the wall clock, which a loaded machine can exhaust), at most 5 times."""
        from sewerdrone.messages import Command, CommandName, Keys, key

        bridge = self.onboard.bridge
        ready = bridge is not None and bridge.connected and self.now_s >= self._estimator_ready_s()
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

    def _estimator_ready_s(self) -> float:
        return self.runner.settings.estimator_init_s + 1.0

    # -- the loop's hooks (ExternalMissionHarness changes them) ---------------------------------------------

    def _begin(self) -> None:
        """Start the onboard process; put the nodes' work on the simulated clock."""
        from evaluation.profiles import DESCENT_CPU_MS_Q, DETECTION_CPU_MS_Q, DelayedDescent, LatencyModel, NodeLatency

        self.onboard.start()
        lat = self.profile.node_latency
        modelled = self.settings.latency == "model"

        def model(q_ms: tuple[float, ...], stream: int) -> Any:
            return LatencyModel(q_ms, np.random.default_rng([self.seed, stream])) if modelled else None

        self._det_gate = (NodeLatency(self.onboard.detection, enabled=lat, model=model(DETECTION_CPU_MS_Q, 41))
                          if self.onboard.detection is not None else None)
        self._desc_gate = None
        if self.onboard.descent is not None:
            delayed = DelayedDescent(self.onboard.descent)
            mission = self.onboard.mission
            if hasattr(mission, "descent"):
                mission.descent = delayed
            self._desc_gate = NodeLatency(self.onboard.descent, enabled=lat, descent=delayed, model=model(DESCENT_CPU_MS_Q, 43))

    def _pump(self, detect: bool) -> None:
        """Lockstep: the bridge's MAVLink on the simulated clock, then the nodes' pending frames."""
        now = self.clock_s()
        onboard = self.onboard
        if onboard.bridge is not None:
            onboard.bridge.pump(now)
            onboard.bridge.settle()  # the vehicle jobs act at this step, however the threads ran
        t = self.runner.sim_time_s
        if self._det_gate is not None:
            if detect:
                self._det_gate.run(t, onboard.detection.process_pending)
            self._det_gate.poll(t)
        if self._desc_gate is not None:
            self._desc_gate.run(t, onboard.descent.process_pending)
            self._desc_gate.poll(t)

    def _after_tick(self, st: Any) -> None:
        """Per tick after the mission's step (external: contacts, arming, heartbeat)."""

    def _pace(self) -> None:
        """Between physics steps (external: keep to the wall clock)."""

    def _finish(self, interrupted: bool) -> None:
        """After the loop, before closing (external: bring the vehicle down)."""

    # -- running -----------------------------------------------------------------------------------------

    def run(self) -> MissionResult:
        """Fly the mission: the one loop of lockstep and external-autopilot runs."""
        from sewerdrone.messages import MissionStateName as S

        wall0 = time.perf_counter()
        cpu0 = time.process_time()
        s = self.settings
        runner, onboard = self.runner, self.onboard
        detect_states = {S.IDLE, S.ARMING, S.TAKEOFF, S.SEARCH, S.AWAIT_TARGET, S.APPROACH, S.ALIGN}
        tof_states = {S.ALIGN, S.DESCEND, S.AT_BOTTOM, S.ASCEND, S.ABORT}
        rec = MissionRecord(self.scene, self.world, runner.settings.vehicle.height_m / 2)
        self._states, self._state_log = rec.states, rec.state_log
        descent_started = False
        fault = self.fault
        fault_started_at: float | None = None
        fault_stopped_at: float | None = None
        state_entered: dict[Any, float] = {}
        hover_since: float | None = None
        mission = None
        error = ""
        interrupted: BaseException | None = None
        timed_out = False
        try:
            self._begin()
            self._await_bridge_socket()
            mission = onboard.mission
            steps_per_tick = max(1, round(runner.settings.physics_hz / onboard.settings.tick_rate_hz))
            step = 0
            while True:
                if self.now_s >= s.max_time_s:
                    timed_out = True
                    break
                if self.udp is not None and not self.udp.attached:
                    self._attach_udp()
                runner.step()
                step += 1
                p, q, _ = runner.true_pose()
                self.poses.add(runner.stamp_ns(), (np.array(p, dtype=float), np.array(q, dtype=float)))  # T_map_base when asked
                st = mission.state
                detect = st in detect_states or (st == S.HOLD and not descent_started)
                if detect != (runner.settings.tracking_rate_hz > 0):
                    runner.set_tracking_rate(s.tracking_rate_hz if detect else 0.0)
                runner.set_tof_enabled(st in tof_states or (st in (S.HOLD, S.FAILSAFE) and descent_started))
                self._pump(detect)
                if step % steps_per_tick == 0:
                    onboard.step(self.clock_s())
                    if onboard.bridge is not None:
                        onboard.bridge.settle()  # a job the tick started sends at this step
                    st = mission.state
                    self._after_tick(st)
                    if rec.tick(st, runner.sim_time_s):
                        state_entered.setdefault(st, self.now_s)
                    if st == S.DESCEND and not descent_started:
                        descent_started = True
                        self.descent_goal = getattr(mission, "goal_m", None)
                        self.descent_goal_frame_offset = self._estimate_offset()
                    self._people(st)
                    p, _, _ = runner.true_pose()
                    est = onboard.bridge.state().position_m if onboard.bridge is not None else (math.nan,) * 3
                    rec.path(self.now_s, p, est)
                    if fault is not None:
                        fault_started_at, fault_stopped_at = self._drive_fault(fault, state_entered, fault_started_at, fault_stopped_at)
                    if st == S.LANDED:
                        break
                    if fault is not None and fault_started_at is not None:
                        hovering = st in (S.HOLD, S.FAILSAFE) and p[2] > 0.3
                        hover_since = (hover_since if hover_since is not None else self.now_s) if hovering else None
                        if hover_since is not None and self.now_s - hover_since >= s.hover_end_s:
                            break
                p, q_true, _ = runner.true_pose()
                rec.body(step, st, p, q_true)
                self._pace()
        except KeyboardInterrupt as exc:
            interrupted = exc
        except Exception as exc:  # the mission's outcome is "error", with the reason; the evaluation goes on
            if getattr(self, "autopilot_name", "") and type(exc).__name__ == "ExternalAutopilotError":
                raise
            log.exception("mission %d failed", self.seed)
            error = f"{type(exc).__name__}: {exc}"
        finally:
            try:
                if fault is not None and fault_started_at is not None and fault_stopped_at is None:
                    try:
                        fault.stop(self)
                    except Exception:
                        log.exception("stopping fault %s failed", getattr(fault, "name", fault))
                if mission is not None:
                    try:
                        self._finish(interrupted is not None)
                    except KeyboardInterrupt as exc:
                        interrupted = exc
            finally:
                final = mission.state if mission is not None else S.IDLE
                p, _, _ = runner.true_pose()
                vs = onboard.bridge.state() if onboard.bridge is not None else None
                self._close()
        result = rec.result(self, final=final, p=p, vs=vs, wall0=wall0, cpu0=cpu0, fault=fault, error=error,
                            timed_out=timed_out)
        result = dataclasses.replace(result, **rec.phase_metrics(list(getattr(runner, "collisions", [])), mission))
        if interrupted is not None:  # the report keeps the interrupted mission (how it ended)
            self.result = dataclasses.replace(result, success=False, outcome=Outcome.ERROR.value,
                                              reason=f"interrupted (Ctrl-C); ended {final.value}, landed {result.landed}")
            raise interrupted
        self.result = result
        return result

    def _close(self) -> None:
        for name in ("onboard", "runner"):
            try:
                getattr(self, name).close()
            except Exception:
                log.exception("closing the %s failed", name)
        for h in (self.gs_token,):
            try:
                h.close()
            except Exception:
                pass
        if self.operator is not None:
            self.operator.close()
        if self.recorder is not None:
            try:
                self._rec_handle.close()
            except Exception:
                pass
            self.recorder.close()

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


def run_mission(seed: int, settings: EvalSettings = EvalSettings(), fault_name: str = "", *, record: str = "", index: int = 0) -> MissionResult:
    """One mission (with the named fault of ``evaluation.faults.FAULTS`` when given; its log into
    ``record`` when given)."""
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
    try:
        harness = MissionHarness(seed, settings, fault=fault, record=record)
    except Exception as exc:  # set-up failed: the mission's outcome is "error"
        log.exception("setting up mission %d failed", seed)
        return _error_result(seed, settings, f"{type(exc).__name__}: {exc}", index)
    return dataclasses.replace(harness.run(), index=index)


def _error_result(seed: int, settings: EvalSettings, error: str, index: int = 0) -> MissionResult:
    return MissionResult(
        seed=int(seed), success=False, reason=f"error: {error}", final_state="", reached_bottom=False, landed=False,
        hovering_in_open=False, collisions=0, collision_surfaces=(), goal_error_m=math.nan, lateral_rms_m=math.nan,
        lateral_max_m=math.nan, min_clearance_m=math.inf, time_s=0.0, wall_s=0.0, shaft_depth_m=math.nan,
        radius_m=math.nan, varying=False, ladder=False, drift=settings.drift_on, start_to_shaft_m=(math.nan, math.nan),
        states=(), outcome=Outcome.ERROR.value, profile=settings.profile, error=error, index=index,
    )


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
    tune_ekf2: bool = True  # the bridge sets EKF2 up for the VIO's ODOMETRY (onboard --tune-ekf2), restores it after
    log_dir: str = ""  # each mission's onboard and simulator log (INFO) goes to <log_dir>/mission-<seed>.log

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

    def __init__(self, seed: int, settings: EvalSettings, ext: ExternalSettings, pose: Any, *, status: Any = None,
                 record: str = "") -> None:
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
        from evaluation.profiles import draw_calibration, profile

        self.profile = profile(settings.profile)
        self.rng = np.random.default_rng(self.seed)
        local = profile_scene(mission_scene(self.rng, self.seed, settings), self.seed, self.profile)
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
        self.world = placed_world(scene_world(local, self.seed, near_distractors=self.profile.near_distractors), self._start_xy, yaw0)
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
        fx_rng = np.random.default_rng([self.seed, 13])
        self.calibration = draw_calibration(fx_rng, self.profile)
        self._make_cameras(sim_settings, fx_rng)
        self.runner = SimRunner(self.world, self.sim_link, self.DRONE_ID, settings=sim_settings, external=pose,
                                cameras=self._cams.cameras if self._cams is not None else None)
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
            mission=mission, bridge=dataclasses.replace(BridgeSettings(), map_z_offset_m=float(offset), tune_ekf2=ext.tune_ekf2),
        )
        self.onboard = OnboardProcess(LinkSettings(drone_id=self.DRONE_ID), onboard_settings, link=self.link)
        self._t0 = time.monotonic()
        self._setup_people(record)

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

    # -- the loop's hooks: threaded nodes, the wall clock, the vehicle brought down at the end ------------

    def _begin(self) -> None:
        self._det_gate = self._desc_gate = None
        self._mission_log = _MissionLog(Path(self.ext.log_dir) / f"mission-{self.seed}.log") if self.ext.log_dir else None
        self.onboard.start()
        self._wait_connected()
        self._t0 = time.monotonic()
        self._next_t = time.monotonic()
        self._last_say = -math.inf

    def _pump(self, detect: bool) -> None:
        """Threaded nodes and bridge, as on the drone: nothing to pump."""

    def _after_tick(self, st: Any) -> None:
        self._sort_contacts(st)
        self._check_arming(st)
        if not self.onboard.bridge.connected and self.now_s > 5.0:
            raise ExternalAutopilotError(f"lost the autopilot's heartbeat on {self.ext.autopilot_url} in {st.value}")
        if self.now_s - self._last_say >= 1.0:
            self._last_say = self.now_s
            p, _, _ = self.runner.true_pose()
            self._say(f"{st.value} {self.now_s:.0f} s, z {p[2]:+.1f} m ({self.pose.source or 'no pose'})")

    def _pace(self) -> None:
        self._next_t += 1.0 / self.runner.settings.physics_hz
        delay = self._next_t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        elif delay < -0.5:
            self._next_t = time.monotonic()  # fell behind: do not burst to catch up

    def _finish(self, interrupted: bool) -> None:
        if interrupted:
            self._say("interrupted: bringing the vehicle down")
        try:
            self._bring_down(interrupted)
        except KeyboardInterrupt:  # a second Ctrl-C: land where it is, now
            self._land_now()
            raise
        finally:
            if getattr(self, "_mission_log", None) is not None:
                self._mission_log.close()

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


class _MissionLog:
    """The onboard's and the simulator's log (INFO and up) of one mission into its own file, while the
    console stays quiet (their loggers are at ERROR there)."""

    NAMES = ("onboard", "sim", "sewerdrone")

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.handler = logging.FileHandler(path, mode="w")
        self.handler.setLevel(logging.INFO)
        self.handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        self._saved = []
        for name in self.NAMES:
            lg = logging.getLogger(name)
            self._saved.append((lg, lg.level))
            lg.setLevel(logging.INFO)
            lg.addHandler(self.handler)
        self._quiet = _QuietBelow(logging.ERROR)
        for h in logging.getLogger().handlers:  # the console keeps only errors of these loggers
            h.addFilter(self._quiet)

    def close(self) -> None:
        for lg, level in self._saved:
            lg.removeHandler(self.handler)
            lg.setLevel(level)
        for h in logging.getLogger().handlers:
            h.removeFilter(self._quiet)
        self.handler.close()


class _QuietBelow(logging.Filter):
    def __init__(self, level: int) -> None:
        super().__init__()
        self.level = level

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= self.level or not record.name.startswith(_MissionLog.NAMES)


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
    progress: Any = None, status: Any = None, results: list | None = None, record: str = "",
) -> list[MissionResult]:
    """``n`` missions (seeds as :func:`evaluate`) against the external autopilot of ``ext``, one after
    the other in real time, each starting where the previous one landed. ``results`` (optional) is
    filled as missions finish, so an interrupted run keeps what it has; ``status(text)`` gets a line
    about the running mission every second. ``record`` (with ``n`` 1): the mission's log (MCAP), the
    simulator's truth included, as the lockstep evaluation writes it."""
    from sim.runner import ExternalPose

    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if settings.faults:
        raise ValueError("faults are injected into the sim vehicle; against an external autopilot there is none")
    if record and n != 1:
        raise ValueError(f"record writes one mission's log: n must be 1, got {n}")
    seeds = mission_seeds(n, seed)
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
            harness = ExternalMissionHarness(sd, settings, ext, pose, status=say, record=record)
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


# ---------------------------------------------------------------------------------------------
# Many missions: seeds, workers (Ray or a process pool), shards, tables, totals
# ---------------------------------------------------------------------------------------------


def mission_seeds(n: int, seed: int = 0) -> list[int]:
    """The seeds of an evaluation of ``n`` missions from ``seed``: mission i flies seed ``seed + i``, so
    ``evaluate --seed S --missions 1`` flies the mission of seed S alone (every generator of a mission is
    seeded through numpy's SeedSequence, so neighbouring seeds give independent missions)."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**62:
        raise ValueError(f"seed must be an integer within [0, 2**62), got {seed!r}")
    return [seed + i for i in range(n)]


def parse_shard(text: str) -> tuple[int, int]:
    """``"K/N"`` → (K, N) with 1 ≤ K ≤ N; ValueError naming the form otherwise."""
    try:
        k, n = (int(x) for x in str(text).split("/"))
    except ValueError:
        raise ValueError(f"shard must be K/N (e.g. 2/4), got {text!r}") from None
    if not 1 <= k <= n:
        raise ValueError(f"shard K/N needs 1 ≤ K ≤ N, got {text!r}")
    return k, n


def _run_job(job: tuple) -> MissionResult:
    logging.getLogger().setLevel(logging.ERROR)
    seed, settings, fault, index = job
    return run_mission(seed, settings, fault, index=index)


def _cpu_per_sim_s(rows: list[dict]) -> float:
    """Total CPU seconds over total simulated seconds of the missions whose both are known."""
    pairs = [(float(r.get("cpu_s", math.nan)), float(r.get("time_s", math.nan))) for r in rows]
    pairs = [(c, t) for c, t in pairs if math.isfinite(c) and math.isfinite(t) and t > 0]
    return sum(c for c, _ in pairs) / sum(t for _, t in pairs) if pairs else math.nan


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else ``platform.processor()``."""
    import platform

    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def evaluate(n: int, seed: int = 0, settings: EvalSettings = EvalSettings(), *, jobs: int = 1, progress: Any = None,
             ray_address: str = "", shard: tuple[int, int] = (1, 1)) -> list[MissionResult]:
    """``n`` missions with seeds derived from ``seed`` (only shard K of N: every N-th from the K-th);
    with ``settings.faults`` each gets one fault of ``evaluation.faults.FAULTS`` drawn by its seed.
    ``jobs`` > 1 or ``ray_address``: one Ray task a mission (a process pool when Ray is not installed
    and no address is given). Results come in mission order whatever the workers."""
    seeds = mission_seeds(n, seed)
    k, m = shard
    if not (isinstance(k, int) and isinstance(m, int) and 1 <= k <= m):
        raise ValueError(f"shard must be (K, N) with 1 ≤ K ≤ N, got {shard!r}")
    names = [""] * n
    if settings.faults:
        faults = load_faults()
        if faults:
            keys = sorted(faults)
            names = [keys[int(np.random.default_rng(s).integers(len(keys)))] for s in seeds]
    job_list = [(s, settings, f, i) for i, (s, f) in enumerate(zip(seeds, names)) if i % m == k - 1]
    total = len(job_list)
    results: list[MissionResult] = []
    if jobs <= 1 and not ray_address:
        try:
            for job in job_list:
                results.append(run_mission(job[0], job[1], job[2], index=job[3]))
                if progress:
                    progress(len(results), total, results[-1])
        except KeyboardInterrupt:  # Ctrl-C: the missions flown so far still make a summary
            log.warning("interrupted after %d of %d missions", len(results), total)
        return results
    try:
        import ray  # noqa: F401
    except ImportError:
        if ray_address:
            raise ValueError("--ray-address needs Ray: pip install 'sewerdrone[ray]'") from None
        log.warning("Ray is not installed (pip install 'sewerdrone[ray]'): a local process pool runs the missions")
        return _pool(job_list, jobs, progress)
    return _ray(job_list, jobs, ray_address, progress)


def _pool(job_list: list, jobs: int, progress: Any) -> list[MissionResult]:
    from concurrent.futures import ProcessPoolExecutor
    import multiprocessing as mp

    results: list[MissionResult] = []
    with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as ex:
        for r in ex.map(_run_job, job_list):
            results.append(r)
            if progress:
                progress(len(results), len(job_list), r)
    return results


def _ray(job_list: list, jobs: int, address: str, progress: Any, fn: Any = None) -> list:
    """One Ray task a job (``fn(job)``, default one mission); the results in the jobs' order."""
    import os

    import ray

    root = str(Path(__file__).resolve().parents[1])
    started = False
    if not ray.is_initialized():
        kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "logging_level": logging.ERROR}
        if address:
            kw["address"] = address
        else:
            # Ray starts its workers at nice 15; on a busy machine they would get almost no CPU (the
            # missions are the work here, not background): normal priority unless the user says otherwise
            os.environ.setdefault("RAY_worker_niceness", "0")
            kw.update(num_cpus=jobs, object_store_memory=200 * 1024 * 1024,
                      runtime_env={"env_vars": {"PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH", "")) if p),
                                                "SEWERDRONE_EVAL_WORKER": "1"}})
        ray.init(**kw)
        started = True
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, signal.default_int_handler)  # Ctrl-C stops the run (and Ray, below)
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(fn or _run_job)
        refs = [task.remote(job) for job in job_list]
        where = {ref: i for i, ref in enumerate(refs)}
        out: list[MissionResult | None] = [None] * len(refs)
        pending = list(refs)
        done_n = 0
        while pending:
            try:
                done, pending = ray.wait(pending, num_returns=1, timeout=1.0)  # back to Python each second (Ctrl-C)
            except KeyboardInterrupt:  # the missions flown so far still make a summary
                log.warning("interrupted after %d of %d missions", done_n, len(refs))
                for ref in pending:
                    ray.cancel(ref, force=True)
                break
            for ref in done:
                i = where[ref]
                try:
                    out[i] = ray.get(ref)
                except Exception as exc:  # a worker lost: that mission's outcome is "error"
                    sd, st, _f, idx = job_list[i]
                    out[i] = _error_result(sd, st, f"Ray task failed: {exc}", idx)
                done_n += 1
                if progress:
                    progress(done_n, len(refs), out[i])
        return [r for r in out if r is not None]
    finally:
        if started:
            ray.shutdown()


def _finite(values: Any) -> np.ndarray:
    return np.asarray([float(v) for v in values if v is not None and v == v and math.isfinite(float(v))], dtype=float)


def _node_cpu(rows: list[dict]) -> dict:
    """The nodes' measured CPU time per frame (the median over missions of each mission's median, ms)
    beside the latency model's median, and how the missions' work times were made."""
    from evaluation.profiles import DESCENT_CPU_MS_Q, DETECTION_CPU_MS_Q, LATENCY_Q

    lat = sorted({r.get("latency", "") for r in rows if r.get("latency")})
    if not lat:
        return {}
    out: dict[str, Any] = {"latency": ",".join(lat), "node_cpu_ms": {}}
    for node, q in (("detection", DETECTION_CPU_MS_Q), ("descent", DESCENT_CPU_MS_Q)):
        med = _finite(r.get(f"{node}_cpu_ms", math.nan) for r in rows)
        model = float(np.interp(0.5, LATENCY_Q, q))
        measured = float(np.median(med)) if len(med) else math.nan
        out["node_cpu_ms"][node] = {"measured_median": measured, "model_median": model}
        if "model" in lat and measured > 1.1 * model:
            log.warning("the %s node measured %.1f ms a frame (median), the latency model %.1f ms: the model is "
                        "the faster; update evaluation.profiles.%s", node, measured, model,
                        "DETECTION_CPU_MS_Q" if node == "detection" else "DESCENT_CPU_MS_Q")
    return out


def summarize(results: list) -> dict:
    """The totals over ``results`` (MissionResult or rows of the per-mission table; the JSON's top level)."""
    from sewerdrone.metrics import percentile, summary_metrics

    rows = [r.to_dict() if isinstance(r, MissionResult) else dict(r) for r in results]
    n = len(rows)
    goal = _finite(r["goal_error_m"] for r in rows)
    rms = _finite(r["lateral_rms_m"] for r in rows)
    mx = _finite(r["lateral_max_m"] for r in rows)
    clear = _finite(r["min_clearance_m"] for r in rows)
    cpu = _finite(r.get("cpu_s", math.nan) for r in rows)
    outcomes = {o.value: 0 for o in Outcome}
    for r in rows:
        o = r.get("outcome") or (Outcome.SUCCESS.value if r["success"] else Outcome.ABORTED_SAFELY.value)
        outcomes[o] = outcomes.get(o, 0) + 1
    profiles = sorted({r.get("profile", "") for r in rows if r.get("profile")})
    out = {
        "profile": profiles[0] if len(profiles) == 1 else ",".join(profiles),
        "missions": n,
        "success_rate": (sum(bool(r["success"]) for r in rows) / n) if n else 0.0,
        "successes": sum(bool(r["success"]) for r in rows),
        "collisions": sum(int(r["collisions"]) for r in rows),
        "missions_with_contact": sum(int(r["collisions"]) > 0 for r in rows),
        "outcomes": outcomes,
        **summary_metrics(goal, rms, mx),
        "descent_goal_error_p95_m": percentile((r.get("descent_goal_error_m", math.nan) for r in rows), 95),
        # the accepted goal against the true axis in the world's frame: adds the estimate's drift since take-off
        "goal_error_world_p95_m": percentile((r.get("goal_error_world_m", math.nan) for r in rows), 95),
        "goal_error_median_m": float(np.median(goal)) if len(goal) else math.nan,
        "lateral_rms_m": float(np.sqrt(np.mean(rms**2))) if len(rms) else math.nan,
        "lateral_max_m": float(mx.max()) if len(mx) else math.nan,
        "lateral_reference": "true axis",
        "min_clearance_m": float(clear.min()) if len(clear) else math.nan,
        "mission_time_mean_s": float(np.mean([float(r["time_s"]) for r in rows])) if n else math.nan,
        "wall_s_per_mission": float(np.mean([float(r["wall_s"]) for r in rows])) if n else math.nan,
        "cpu_s_per_mission_median": float(np.median(cpu)) if len(cpu) else math.nan,
        "cpu_s_per_mission_mean": float(np.mean(cpu)) if len(cpu) else math.nan,
        # CPU seconds per simulated second (missions whose CPU time is known), as bench sim reports it
        "cpu_s_per_sim_s": _cpu_per_sim_s(rows),
        "cpu_model": cpu_model(),
        "drift": bool(rows[0]["drift"]) if n else False,
        **_node_cpu(rows),
        "failures": [{"seed": int(r["seed"]), "index": int(r.get("index", 0)), "outcome": r.get("outcome", ""), "reason": r["reason"]}
                     for r in rows if not r["success"]],
    }
    faulted = [r for r in rows if r.get("fault")]
    if faulted:
        per: dict[str, dict] = {}
        for r in faulted:
            d = per.setdefault(r["fault"], {"missions": 0, "contacts": 0, "landed": 0, "hovering_in_open": 0, "unsafe": 0, "final_states": {}})
            d["missions"] += 1
            d["contacts"] += int(r["collisions"])
            d["landed"] += int(bool(r["landed"]))
            d["hovering_in_open"] += int(bool(r["hovering_in_open"]))
            d["unsafe"] += int(_unsafe(r))
            d["final_states"][r["final_state"]] = d["final_states"].get(r["final_state"], 0) + 1
        out["faults"] = per
    out["unsafe_outcomes"] = sum(_unsafe(r) for r in rows)
    flown = [r for r in rows if r.get("autopilot")]
    if flown:  # which missions ran against which external autopilot
        per_ap: dict[str, list[int]] = {}
        for r in flown:
            per_ap.setdefault(r["autopilot"], []).append(int(r["seed"]))
        out["autopilots"] = per_ap
        out["street_crossings"] = sum(int(r.get("street_crossings", 0)) for r in flown)
    return out


def _unsafe(r: Any) -> bool:
    if isinstance(r, MissionResult):
        r = r.to_dict()
    return int(r["collisions"]) > 0 or not (bool(r["landed"]) or bool(r["hovering_in_open"]))


#: the per-mission table's columns: every field of MissionResult but the arrays
TABLE_COLUMNS = tuple(f.name for f in dataclasses.fields(MissionResult) if f.name not in ("trajectory", "scene", "depth_deviation"))


def write_table(results: list[MissionResult], path: str | Path) -> str:
    """The per-mission table as CSV (one row a mission; tuples as JSON)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=TABLE_COLUMNS)
        w.writeheader()
        for r in results:
            d = r.to_dict()
            w.writerow({k: json.dumps(v, default=_json_default) if isinstance(v, (tuple, list, dict)) else v for k, v in d.items()})
    return str(path)


def read_table(path: str | Path) -> list[dict]:
    """Rows of a per-mission table written by :func:`write_table` (values typed as in MissionResult), or
    of the ``missions.jsonl`` a run appends to as missions finish (one JSON object a line)."""
    types = {f.name: f.type for f in dataclasses.fields(MissionResult)}
    rows = []
    if str(path).endswith(".jsonl"):
        with open(path) as f:
            for n, line in enumerate(f, 1):
                if not line.strip():
                    continue
                try:
                    r = json.loads(line)
                except json.JSONDecodeError as exc:
                    raise ValueError(f"{path}:{n}: not a JSON line ({exc})") from None
                if not isinstance(r, dict) or "seed" not in r or "success" not in r:
                    raise ValueError(f"{path}:{n}: not a per-mission row (no 'seed' or 'success')")
                rows.append({k: (math.nan if v is None and str(types.get(k)) == "float" else v) for k, v in r.items()})
        return rows
    with open(path, newline="") as f:
        for raw in csv.DictReader(f):
            missing = [c for c in ("seed", "success", "collisions", "goal_error_m") if c not in raw]
            if missing:
                raise ValueError(f"{path}: not a per-mission table (no column {missing[0]!r})")
            row: dict[str, Any] = {}
            for k, v in raw.items():
                t = str(types.get(k, "str"))
                if t == "bool":
                    row[k] = v == "True"
                elif t == "int":
                    row[k] = int(v) if v else 0
                elif t == "float":
                    row[k] = float(v) if v else math.nan
                elif t.startswith("tuple"):
                    row[k] = tuple(json.loads(v)) if v else ()
                else:
                    row[k] = v
            rows.append(row)
    return rows


def _num(v: Any) -> float:
    """A table cell as a float (NaN for an empty or unreadable one)."""
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def merged_rows(paths: list[str | Path]) -> list[dict]:
    """The per-mission rows of several shards' tables, a mission once (by index and seed), in order."""
    seen: dict[tuple[int, int], dict] = {}
    for p in paths:
        for r in read_table(p):
            seen[(int(r.get("index", 0)), int(r["seed"]))] = r
    return [seen[k] for k in sorted(seen)]


def merge_tables(paths: list[str | Path]) -> dict:
    """One summary over the per-mission tables of several shards (a mission counted once, by index and seed)."""
    return summarize(merged_rows(paths))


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
    """The thesis's figures (3D path with shaft and safe zone, x and y against depth, summary), the
    outcomes by class and the lateral deviation against depth, as PNG."""
    from evaluation import plots

    out: list[str] = []
    runs = [_as_run_result(r) for r in results if r.trajectory is not None and len(r.trajectory)]
    if runs:
        out += plots.write_figures(runs, Path(out_dir), plot_runs=plot_runs)
    if results:
        out.append(plots.outcomes_figure(summarize(results)["outcomes"], Path(out_dir) / "outcomes.png",
                                         title=f"{len(results)} missions, profile {results[0].profile or '?'}"))
        out.append(plots.goal_error_figure([r.goal_error_m for r in results], [r.descent_goal_error_m for r in results],
                                           Path(out_dir) / "goal_error.png", title=f"{len(results)} missions"))
        dd = [r.depth_deviation for r in results if r.depth_deviation is not None and len(r.depth_deviation)]
        if dd:
            out.append(plots.deviation_vs_depth_figure(dd, Path(out_dir) / "lateral_vs_depth.png", reference="true axis"))
    return out


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--missions", type=int, default=10, help="number of missions (default 10)")
    parser.add_argument("--seed", type=int, default=0,
                        help="mission i flies seed SEED + i (default 0): --seed S --missions 1 flies the mission of seed S alone")
    parser.add_argument("--mission-seed", type=int, default=None, metavar="S",
                        help="fly the one mission of this seed (the same as --seed S --missions 1)")
    parser.add_argument("--profile", choices=("field", "ideal"), default="field",
                        help="the world: field (drift, prop wash, late plans, calibration error, sensor effects; the default) "
                             "or ideal (the gentle world of before)")
    parser.add_argument("--latency", choices=("model", "measured"), default="model",
                        help="the nodes' work time in the field profile: drawn per frame (seeded) from their measured "
                             "CPU times (model, the default: a seed repeats exactly) or each frame's own CPU time "
                             "(measured: exact, but no run repeats)")
    parser.add_argument("--drift", action="store_true", help="visual-odometry drift on (always on in the field profile)")
    parser.add_argument("--faults", action="store_true", help="inject one random fault of evaluation.faults.FAULTS per mission")
    parser.add_argument("--jobs", type=int, default=1, help="missions in parallel: Ray tasks on a local Ray (default 1)")
    parser.add_argument("--ray-address", default="", metavar="ADDR", help="run the missions on an existing Ray cluster (ray://host:10001 or auto)")
    parser.add_argument("--shard", default="1/1", metavar="K/N", help="run only every N-th mission from the K-th (default 1/1)")
    parser.add_argument("--merge", nargs="+", default=None, metavar="CSV", help="sum the per-mission tables of shards into one summary, fly nothing")
    parser.add_argument("--table", default="", metavar="CSV", help="the per-mission table (default OUT/missions.csv)")
    parser.add_argument("--record", default="", metavar="FILE", help="with one mission: write its log (MCAP) for replay and report")
    parser.add_argument("--vehicle-params", default="", metavar="JSON",
                        help="the simulated vehicle as an identification fitted it (identify.json of sewerdrone bench identify): "
                             "its dynamics, and its hover wander as the disturbance in the open and in the shaft")
    parser.add_argument("--no-prop-wash", action="store_true",
                        help="no prop wash in the shaft: only to compare with PX4 SITL, whose SIH has no shaft (not the field's world)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--wind", type=float, default=0.15, help="the vehicle's own gusts in the shaft, σ m/s² (default 0.15)")
    parser.add_argument("--dropout", type=float, default=0.05, help="ToF frame dropout probability (default 0.05)")
    parser.add_argument("--max-time", type=float, default=300.0, help="simulated seconds per mission at most (default 300)")
    parser.add_argument("--algorithm", choices=("aamed", "contour"), default="aamed", help="manhole detector (default aamed)")
    parser.add_argument("--out", default="evaluation", help="directory for the PNG figures and the table (default ./evaluation)")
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


class _Progress:
    """A tqdm bar on stderr with the running success rate (and ETA); a plain line without tqdm."""

    def __init__(self, total: int, enabled: bool = True, log_path: str | Path | None = None) -> None:
        self.log_path = log_path
        self.t0 = time.monotonic()
        self.ok = 0
        self.bar = None
        self.enabled = enabled
        if enabled:
            try:
                from tqdm import tqdm

                self.bar = tqdm(total=total, file=sys.stderr, unit="mission", dynamic_ncols=True, smoothing=0.1)
            except ImportError:
                self.bar = None

    def __call__(self, i: int, n: int, r: MissionResult) -> None:
        self.ok += int(r.success)
        if self.log_path:  # each mission's row as it finishes: a long run that is cut keeps what it has
            with open(self.log_path, "a") as f:
                f.write(json.dumps(r.to_dict(), default=_json_default) + "\n")
        if not self.enabled:
            return
        rate = self.ok / i
        if self.bar is not None:
            self.bar.set_postfix_str(f"success {rate:.1%}, last: {r.outcome or ('success' if r.success else 'failed')}")
            self.bar.update(1)
        else:
            el = time.monotonic() - self.t0
            eta = el / i * (n - i)
            print(f"\r{i}/{n} success {rate:.1%}, {el:.0f} s, ETA {eta:.0f} s", end="", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        elif self.enabled:
            print("", file=sys.stderr)


def _print_summary(summary: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(summary, default=_json_default))
        return
    for k, v in summary.items():
        if k not in ("runs", "failures"):
            print(f"{k:26s} {v}")
    for f in summary.get("failures", []):
        print(f"mission {f['index']} {f['outcome']}: {f['reason']} (alone: sewerdrone evaluate --seed {f['seed']} --missions 1 --record FILE)")


def run(args: argparse.Namespace) -> int:
    if getattr(args, "merge", None):
        try:
            rows = merged_rows(args.merge)
        except (OSError, ValueError) as exc:
            print(f"--merge: {exc}", file=sys.stderr)
            return 2
        summary = summarize(rows)
        if getattr(args, "out", None):  # the figures a table holds enough for
            from evaluation import plots

            plots.outcomes_figure(summary["outcomes"], Path(args.out) / "outcomes.png", title=f"{summary['missions']} missions (merged)")
            plots.goal_error_figure([_num(r.get("goal_error_m")) for r in rows], [_num(r.get("descent_goal_error_m")) for r in rows],
                                    Path(args.out) / "goal_error.png", title=f"{summary['missions']} missions (merged)")
        _print_summary(summary, getattr(args, "json", False))
        return 0 if summary["success_rate"] == 1.0 else 1
    if args.missions < 1:
        print("--missions must be at least 1", file=sys.stderr)
        return 2
    if args.jobs < 1:
        print("--jobs must be at least 1", file=sys.stderr)
        return 2
    try:
        shard = parse_shard(getattr(args, "shard", "1/1"))
    except ValueError as exc:
        print(f"--shard: {exc}", file=sys.stderr)
        return 2
    mission_seed = getattr(args, "mission_seed", None)
    record = getattr(args, "record", "")
    if record and args.missions != 1 and mission_seed is None:
        print("--record writes one mission's log: give --missions 1 (or --mission-seed S)", file=sys.stderr)
        return 2
    external = bool(getattr(args, "autopilot", ""))
    ext = None
    if external:
        if args.jobs != 1 or getattr(args, "ray_address", ""):
            print(f"--autopilot: missions against an external autopilot fly one after the other in real time; "
                  f"--jobs must be 1, got {args.jobs}", file=sys.stderr)
            return 2
        if args.faults:
            print("--autopilot: --faults are injected into the sim vehicle; against an external autopilot there is none", file=sys.stderr)
            return 2
        if args.drift:
            print("--autopilot: --drift is the sim vehicle's model; the external autopilot has its own estimator", file=sys.stderr)
            return 2
        if getattr(args, "vehicle_params", ""):
            print("--autopilot: --vehicle-params sets the sim vehicle; the external autopilot flies its own", file=sys.stderr)
            return 2
        try:
            ext = ExternalSettings(autopilot_url=args.autopilot, state_url=args.autopilot_state,
                                   world_offset_z_m=args.world_offset_z, connect_timeout_s=args.connect_timeout,
                                   log_dir=str(Path(args.out) / "logs"))
        except Exception as exc:
            print(f"--autopilot: {exc}", file=sys.stderr)
            return 2
    vehicle: tuple[tuple[str, float], ...] = ()
    if getattr(args, "vehicle_params", ""):
        from evaluation.identify import vehicle_overrides

        try:
            vehicle = tuple(sorted(vehicle_overrides(args.vehicle_params).items()))
        except ValueError as exc:
            print(f"--vehicle-params: {exc}", file=sys.stderr)
            return 2
    try:
        settings = EvalSettings(drift=args.drift, faults=args.faults, wind_sigma_shaft_m_s2=args.wind,
                                dropout_prob=args.dropout, max_time_s=args.max_time, algorithm=args.algorithm,
                                depth_range_m=tuple(getattr(args, "depth_range", (4.5, 8.0))),
                                start_x_range_m=tuple(getattr(args, "start_x_range", (1.0, 6.0))),
                                start_y_range_m=tuple(getattr(args, "start_y_range", (-3.0, 3.0))),
                                profile=getattr(args, "profile", "field"), latency=getattr(args, "latency", "model"),
                                vehicle=vehicle, prop_wash=not getattr(args, "no_prop_wash", False))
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
    logging.getLogger("evaluation").setLevel(logging.ERROR)
    t0 = time.monotonic()
    exit_code = None
    results: list[MissionResult] = []
    if ext is not None:
        n_ext, seed_ext = (1, int(mission_seed)) if mission_seed is not None else (args.missions, args.seed)
        progress = _Progress(n_ext, enabled=not getattr(args, "no_progress", False))

        def status(text: str) -> None:
            if progress.bar is not None:
                progress.bar.set_description_str(text[:60])

        try:
            evaluate_external(n_ext, seed_ext, settings, ext, progress=progress, status=status, results=results, record=record)
        except ExternalAutopilotError as exc:
            print(f"\n--autopilot: {exc}", file=sys.stderr)
            exit_code = 1
        except KeyboardInterrupt:
            print(f"\ninterrupted after {len(results)} mission(s)", file=sys.stderr)
            exit_code = 130
        progress.close()
        if not results:
            return exit_code if exit_code is not None else 1
    elif mission_seed is not None or record:
        sd = int(mission_seed) if mission_seed is not None else mission_seeds(1, args.seed)[0]
        results = [run_mission(sd, settings, record=record)]
    else:
        n_run = len(range(shard[0] - 1, args.missions, shard[1]))
        Path(args.out).mkdir(parents=True, exist_ok=True)
        jsonl = Path(args.out) / "missions.jsonl"
        jsonl.write_text("")
        progress = _Progress(n_run, enabled=not getattr(args, "no_progress", False), log_path=jsonl)
        try:
            results = evaluate(args.missions, args.seed, settings, jobs=args.jobs, progress=progress,
                               ray_address=getattr(args, "ray_address", ""), shard=shard)
        except ValueError as exc:
            progress.close()
            print(f"evaluate: {exc}", file=sys.stderr)
            return 2
        progress.close()
    summary = summarize(results)
    summary["seed"] = args.seed
    summary["shard"] = f"{shard[0]}/{shard[1]}"
    summary["jobs"] = args.jobs
    summary["vehicle_params"] = dict(settings.vehicle)
    summary["prop_wash"] = bool(settings.prop_wash)
    summary["wall_s_total"] = time.monotonic() - t0
    try:
        summary["table"] = write_table(results, getattr(args, "table", "") or Path(args.out) / "missions.csv")
    except OSError as exc:
        summary["table_error"] = str(exc)
    try:
        summary["figures"] = write_figures(results, args.out, plot_runs=args.plots)
    except Exception as exc:  # plots must not lose the numbers
        log.exception("writing the figures failed")
        summary["figures"] = []
        summary["figures_error"] = str(exc)
    if record:
        summary["record"] = record
    summary["runs"] = [r.to_dict() for r in results]
    _print_summary(summary, getattr(args, "json", False))
    if exit_code is not None:
        return exit_code
    return 0 if summary["success_rate"] == 1.0 else 1


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)
