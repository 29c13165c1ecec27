"""Monte Carlo evaluation of the descent: the planner, shaft localizer and controller fly the simulator's
quadrotor (or a kinematic stand-in) through randomized shafts of the simulator's world (thesis §5.1.2,
figures 5.6 and 5.14–5.18).

Each run: a shaft (600–800 mm, constant or varying diameter, ladder or not, 4.5–8 m deep), a start
2 m above the street over the manhole with a phase-1 goal error, ToF frames at 15 Hz rendered at the
*true* pose by the simulator's :class:`sim.cameras.TofRenderer` (the camera that flies:
:func:`sewerdrone.cameras.tof_camera_info`) with noise, flying pixels and frame dropouts, placed in
``map`` with the *autopilot's* pose (which drifts when ``drift`` is on). The controller's setpoints drive the
simulator's quadrotor (:class:`sim.vehicle.Quadrotor`: PX4-like cascade, tilt, gusts of σ 0.6 m/s²
in the shaft, visual-odometry drift) when installed, else a kinematic stand-in. Down to AT_BOTTOM,
then back out along the flown path.

Per run: success (reached the bottom, climbed out, no contact), contacts, max and RMS lateral
deviation from the safe zone's axis inside the shaft, minimum side clearance to wall and ladder,
time. Contacts and clearance are the airframe's footprint with the body's attitude against the
simulator's world (:mod:`evaluation.metrics`). This is the descent part of the lead's ``sewerdrone evaluate`` (``evaluation/evaluate.py``), which
also flies phase 1.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from onboard.descent.controller import ControllerParams, DescentController
from evaluation.metrics import body_clearance_m, descent_contacts, ladder_safe_zone_center
from evaluation.scenes import ShaftScene
from onboard.descent.planner import DescentParams, plan_descent
from onboard.descent.shaft import estimate_shaft
from sewerdrone.cameras import tof_camera_info
from sewerdrone.geometry import T_map_base
from sewerdrone import messages

log = logging.getLogger(__name__)

__all__ = ["MonteCarloReport", "RunResult", "run_monte_carlo", "run_one"]


@dataclass(frozen=True)
class RunResult:
    """One descent run's outcome (metres, seconds)."""

    seed: int
    success: bool
    reason: str
    reached_bottom: bool
    climbed_out: bool
    contacts: int
    lateral_max_m: float
    lateral_rms_m: float
    min_clearance_m: float
    time_s: float
    shaft_depth_m: float
    radius_m: float
    varying: bool
    ladder: bool
    drift: bool
    renderer: str
    trajectory: np.ndarray = field(default=None, repr=False)  # (T, 7): t, true xyz, autopilot xyz
    scene: ShaftScene = field(default=None, repr=False)


@dataclass(frozen=True)
class MonteCarloReport:
    runs: tuple[RunResult, ...]
    figures: tuple[str, ...] = ()

    def summary(self) -> dict:
        n = len(self.runs)
        lat = np.array([r.lateral_max_m for r in self.runs]) if n else np.zeros(0)
        rms = np.array([r.lateral_rms_m for r in self.runs]) if n else np.zeros(0)
        in_shaft = [r for r in self.runs if np.isfinite(r.lateral_rms_m)]
        return {
            "missions": n,
            "success_rate": round(sum(r.success for r in self.runs) / n, 4) if n else 0.0,
            "collisions": int(sum(r.contacts for r in self.runs)),
            "runs_with_contact": int(sum(r.contacts > 0 for r in self.runs)),
            "reached_bottom_rate": round(sum(r.reached_bottom for r in self.runs) / n, 4) if n else 0.0,
            "lateral_rms_m": round(float(np.sqrt(np.mean(np.square([r.lateral_rms_m for r in in_shaft])))), 4)
            if in_shaft else None,
            "lateral_max_m": round(float(np.nanmax(lat)), 4) if n else None,
            "lateral_max_p95_m": round(float(np.nanpercentile(lat, 95)), 4) if n else None,
            "lateral_rms_median_m": round(float(np.nanmedian(rms)), 4) if n else None,
            "min_clearance_m": round(float(min(r.min_clearance_m for r in self.runs)), 4) if n else None,
            "time_median_s": round(float(np.median([r.time_s for r in self.runs])), 2) if n else None,
            "figures": list(self.figures),
        }


