"""One evaluation mission's record and result.

:class:`MissionRecord` is what the mission loop (:meth:`evaluation.evaluate.MissionHarness.run`)
measures of the true body as it flies: the states entered, the path near the shaft, the in-shaft
lateral deviation from the axis of the free space (:func:`evaluation.metrics.ladder_safe_zone_center`)
by phase and by depth, the side clearance of the airframe; and, once the mission is over, the
:class:`MissionResult` made of it and of the harness (:meth:`MissionRecord.result`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from evaluation.outcomes import Outcome, classify

__all__ = ["MissionRecord", "MissionResult"]


@dataclass(frozen=True)
class MissionResult:
    """One mission's outcome (metres, seconds; ``time_s`` simulated, ``wall_s`` on the wall clock,
    ``cpu_s`` the process's CPU time)."""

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
    outcome: str = ""
    profile: str = ""
    climbed_out: bool = False
    landing_offset_m: float = math.nan
    operator_clicks: int = 0
    operator_gave_up: bool = False
    cpu_s: float = math.nan
    detection_cpu_ms: float = math.nan  # median per frame
    descent_cpu_ms: float = math.nan
    latency: str = ""  # the nodes' work time: "model" (seeded draws) or "measured" (evaluation.profiles)
    ladder_width_m: float = math.nan
    ladder_protrusion_m: float = math.nan
    lateral_reference: str = "true axis"
    udp_late_reads: int = 0  # receives that waited for a late loopback datagram (evaluation.lockstep_udp)
    goal_error_world_m: float = math.nan  # the goal against the true axis in the world's frame (includes the estimate's drift)
    descent_goal_error_m: float = math.nan  # the goal the mission held when the descent started (refined in APPROACH/ALIGN)
    contact_detail: str = ""  # each contact: surface, state, time, position, speed
    lateral_rms_descent_m: float = math.nan  # the in-shaft lateral RMS (sewerdrone.metrics) in DESCEND only
    lateral_rms_climb_m: float = math.nan  # ... in the climb (ASCEND, ABORT) only
    climb_contacts: int = 0  # contacts while climbing (ASCEND, ABORT)
    climb_fallback: str = ""  # the climb's fallback from the top ToF camera to the flown path: "cause: reason", else ""
    error: str = ""
    index: int = 0  # the mission's place in the evaluation (its seed is the index-th of the seed sequence)
    trajectory: Any = field(default=None, repr=False, compare=False)
    scene: Any = field(default=None, repr=False, compare=False)
    depth_deviation: Any = field(default=None, repr=False, compare=False)  # (N, 2): depth below street m, deviation m

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        for k in ("trajectory", "scene", "depth_deviation"):
            d.pop(k, None)
        return d


