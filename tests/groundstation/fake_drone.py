"""A scripted fake drone for the ground station's tests (never used by the product).

It plays the onboard side on any Link: a liveliness token, the tracking camera (rendered with the
simulator's :class:`sim.cameras.TrackingRenderer` when it exists, else a synthetic image with a
dark ellipse), Detections with the same stamp as each frame (the manhole's rim projected into the
undistorted image), vehicle and mission state, health, ToF depth with a descent plan, and
queryables that answer TargetRequests (accepted when the pixel lies on the manhole, else rejected
with a reason) and Commands (always acknowledged).

Run as a process: ``python fake_drone.py --listen tcp/127.0.0.1:0 --connect tcp/127.0.0.1:PORT``;
it prints ``READY`` once it publishes and stops on SIGTERM or when stdin closes.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
from typing import Any

import numpy as np

from sewerdrone import messages as m
from sewerdrone.messages import Keys

STATE_AFTER = {
    m.CommandName.TAKEOFF: m.MissionStateName.TAKEOFF,
    m.CommandName.START_DESCENT: m.MissionStateName.DESCEND,
    m.CommandName.HOLD: m.MissionStateName.HOLD,
    m.CommandName.RESUME: m.MissionStateName.SEARCH,
    m.CommandName.ABORT: m.MissionStateName.ABORT,
    m.CommandName.LAND: m.MissionStateName.LAND,
}


def _ellipse_from_points(uv: np.ndarray) -> m.Ellipse:
    import cv2

    (cx, cy), (w, h), ang = cv2.fitEllipse(uv.astype(np.float32))
    a, b, angle = w / 2, h / 2, math.radians(ang)
    if b > a:
        a, b, angle = b, a, angle + math.pi / 2
    return m.Ellipse(cx, cy, a, b, angle, 0.95)


class FakeDrone:
    """The drone's side of the link for tests; :meth:`start` publishes at ``rate_hz``."""

    def __init__(self, link: Any, drone_id: str = "drone1", *, rate_hz: float = 15.0, use_sim: bool = True) -> None:
        self.link = link
        self.drone_id = drone_id
        self.rate_hz = rate_hz
        self.position = np.array([2.6, 0.0, 1.4])
        self.wxyz = np.array([1.0, 0.0, 0.0, 0.0])
        self.goal = np.array([4.0, 0.0, 0.0])
        self.state = m.MissionStateName.AWAIT_TARGET
        self.previous = m.MissionStateName.SEARCH
        self.reason = "manhole found: waiting for the operator"
        self.selected = 0
        self.requests: list[Any] = []
        self.seq = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._handles: list[Any] = []
        self._setup_camera(use_sim)

    # -- camera and detections --------------------------------------------------------------

    def _setup_camera(self, use_sim: bool) -> None:
        from sewerdrone.geometry import T_map_base, project_points, invert_transform, transform_points

        self.sim = False
        if use_sim:
            try:
                from sim.cameras import TofRenderer, TrackingRenderer, tof_camera_info, tracking_camera_info
                from sim.scenario import default_scenario

                world = default_scenario()
                self.info = tracking_camera_info()
                try:
                    from onboard.detection.undistort import Undistorter

                    self.K_und = Undistorter(self.info).K_undistorted
                except Exception:
                    self.K_und = self.info.K_matrix()
                T = T_map_base(self.position, self.wxyz) @ self.info.T_base_optical_matrix()
                self.image = TrackingRenderer(world, self.info, noise=False).render(T)
                shaft = world.shafts[0]
                self.goal = np.array([shaft.center_xy_m[0], shaft.center_xy_m[1], 0.0])
                rim_r = shaft.opening_radius_m
                self.tof_info = tof_camera_info()
                T_tof = T_map_base(self.position, self.wxyz) @ self.tof_info.T_base_optical_matrix()
                self.depth = TofRenderer(world, self.tof_info, noise=False).render(T_tof)
                self.sim = True
            except ImportError:
                pass
        if not self.sim:
            from sewerdrone.geometry import camera_mount_transform, intrinsics_matrix

            K = intrinsics_matrix(300.0, 300.0, 319.5, 239.5)
            T_bo = camera_mount_transform((0.1, 0.0, 0.0), math.pi / 4)
            self.info = m.CameraInfo(m.Header(0, "tracking_optical"), "tracking", 640, 480, tuple(K.ravel()), (),
                                     m.DistortionModel.NONE, tuple(T_bo.ravel()), 30.0)
            self.K_und = K
            rim_r = 0.30
            img = np.full((480, 640), 130, np.uint8)
            T = T_map_base(self.position, self.wxyz) @ self.info.T_base_optical_matrix()
            self.image = img
            K_t = intrinsics_matrix(110.0, 110.0, 111.5, 85.5)
            self.tof_info = m.CameraInfo(m.Header(0, "tof_optical"), "tof", 224, 172, tuple(K_t.ravel()), (),
                                         m.DistortionModel.NONE, tuple(camera_mount_transform((0, 0, -0.06), math.pi / 2).ravel()),
                                         15.0, 0.5, 4.0)
            self.depth = np.full((172, 224), 2.0, np.float32)
        # The rim's image in the undistorted (pinhole K_und) view: the overlay the detector would draw.
        a = np.linspace(0, 2 * math.pi, 64, endpoint=False)
        rim = np.column_stack([self.goal[0] + rim_r * np.cos(a), self.goal[1] + rim_r * np.sin(a), np.zeros_like(a)])
        T_optical_map = invert_transform(T)
        uv, _ = project_points(transform_points(T_optical_map, rim), self.K_und)
        self.ellipse = _ellipse_from_points(uv)
        c = project_points(transform_points(T_optical_map, self.goal[None, :]), self.K_und)[0][0]
        self.center_px = (float(c[0]), float(c[1]))
        self.diameter_m = 2 * rim_r
        if not self.sim:
            import cv2

            e = self.ellipse
            cv2.ellipse(self.image, (int(e.cx_px), int(e.cy_px)), (int(e.a_px), int(e.b_px)), math.degrees(e.angle_rad),
                        0, 360, 25, -1)

    def inside_manhole(self, u: float, v: float, slack: float = 1.1) -> bool:
        e = self.ellipse
        du, dv = u - e.cx_px, v - e.cy_px
        c, s = math.cos(e.angle_rad), math.sin(e.angle_rad)
        x, y = du * c + dv * s, -du * s + dv * c
        return (x / e.a_px) ** 2 + (y / e.b_px) ** 2 <= slack**2

    def detections(self, stamp_ns: int) -> m.Detections:
        e = self.ellipse
        distractor = m.Ellipse(e.cx_px - 150, e.cy_px + 60, 30.0, 18.0, 0.2, 0.6)
        mh = m.Manhole(track_id=1, ellipse=e, center_map_m=tuple(self.goal), center_px=self.center_px,
                       diameter_m=self.diameter_m, confidence=0.93, confirmed=True, hits=12)
        return m.Detections(m.Header(stamp_ns, "tracking_optical", self.seq), "contour", (e, distractor), (mh,),
                            K_undistorted=tuple(float(x) for x in np.asarray(self.K_und).ravel()), processing_ms=4.2,
                            selected_track_id=self.selected)

    # -- queryables ---------------------------------------------------------------------------

    def on_target(self, key: str, req: Any) -> Any:
        self.requests.append(req)
        if not isinstance(req, m.TargetRequest):
            return m.TargetReply("?", False, "not a TargetRequest")
        ok = (req.track_id == 1) or (req.pixel_uv is not None and self.inside_manhole(*req.pixel_uv))
        if not ok:
            where = f"({req.pixel_uv[0]:.0f}, {req.pixel_uv[1]:.0f})" if req.pixel_uv else f"track {req.track_id}"
            return m.TargetReply(req.request_id, False, f"no manhole at {where}: that is empty ground")
        self.selected = 1
        self.previous, self.state, self.reason = self.state, m.MissionStateName.APPROACH, "operator chose manhole #1"
        return m.TargetReply(req.request_id, True, "flying to manhole #1", track_id=1, goal_m=tuple(float(x) for x in self.goal))

    def on_command(self, key: str, cmd: Any) -> Any:
        self.requests.append(cmd)
        new = STATE_AFTER[cmd.command]
        self.previous, self.state, self.reason = self.state, new, f"operator: {cmd.command.value}"
        return m.CommandAck(cmd.request_id, cmd.command, True, "ok", new)

    # -- publishing ---------------------------------------------------------------------------

    def publish_once(self) -> int:
        stamp = time.time_ns()
        self.seq += 1
        k = lambda s: m.key(self.drone_id, s)  # noqa: E731
        info = m.CameraInfo(**{**self.info.__dict__, "header": m.Header(stamp, "tracking_optical")})
        self.link.publish(k(Keys.TRACKING_INFO), info)
        self.link.publish(k(Keys.TRACKING_IMAGE),
                          m.image_from_array(self.image, stamp_ns=stamp, camera="tracking", seq=self.seq), video=True)
        self.link.publish(k(Keys.DETECTIONS), self.detections(stamp))
        self.link.publish(k(Keys.VEHICLE_STATE), m.VehicleState(
            m.Header(stamp, "map"), tuple(self.position), (0.0, 0.0, 0.0), tuple(self.wxyz), True, "OFFBOARD", False,
            True, 0.2, 87.0, 15.9))
        if self.seq % 3 == 0:
            self.link.publish(k(Keys.MISSION_STATE), m.MissionState(
                m.Header(stamp), self.state, self.previous, self.reason,
                target_m=tuple(self.goal) if self.selected else None, target_track_id=self.selected))
            self.link.publish(k(Keys.TOF_INFO), self.tof_info)
            self.link.publish(k(Keys.TOF_DEPTH), m.image_from_array(self.depth, stamp_ns=stamp, camera="tof"), video=True)
            ivs = (m.IntervalCenter(1.5, 2.5, (112.0, 86.0), 40.0, 0.3, True, "", (2.0, 0.0, 0.5)),
                   m.IntervalCenter(2.5, 4.0, (150.0, 60.0), 5.0, 0.02, False, "too narrow"))
            self.link.publish(k(Keys.DESCENT_PLAN), m.DescentPlan(
                m.Header(stamp), True, "ok", ((2.0, 0.0, 1.0), (2.0, 0.0, 0.0), (2.0, 0.0, -1.0)), ivs,
                tuple(self.position), 0.1, 2.0, 3.0))
        if self.seq % 10 == 1:
            self.link.publish(k(Keys.HEALTH + "/onboard"), m.Health(
                m.Header(stamp), "onboard", True, "all nodes running",
                (m.StreamStat("detections", 15.0, 6.0), m.StreamStat("vehicle", 50.0, 2.0))))
            self.link.publish(k(Keys.LOG), m.LogEvent(m.Header(stamp), m.LogLevel.INFO, "mission", "state",
                                                      f"state {self.state.value}: {self.reason}"))
        return stamp

    def start(self) -> "FakeDrone":
        self._handles.append(self.link.declare_token(m.key(self.drone_id, f"{Keys.ALIVE}/onboard")))
        self._handles.append(self.link.declare_queryable(m.key(self.drone_id, Keys.TARGET), self.on_target))
        self._handles.append(self.link.declare_queryable(m.key(self.drone_id, Keys.COMMAND), self.on_command))
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        while not self._stop.is_set():
            t0 = time.monotonic()
            try:
                self.publish_once()
            except Exception as exc:  # keep publishing; the test sees what is missing
                print(f"fake drone: {exc!r}", file=sys.stderr)
            self._stop.wait(max(0.0, period - (time.monotonic() - t0)))

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for h in reversed(self._handles):
            h.close()
        self._handles.clear()


def main(argv: list[str] | None = None) -> int:
    from sewerdrone.link import ZenohLink
    from sewerdrone.settings import LinkSettings

    p = argparse.ArgumentParser()
    p.add_argument("--listen", default="tcp/127.0.0.1:0")
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--drone-id", default="drone1")
    p.add_argument("--rate", type=float, default=15.0)
    a = p.parse_args(argv)
    link = ZenohLink(LinkSettings(drone_id=a.drone_id, listen=(a.listen,), connect=tuple(a.connect)))
    drone = FakeDrone(link, a.drone_id, rate_hz=a.rate).start()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    print(f"READY sim={drone.sim} ellipse={drone.ellipse.cx_px:.1f},{drone.ellipse.cy_px:.1f},"
          f"{drone.ellipse.a_px:.1f},{drone.ellipse.b_px:.1f}", flush=True)
    stop.wait()
    drone.stop()
    link.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