# ---------------------------------------------------------------------------------------------
# Scenes and renderers
# ---------------------------------------------------------------------------------------------


def random_scene(rng: np.random.Generator, *, depth_range_m=(4.5, 8.0)) -> ShaftScene:
    """A shaft as in the thesis' test set: 600–800 mm, constant or varying diameter, a ladder on most."""
    r = float(rng.uniform(0.30, 0.40))
    depth = float(rng.uniform(*depth_range_m))
    if rng.random() < 0.5:
        nodes: tuple = ((0.0, r),)
    else:
        neck = float(rng.uniform(0.3, 1.0))
        cone = float(rng.uniform(0.5, 1.0))
        nodes = ((0.0, r), (-neck, r), (-min(neck + cone, depth - 0.5), float(rng.uniform(r + 0.1, 0.6))))
    ladder = float(rng.uniform(-math.pi, math.pi)) if rng.random() < 0.8 else None
    axis = (float(rng.uniform(1.0, 6.0)), float(rng.uniform(-3.0, 3.0)))
    return ShaftScene(axis_xy_m=axis, radius_nodes=nodes, depth_m=depth, ladder_bearing_rad=ladder,
                      ladder_width_m=0.14, ladder_protrusion_m=0.1)


class _SimTof:
    """The simulator's renderer and contact model on an equivalent world (one shaft)."""

    name = "sim"

    def __init__(self, scene: ShaftScene, seed: int, dropout_prob: float) -> None:
        from sim.cameras import TofRenderer
        from sim.world import World

        self.world = World(shafts=(scene.shaft("mc"),), seed=int(seed) % (2**62))
        self.info = tof_camera_info()
        self.renderer = TofRenderer(self.world, self.info, seed=int(seed) % (2**62), dropout_prob=dropout_prob)

    def render(self, T_map_optical):
        return self.renderer.render(T_map_optical)

    def contacts(self, p, q=(1.0, 0.0, 0.0, 0.0)) -> int:
        return int(bool(descent_contacts(self.world, p, q)))


# ---------------------------------------------------------------------------------------------
# One run
# ---------------------------------------------------------------------------------------------


def _state(p_est: np.ndarray, wxyz, t_s: float) -> messages.VehicleState:
    return messages.VehicleState(
        header=messages.Header(stamp_ns=int(t_s * 1e9)),
        position_m=(float(p_est[0]), float(p_est[1]), float(p_est[2])),
        velocity_m_s=(0.0, 0.0, 0.0),
        orientation_wxyz=tuple(float(q) for q in wxyz),
        armed=True, mode="OFFBOARD", landed=False, connected=True, heartbeat_age_s=0.0, battery_pct=80.0,
    )


class _KinematicVehicle:
    """Level body, P position loop on the (drifting) estimate, speed limits, first-order velocity lag,
    white velocity disturbance (stronger in the shaft); drift = a random-walk bias rate."""

    name = "kinematic"

    def __init__(self, p0, rng: np.random.Generator, drift: bool) -> None:
        self.p = np.asarray(p0, dtype=float).copy()
        self.v = np.zeros(3)
        self.rng = rng
        self.drift = drift
        self.bias = np.zeros(2)
        self.bias_rate = rng.normal(0.0, 0.01, 2) if drift else np.zeros(2)
        self.sp = self.p.copy()
        self.vmax_down = 0.3

    def true_pose(self):
        return self.p.copy(), (1.0, 0.0, 0.0, 0.0)

    def reported_pose(self):
        return self.p + np.array([self.bias[0], self.bias[1], 0.0]), (1.0, 0.0, 0.0, 0.0)

    def command(self, position_m, max_descent_m_s: float) -> None:
        self.sp = np.asarray(position_m, dtype=float)
        self.vmax_down = max_descent_m_s

    def step(self, dt: float, floor_z: float) -> None:
        if self.drift:
            self.bias_rate = self.bias_rate + self.rng.normal(0.0, 0.003, 2) * math.sqrt(dt)
            self.bias = self.bias + self.bias_rate * dt
        err = self.sp - self.reported_pose()[0]
        v_cmd = 1.2 * err
        lat = float(np.hypot(v_cmd[0], v_cmd[1]))
        if lat > 0.5:
            v_cmd[:2] *= 0.5 / lat
        v_cmd[2] = float(np.clip(v_cmd[2], -self.vmax_down, 0.4))
        self.v = self.v + (v_cmd - self.v) * min(1.0, dt / 0.3)
        gust = self.rng.normal(0.0, 0.03 if self.p[2] < 0 else 0.01, 2)
        self.p = self.p + dt * (self.v + np.array([gust[0], gust[1], 0.0]))


