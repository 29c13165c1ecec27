"""The simulator's main loop: world + vehicle + PX4-like autopilot + cameras, published as the drone's.

:class:`SimRunner` steps the :class:`~sim.vehicle.Quadrotor` at ``physics_hz``, lets the
:class:`~sim.autopilot.SimAutopilot` talk MAVLink (UDP, as PX4 SITL), renders the tracking camera
(30 Hz) and the ToF camera (15 Hz, up to 45) at the vehicle's *true* pose
(``T_map_optical = T_map_base(true) · T_base_optical``), and publishes on the link exactly what the
drone's camera drivers publish:

* ``Keys.TRACKING_IMAGE``: :class:`~sewerdrone.messages.Image` mono8, ``frame_id="tracking_optical"``
* ``Keys.TOF_DEPTH``: Image 16UC1 (millimetres, 0 = invalid), ``frame_id="tof_optical"``
* ``Keys.TRACKING_INFO`` / ``Keys.TOF_INFO``: :class:`~sewerdrone.messages.CameraInfo` every
  ``info_period_s`` and whenever it changes
* ``Keys.TOF_TOP_DEPTH`` / ``Keys.TOF_TOP_INFO``: the top ToF camera (the same model, looking up), at
  ``tof_rate_hz``, only while it is wanted: enabled (:meth:`SimRunner.set_top_tof_enabled`) or asked for
  by a liveliness token under ``Keys.TOF_TOP_WANTED`` (the descent node holds one while it plans the
  climb on it), so it costs nothing when unused; a recorder's or ground station's catch-all subscription
  does not start it (Zenoh's matching status cannot tell it from a consumer's)
* ``Keys.SIM_TRUTH``: :class:`~sewerdrone.messages.SimTruth` at 10 Hz (never used onboard)
* ``Keys.ODOMETRY``: :class:`~sewerdrone.messages.VisualOdometry` at ``vio_rate_hz`` (50 Hz): the tracking
  camera's VIO, the true pose plus the VO drift model (the onboard forwards it to the autopilot)
* a liveliness token ``sewerdrone/<drone>/alive/sim``

``header.stamp_ns`` is the capture time: the wall clock in real-time mode, a simulated epoch clock
(``epoch_start_ns`` + simulated time) in the headless fast mode, where the autopilot also runs on
simulated time.

Contacts of the true body with the world (:meth:`sim.world.World.contacts`) are recorded with their
surface and counted once per contact episode; resting on the street or a shaft's floor is not a
collision (a touch-down faster than ``hard_landing_m_s`` is). Walls and ladders are solid: the body is
put back to its last free spot and its horizontal motion stops (an inelastic bump).

With ``external_autopilot`` the runner has no vehicle or autopilot of its own: it listens to an
external PX4 (e.g. SITL with SIH) and renders the world at that vehicle's pose: PX4's simulated true
state from HIL_STATE_QUATERNION where PX4 sends it, else its estimate (LOCAL_POSITION_NED +
ATTITUDE_QUATERNION). ``map`` z = PX4's up − ``world_offset_z_m``: the virtual street lies that far
above PX4's own flat ground, so a shaft can be deeper than PX4's ground allows; onboard code must use
the same offset.

Its parts: :mod:`sim.contacts` (contacts as collisions), :mod:`sim.frames` (frames published as
payloads written in place), :mod:`sim.camera_demand` (the standby and top-ToF tokens on the link).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import numpy as np

try:  # the renderers' library: its 8-bit sums are quicker than NumPy's over a strided view (see _low_texture)
    import cv2 as _cv2
except ImportError:  # pragma: no cover - without OpenCV the NumPy sums serve
    _cv2 = None

from sewerdrone.geometry import T_map_base
from sewerdrone.errors import SettingsError
from sewerdrone.messages import CameraInfo, Header, Keys, SimTruth, image_from_array, key
from sewerdrone.settings import check_name, check_range
from sewerdrone.geometry import matrix_to_quat_wxyz, quat_wxyz_to_matrix, rot_z
from sewerdrone.messages import VisualOdometry
from sim.autopilot import AutopilotParams, SimAutopilot, mavlink_module, ned_enu, quat_ned_frd_to_enu_flu
from sim.vehicle import Quadrotor, VehicleParams, VioDrift
from sim.camera_demand import CameraDemand
from sim.contacts import Collision, ContactMonitor
from sim.frames import FramePublisher

log = logging.getLogger(__name__)

__all__ = ["Collision", "ExternalPose", "MavlinkTee", "SimCameras", "SimRunner", "SimSettings", "SimStats"]


@dataclass(frozen=True)
class SimSettings:
    """Settings of one simulator process; a bad value raises SettingsError naming the field.

    ``mavlink_url``: where the sim autopilot sends MAVLink (PX4 SITL's offboard link by default).
    ``physics_hz``: vehicle and autopilot rate. ``tracking_rate_hz`` (0 = off), ``tof_rate_hz``
    (0 = off, ≤ 45), ``truth_rate_hz``, ``info_period_s``: publication rates; ``standby_rate_hz``: a
    camera's rate (at most) while a liveliness token under its ``Keys.*_STANDBY`` is alive (the mission
    holds one where it does not need that camera). ``start_xy_m`` /
    ``start_yaw_rad``: take-off spot. ``px4_params``: PX4 parameter overrides
    (``{"COM_OBL_RC_ACT": 5}``). ``epoch_start_ns``: origin of the simulated epoch clock of the fast
    mode (0 = the wall clock at start). ``external_autopilot``: a pymavlink URL of an external PX4
    ("" = fly our own vehicle). ``world_offset_z_m``: height of the virtual street above the
    external PX4's ground.
    """

    mavlink_url: str = "udpout:127.0.0.1:14540"
    sysid: int = 1
    physics_hz: float = 100.0
    tracking_rate_hz: float = 30.0
    tof_rate_hz: float = 15.0
    standby_rate_hz: float = 2.0
    truth_rate_hz: float = 10.0
    vio_rate_hz: float = 50.0
    info_period_s: float = 1.0
    seed: int = 0
    start_xy_m: tuple[float, float] = (0.0, 0.0)
    start_yaw_rad: float = 0.0
    tracking_noise: bool = True
    tof_noise: bool = True
    tof_dropout_prob: float = 0.0
    estimator_init_s: float = 3.0
    px4_params: dict[str, float] = field(default_factory=dict)
    epoch_start_ns: int = 0
    hard_landing_m_s: float = 1.0
    external_autopilot: str = ""
    world_offset_z_m: float = 0.0
    gcs_mavlink_url: str = ""
    send_hil_state: bool = False
    vehicle: VehicleParams = field(default_factory=VehicleParams)

    def __post_init__(self) -> None:
        if not isinstance(self.mavlink_url, str) or ":" not in self.mavlink_url:
            raise SettingsError("sim.mavlink_url", f"must be a pymavlink URL such as 'udpout:127.0.0.1:14540', got {self.mavlink_url!r}")
        if isinstance(self.sysid, bool) or not isinstance(self.sysid, int) or not 1 <= self.sysid <= 255:
            raise SettingsError("sim.sysid", f"must be an integer within [1, 255], got {self.sysid!r}")
        check_range("sim.physics_hz", self.physics_hz, 20.0, 1000.0)
        check_range("sim.tracking_rate_hz", self.tracking_rate_hz, 0.0, 120.0)
        check_range("sim.tof_rate_hz", self.tof_rate_hz, 0.0, 45.0)
        check_range("sim.standby_rate_hz", self.standby_rate_hz, 0.1, 45.0)
        check_range("sim.truth_rate_hz", self.truth_rate_hz, 0.0, 100.0)
        check_range("sim.vio_rate_hz", self.vio_rate_hz, 0.0, 200.0)
        check_range("sim.info_period_s", self.info_period_s, 0.05, 60.0)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise SettingsError("sim.seed", f"must be an integer ≥ 0, got {self.seed!r}")
        if len(self.start_xy_m) != 2:
            raise SettingsError("sim.start_xy_m", f"must be 2 numbers, got {self.start_xy_m!r}")
        for v in self.start_xy_m:
            check_range("sim.start_xy_m", v, -100.0, 100.0)
        check_range("sim.start_yaw_rad", self.start_yaw_rad, -2 * math.pi, 2 * math.pi)
        check_range("sim.tof_dropout_prob", self.tof_dropout_prob, 0.0, 1.0)
        check_range("sim.estimator_init_s", self.estimator_init_s, 0.0, 60.0)
        check_range("sim.hard_landing_m_s", self.hard_landing_m_s, 0.1, 20.0)
        check_range("sim.world_offset_z_m", self.world_offset_z_m, 0.0, 100.0)
        if isinstance(self.epoch_start_ns, bool) or not isinstance(self.epoch_start_ns, int) or self.epoch_start_ns < 0:
            raise SettingsError("sim.epoch_start_ns", f"must be an integer ≥ 0, got {self.epoch_start_ns!r}")
        if not isinstance(self.external_autopilot, str):
            raise SettingsError("sim.external_autopilot", "must be a pymavlink URL or ''")
        if not isinstance(self.gcs_mavlink_url, str):
            raise SettingsError("sim.gcs_mavlink_url", "must be 'udpout:HOST:PORT' or ''")
        if self.gcs_mavlink_url:
            _udpout_address("sim.gcs_mavlink_url", self.gcs_mavlink_url)
            _udpout_address("sim.mavlink_url", self.mavlink_url)
        if not isinstance(self.px4_params, dict):
            raise SettingsError("sim.px4_params", "must be a table of PX4 parameter names to values")
        if not isinstance(self.vehicle, VehicleParams):
            raise SettingsError("sim.vehicle", f"must be VehicleParams, got {type(self.vehicle).__name__}")


def _udpout_address(name: str, url: str) -> tuple[str, int]:
    """``(host, port)`` of a ``udpout:HOST:PORT`` URL; SettingsError naming ``name`` otherwise."""
    kind, _, rest = url.partition(":")
    host, _, port = rest.rpartition(":")
    if kind != "udpout" or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise SettingsError(name, f"must be 'udpout:HOST:PORT' (PX4 SITL sends to fixed ports) when a GCS link is set, got {url!r}")
    return host, int(port)


class MavlinkTee:
    """Several MAVLink links for the one socket of the sim autopilot, as PX4 SITL's MAVLink instances.

    PX4 SITL runs one MAVLink instance per link, each on its own UDP port sending to a fixed remote port
    (the offboard API link from 14580 to 14540, the GCS link from 18570 to 14550). The sim autopilot
    has one socket; it sends to this relay's inner socket (:attr:`autopilot_url`), and every datagram
    from it goes out on every link, each from its own socket to its ``udpout:HOST:PORT``; whatever
    arrives on a link's socket goes to the autopilot. Datagrams are relayed raw (MAVLink frames are
    self-contained), so the autopilot sees every peer's messages and all peers see its telemetry and
    acks (a real PX4 streams a different set per link). Call :meth:`pump` often (every physics step).
    """

    MAX_DATAGRAMS = 2000

    def __init__(self, urls: list[str]) -> None:
        import socket

        self._inner = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._inner.bind(("127.0.0.1", 0))
        self._inner.setblocking(False)
        self.autopilot_url = f"udpout:127.0.0.1:{self._inner.getsockname()[1]}"
        self._links: list[tuple[Any, tuple[str, int]]] = []
        for i, url in enumerate(urls):
            host, port = _udpout_address(f"sim.mavlink link {i}", url)
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(("0.0.0.0", 0))
            sock.setblocking(False)
            self._links.append((sock, (host, port)))
        self._autopilot_addr: tuple[str, int] | None = None
        self.relayed = 0

    def pump(self) -> None:
        """Relay what is pending in both directions (never blocks)."""
        for _ in range(self.MAX_DATAGRAMS):
            try:
                data, addr = self._inner.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            self._autopilot_addr = addr
            for sock, target in self._links:
                try:
                    sock.sendto(data, target)
                    self.relayed += 1
                except OSError:
                    pass  # nobody listening there yet
        for sock, _ in self._links:
            for _ in range(self.MAX_DATAGRAMS):
                try:
                    data, _addr = sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break
                if self._autopilot_addr is not None:
                    try:
                        self._inner.sendto(data, self._autopilot_addr)
                    except OSError:
                        pass

    def close(self) -> None:
        for sock in [self._inner] + [s for s, _ in self._links]:
            try:
                sock.close()
            except OSError:
                pass


class Renderer(Protocol):
    def render(self, T_map_optical: np.ndarray) -> np.ndarray | None: ...


@dataclass(frozen=True)
class SimCameras:
    """The two cameras: their infos and renderers (``render(T_map_optical)``)."""

    tracking_info: CameraInfo
    tof_info: CameraInfo
    tracking: Renderer
    tof: Renderer
    tof_top_info: CameraInfo | None = None  # the top ToF camera (None: the vehicle has none)
    tof_top: Renderer | None = None

    @classmethod
    def default(cls, world: Any, settings: SimSettings) -> "SimCameras":
        """The real renderers of :mod:`sim.cameras` for ``world``."""
        from sim import cameras

        ti = cameras.tracking_camera_info()
        fi = cameras.tof_camera_info(rate_hz=settings.tof_rate_hz if settings.tof_rate_hz > 0 else 15.0)
        from sewerdrone.cameras import top_tof_camera_info

        ui = top_tof_camera_info(rate_hz=fi.rate_hz)
        return cls(
            tracking_info=ti,
            tof_info=fi,
            tracking=cameras.TrackingRenderer(world, ti, noise=settings.tracking_noise, seed=settings.seed),
            tof=cameras.TofRenderer(world, fi, seed=settings.seed + 1, dropout_prob=settings.tof_dropout_prob, noise=settings.tof_noise),
            tof_top_info=ui,
            tof_top=cameras.TofRenderer(world, ui, seed=settings.seed + 2, dropout_prob=settings.tof_dropout_prob, noise=settings.tof_noise),
        )


@dataclass(frozen=True)
class SimStats:
    """Counters and timings of a run. ``timings_ms``: mean milliseconds per call of each part;
    ``real_time_factor``: simulated seconds per second spent stepping."""

    sim_time_s: float
    steps: int
    step_wall_s: float
    real_time_factor: float
    tracking_frames: int
    tof_frames: int
    tof_dropouts: int
    infos: int
    truths: int
    collisions: int
    last_collision: str
    timings_ms: dict[str, float]
    totals_s: dict[str, float]
    tof_top_frames: int = 0


class ExternalPose:
    """The pose of an external PX4 over MAVLink, in ``map`` (ENU; z = PX4 up − ``world_offset_z_m``).

    Prefers HIL_STATE_QUATERNION (PX4's simulated true state; position from lat/lon/alt relative to
    the first fix, smoothed between the 1e-7° steps of its integers: :meth:`_smooth_fix`) and falls
    back to LOCAL_POSITION_NED + ATTITUDE_QUATERNION when it has not seen one for a second. Sends a heartbeat at 1 Hz and asks for the streams with SET_MESSAGE_INTERVAL.
    """

    _EARTH_R = 6378137.0
    HIL_SMOOTH_TAU_S = 0.3
    HIL_SMOOTH_MAX_GAP_S = 0.2
    HIL_SMOOTH_MAX_JUMP_M = 0.1

    def __init__(self, url: str, *, world_offset_z_m: float = 0.0, sysid: int = 1) -> None:
        mavutil = mavlink_module()
        self._ml = mavutil.mavlink
        try:
            self._conn = mavutil.mavlink_connection(url, source_system=250, source_component=191, dialect="common")
        except Exception as exc:
            raise SettingsError("sim.external_autopilot", f"cannot open MAVLink connection {url!r}: {exc}") from exc
        self.url = url
        self.offset_z = float(world_offset_z_m)
        self.sysid = int(sysid)
        self.position_m = np.array([0.0, 0.0, -self.offset_z])
        self.velocity_m_s = np.zeros(3)
        self.orientation_wxyz = np.array([1.0, 0.0, 0.0, 0.0])
        self.source = ""
        self.connected = False
        self.armed = False
        self.landed_state = 0  # MAV_LANDED_STATE (0 undefined, 1 on ground, 2 in air, 3 taking off, 4 landing)
        self.autopilot_type: int | None = None
        self.last_heartbeat_monotonic = -math.inf
        self.last_pose_monotonic = -math.inf
        self._local_seen = False
        self._first_hil_s: float | None = None
        self._origin: tuple[float, float, float] | None = None
        self._origin_local = np.zeros(3)
        self._local_enu = np.zeros(3)
        self._last_hil_s = -math.inf
        self._next_hb_s = 0.0
        self._next_req_s = 0.0
        self._smoothed: np.ndarray | None = None  # see _smooth_fix
        self._smoothed_us = 0

    def poll(self, now_s: float) -> None:
        """Read everything pending; send the heartbeat and stream requests when due."""
        ml = self._ml
        for _ in range(1000):
            try:
                m = self._conn.recv_match(blocking=False)
            except Exception as exc:
                log.warning("external autopilot: receive error %s", exc)
                continue
            if m is None:
                break
            t = m.get_type()
            if t == "HEARTBEAT" and m.autopilot != ml.MAV_AUTOPILOT_INVALID:
                if not self.connected:
                    log.info("external autopilot %s: heartbeat from system %d", self.url, m.get_srcSystem())
                self.connected = True
                self.sysid = m.get_srcSystem()
                self.autopilot_type = int(m.autopilot)
                self.armed = bool(m.base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED)
                self.last_heartbeat_monotonic = time.monotonic()
            elif t == "EXTENDED_SYS_STATE":
                self.landed_state = int(m.landed_state)
            elif t == "HIL_STATE_QUATERNION":
                self._on_hil(m, now_s)
            elif t == "LOCAL_POSITION_NED":
                self._local_enu = ned_enu((m.x, m.y, m.z))
                self._local_seen = True
                if now_s - self._last_hil_s > 1.0:
                    self.last_pose_monotonic = time.monotonic()
                    self.position_m = self._local_enu - np.array([0.0, 0.0, self.offset_z])
                    self.velocity_m_s = ned_enu((m.vx, m.vy, m.vz))
                    self.source = "local_position"
            elif t == "ATTITUDE_QUATERNION" and now_s - self._last_hil_s > 1.0:
                self.orientation_wxyz = quat_ned_frd_to_enu_flu((m.q1, m.q2, m.q3, m.q4))
        try:
            if now_s >= self._next_hb_s:
                self._next_hb_s = now_s + 1.0
                self._conn.mav.heartbeat_send(ml.MAV_TYPE_ONBOARD_CONTROLLER, ml.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            if self.connected and now_s >= self._next_req_s and now_s - self._last_hil_s > 1.0:
                self._next_req_s = now_s + 5.0
                for msg_id in (115, 32, 31):  # HIL_STATE_QUATERNION, LOCAL_POSITION_NED, ATTITUDE_QUATERNION
                    self._conn.mav.command_long_send(self.sysid, 1, ml.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 20000, 0, 0, 0, 0, 0)
        except OSError as exc:
            log.debug("external autopilot: send failed: %s", exc)

    def _on_hil(self, m: Any, now_s: float) -> None:
        lat, lon, alt = m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3
        if self._origin is None and not self._local_seen:
            # anchor the fix to PX4's local frame: wait up to a second for a LOCAL_POSITION_NED
            if self._first_hil_s is None:
                self._first_hil_s = now_s
            if now_s - self._first_hil_s < 1.0:
                return
        if self._origin is None:
            # the first fix is where PX4's local frame put the vehicle then (its origin if no local
            # position was seen yet, i.e. on the ground at boot)
            self._origin = (lat, lon, alt)
            self._origin_local = self._local_enu.copy()
        lat0, lon0, alt0 = self._origin
        north = math.radians(lat - lat0) * self._EARTH_R
        east = math.radians(lon - lon0) * self._EARTH_R * math.cos(math.radians(lat0))
        fix = self._origin_local + np.array([east, north, alt - alt0])
        self.velocity_m_s = ned_enu((m.vx / 100.0, m.vy / 100.0, m.vz / 100.0))
        # PX4 v1.16 leaves the message's time_usec at 0: then the receive clock times the fixes
        stamp_us = int(getattr(m, "time_usec", 0) or 0) or int(round(now_s * 1e6))
        self.position_m = self._smooth_fix(fix, self.velocity_m_s, stamp_us) - np.array([0.0, 0.0, self.offset_z])
        self.orientation_wxyz = quat_ned_frd_to_enu_flu(tuple(m.attitude_quaternion))
        self._last_hil_s = now_s
        self.last_pose_monotonic = time.monotonic()
        self.source = "hil_state"

    def _smooth_fix(self, fix: np.ndarray, velocity: np.ndarray, time_usec: int) -> np.ndarray:
        """The true position between HIL_STATE_QUATERNION's quantisation steps.

        The message carries latitude and longitude as integers of 1e-7° (11 mm north, 11 mm × cos(lat)
        east), so a drone moving at 0.1 m/s would jump 11 mm every ~0.1 s, and the cameras (and the VIO
        the simulator makes from this pose) with it: steps no real camera sees. The fix is blended with
        the integrated velocity (cm/s): a complementary filter of time constant ``HIL_SMOOTH_TAU_S`` on
        ``time_usec`` (µs). The estimate stays within the quantisation of the fixes and moves smoothly.
        A gap of more than ``HIL_SMOOTH_MAX_GAP_S`` or a jump of more than ``HIL_SMOOTH_MAX_JUMP_M`` (a
        teleport, a reset) takes the fix as it is.
        """
        prev, dt = self._smoothed, (time_usec - self._smoothed_us) * 1e-6
        self._smoothed_us = time_usec
        out = fix.copy()
        if prev is not None and 0.0 < dt <= self.HIL_SMOOTH_MAX_GAP_S:
            pred = prev + velocity * dt
            if float(np.max(np.abs(fix - pred))) <= self.HIL_SMOOTH_MAX_JUMP_M:
                out = pred + min(1.0, dt / self.HIL_SMOOTH_TAU_S) * (fix - pred)
        self._smoothed = out
        return out

    def reset_clock(self) -> None:
        """Forget the times of the ``now_s`` given so far (a new runner, or another clock, polls next);
        keeps the origin of the HIL fixes, so ``map`` stays the same frame."""
        self._last_hil_s = -math.inf
        self._next_hb_s = 0.0
        self._next_req_s = 0.0
        if self._first_hil_s is not None:
            self._first_hil_s = -math.inf if self._origin is None else self._first_hil_s

    def set_world_offset(self, world_offset_z_m: float) -> None:
        """Lift the virtual street to ``world_offset_z_m`` above PX4's ground from now on."""
        check_range("world_offset_z_m", world_offset_z_m, 0.0, 100.0)
        self.position_m = self.position_m + np.array([0.0, 0.0, self.offset_z - float(world_offset_z_m)])
        self.offset_z = float(world_offset_z_m)

    @property
    def has_pose(self) -> bool:
        """A pose arrived within the last second (wall clock)."""
        return time.monotonic() - self.last_pose_monotonic < 1.0

    def heartbeat_age_s(self) -> float:
        return time.monotonic() - self.last_heartbeat_monotonic

    def describe(self) -> str:
        """Which autopilot this is, e.g. ``PX4 system 1 at udpin:0.0.0.0:14550``."""
        names = {12: "PX4", 3: "ArduPilot"}
        kind = names.get(self.autopilot_type, f"MAV_AUTOPILOT {self.autopilot_type}") if self.autopilot_type is not None else "no autopilot yet"
        return f"{kind} system {self.sysid} at {self.url}"

    def close(self) -> None:
        try:
            self._conn.close()
        except Exception:
            log.debug("closing the external MAVLink connection failed", exc_info=True)


