"""The worlds ``sewerdrone evaluate`` flies: ``--profile field`` (the default) and ``--profile ideal``.

``ideal`` is the world the evaluation flew before issue 13: no visual-odometry drift, the vehicle's
own gusts only, the nodes' work in zero simulated time, exact calibration (the onboard gets the
renderer's own camera infos), every ladder 0.14 m wide reaching 0.10 m from the wall, no blur, no
exposure steps, no multipath, the renderer's own ToF noise and water drops.

``field`` is the world the drone will meet (sources and numbers in ``docs/disturbances.md``):

* visual-odometry drift on (the vehicle's drift model);
* prop wash in the shaft (:class:`sim.propwash.PropWash`: wall suction and recirculation turbulence,
  sized by momentum theory), on top of the vehicle's gusts;
* late outputs (:class:`NodeLatency`): each node's work takes simulated time, the node is busy
  meanwhile (frames that arrive are kept newest-only, as the threaded node does) and its outputs
  (detections, plans, shaft estimates) reach the mission only then. The time of a frame is drawn
  (seeded, per mission and node) from the node's measured per-frame CPU time (``latency="model"``,
  the default: :data:`DETECTION_CPU_MS_Q`, :data:`DESCENT_CPU_MS_Q`), so a seed repeats exactly; or
  it is the CPU time the node measured for that very frame (``latency="measured"``, ``time.thread_time``:
  exact for the frame, but no run repeats). Every run reports the CPU times its nodes measured next
  to the model's, and warns when the model is the faster;
* calibration error drawn per mission (:func:`draw_calibration`): the onboard's camera infos differ
  from the rendering ones (focal ±2 %, principal point ±3 px, mount angles ±1°, ToF extrinsics ±5 mm);
* tracking camera: motion blur from the body's rates (8 ms exposure) and auto-exposure steps;
* ToF camera: multipath near walls and a wet floor (:mod:`sim.sensor_effects`), besides the
  renderer's flying pixels and dropouts;
* ladders 0.10–0.20 m wide, reaching 0.05–0.15 m from the wall;
* distractors at 1–3 m from the target (closed covers 0.6–0.8 m, grates, planters, dark patches,
  puddles) — see :func:`evaluation.evaluate.scene_world`.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "PROFILES",
    "Calibration",
    "DelayedDescent",
    "FieldCameras",
    "LatencyModel",
    "NodeLatency",
    "Profile",
    "draw_calibration",
    "perturbed_info",
    "profile",
]


@dataclass(frozen=True)
class Profile:
    """What a profile turns on (see the module docstring)."""

    name: str
    drift: bool
    prop_wash: bool
    node_latency: bool
    calibration_error: bool
    tracking_effects: bool
    tof_effects: bool
    ladder_width_range_m: tuple[float, float]
    ladder_protrusion_range_m: tuple[float, float]
    near_distractors: bool
    focal_error: float = 0.02
    principal_point_error_px: float = 3.0
    mount_error_rad: float = math.radians(1.0)
    tof_extrinsics_error_m: float = 0.005
    exposure_s: float = 0.008
    latency: str = "model"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


PROFILES = {
    "field": Profile("field", drift=True, prop_wash=True, node_latency=True, calibration_error=True, tracking_effects=True,
                     tof_effects=True, ladder_width_range_m=(0.10, 0.20), ladder_protrusion_range_m=(0.05, 0.15),
                     near_distractors=True),
    "ideal": Profile("ideal", drift=False, prop_wash=False, node_latency=False, calibration_error=False, tracking_effects=False,
                     tof_effects=False, ladder_width_range_m=(0.14, 0.14), ladder_protrusion_range_m=(0.10, 0.10),
                     near_distractors=False),
}


# The nodes' CPU time per frame (ms) at the quantiles LATENCY_Q, as NodeLatency measured it
# (``time.thread_time``) over field missions of seeds 1 and 4 flown side by side (738 detection and 2855
# descent-node frames; 2026-12-18, 2-core AMD EPYC at load ~3, at commit 99f7fbe: the descent node's C
# kernels in, the detection node as it flies). Re-measure with ``evaluate --latency measured --json``
# (its ``node_cpu_ms``); a run whose nodes measure slower than the model warns.
LATENCY_Q = (0.0, 0.05, 0.10, 0.25, 0.50, 0.75, 0.90, 0.95, 0.99, 1.0)
DETECTION_CPU_MS_Q = (0.1, 5.5, 7.3, 11.3, 12.4, 14.5, 16.9, 18.3, 19.5, 20.3)
DESCENT_CPU_MS_Q = (0.1, 0.4, 1.6, 2.3, 2.7, 3.1, 4.1, 4.4, 6.6, 54.2)
LATENCIES = ("model", "measured")


class LatencyModel:
    """Seeded per-frame work times (s) with the quantiles ``q_ms`` at :data:`LATENCY_Q`
    (piecewise linear between them)."""

    def __init__(self, q_ms: tuple[float, ...], rng: np.random.Generator) -> None:
        if len(q_ms) != len(LATENCY_Q) or any(b < a for a, b in zip(q_ms, q_ms[1:])) or q_ms[0] < 0:
            raise ValueError(f"q_ms must be {len(LATENCY_Q)} non-decreasing times ≥ 0 (ms), got {q_ms!r}")
        self.q_s = np.asarray(q_ms, dtype=float) / 1e3
        self.rng = rng

    def draw(self) -> float:
        return float(np.interp(self.rng.random(), LATENCY_Q, self.q_s))


def latency_summary(cpu_s: list[float], model_q_ms: tuple[float, ...]) -> dict:
    """The measured per-frame CPU times (ms) at the median and p95, beside the model's."""
    v = np.asarray(cpu_s, dtype=float) * 1e3
    model = {"median": float(np.interp(0.5, LATENCY_Q, model_q_ms)), "p95": float(np.interp(0.95, LATENCY_Q, model_q_ms))}
    if len(v) == 0:
        return {"frames": 0, "median": math.nan, "p95": math.nan, "model": model}
    return {"frames": int(len(v)), "median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "model": model}


def profile(name: str) -> Profile:
    """The profile called ``name`` (``field`` or ``ideal``); ValueError naming the choices otherwise."""
    if name not in PROFILES:
        raise ValueError(f"profile must be one of {', '.join(PROFILES)}, got {name!r}")
    return PROFILES[name]


# ---------------------------------------------------------------------------------------------
# Calibration error
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Calibration:
    """One mission's calibration error per camera: focal scale (1 + e), principal point shift (px),
    mount rotation (roll, pitch, yaw about the optical frame, rad), mount translation (m)."""

    tracking_focal: float = 1.0
    tracking_pp_px: tuple[float, float] = (0.0, 0.0)
    tracking_rot_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tof_focal: float = 1.0
    tof_pp_px: tuple[float, float] = (0.0, 0.0)
    tof_rot_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tof_xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def draw_calibration(rng: np.random.Generator, p: Profile) -> Calibration:
    """Uniform draws within the profile's bounds (exact when it has no calibration error)."""
    if not p.calibration_error:
        return Calibration()

    def u(a: float, n: int | None = None) -> Any:
        return rng.uniform(-a, a) if n is None else tuple(float(x) for x in rng.uniform(-a, a, n))

    return Calibration(
        tracking_focal=1.0 + float(u(p.focal_error)), tracking_pp_px=u(p.principal_point_error_px, 2),
        tracking_rot_rad=u(p.mount_error_rad, 3),
        tof_focal=1.0 + float(u(p.focal_error)), tof_pp_px=u(p.principal_point_error_px, 2),
        tof_rot_rad=u(p.mount_error_rad, 3), tof_xyz_m=u(p.tof_extrinsics_error_m, 3),
    )


def perturbed_info(info: Any, focal: float, pp_px: tuple[float, float], rot_rad: tuple[float, float, float],
                   xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Any:
    """``info`` (a CameraInfo) as the onboard's calibration has it: focal × ``focal``, principal point
    + ``pp_px``, the mount turned by ``rot_rad`` (about the optical x, y, z) and moved by ``xyz_m``
    (base_link)."""
    from sewerdrone.geometry import rot_x, rot_y, rot_z

    K = np.asarray(info.K, dtype=float).reshape(3, 3).copy()
    K[0, 0] *= focal
    K[1, 1] *= focal
    K[0, 2] += pp_px[0]
    K[1, 2] += pp_px[1]
    T = np.asarray(info.T_base_optical, dtype=float).reshape(4, 4).copy()
    T[:3, :3] = T[:3, :3] @ (rot_z(rot_rad[2]) @ rot_y(rot_rad[1]) @ rot_x(rot_rad[0]))
    T[:3, 3] += np.asarray(xyz_m, dtype=float)
    return dataclasses.replace(info, K=tuple(float(v) for v in K.ravel()), T_base_optical=tuple(float(v) for v in T.ravel()))


# ---------------------------------------------------------------------------------------------
# Cameras: true rendering, the onboard's infos, sensor effects
# ---------------------------------------------------------------------------------------------


class _TrueMount:
    """A renderer behind the onboard's camera info: the simulator computes ``T_map_optical`` with
    the published (calibrated) mount; this renders at the true mount instead, then applies effects."""

    def __init__(self, inner: Any, T_pub: np.ndarray, T_true: np.ndarray, effect: Any = None) -> None:
        from sewerdrone.geometry import invert_transform

        self.inner = inner
        self._fix = invert_transform(T_pub) @ T_true
        self.effect = effect

    def render(self, T_map_optical: np.ndarray) -> Any:
        T = np.asarray(T_map_optical, dtype=float) @ self._fix
        if self.effect is None:
            return self.inner.render(T)
        return self.effect(self.inner, T)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


class FieldCameras:
    """Builds the :class:`sim.runner.SimCameras` of a mission: the renderers on the true camera
    infos, the onboard's (published) infos with the calibration error, the field's sensor effects.

    ``state()`` -> ``(t_s, angular_rate_rad_s, speed_m_s)`` of the true body, for the motion blur.
    """

    def __init__(self, world: Any, sim_settings: Any, p: Profile, cal: Calibration, rng: np.random.Generator, state: Any) -> None:
        from sim import cameras
        from sim.runner import SimCameras
        from sim.sensor_effects import ExposureSteps, TofEffects

        ti = cameras.tracking_camera_info()
        fi = cameras.tof_camera_info(rate_hz=sim_settings.tof_rate_hz if sim_settings.tof_rate_hz > 0 else 15.0)
        self.true_tracking_info, self.true_tof_info = ti, fi
        pub_t = perturbed_info(ti, cal.tracking_focal, cal.tracking_pp_px, cal.tracking_rot_rad)
        pub_f = perturbed_info(fi, cal.tof_focal, cal.tof_pp_px, cal.tof_rot_rad, cal.tof_xyz_m)
        self.profile = p
        self._rng = rng
        self._state = state
        self._exposure = ExposureSteps(rng) if p.tracking_effects else None
        tr = cameras.TrackingRenderer(world, ti, noise=sim_settings.tracking_noise, seed=sim_settings.seed)
        tof = cameras.TofRenderer(world, fi, seed=sim_settings.seed + 1, dropout_prob=sim_settings.tof_dropout_prob,
                                  noise=sim_settings.tof_noise)
        # the top ToF camera (the same model, looking up): the bottom one's calibration error draws, multipath
        from sewerdrone.cameras import top_tof_camera_info

        ui = top_tof_camera_info(rate_hz=fi.rate_hz)
        pub_u = perturbed_info(ui, cal.tof_focal, cal.tof_pp_px, cal.tof_rot_rad, cal.tof_xyz_m)
        top = cameras.TofRenderer(world, ui, seed=sim_settings.seed + 2, dropout_prob=sim_settings.tof_dropout_prob,
                                  noise=sim_settings.tof_noise)
        # the ToF effects in place on the renderers' frames (C kernels when built): the bottom camera's
        # multipath, wet floor and range, the top one's multipath and range (both the same model)
        valid_m = (fi.depth_min_m, fi.depth_max_m)
        self._tof_fx = TofEffects((tof.height, tof.width), valid_m, wet=True)
        self._top_fx = TofEffects((top.height, top.width), valid_m, wet=False)
        self.blur_px: list[float] = []
        self.cameras = SimCameras(
            tracking_info=pub_t, tof_info=pub_f,
            tracking=_TrueMount(tr, pub_t.T_base_optical_matrix(), ti.T_base_optical_matrix(),
                                self._tracking_effect if p.tracking_effects else None),
            tof=_TrueMount(tof, pub_f.T_base_optical_matrix(), fi.T_base_optical_matrix(),
                           self._tof_effect if p.tof_effects else None),
            tof_top_info=pub_u,
            tof_top=_TrueMount(top, pub_u.T_base_optical_matrix(), ui.T_base_optical_matrix(),
                               self._top_tof_effect if p.tof_effects else None),
        )

    def _tracking_effect(self, inner: Any, T: np.ndarray) -> Any:
        from sim.sensor_effects import motion_blur_px

        t_s, w, v = self._state()
        focal = float(self.true_tracking_info.K[0])
        rng_m = max(1.0, float(T[2, 3]) / 0.7)  # ~ the slant range to the street in front
        blur = min(motion_blur_px(focal, self.profile.exposure_s, w, v, rng_m), 100.0)
        self.blur_px.append(blur)
        return inner.render(T, exposure=self._exposure.factor(t_s), motion_blur_px=blur)

    def _tof_effect(self, inner: Any, T: np.ndarray) -> Any:
        """The bottom ToF's field effects: multipath, the wet floor, then its range
        (:class:`sim.sensor_effects.TofEffects`, on the rendered frame)."""
        depth = inner.render(T)
        if depth is None:
            return None
        return self._tof_fx.apply(depth, self._rng)

    def _top_tof_effect(self, inner: Any, T: np.ndarray) -> Any:
        """The top ToF's field effects: multipath (no wet floor above it), then its range."""
        depth = inner.render(T)
        return None if depth is None else self._top_fx.apply(depth)


# ---------------------------------------------------------------------------------------------
# Late outputs: the nodes' work takes simulated time
# ---------------------------------------------------------------------------------------------


class _DelayLink:
    """The node's link, whose publications made while the harness times the node's work on its
    thread are held until the work's simulated end; others go straight through."""

    def __init__(self, link: Any, gate: "NodeLatency") -> None:
        self._link = link
        self._gate = gate

    def publish(self, k: str, msg: Any, **kw: Any) -> Any:
        if self._gate.capturing():
            self._gate.held.append(("pub", k, msg, kw))
            return None
        return self._link.publish(k, msg, **kw)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._link, name)


class DelayedDescent:
    """What the mission reads of the descent node (``latest_plan``, ``latest_shaft``, ``latest_ascent_plan``) as of the end
    of the node's simulated work; everything else is the node's."""

    def __init__(self, node: Any) -> None:
        self._node = node
        self._plan = node.latest_plan()
        self._shaft = node.latest_shaft() if hasattr(node, "latest_shaft") else None
        self._ascent = node.latest_ascent_plan() if hasattr(node, "latest_ascent_plan") else None

    def release(self) -> None:
        self._plan = self._node.latest_plan()
        self._shaft = self._node.latest_shaft() if hasattr(self._node, "latest_shaft") else None
        self._ascent = self._node.latest_ascent_plan() if hasattr(self._node, "latest_ascent_plan") else None

    def latest_ascent_plan(self) -> Any:
        return self._ascent

    def latest_plan(self) -> Any:
        return self._plan

    def latest_shaft(self) -> Any:
        return self._shaft

    def __getattr__(self, name: str) -> Any:
        return getattr(self._node, name)


class NodeLatency:
    """One node's work on the simulated clock: :meth:`run` does the node's pending frame when the
    node is free, measures its CPU time (``time.thread_time``) and holds its outputs until ``now +``
    the frame's work time: ``model.draw()`` when a :class:`LatencyModel` is given (repeatable), else the
    CPU time measured; :meth:`poll` releases them when due. ``enabled=False``: immediate (zero time)."""

    def __init__(self, node: Any, *, enabled: bool, descent: DelayedDescent | None = None,
                 model: LatencyModel | None = None) -> None:
        self.node = node
        self.enabled = enabled
        self.descent = descent
        self.model = model
        self.held: list = []
        self._thread = threading.get_ident()
        self._capturing = False
        self._busy_until = -math.inf
        self._pending: list[tuple[float, list]] = []
        self.cpu_s: list[float] = []
        if enabled and hasattr(node, "link"):
            node.link = _DelayLink(node.link, self)

    def capturing(self) -> bool:
        return self._capturing and threading.get_ident() == self._thread

    def run(self, now_s: float, work: Any) -> None:
        """``work()`` (the node's ``process_pending``) at ``now_s`` if the node is free."""
        if not self.enabled:
            work()
            if self.descent is not None:
                self.descent.release()
            return
        if now_s < self._busy_until:
            return
        pending = getattr(self.node, "has_pending", None)
        if pending is not None and not pending() and not self.held:
            work()  # no frame: the node's bookkeeping only (nothing to time: time.thread_time costs
            return  # 0.4 ms a call in a mission's process here, called at every physics step)
        self._capturing = True
        c0 = time.thread_time()
        try:
            did = work()
        finally:
            self._capturing = False
        cpu = time.thread_time() - c0
        if not did and not self.held:
            return
        self.cpu_s.append(cpu)
        work_s = self.model.draw() if self.model is not None else cpu
        self._busy_until = now_s + work_s
        self._pending.append((now_s + work_s, self.held))
        self.held = []
        self.poll(now_s)

    def poll(self, now_s: float) -> None:
        while self._pending and self._pending[0][0] <= now_s:
            _, items = self._pending.pop(0)
            for _kind, k, msg, kw in items:
                self.node.link._link.publish(k, msg, **kw)
            if self.descent is not None:
                self.descent.release()