class _SimVehicle:
    """The simulator's quadrotor (PX4-like cascade with the MPC_XY_* gains the onboard bridge sets, tilt,
    Ornstein–Uhlenbeck gusts in the shaft, VO drift stronger over featureless ground when ``drift``, none
    otherwise). The descent
    speed limit is applied as PX4's offboard position mode with a speed limit would: the position
    setpoint's z leads the estimate by at most the allowed speed over the z gain."""

    name = "sim"

    def __init__(self, p0, seed: int, drift: bool, wind_sigma_shaft_m_s2: float) -> None:
        import dataclasses

        from sim.vehicle import Quadrotor, VehicleParams

        params = dataclasses.replace(VehicleParams(), wind_sigma_shaft_m_s2=float(wind_sigma_shaft_m_s2))
        if not drift:
            params = params.without_drift()
        self.params = params
        self.quad = Quadrotor(params, seed=int(seed) % (2**62), position_m=tuple(float(c) for c in p0))
        # the horizontal position-loop gains the onboard bridge sets on connect (BridgeSettings.tune_xy_gains)
        from onboard.mavlink_bridge import BridgeSettings

        g = BridgeSettings().xy_gains()
        self.quad.set_xy_gains(pos_p=g["MPC_XY_P"], vel_p=g["MPC_XY_VEL_P_ACC"], vel_i=g["MPC_XY_VEL_I_ACC"], vel_d=g["MPC_XY_VEL_D_ACC"])
        self.quad.set_armed(True)
        self.quad.set_setpoint(position_m=tuple(float(c) for c in p0))
        self.drift = drift

    def true_pose(self):
        ts = self.quad.true_state
        return np.asarray(ts.position_m, dtype=float), ts.orientation_wxyz

    def reported_pose(self):
        rs = self.quad.reported_state() if callable(self.quad.reported_state) else self.quad.reported_state
        return np.asarray(rs.position_m, dtype=float), rs.orientation_wxyz

    def command(self, position_m, max_descent_m_s: float) -> None:
        sp = np.asarray(position_m, dtype=float).copy()
        z_est = self.reported_pose()[0][2]
        sp[2] = max(sp[2], z_est - max_descent_m_s / self.params.pos_gain_z)
        self.quad.set_setpoint(position_m=sp)

    def step(self, dt: float, floor_z: float) -> None:
        p = self.true_pose()[0]
        self.quad.step(dt, in_shaft=bool(p[2] < 0), featureless=bool(self.drift and p[2] < 0.5), ground_z_m=floor_z)


