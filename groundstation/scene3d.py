"""The 3D view (viser): drone pose and trail, manholes, the shaft with its ladder, the safe zone, the
planned descent path and the waypoints reached, the ToF point cloud and the tracking camera's frustum.

viser runs its own websocket server on 127.0.0.1 (a free port by default); the browser never talks
to it directly: FastAPI serves viser's client build under ``/viser/`` and relays the websocket at
``/viser-ws`` behind the operator's token (:mod:`groundstation.api.scene`). viser has no
authentication and lets any client ask for a public share tunnel: the share button is hidden and
the request is disabled on the server.

All updates come from the ground station's processing thread (:class:`GroundStationState`), never
from a Zenoh callback. The scene has a budget so the 3D view never costs the camera (each update is
a message every browser must apply and redraw): the pose at 2.5 Hz, the flown path once a second as one
line object of at most ``trail_max_points`` points, the ToF cloud once a second decimated to at most
``cloud_max_points`` points, a known manhole at most once a second, the plan twice, everything else
only when it changed. Periods fall on the clock's boundaries, so what falls due together reaches the
browser as one burst (one redraw); a hovering drone's pose and ToF cloud are re-sent only past a
2 cm / 2° deadband. The browser side of the budget (render on change) is
``groundstation/ui/budget3d.js``. Labels are placed so they do not overlap.
"""

from __future__ import annotations

import contextlib
import logging
import math
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sewerdrone import messages as m
from sewerdrone.airframe import AIRFRAME

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SceneParams:
    """Defaults for what the drone did not measure.

    ``shaft_radius_m`` (a 600 mm shaft) and ``shaft_depth_m`` draw the shaft around the target until
    a ShaftEstimate gives the radius; ``safe_zone_radius_m`` is the thesis' 120 mm safe zone;
    ``reached_tolerance_m`` how close the drone must pass a waypoint to count it as reached.
    """

    shaft_radius_m: float = 0.30
    shaft_depth_m: float = 4.5
    ladder_width_m: float = 0.40
    ladder_depth_m: float = 0.14
    safe_zone_radius_m: float = 0.12
    reached_tolerance_m: float = 0.15
    pose_period_s: float = 0.4
    # a hovering drone's pose is re-sent only when it moved by more than these (a pixel or two at the
    # 3D view's scale, ~1.5 cm a pixel across 10 m) or after pose_refresh_s: every update is a redraw
    # in every browser
    pose_deadband_m: float = 0.02
    pose_deadband_deg: float = 2.0
    pose_refresh_s: float = 2.0
    trail_period_s: float = 1.0
    trail_max_points: int = 400
    cloud_period_s: float = 1.0
    cloud_refresh_s: float = 3.0  # the cloud of a drone that stays within the pose deadband
    plan_period_s: float = 0.5
    manhole_period_s: float = 1.0  # a known manhole redrawn at most this often (a new one at once)
    survey_period_s: float = 0.2  # ToF frames fused into the live survey at most this often
    survey_draw_period_s: float = 1.0
    survey_max_points: int = 80_000
    cloud_stride_px: int = 2
    cloud_max_points: int = 1500
    label_gap_m: float = 0.22


def _same_slot(t_s: float, last_s: float, period_s: float) -> bool:
    """Whether ``t_s`` and ``last_s`` fall in one slot of the clock cut every ``period_s`` (never with a
    period ≤ 0)."""
    return period_s > 0 and math.floor(t_s / period_s) == math.floor(last_s / period_s)


def viser_client_dir() -> Path:
    """The viser client build shipped in the wheel (``viser/client/build``)."""
    import viser

    return Path(viser.__file__).resolve().parent / "client" / "build"


def viser_version() -> str:
    import viser

    return str(viser.__version__)