def _own_vehicle(world: Any, settings: SimSettings) -> tuple[Quadrotor, SimAutopilot, MavlinkTee | None]:
    """The simulator's own quadrotor, standing on the floor at ``settings.start_xy_m``, and its PX4-like
    autopilot on ``settings.mavlink_url`` (through a :class:`MavlinkTee` when a GCS link is set too)."""
    x, y = settings.start_xy_m
    z = world.floor_z_at(x, y) + settings.vehicle.height_m / 2
    vehicle = Quadrotor(settings.vehicle, seed=settings.seed, position_m=(x, y, z), yaw_rad=settings.start_yaw_rad)
    url, tee = settings.mavlink_url, None
    if settings.gcs_mavlink_url:
        tee = MavlinkTee([settings.mavlink_url, settings.gcs_mavlink_url])
        url = tee.autopilot_url
    try:
        autopilot = SimAutopilot(
            vehicle,
            url,
            sysid=settings.sysid,
            params=settings.px4_params,
            settings=AutopilotParams(estimator_init_s=settings.estimator_init_s, send_hil_state=settings.send_hil_state),
        )
    except ValueError as exc:
        if tee is not None:
            tee.close()
        raise SettingsError("sim.px4_params" if "params" in str(exc) else "sim.mavlink_url", str(exc)) from exc
    return vehicle, autopilot, tee