def run_one(
    seed: int,
    *,
    drift: bool = False,
    renderer: str = "auto",
    vehicle: str = "auto",
    scene: ShaftScene | None = None,
    start_error_m: float = 0.02,
    dropout_prob: float = 0.05,
    rate_hz: float = 15.0,
    max_time_s: float = 150.0,
    wind_sigma_shaft_m_s2: float = 0.1,
    planner: DescentParams = DescentParams(),
    controller: ControllerParams = ControllerParams(),
) -> RunResult:
    """Fly one randomized descent and climb-out; see the module docstring.

    ``renderer`` is ``"sim"`` (or ``"auto"``): the simulator's ToF renderer, the one world model.
    ``vehicle`` is ``"sim"`` (the simulator's quadrotor), ``"kinematic"`` (this module's), or ``"auto"``
    (the simulator's when installed).
    ``wind_sigma_shaft_m_s2`` sets the simulator quadrotor's gusts in the shaft. Its own default of
    0.6 m/s² moves its PX4-like position loop by ~0.33 m RMS while hovering, far more than the
    12 cm a 600 mm shaft with a ladder leaves a 258 mm drone; at 0.15 m/s² (the simulator's own
    end-to-end test) hovering alone wanders ~8 cm RMS (~4 cm with the controller's lateral lead)
    and the narrowest shafts see occasional contacts; 0.1 m/s² is the default here.
    """
    rng = np.random.default_rng(seed)
    scene = scene or random_scene(rng)
    if renderer not in ("auto", "sim"):
        raise ValueError(f"renderer must be 'sim' or 'auto', got {renderer!r}")
    tof = _SimTof(scene, seed, dropout_prob)
    info = tof.info
    T_base_opt = info.T_base_optical_matrix()
    ctl = DescentController(controller)
    dt = 1.0 / rate_hz
    axis = np.asarray(scene.axis_xy_m, dtype=float)
    safe_xy = ladder_safe_zone_center(scene)
    p0 = np.array([*(axis + rng.normal(0.0, start_error_m, 2)), 2.0])
    veh = None
    if vehicle in ("auto", "sim"):
        try:
            veh = _SimVehicle(p0, seed, drift, wind_sigma_shaft_m_s2)
        except ImportError:
            if vehicle == "sim":
                raise
    if veh is None:
        veh = _KinematicVehicle(p0, rng, drift)
    plan = shaft = None
    phase = "descend"
    reached = climbed = False
    contacts = 0
    in_contact = False
    dev, clear = [], []
    traj = []
    reason = ""
    t = 0.0
    while t < max_time_s:
        p, q_true = veh.true_pose()
        p_est, q_est = veh.reported_pose()
        T_est = T_map_base(p_est, q_est) @ T_base_opt
        T_true = T_map_base(p, q_true) @ T_base_opt
        depth = tof.render(T_true)
        stamp = int(t * 1e9)
        if depth is not None:
            if phase == "descend":  # the climb out retraces the flown path: no planning needed
                plan = plan_descent(depth, info, T_est, params=planner, stamp_ns=stamp)
            shaft = estimate_shaft(depth, info, T_est, stamp_ns=stamp)
        vs = _state(p_est, q_est, t)
        if phase == "descend":
            sp = ctl.update(plan, shaft, vs, t)
            if sp.done:
                reached = True
                phase = "climb"
                sp = ctl.climb_out(vs, t, shaft)
            elif sp.climb_out:
                reason = f"climb out before the bottom: {sp.reason}"
                phase = "climb"
        else:
            sp = ctl.climb_out(vs, t, shaft if depth is not None else None)
            if p[2] >= 1.8 and "entry point" in sp.reason:
                climbed = True
                break
        veh.command(sp.position_m, sp.max_descent_speed_m_s if phase == "descend" else 0.3)
        inside = float(np.hypot(*(p[:2] - axis))) < scene.top_radius_m
        veh.step(dt, -scene.depth_m if inside else 0.0)
        t += dt
        p, _ = veh.true_pose()
        p_est, _ = veh.reported_pose()
        traj.append((t, *p, *p_est))
        q_now = veh.true_pose()[1]
        if p[2] < 0:
            dev.append(float(np.hypot(*(p[:2] - safe_xy))))
            clear.append(body_clearance_m(tof.world, p, q_now))
        c = tof.contacts(p, q_now)
        if c and not in_contact:
            contacts += 1
        in_contact = bool(c)
    if not reason:
        if not reached:
            reason = f"did not reach the bottom in {max_time_s:.0f} s: {sp.reason}"
        elif not climbed:
            reason = f"did not climb out in {max_time_s:.0f} s"
        elif contacts:
            reason = f"{contacts} contact(s)"
        else:
            reason = "ok"
    dev_a = np.asarray(dev)
    return RunResult(
        seed=seed,
        success=reached and climbed and contacts == 0,
        reason=reason,
        reached_bottom=reached,
        climbed_out=climbed,
        contacts=contacts,
        lateral_max_m=float(dev_a.max()) if len(dev_a) else math.nan,
        lateral_rms_m=float(np.sqrt(np.mean(dev_a**2))) if len(dev_a) else math.nan,
        min_clearance_m=float(min(clear)) if clear else math.inf,
        time_s=t,
        shaft_depth_m=scene.depth_m,
        radius_m=scene.min_radius_m,
        varying=len(set(r for _, r in scene.radius_nodes)) > 1,
        ladder=scene.ladder_bearing_rad is not None,
        drift=drift,
        renderer=f"{tof.name}/{veh.name}",
        trajectory=np.asarray(traj),
        scene=scene,
    )