def circle_segments(center_m: np.ndarray, radius_m: float, n: int = 48) -> np.ndarray:
    """(n, 2, 3) line segments of a horizontal circle."""
    a = np.linspace(0.0, 2 * math.pi, n + 1)
    pts = np.stack([center_m[0] + radius_m * np.cos(a), center_m[1] + radius_m * np.sin(a),
                    np.full_like(a, center_m[2])], axis=1)
    return np.stack([pts[:-1], pts[1:]], axis=1)


def cylinder_wireframe(axis_xy_m: tuple[float, float], top_z_m: float, bottom_z_m: float, radius_m: float, *,
                       rings: int = 10, verticals: int = 12) -> np.ndarray:
    """(N, 2, 3) segments of a vertical cylinder: ``rings`` circles and ``verticals`` generators."""
    segs = []
    for z in np.linspace(top_z_m, bottom_z_m, max(rings, 2)):
        segs.append(circle_segments(np.array([axis_xy_m[0], axis_xy_m[1], z]), radius_m))
    for a in np.linspace(0.0, 2 * math.pi, verticals, endpoint=False):
        x, y = axis_xy_m[0] + radius_m * math.cos(a), axis_xy_m[1] + radius_m * math.sin(a)
        segs.append(np.array([[[x, y, top_z_m], [x, y, bottom_z_m]]]))
    return np.concatenate(segs, axis=0)


def ladder_segments(axis_xy_m: tuple[float, float], radius_m: float, bearing_rad: float, top_z_m: float,
                    bottom_z_m: float, *, width_m: float = 0.40, standoff_m: float = 0.14,
                    rung_step_m: float = 0.30) -> np.ndarray:
    """(N, 2, 3) segments of a ladder on the shaft wall at ``bearing_rad`` (two rails and rungs)."""
    radial = np.array([math.cos(bearing_rad), math.sin(bearing_rad), 0.0])
    tangent = np.array([-radial[1], radial[0], 0.0])
    base = np.array([axis_xy_m[0], axis_xy_m[1], 0.0]) + radial * max(radius_m - standoff_m, 0.05)
    top, bottom = np.array([0, 0, top_z_m]), np.array([0, 0, bottom_z_m])
    half = tangent * (width_m / 2)
    segs = [[base - half + top, base - half + bottom], [base + half + top, base + half + bottom]]
    z = top_z_m - rung_step_m
    while z > bottom_z_m:
        segs.append([base - half + np.array([0, 0, z]), base + half + np.array([0, 0, z])])
        z -= rung_step_m
    return np.asarray(segs, dtype=float)


def tof_points_map(depth_m: np.ndarray, info: m.CameraInfo, T_map_base: np.ndarray, *, stride: int = 2) -> np.ndarray:
    """(N, 3) float32 points in ``map`` from a ToF depth image (depth = optical z, NaN invalid)."""
    from sewerdrone.geometry import transform_points

    K = info.K_matrix()
    d = depth_m[::stride, ::stride]
    v, u = np.mgrid[0 : depth_m.shape[0] : stride, 0 : depth_m.shape[1] : stride]
    ok = np.isfinite(d) & (d > 0)
    z = d[ok].astype(float)
    x = (u[ok] - K[0, 2]) / K[0, 0] * z
    y = (v[ok] - K[1, 2]) / K[1, 1] * z
    pts_opt = np.stack([x, y, z], axis=1)
    T_map_optical = T_map_base @ info.T_base_optical_matrix()
    return transform_points(T_map_optical, pts_opt).astype(np.float32)


def decimate(points: np.ndarray, max_points: int) -> np.ndarray:
    """At most ``max_points`` rows of ``points``, evenly spread, keeping the first and the last."""
    n = len(points)
    if max_points < 2:
        raise ValueError(f"max_points must be ≥ 2, got {max_points}")
    if n <= max_points:
        return points
    idx = np.unique(np.linspace(0, n - 1, max_points).round().astype(int))
    return points[idx]