class SimRunner:
    """World, vehicle, autopilot and cameras on one clock, publishing on ``link`` as drone ``drone_id``.

    Parameters
    ----------
    world : sim.world.World
    link : sewerdrone.link.Link
    drone_id : str
    settings : SimSettings
    cameras : SimCameras, optional
        Default: the renderers of :mod:`sim.cameras` (tests may pass fakes).
    external : ExternalPose, optional
        An already open external autopilot's pose to follow (kept open by :meth:`close`; one
        evaluation flies several missions on one connection, so ``map`` stays PX4's frame); by
        default one is opened from ``settings.external_autopilot``.
    """

    #: seconds clear of a surface before touching it again counts as a new collision
    CONTACT_GAP_S = 0.5

    def __init__(
        self, world: Any, link: Any, drone_id: str, *, settings: SimSettings = SimSettings(), cameras: SimCameras | None = None,
        external: ExternalPose | None = None,
    ) -> None:
        check_name("drone_id", drone_id)
        if not isinstance(settings, SimSettings):
            raise ValueError(f"settings must be SimSettings, got {type(settings).__name__}")
        self.world = world
        self.link = link
        self.drone_id = drone_id
        self.settings = settings
        self.cameras = cameras if cameras is not None else SimCameras.default(world, settings)
        self._keys = {
            "tracking": key(drone_id, Keys.TRACKING_IMAGE),
            "tracking_info": key(drone_id, Keys.TRACKING_INFO),
            "tof": key(drone_id, Keys.TOF_DEPTH),
            "tof_info": key(drone_id, Keys.TOF_INFO),
            "tof_top": key(drone_id, Keys.TOF_TOP_DEPTH),
            "tof_top_info": key(drone_id, Keys.TOF_TOP_INFO),
            "truth": key(drone_id, Keys.SIM_TRUTH),
            "vio": key(drone_id, Keys.ODOMETRY),
        }
        self._half_h = settings.vehicle.height_m / 2
        self.external: ExternalPose | None = None
        self.vehicle: Quadrotor | None = None
        self.autopilot: SimAutopilot | None = None
        self.tee: MavlinkTee | None = None
        self._own_external = external is None
        if external is not None:
            self.external = external
            external.reset_clock()
            external.set_world_offset(settings.world_offset_z_m)
        elif settings.external_autopilot:
            self.external = ExternalPose(settings.external_autopilot, world_offset_z_m=settings.world_offset_z_m)
        else:
            self.vehicle, self.autopilot, self.tee = _own_vehicle(world, settings)
        self._dt = 1.0 / settings.physics_hz
        self._t = 0.0
        self._steps = 0
        self._realtime = True
        self._epoch0_ns = settings.epoch_start_ns or time.time_ns()
        self._next = {"tracking": 0.0, "tof": 0.0, "tof_top": 0.0, "truth": 0.0, "info": 0.0, "vio": 0.0}
        self._vio_drift = VioDrift(settings.vehicle, seed=settings.seed + 7919)
        self._vio_drift_t = 0.0
        self._seq = {"tracking": 0, "tof": 0, "tof_top": 0}
        self._counts = {"tracking": 0, "tof": 0, "tof_top": 0, "tof_dropouts": 0, "infos": 0, "truths": 0}
        self._timing: dict[str, list[float]] = {}
        self._step_wall_s = 0.0
        self._featureless = False
        self._contacts = ContactMonitor(world, self.vehicle, half_height_m=self._half_h,
                                        hard_landing_m_s=settings.hard_landing_m_s,
                                        start_xy_m=tuple(settings.start_xy_m), gap_s=self.CONTACT_GAP_S)
        #: every collision so far (:class:`sim.contacts.Collision`), in order
        self.collisions: list[Collision] = self._contacts.collisions
        self._stop = threading.Event()
        self._closed = False
        self._info_dirty = True
        self._tof_enabled = True
        # standby tokens per camera and the top ToF camera's requests (a camera leaving standby takes
        # its next frame at once)
        self._demand = CameraDemand(self.link, drone_id, has_top_tof=self.cameras.tof_top is not None)
        self._token = link.declare_token(key(drone_id, Keys.ALIVE + "/sim"))
        self._frames = FramePublisher(link)
        self._pose_T: tuple[Any, np.ndarray] | None = None  # (the true state it is of, T_map_base)
        self._optical_T: dict[str, tuple[Any, np.ndarray]] = {}  # camera → (its info, T_base_optical)

    # ------------------------------------------------------------------------------- clock

    @property
    def sim_time_s(self) -> float:
        return self._t

    def stamp_ns(self) -> int:
        """Capture time now: wall clock in real-time mode, the simulated epoch clock in fast mode."""
        if self._realtime:
            return time.time_ns()
        return self._epoch0_ns + int(round(self._t * 1e9))

    # ------------------------------------------------------------------------------- state

    def true_pose(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(position_m, orientation_wxyz, velocity_m_s)`` of the body in ``map``."""
        if self.vehicle is not None:
            s = self.vehicle.true_state
            return np.array(s.position_m), np.array(s.orientation_wxyz), np.array(s.velocity_m_s)
        e = self.external
        return e.position_m.copy(), np.asarray(e.orientation_wxyz, dtype=float), e.velocity_m_s.copy()

    def set_realtime(self, realtime: bool) -> None:
        """Stamp by the wall clock (True) or by the simulated epoch clock (False) when stepping with
        :meth:`step` directly (lockstep runs; :meth:`run` sets it from its own argument)."""
        self._realtime = bool(realtime)

    def set_tracking_rate(self, rate_hz: float) -> None:
        """Change the tracking camera's rate (0 = off, up to 120 Hz), e.g. off while nothing needs it."""
        check_range("sim.tracking_rate_hz", rate_hz, 0.0, 120.0)
        if float(rate_hz) != self.settings.tracking_rate_hz:
            self.settings = dataclasses.replace(self.settings, tracking_rate_hz=float(rate_hz))
            self._next["tracking"] = self._t

    def set_tof_enabled(self, enabled: bool) -> None:
        """Render and publish the ToF camera (True, the default) or not, e.g. while nothing needs it."""
        enabled = bool(enabled)
        if enabled and not self._tof_enabled:
            self._next["tof"] = self._t
        self._tof_enabled = enabled

    def set_top_tof_enabled(self, enabled: bool) -> None:
        """Render and publish the top ToF camera whether or not anyone asks for it (True) or only while a
        liveliness token under ``Keys.TOF_TOP_WANTED`` is alive (False, the default)."""
        self._demand.top_enabled = bool(enabled)

    def camera_rate_hz(self, cam: str) -> float:
        """The rate camera ``cam`` ("tracking" or "tof") runs at now: its setting, at most
        ``standby_rate_hz`` while a standby token is held."""
        s = self.settings
        rate = s.tracking_rate_hz if cam == "tracking" else s.tof_rate_hz
        return min(rate, s.standby_rate_hz) if self._demand.in_standby(cam) else rate

    def _top_tof_wanted(self) -> bool:
        """Enabled, or asked for by a live token."""
        if self.cameras.tof_top is None or self.cameras.tof_top_info is None:
            return False
        wanted, started = self._demand.update_top()
        if started:
            self._next["tof_top"] = self._t
            self._info_dirty = True
        return wanted

    def set_tof_rate(self, rate_hz: float) -> None:
        """Change the ToF rate (0.5–45 Hz); the new camera info is published at once."""
        check_range("sim.tof_rate_hz", rate_hz, 0.5, 45.0)
        self.settings = dataclasses.replace(self.settings, tof_rate_hz=float(rate_hz))
        self.cameras = dataclasses.replace(self.cameras, tof_info=dataclasses.replace(self.cameras.tof_info, rate_hz=float(rate_hz)))
        self._info_dirty = True

    # ------------------------------------------------------------------------------- stepping

    def _timed(self, name: str, t0: float) -> float:
        t1 = time.perf_counter()
        rec = self._timing.setdefault(name, [0.0, 0])
        rec[0] += t1 - t0
        rec[1] += 1
        return t1

    def step(self) -> None:
        """Advance one physics tick: vehicle, autopilot, contacts, and whatever publication is due."""
        if self._closed:
            return
        w0 = t0 = time.perf_counter()
        dt = self._dt
        if self.vehicle is not None:
            p = self.vehicle.true_state.position_m
            self._contacts.before_step()
            shaft = self.world.shaft_at(p[0], p[1])
            in_shaft = p[2] - self._half_h < 0.0 and shaft is not None
            # floor_z_at's answer (it asks shaft_at first: over an opening, that shaft's floor)
            ground_z = -float(shaft.depth_m) if shaft is not None else self.world.floor_z_at(p[0], p[1], z_m=p[2])
            self.vehicle.step(dt, in_shaft=in_shaft, featureless=self._featureless or p[2] < 0.0, ground_z_m=ground_z)
            t0 = self._timed("vehicle", t0)
        self._t += dt
        self._steps += 1
        if self.autopilot is not None:
            if self.tee is not None:
                self.tee.pump()
            self.autopilot.update(self._t)
            if self.tee is not None:
                self.tee.pump()
            t0 = self._timed("autopilot", t0)
        if self.external is not None:
            self.external.poll(self._t)
            t0 = self._timed("external", t0)
        self._check_contacts()
        t0 = self._timed("contacts", t0)
        s = self.settings
        if self._info_dirty or self._t >= self._next["info"]:
            self._next["info"] = self._t + s.info_period_s
            self._info_dirty = False
            self._publish_infos()
            t0 = self._timed("infos", t0)
        for cam in ("tracking", "tof"):
            if self._demand.woken(cam):
                self._next[cam] = min(self._next[cam], self._t)
        if s.tracking_rate_hz > 0 and self._t >= self._next["tracking"]:
            self._next["tracking"] = _next_due(self._next["tracking"], 1.0 / self.camera_rate_hz("tracking"), self._t)
            self._capture("tracking")
        if s.tof_rate_hz > 0 and self._tof_enabled and self._t >= self._next["tof"]:
            self._next["tof"] = _next_due(self._next["tof"], 1.0 / self.camera_rate_hz("tof"), self._t)
            self._capture("tof")
        if s.tof_rate_hz > 0 and self._t >= self._next["tof_top"] and self._top_tof_wanted():
            self._next["tof_top"] = _next_due(self._next["tof_top"], 1.0 / s.tof_rate_hz, self._t)
            self._capture("tof_top")
        if s.vio_rate_hz > 0 and self._t >= self._next["vio"]:
            self._next["vio"] = _next_due(self._next["vio"], 1.0 / s.vio_rate_hz, self._t)
            self._publish_vio()
        if s.truth_rate_hz > 0 and self._t >= self._next["truth"]:
            self._next["truth"] = _next_due(self._next["truth"], 1.0 / s.truth_rate_hz, self._t)
            self._publish_truth()
            self._timed("truth", time.perf_counter())
        self._step_wall_s += time.perf_counter() - w0

    def _publish(self, k: str, msg: Any, *, video: bool = False) -> None:
        try:
            self.link.publish(k, msg, video=video)
        except Exception as exc:  # a link hiccup must not stop the simulation
            log.warning("publishing on %s failed: %s", k, exc)

    def _publish_infos(self) -> None:
        stamp = self.stamp_ns()
        infos = [("tracking_info", self.cameras.tracking_info), ("tof_info", self.cameras.tof_info)]
        if self._demand.top_wanted and self.cameras.tof_top_info is not None:
            infos.append(("tof_top_info", self.cameras.tof_top_info))
        for name, info in infos:
            frame = info.header.frame_id or name.replace("_info", "_optical")
            self._publish(self._keys[name], dataclasses.replace(info, header=Header(stamp_ns=stamp, frame_id=frame)))
            self._counts["infos"] += 1

    def _capture(self, cam: str) -> None:
        t0 = time.perf_counter()
        c = self.cameras
        info = c.tracking_info if cam == "tracking" else c.tof_top_info if cam == "tof_top" else c.tof_info
        renderer = c.tracking if cam == "tracking" else c.tof_top if cam == "tof_top" else c.tof
        stamp = self.stamp_ns()
        T_map_optical = self._T_map_base() @ self._T_base_optical(cam, info)
        out_buf, kw = self._frames.target(cam, renderer, info)  # the renderer may draw into the payload
        try:
            arr = renderer.render(T_map_optical, **kw)
        except Exception:
            log.exception("rendering the %s camera failed", cam)
            return
        t0 = self._timed(f"{cam}_render", t0)
        if arr is None:  # a dropped frame (the ToF camera loses some)
            if cam in ("tof", "tof_top"):
                self._counts["tof_dropouts"] += 1
            return
        if cam == "tracking":
            self._featureless = _low_texture(arr)  # VO needs texture (a shaft's wall is dark and smooth)
        self._seq[cam] += 1
        frame = info.header.frame_id or f"{cam}_optical"
        in_place = out_buf if out_buf is not None and arr is kw["out"] else None
        if not self._frames.publish(cam, self._keys[cam], arr, stamp, self._seq[cam], info.camera, frame, in_place):
            msg = image_from_array(arr, stamp_ns=stamp, camera=info.camera, frame_id=frame, seq=self._seq[cam])
            self._publish(self._keys[cam], msg, video=True)
        self._counts[cam] += 1
        self._timed(f"{cam}_publish", t0)

    def _T_map_base(self) -> np.ndarray:
        """``T_map_base`` of the true pose; with a vehicle, computed once per state (the cameras due in the
        same step share it: the same inputs, the same matrix)."""
        if self.vehicle is None:
            p, q, _ = self.true_pose()
            return T_map_base(p, q)
        s = self.vehicle.true_state  # a new object whenever the state changes (the vehicle's cache)
        cached = self._pose_T
        if cached is not None and cached[0] is s:
            return cached[1]
        T = T_map_base(np.array(s.position_m), np.array(s.orientation_wxyz))
        self._pose_T = (s, T)
        return T

    def _T_base_optical(self, cam: str, info: Any) -> np.ndarray:
        """``info.T_base_optical_matrix()``, kept while the camera's info is the same object."""
        cached = self._optical_T.get(cam)
        if cached is None or cached[0] is not info:
            cached = self._optical_T[cam] = (info, info.T_base_optical_matrix())
        return cached[1]

    def _publish_vio(self) -> None:
        """The tracking camera's visual odometry, as the VIO on the drone publishes it: the true pose plus
        the VO drift (the vehicle's drift model; for an external PX4, :class:`~sim.vehicle.VioDrift` on its
        true pose), with the covariance a VIO reports (larger over featureless ground, where it drifts)."""
        featureless = self._featureless
        if self.vehicle is not None:
            vio = self.vehicle.vio_state()
            p, q, v = vio.position_m, vio.orientation_wxyz, vio.velocity_m_s
            w = self.vehicle.true_state.angular_velocity_rad_s
            featureless = featureless or p[2] < 0.0
        else:
            tp, tq, tv = self.true_pose()
            featureless = featureless or tp[2] < 0.0  # map z: below the street, in a shaft
            d = self._vio_drift
            d.step(tp, self._t - self._vio_drift_t, featureless=featureless, still=not self.external.armed)
            self._vio_drift_t = self._t
            p = tuple(float(a + b) for a, b in zip(tp, d.bias_m))
            q = tuple(float(c) for c in matrix_to_quat_wxyz(rot_z(d.yaw_bias_rad) @ quat_wxyz_to_matrix(tq)))
            v, w = tuple(float(c) for c in tv), (0.0, 0.0, 0.0)
        sd = 0.05 if featureless else 0.02
        self._counts["vio"] = self._counts.get("vio", 0) + 1
        self._publish(self._keys["vio"], VisualOdometry(
            Header(stamp_ns=self.stamp_ns(), frame_id="odom"), tuple(float(c) for c in p), tuple(float(c) for c in q),
            tuple(float(c) for c in v), tuple(float(c) for c in w), (sd * sd, sd * sd, (sd / 2) ** 2), (0.05**2,) * 3, 0.01**2,
            0, 40 if featureless else 100))

    def _publish_truth(self) -> None:
        p, q, v = self.true_pose()
        self._counts["truths"] += 1
        self._publish(
            self._keys["truth"],
            SimTruth(
                header=Header(stamp_ns=self.stamp_ns(), frame_id="map"),
                position_m=tuple(float(x) for x in p),
                orientation_wxyz=tuple(float(x) for x in q),
                velocity_m_s=tuple(float(x) for x in v),
                collisions=len(self.collisions),
                last_collision=self.collisions[-1].surface if self.collisions else "",
                sim_time_s=self._t,
            ),
        )

    def _check_contacts(self) -> None:
        if self.vehicle is not None:  # the true state's own tuples (the contact check reads them as floats)
            s = self.vehicle.true_state
            self._contacts.check(self._t, s.position_m, s.orientation_wxyz, s.velocity_m_s)
            return
        p, q, v = self.true_pose()
        self._contacts.check(self._t, p, q, v)

    # ------------------------------------------------------------------------------- running

    def run(self, duration_s: float | None = None, *, realtime: bool = True, on_step: Callable[["SimRunner"], None] | None = None) -> SimStats:
        """Step until ``duration_s`` simulated seconds have passed (None: until :meth:`stop`).

        ``realtime`` paces the loop by the wall clock; without it the loop runs as fast as it can
        and stamps use the simulated epoch clock. ``on_step`` is called after every step.
        """
        if duration_s is not None:
            check_range("duration_s", duration_s, 0.0, 1e7)
        self._realtime = bool(realtime)
        t_start = self._t
        wall0 = time.perf_counter()
        while not self._stop.is_set() and not self._closed:
            if duration_s is not None and self._t - t_start >= duration_s - 1e-9:
                break
            self.step()
            if on_step is not None:
                on_step(self)
            if self._realtime:
                ahead = (self._t - t_start) - (time.perf_counter() - wall0)
                if ahead > 0:
                    self._stop.wait(ahead)
                elif ahead < -0.5:
                    wall0 += -ahead - 0.5  # fell behind: do not try to catch up more than 0.5 s
        return self.stats()

    def stop(self) -> None:
        """Make :meth:`run` return after the current step (thread- and signal-safe)."""
        self._stop.set()

    def stats(self) -> SimStats:
        timings = {k: (v[0] / v[1] * 1000.0 if v[1] else 0.0) for k, v in self._timing.items()}
        totals = {k: v[0] for k, v in self._timing.items()}
        return SimStats(
            sim_time_s=self._t,
            steps=self._steps,
            step_wall_s=self._step_wall_s,
            real_time_factor=self._t / self._step_wall_s if self._step_wall_s > 0 else 0.0,
            tracking_frames=self._counts["tracking"],
            tof_frames=self._counts["tof"],
            tof_dropouts=self._counts["tof_dropouts"],
            infos=self._counts["infos"],
            truths=self._counts["truths"],
            collisions=len(self.collisions),
            last_collision=self.collisions[-1].surface if self.collisions else "",
            timings_ms=timings,
            totals_s=totals,
            tof_top_frames=self._counts["tof_top"],
        )

    def close(self) -> None:
        """Stop, drop the liveliness token, close the MAVLink sockets (not the link); idempotent."""
        if self._closed:
            return
        self._stop.set()
        self._closed = True
        try:
            self._token.close()
        except Exception:
            log.debug("closing a liveliness handle failed", exc_info=True)
        self._demand.close()
        if self.autopilot is not None:
            self.autopilot.close()
        if self.tee is not None:
            self.tee.close()
        if self.external is not None and self._own_external:
            self.external.close()

    def __enter__(self) -> "SimRunner":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _low_texture(frame: np.ndarray) -> bool:
    """``float(frame[::4, ::4].std()) < 10.0``: too little texture for the VO.

    For a mono8 frame from integer sums: the variance of n pixels is K / n² with K = n·Σx² − (Σx)² an
    exact integer, so std < 10 ⇔ K < 100·n². Float rounding in NumPy's std is far smaller than the
    step between such variances (1/n²), so the two agree except at K = 100·n² exactly, where NumPy's
    own rounding decides: it is asked then (and for frames that are not mono8)."""
    sub = frame[::4, ::4]
    if frame.dtype != np.uint8 or sub.size == 0:
        return float(sub.std()) < 10.0
    n = sub.size
    if _cv2 is not None:
        c = np.ascontiguousarray(sub)
        s1 = int(_cv2.sumElems(c)[0])  # OpenCV sums 8-bit pixels in integers: exact
        # Σx² of 8-bit pixels is summed in integers too and returned as a double within far less than 0.5
        # of it (tests/sim/test_runner.py compares both sums with NumPy's exact ones)
        s2 = round(_cv2.norm(c, _cv2.NORM_L2SQR))
    else:
        f = sub.astype(np.float64)  # integers: their sums and squares are exact in doubles (n·255² < 2⁵³)
        s1 = int(f.sum())
        s2 = int(np.multiply(f, f, out=f).sum())  # a ufunc, not BLAS (whose threads would wait on a busy core)
    k = n * s2 - s1 * s1
    if k == 100 * n * n:
        return float(sub.std()) < 10.0
    return k < 100 * n * n


def _next_due(prev_due: float, period: float, now: float) -> float:
    """The next due time on a fixed cadence; after a stall, restart from now."""
    nxt = prev_due + period
    return nxt if nxt > now else now + period