class MissionRecord:
    """What one mission's loop measured (see the module docstring).

    Parameters
    ----------
    scene : ShaftScene
        The mission's shaft (map, relative to the take-off spot or placed at PX4's pose).
    world : sim.world.World
        Its world (for the airframe's side clearance).
    half_height_m : float
        Half the airframe's height, m (out of the shaft once its bottom is above the street).
    """

    def __init__(self, scene: Any, world: Any, half_height_m: float) -> None:
        from evaluation.metrics import ladder_safe_zone_center

        self.scene, self.world = scene, world
        self.axis = np.asarray(scene.axis_xy_m, dtype=float)
        self.safe_xy = ladder_safe_zone_center(scene)
        self.top_r = float(scene.top_radius_m)
        self.half_h = half_height_m
        self.dev: list[float] = []
        self.phase_dev: dict[str, list[float]] = {"descent": [], "climb": []}
        self.depth_dev: list[tuple[float, float]] = []
        self.clear: list[float] = []
        self.traj: list[tuple[float, ...]] = []
        self.states: list[str] = []
        self.state_log: list[tuple[float, str]] = []  # (simulator time s, state entered)
        self.reached_bottom = False
        self.climbed_out = False

    def tick(self, st: Any, sim_time_s: float) -> bool:
        """The mission's state after a tick; True when it was entered now."""
        from sewerdrone.messages import MissionStateName as S

        entered = not self.states or self.states[-1] != st.value
        if entered:
            self.states.append(st.value)
            self.state_log.append((sim_time_s, st.value))
        if st == S.AT_BOTTOM:
            self.reached_bottom = True
        return entered

    def path(self, now_s: float, p: np.ndarray, est: Any) -> None:
        """The true position ``p`` (map, m) and the estimate ``est`` at ``now_s``, kept near the shaft."""
        axis = self.axis
        if math.hypot(p[0] - axis[0], p[1] - axis[1]) < self.top_r + 0.6:
            self.traj.append((now_s, float(p[0]), float(p[1]), float(p[2]), *map(float, est)))

    def body(self, step: int, st: Any, p: np.ndarray, q_true: np.ndarray) -> None:
        """The true body after physics step ``step`` in state ``st``: out of the shaft after the bottom,
        its in-shaft deviation, and at 10 Hz its deviation by depth and its side clearance."""
        from evaluation.metrics import body_clearance_m
        from sewerdrone.messages import MissionStateName as S

        axis, safe_xy = self.axis, self.safe_xy
        if self.reached_bottom and p[2] - self.half_h > 0.0:
            self.climbed_out = True
        if p[2] < 0.0 and math.hypot(p[0] - axis[0], p[1] - axis[1]) < self.top_r + 0.2:
            d = math.hypot(p[0] - safe_xy[0], p[1] - safe_xy[1])
            self.dev.append(d)
            if st == S.DESCEND or st in (S.ASCEND, S.ABORT):
                self.phase_dev["descent" if st == S.DESCEND else "climb"].append(d)
            if step % 10 == 0:  # 10 Hz: the airframe's clearance with attitude costs ~2–5 ms a call
                self.depth_dev.append((-float(p[2]), d))
                self.clear.append(body_clearance_m(self.world, p, q_true))  # the airframe, with its attitude

    def result(
        self, h: Any, *, final: Any, p: np.ndarray, vs: Any, wall0: float, cpu0: float, fault: Any, error: str = "",
        timed_out: bool = False,
    ) -> MissionResult:
        """The mission's :class:`MissionResult` from this record and the harness ``h`` (its settings,
        profile, onboard process, operator, contacts (``h._collisions()``), ground height, take-off spot,
        node gates), given the final state, the true position ``p`` and the vehicle state ``vs`` at the
        end, the wall and CPU clocks at the start, the fault, the error and whether it timed out."""
        from sewerdrone.messages import MissionStateName as S
        from sewerdrone.metrics import TRUE_AXIS, deviation_stats, goal_error_m

        reached_bottom, climbed_out, dev, clear = self.reached_bottom, self.climbed_out, self.dev, self.clear
        traj, states, axis, top_r, depth_dev = self.traj, self.states, self.axis, self.top_r, self.depth_dev
        s, mission = h.settings, h.onboard.mission
        ground_z = h._ground_z
        collisions = h._collisions()
        landed = final == S.LANDED or bool(vs is not None and vs.landed and not vs.armed and p[2] < ground_z + 0.3 + 0.11 and p[2] > ground_z - 0.1)
        in_shaft = math.hypot(p[0] - axis[0], p[1] - axis[1]) < top_r + 0.3
        hovering_open = (not landed) and p[2] > 0.3 and not in_shaft
        goal = h.target_reply.goal_m if h.target_reply is not None else None
        # the goal is a point of the drone's frame: scored against the true axis as that frame had it then
        goal_err = goal_error_m(goal, axis + getattr(h, "goal_frame_offset", np.zeros(2)))
        goal_err_world = goal_error_m(goal, axis)
        landing_offset = float(math.hypot(p[0] - h._start_xy[0], p[1] - h._start_xy[1])) if landed else math.nan
        op = h.operator
        outcome, reason = classify(
            error=error, contacts=len(collisions), contact_surfaces=tuple(c.surface for c in collisions),
            gave_up=bool(op is not None and op.gave_up), reached_bottom=reached_bottom, climbed_out=climbed_out,
            landed=landed, landing_offset_m=landing_offset, timed_out=timed_out, safe_hover=hovering_open,
            final_state=final.value,
            # the cause that turned the mission (battery reserve, drift, no opening, ...), not its last transition
            mission_reason=(getattr(mission, "outcome_reason", "") or getattr(mission, "reason", "")) if mission is not None else "",
        )
        stats = deviation_stats(dev, TRUE_AXIS)

        def med_ms(gate: Any) -> float:
            c = getattr(gate, "cpu_s", None) if gate is not None else None
            return float(np.median(c) * 1e3) if c else math.nan

        return MissionResult(
            seed=h.seed,
            success=outcome == Outcome.SUCCESS,
            reason=reason,
            final_state=final.value,
            reached_bottom=reached_bottom,
            landed=landed,
            hovering_in_open=hovering_open,
            collisions=len(collisions),
            collision_surfaces=tuple(c.surface for c in collisions),
            goal_error_m=goal_err,
            lateral_rms_m=stats.rms_m,
            lateral_max_m=stats.max_m,
            min_clearance_m=float(min(clear)) if clear else math.inf,
            time_s=h.now_s,
            wall_s=time.perf_counter() - wall0,
            shaft_depth_m=float(h.scene.depth_m),
            radius_m=float(h.scene.min_radius_m),
            varying=len({r for _, r in h.scene.radius_nodes}) > 1,
            ladder=h.scene.ladder_bearing_rad is not None,
            drift=s.drift_on if not h.autopilot_name else False,
            start_to_shaft_m=(float(axis[0] - h._start_xy[0]), float(axis[1] - h._start_xy[1])),
            states=tuple(states),
            fault=getattr(fault, "name", "") if fault is not None else "",
            trajectory=np.asarray(traj) if traj else np.zeros((0, 7)),
            scene=h.scene,
            autopilot=h.autopilot_name,
            start_xy_m=(float(h._start_xy[0]), float(h._start_xy[1])),
            world_offset_z_m=h._world_offset_z,
            street_crossings=len(h.street_crossings),
            outcome=outcome.value,
            profile=h.profile.name,
            climbed_out=climbed_out,
            landing_offset_m=landing_offset,
            operator_clicks=len(op.clicks) if op is not None else 0,
            operator_gave_up=bool(op is not None and op.gave_up),
            cpu_s=time.process_time() - cpu0,
            detection_cpu_ms=med_ms(getattr(h, "_det_gate", None)),
            descent_cpu_ms=med_ms(getattr(h, "_desc_gate", None)),
            latency=h.settings.latency if h.profile.node_latency else "",
            ladder_width_m=float(h.scene.ladder_width_m) if h.scene.ladder_bearing_rad is not None else math.nan,
            ladder_protrusion_m=float(h.scene.ladder_protrusion_m) if h.scene.ladder_bearing_rad is not None else math.nan,
            lateral_reference=stats.reference,
            descent_goal_error_m=goal_error_m(getattr(h, "descent_goal", None),
                                              axis + getattr(h, "descent_goal_frame_offset", np.zeros(2))),
            goal_error_world_m=goal_err_world,
            udp_late_reads=int(h.udp.waits) if getattr(h, "udp", None) is not None else 0,
            contact_detail=self.contact_detail(collisions),
            error=error,
            depth_deviation=np.asarray(depth_dev) if depth_dev else np.zeros((0, 2)),
        )

    def phase_metrics(self, collisions: list, mission: Any) -> dict:
        """The descent's and the climb's lateral RMS (the same deviation, :func:`sewerdrone.metrics.deviation_stats`),
        the contacts while climbing (of ``collisions``, the simulator's) and the climb's fallback cause (top ToF →
        flown path, from ``mission``'s incidents)."""
        from sewerdrone.metrics import TRUE_AXIS, deviation_stats

        log_ = self.state_log

        def state_at(t: float) -> str:
            st = ""
            for t0, name in log_:
                if t0 <= t:
                    st = name
            return st

        incidents = getattr(mission, "incidents", []) if mission is not None else []
        fb = [f"{i.cause}: {i.reason}" for i in incidents if str(getattr(i, "cause", "")).startswith("top_tof_")]
        return dict(
            lateral_rms_descent_m=deviation_stats(self.phase_dev["descent"], TRUE_AXIS).rms_m,
            lateral_rms_climb_m=deviation_stats(self.phase_dev["climb"], TRUE_AXIS).rms_m,
            climb_contacts=sum(state_at(c.time_s) in ("ASCEND", "ABORT") for c in collisions),
            climb_fallback="; ".join(fb),
        )

    def contact_detail(self, collisions: list) -> str:
        """``surface in STATE at t s, (x, y, z) m, v m/s`` for each contact (the simulator's time)."""
        log_ = self.state_log
        out = []
        for c in collisions:
            st = next((name for t, name in reversed(log_) if t <= c.time_s), "?")
            x, y, z = c.position_m
            out.append(f"{c.surface} in {st} at {c.time_s:.1f} s, ({x:.2f}, {y:.2f}, {z:.2f}) m, {c.speed_m_s:.2f} m/s")
        return "; ".join(out)