def place_label(anchor_m: np.ndarray, taken_m: list[np.ndarray], *, gap_m: float = 0.22,
                radius_m: float = 0.6) -> np.ndarray:
    """Where a label anchored at ``anchor_m`` goes so it does not cover the labels at ``taken_m``:
    raised by ``gap_m`` steps until no label within ``radius_m`` horizontally is closer than ``gap_m``
    vertically."""
    p = np.asarray(anchor_m, float).copy()
    for _ in range(50):
        clash = any(np.hypot(*(p[:2] - q[:2])) < radius_m and abs(p[2] - q[2]) < gap_m for q in taken_m)
        if not clash:
            return p
        p[2] += gap_m
    return p


def _height_colors(z_m: np.ndarray) -> np.ndarray:
    t = np.clip((z_m + 5.0) / 7.0, 0.0, 1.0)[:, None]
    low, high = np.array([40, 90, 255]), np.array([255, 200, 40])
    return (low * (1 - t) + high * t).astype(np.uint8)


class Scene3D:
    """A viser server holding the 3D scene of every drone (nodes under ``/drones/<drone_id>/``).

    Parameters
    ----------
    port : int
        Port of viser's own websocket server on 127.0.0.1 (0 = a free port); see :attr:`port`.
    params : SceneParams
        Defaults and throttling.
    """

    def __init__(self, *, port: int = 0, params: SceneParams = SceneParams()) -> None:
        import viser

        self.params = params
        ws_log = logging.getLogger("websockets.server")
        if ws_log.level == logging.NOTSET:
            ws_log.setLevel(logging.WARNING)  # viser's "server listening" lines
        # viser prints a banner on stdout; keep stdout clean for `--json` tools.
        with contextlib.redirect_stdout(sys.stderr):
            self.server = viser.ViserServer(host="127.0.0.1", port=int(port), label="sewerdrone", verbose=False)
        # No public share tunnels, whatever a client asks (the handler looks the method up per call).
        self.server.request_share_url = _refuse_share  # type: ignore[method-assign]
        self.server.gui.configure_theme(show_share_button=False, show_logo=False)
        self.port = int(self.server.get_port())
        self.version = viser.__version__
        self._lock = threading.Lock()
        self._last: dict[tuple[str, str], float] = {}
        self._drones: dict[str, dict[str, Any]] = {}
        self.sent: dict[str, int] = {}  # scene messages sent, per kind (the budget's own count)
        self.server.scene.set_up_direction("+z")
        # Shadows draw the scene again from the light for every frame (cascaded maps), for a scene of
        # lines and points that casts none worth seeing: in software WebGL they cost ~20 % of the 3D view.
        self.server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        self.server.scene.add_grid("/ground", width=20.0, height=20.0, cell_size=1.0, position=(0.0, 0.0, 0.0))
        self.server.scene.add_frame("/map", axes_length=0.5, axes_radius=0.01)
        self.server.initial_camera.position = (-4.0, -4.0, 3.0)
        self.server.initial_camera.look_at = (0.0, 0.0, -1.0)
        self.updates = 0

    def close(self) -> None:
        with contextlib.redirect_stdout(sys.stderr):
            try:
                self.server.stop()
            except Exception:
                log.exception("stopping viser failed")

    # -- helpers ----------------------------------------------------------------------------

    def _due(self, drone_id: str, kind: str, period_s: float) -> bool:
        """Once per ``period_s``, on the clock's boundaries (multiples of the period): kinds of one period
        fall due together, so their messages reach the browser in one burst and cost it one redraw."""
        now = time.monotonic()
        k = (drone_id, kind)
        if _same_slot(now, self._last.get(k, -1e9), period_s):
            return False
        self._last[k] = now
        return True

    def _moved_due(self, drone_id: str, kind: str, pos: Any, wxyz: Any, period_s: float, refresh_s: float) -> bool:
        """Due once per ``period_s`` (on the clock's boundaries, as :meth:`_due`), and then only if the drone
        moved past the pose deadband since ``kind`` was last sent, or ``refresh_s`` passed."""
        p = self.params
        now = time.monotonic()
        k = (drone_id, kind)
        last_t = self._last.get(k, -1e9)
        if _same_slot(now, last_t, period_s):
            return False
        pos, wxyz = np.asarray(pos, float), np.asarray(wxyz, float)
        d = self._d(drone_id)
        sent = d.get(f"sent_{kind}")
        if sent is not None and now - last_t < refresh_s:
            q0, q1 = sent[1] / np.linalg.norm(sent[1]), wxyz / np.linalg.norm(wxyz)
            turned_deg = math.degrees(2.0 * math.acos(min(1.0, abs(float(np.dot(q0, q1))))))
            if float(np.linalg.norm(pos - sent[0])) < p.pose_deadband_m and turned_deg < p.pose_deadband_deg:
                return False
        self._last[k] = now
        d[f"sent_{kind}"] = (pos.copy(), wxyz.copy())
        return True

    def _d(self, drone_id: str) -> dict[str, Any]:
        return self._drones.setdefault(drone_id, {"manholes": {}, "reached": [], "target": None, "plan": None,
                                                  "shaft": None, "drawn_shaft": None, "labels": {},
                                                  "trail_n": 0})

    def _count(self, kind: str) -> None:
        self.sent[kind] = self.sent.get(kind, 0) + 1

    def _label(self, drone_id: str, name: str, text: str, anchor_m: np.ndarray) -> None:
        """A label that does not overlap the drone's other labels (placed once per name and text)."""
        d = self._d(drone_id)
        old = d["labels"].get(name)
        if old is not None and old[0] == text and np.linalg.norm(old[1] - anchor_m) < 0.01:
            return
        taken = [pos for n, (_t, _a, pos) in d["labels"].items() if n != name]
        pos = place_label(anchor_m, taken, gap_m=self.params.label_gap_m)
        d["labels"][name] = (text, np.asarray(anchor_m, float), pos)
        self.server.scene.add_label(f"/drones/{drone_id}/{name}", text, position=tuple(pos), anchor="bottom-left")
        self._count("label")

    def reset(self, drone_id: str) -> None:
        """Forget and remove everything drawn for ``drone_id`` (a replay seek rebuilds it as of then)."""
        with self._lock:
            self._drones.pop(drone_id, None)
            for k in [k for k in self._last if k[0] == drone_id]:
                del self._last[k]
            try:
                self.server.scene.remove_by_name(f"/drones/{drone_id}")
            except Exception:
                log.exception("removing the 3D scene of %s failed", drone_id)

    # -- entry point (processing thread) ----------------------------------------------------

    def update(self, drone_id: str, kind: str, msg: Any, state: Any) -> None:
        """Apply one update: kinds ``pose``, ``manholes``, ``plan``, ``shaft``, ``mission``, ``target``, ``tof``."""
        with self._lock:
            fn = getattr(self, f"_update_{kind}", None)
            if fn is None:
                return
            fn(drone_id, msg, state)
            self.updates += 1

    def _update_pose(self, drone_id: str, msg: m.VehicleState, state: Any) -> None:
        from sewerdrone.geometry import T_map_base, matrix_to_quat_wxyz

        p = self.params
        root = f"/drones/{drone_id}"
        pos, wxyz = np.asarray(msg.position_m, float), np.asarray(msg.orientation_wxyz, float)
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(wxyz)) and np.linalg.norm(wxyz) > 0.5):
            return
        d = self._d(drone_id)
        if self._moved_due(drone_id, "pose", pos, wxyz, p.pose_period_s, p.pose_refresh_s):
            body = d.get("body")
            if body is None:
                d["body"] = body = self.server.scene.add_frame(f"{root}/base_link", axes_length=0.3, axes_radius=0.01)
                # the airframe's footprint with its propellers, over its height (sewerdrone.airframe)
                verts, faces = AIRFRAME.mesh()
                self.server.scene.add_mesh_simple(f"{root}/base_link/body", verts, faces, color=(230, 80, 30),
                                                  opacity=0.8)
                self.server.scene.add_label(f"{root}/base_link/label", drone_id, position=(0.0, 0.0, 0.25))
            body.position, body.wxyz = tuple(pos), tuple(wxyz / np.linalg.norm(wxyz))
            self._count("pose")
            with state.locked():
                data = state.data(drone_id)
                info = data.tracking_info if data is not None else None
            if info is not None:
                T = T_map_base(pos, wxyz) @ info.T_base_optical_matrix()
                K = info.K_matrix()
                fov = 2.0 * math.atan(info.height / (2.0 * K[1, 1]))
                fr = d.get("frustum")
                if fr is None:
                    d["frustum"] = fr = self.server.scene.add_camera_frustum(
                        f"{root}/tracking_camera", fov=fov, aspect=info.width / info.height, scale=0.25,
                        thickness=0.008, color=(40, 160, 255))
                fr.position, fr.wxyz = tuple(T[:3, 3]), tuple(matrix_to_quat_wxyz(T[:3, :3]))
            # waypoints reached by the drone
            plan = d.get("plan")
            if plan is not None:
                for w in plan.waypoints_m:
                    wp = np.asarray(w, float)
                    if np.linalg.norm(wp - pos) <= p.reached_tolerance_m and not any(
                        np.linalg.norm(wp - r) < 0.05 for r in d["reached"]
                    ):
                        d["reached"].append(wp)
                        pts = np.asarray(d["reached"], dtype=np.float32)
                        self.server.scene.add_point_cloud(f"{root}/reached", pts, (40, 220, 90), point_size=0.05,
                                                          precision="float32", point_shape="circle")
        if self._due(drone_id, "trail", p.trail_period_s):
            with state.locked():
                data = state.data(drone_id)
                trail = np.asarray(list(data.trail_m), dtype=float) if data is not None else np.zeros((0, 3))
            self._draw_trail(drone_id, trail)

    def _draw_trail(self, drone_id: str, trail: np.ndarray, *, force: bool = False) -> None:
        """The flown path: one line object, decimated, redrawn only when it grew."""
        d = self._d(drone_id)
        if len(trail) < 2 or (len(trail) == d["trail_n"] and not force):
            return
        d["trail_n"] = len(trail)
        pts = decimate(trail, self.params.trail_max_points)
        segs = np.stack([pts[:-1], pts[1:]], axis=1)
        self.server.scene.add_line_segments(f"/drones/{drone_id}/trail", segs, (250, 170, 30), thickness=0.01)
        self._count("trail")

    def rebuild_trail(self, drone_id: str, trail: np.ndarray) -> None:
        """Draw the flown path ``trail`` ((N, 3) map) now (a replay seek)."""
        with self._lock:
            self._draw_trail(drone_id, np.asarray(trail, float).reshape(-1, 3), force=True)

    def _update_manholes(self, drone_id: str, msg: m.Detections, state: Any) -> None:
        root = f"/drones/{drone_id}/manholes"
        d = self._d(drone_id)
        for mh in msg.manholes:
            if not mh.confirmed or mh.track_id <= 0:
                continue
            c = np.asarray(mh.center_map_m, float)
            if not np.all(np.isfinite(c)) or not (0.05 < mh.diameter_m < 5.0):
                continue
            old = d["manholes"].get(mh.track_id)
            if old is not None and np.linalg.norm(old[0] - c) < 0.01 and abs(old[1] - mh.diameter_m) < 0.01:
                continue
            if old is not None and not self._due(drone_id, f"manhole{mh.track_id}", self.params.manhole_period_s):
                continue  # a tracked manhole's estimate wanders by centimetres at the detector's rate
            d["manholes"][mh.track_id] = (c, mh.diameter_m)
            self.server.scene.add_line_segments(f"{root}/{mh.track_id}", circle_segments(c, mh.diameter_m / 2),
                                                (255, 60, 200), thickness=0.015)
            self._count("manhole")
            self._label(drone_id, f"manholes/{mh.track_id}_label", f"#{mh.track_id} {mh.diameter_m * 1000:.0f} mm",
                        c + np.array([0.0, 0.0, 0.1]))

    def _update_plan(self, drone_id: str, msg: m.DescentPlan, state: Any) -> None:
        root = f"/drones/{drone_id}"
        d = self._d(drone_id)
        d["plan"] = msg
        wps = np.asarray(msg.waypoints_m, dtype=float).reshape(-1, 3)
        if not msg.ok or len(wps) == 0:
            return
        key = tuple(np.round(wps, 2).ravel())
        if key == d.get("drawn_plan") or not self._due(drone_id, "plan", self.params.plan_period_s):
            return  # unchanged (the planner repeats itself at the ToF rate), or redrawn just now
        d["drawn_plan"] = key
        self._count("plan")
        start = np.asarray(msg.drone_position_m, float).reshape(1, 3)
        path = np.concatenate([start, wps], axis=0) if np.all(np.isfinite(start)) else wps
        if len(path) >= 2:
            segs = np.stack([path[:-1], path[1:]], axis=1)
            self.server.scene.add_line_segments(f"{root}/plan/path", segs, (255, 120, 0), thickness=0.012)
        self.server.scene.add_point_cloud(f"{root}/plan/waypoints", wps.astype(np.float32), (255, 120, 0),
                                          point_size=0.04, precision="float32", point_shape="diamond")

    def _update_shaft(self, drone_id: str, msg: m.ShaftEstimate, state: Any) -> None:
        d = self._d(drone_id)
        if msg.ok:
            d["shaft"] = msg
            self._draw_shaft(drone_id)

    def _update_mission(self, drone_id: str, msg: m.MissionState, state: Any) -> None:
        if msg.target_m is not None:
            self._set_target(drone_id, np.asarray(msg.target_m, float))

    def _update_target(self, drone_id: str, msg: m.TargetReply, state: Any) -> None:
        if msg.goal_m is not None:
            self._set_target(drone_id, np.asarray(msg.goal_m, float))

    def _set_target(self, drone_id: str, goal: np.ndarray) -> None:
        if not np.all(np.isfinite(goal)):
            return
        d = self._d(drone_id)
        if d["target"] is not None and np.linalg.norm(d["target"] - goal) < 0.005:
            return
        d["target"] = goal
        self.server.scene.add_icosphere(f"/drones/{drone_id}/goal", radius=0.06, color=(255, 30, 30),
                                        position=tuple(goal))
        self._count("goal")
        self._label(drone_id, "goal_label", "GOAL", goal + np.array([0.0, 0.0, 0.1]))
        self._draw_shaft(drone_id)

    def _draw_shaft(self, drone_id: str) -> None:
        p = self.params
        d = self._d(drone_id)
        goal = d["target"]
        shaft: m.ShaftEstimate | None = d["shaft"]
        if goal is None and shaft is None:
            return
        if goal is not None:
            axis, top = (float(goal[0]), float(goal[1])), float(goal[2])
        else:
            axis, top = (float(shaft.axis_xy_m[0]), float(shaft.axis_xy_m[1])), 0.0
        radius = shaft.radius_m if shaft is not None and 0.1 < shaft.radius_m < 3.0 else p.shaft_radius_m
        bearing = shaft.ladder_bearing_rad if shaft is not None and shaft.ladder_bearing_rad is not None else 0.0
        # the ladder as far in from the wall as the ToF measured it (a plausible value), else the default
        inset = getattr(shaft, "ladder_inset_m", None) if shaft is not None else None
        standoff = float(inset) if inset is not None and 0.01 <= inset <= 0.5 * radius else p.ladder_depth_m
        key = (round(axis[0], 3), round(axis[1], 3), round(top, 3), round(radius, 3), round(bearing, 3), round(standoff, 2))
        if d["drawn_shaft"] == key:
            return
        d["drawn_shaft"] = key
        bottom = top - p.shaft_depth_m
        root = f"/drones/{drone_id}/shaft"
        self.server.scene.add_line_segments(f"{root}/wall", cylinder_wireframe(axis, top, bottom, radius),
                                            (70, 70, 90), thickness=0.01)
        self.server.scene.add_line_segments(
            f"{root}/ladder", ladder_segments(axis, radius, bearing, top, bottom, width_m=p.ladder_width_m,
                                              standoff_m=standoff), (200, 200, 60), thickness=0.01)
        self.server.scene.add_line_segments(
            f"{root}/safe_zone", cylinder_wireframe(axis, top + 2.0, bottom, p.safe_zone_radius_m, rings=8,
                                                    verticals=6), (60, 220, 90), thickness=0.004)

    def _update_tof(self, drone_id: str, msg: tuple[m.Image, np.ndarray], state: Any) -> None:
        from sewerdrone.geometry import T_map_base

        _, depth = msg
        with state.locked():
            data = state.data(drone_id)
            info = data.tof_info if data is not None else None
            vehicle = data.vehicle if data is not None else None
        if info is None or vehicle is None or (info.height, info.width) != depth.shape:
            return
        self._grow_survey(drone_id, depth, info, vehicle)
        if not self._moved_due(drone_id, "cloud", vehicle.position_m, vehicle.orientation_wxyz,
                               self.params.cloud_period_s, self.params.cloud_refresh_s):
            return  # once a second, and a still drone's (a hover's) only every cloud_refresh_s
        pts = tof_points_map(depth, info, T_map_base(vehicle.position_m, vehicle.orientation_wxyz),
                             stride=self.params.cloud_stride_px)
        if len(pts) == 0:
            return
        pts = decimate(pts, self.params.cloud_max_points)
        self._count("cloud")
        self.server.scene.add_point_cloud(f"/drones/{drone_id}/tof_cloud", pts, _height_colors(pts[:, 2]),
                                          point_size=0.02, precision="float32")


    def _grow_survey(self, drone_id: str, depth: np.ndarray, info: m.CameraInfo, vehicle: m.VehicleState) -> None:
        """The shaft survey growing live: ToF frames fused at the drone's pose, shifted by the newest shaft
        axis (:class:`onboard.descent.survey.SurveyCloud`), drawn in ``map`` under ``.../survey``. A new
        shaft (an axis 0.5 m from the survey's) starts a new survey."""
        from onboard.descent.survey import SurveyCloud
        from sewerdrone.geometry import T_map_base

        d = self._d(drone_id)
        shaft: m.ShaftEstimate | None = d["shaft"]
        if shaft is None or not self._due(drone_id, "survey", self.params.survey_period_s):
            return
        axis = np.asarray(shaft.axis_xy_m, dtype=float)
        if not np.all(np.isfinite(axis)):
            return
        cloud = d.get("survey")
        if cloud is None or np.hypot(*(axis - d["survey_axis"])) > 0.5:
            cloud = d["survey"] = SurveyCloud()
            d["survey_axis"] = axis
        T = T_map_base(vehicle.position_m, vehicle.orientation_wxyz) @ info.T_base_optical_matrix()
        try:
            cloud.add_frame(depth, info, T, axis)
        except ValueError as exc:
            log.debug("survey frame of %s skipped: %s", drone_id, exc)
            return
        if not self._due(drone_id, "survey_draw", self.params.survey_draw_period_s):
            return
        pts, _counts, vertical = cloud.points()
        pts = pts[vertical]
        if len(pts) == 0:
            return
        if len(pts) > self.params.survey_max_points:
            pts = pts[np.linspace(0, len(pts) - 1, self.params.survey_max_points).astype(int)]
        shown = (pts + np.array([axis[0], axis[1], cloud.params.street_z_m])).astype(np.float32)
        self.server.scene.add_point_cloud(f"/drones/{drone_id}/survey", shown, _height_colors(shown[:, 2]),
                                          point_size=0.012, precision="float32")
        d["survey_points"] = len(pts)


def _refuse_share(*_args: Any, **_kwargs: Any) -> None:
    log.warning("a 3D client asked for a public share URL: refused (disabled in the ground station)")
    return None