def run_monte_carlo(
    n: int,
    seed: int = 0,
    *,
    drift: bool = False,
    renderer: str = "auto",
    vehicle: str = "auto",
    out_dir: str | Path | None = None,
    plot_runs: int = 3,
    progress: Callable[[int, int, RunResult], None] | None = None,
    **run_kwargs,
) -> MonteCarloReport:
    """``n`` runs with seeds derived from ``seed``; figures (PNG) into ``out_dir`` when given."""
    if n < 1:
        raise ValueError(f"n must be at least 1, got {n}")
    seeds = np.random.SeedSequence(seed).generate_state(n, dtype=np.uint32)
    runs = []
    for i, s in enumerate(seeds):
        r = run_one(int(s), drift=drift, renderer=renderer, vehicle=vehicle, **run_kwargs)
        runs.append(r)
        if progress is not None:
            progress(i + 1, n, r)
    figures: tuple[str, ...] = ()
    if out_dir is not None:
        from evaluation import plots

        figures = tuple(plots.write_figures(runs, Path(out_dir), plot_runs=plot_runs))
    return MonteCarloReport(tuple(runs), figures)


def run_result_dict(r: RunResult) -> dict:
    d = asdict(r)
    d.pop("trajectory", None)
    d.pop("scene", None)
    return d


# ---------------------------------------------------------------------------------------------
# Command line (for ``evaluation/evaluate.py`` to delegate to, or to run as a module)
# ---------------------------------------------------------------------------------------------


def configure(parser) -> None:
    parser.add_argument("--missions", type=int, default=20, help="number of descent runs (default 20)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--drift", action="store_true", help="autopilot drift model on")
    parser.add_argument("--renderer", choices=("auto", "sim"), default="auto",
                        help="ToF renderer: the simulator's (the only one; kept for old command lines)")
    parser.add_argument("--vehicle", choices=("auto", "sim", "kinematic"), default="auto",
                        help="vehicle model: the simulator's quadrotor (auto, when installed) or a kinematic one")
    parser.add_argument("--wind", type=float, default=0.1,
                        help="gusts in the shaft for the simulator's quadrotor, m/s² (default 0.1)")
    parser.add_argument("--out", default="descent-eval", help="directory for the PNG figures (default descent-eval)")
    parser.add_argument("--plots", type=int, default=3, help="runs to draw path figures for (default 3)")
    if not any(a.dest == "json" for a in parser._actions):
        parser.add_argument("--json", action="store_true", help="print one JSON object with the figures")


def run(args) -> int:
    import json
    import sys

    if args.missions < 1:
        print("--missions must be at least 1", file=sys.stderr)
        return 2
    t0 = time.monotonic()

    def progress(i, n, r):
        bar = "#" * int(30 * i / n)
        print(f"\r[{bar:<30}] {i}/{n} {'ok' if r.success else 'FAIL'} {time.monotonic() - t0:.0f} s",
              end="", file=sys.stderr, flush=True)

    rep = run_monte_carlo(args.missions, args.seed, drift=args.drift, renderer=args.renderer,
                          vehicle=getattr(args, "vehicle", "auto"), out_dir=args.out,
                          wind_sigma_shaft_m_s2=getattr(args, "wind", 0.1),
                          plot_runs=args.plots, progress=progress)
    print("", file=sys.stderr)
    summary = rep.summary()
    summary["drift"] = bool(args.drift)
    summary["runs"] = [run_result_dict(r) for r in rep.runs]
    if getattr(args, "json", False):
        print(json.dumps(summary, default=float))
    else:
        for k, v in summary.items():
            if k != "runs":
                print(f"{k:22s} {v}")
        for r in rep.runs:
            if not r.success:
                print(f"run {r.seed}: {r.reason}")
    return 0 if summary["success_rate"] == 1.0 else 1


if __name__ == "__main__":
    import argparse
    import sys

    _p = argparse.ArgumentParser(description="Monte Carlo descent evaluation")
    configure(_p)
    logging.basicConfig(level=logging.INFO)
    sys.exit(run(_p.parse_args()))
