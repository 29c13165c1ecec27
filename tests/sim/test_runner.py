"""The simulator runner: what it publishes over the link, its clock, and contacts as collisions."""

from __future__ import annotations

import math
import socket

import numpy as np
import pytest

from sewerdrone.geometry import T_map_base, camera_mount_transform, intrinsics_matrix
from sewerdrone.errors import SettingsError
from sewerdrone.link import InMemoryLink
from sewerdrone.messages import CameraInfo, DistortionModel, Header, Image, ImageEncoding, Keys, SimTruth, image_to_array, key
from sim.runner import SimCameras, SimRunner, SimSettings

EPOCH = 1_700_000_000_000_000_000


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class FakeWorld:
    """Flat street with one vertical wall at x = 1 m (only for the runner's unit tests)."""

    def shaft_at(self, x, y):
        return None

    def floor_z_at(self, x, y, *, z_m=None):
        return 0.0

    def contacts(self, position_m, orientation_wxyz=(1.0, 0.0, 0.0, 0.0)):
        half_width_m, half_height_m = 0.1289, 0.1089
        x, y, z = position_m
        out = []
        if z - half_height_m <= 0:
            out.append("ground")
        if x + half_width_m >= 1.0:
            out.append("wall:fake")
        return tuple(out)


class FakeRenderer:
    def __init__(self, shape, value, dtype):
        self.shape, self.value, self.dtype = shape, value, dtype
        self.poses: list[np.ndarray] = []

    def render(self, T_map_optical):
        self.poses.append(np.array(T_map_optical))
        return np.full(self.shape, self.value, dtype=self.dtype)


def fake_cameras() -> SimCameras:
    ti = CameraInfo(
        header=Header(0, "tracking_optical"),
        camera="tracking",
        width=640,
        height=480,
        K=tuple(intrinsics_matrix(280, 280, 319.5, 239.5).ravel()),
        D=(0.0, 0.0, 0.0, 0.0),
        distortion_model=DistortionModel.EQUIDISTANT,
        T_base_optical=tuple(camera_mount_transform((0.1, 0, 0), math.pi / 4).ravel()),
        rate_hz=30.0,
    )
    fi = CameraInfo(
        header=Header(0, "tof_optical"),
        camera="tof",
        width=224,
        height=172,
        K=tuple(intrinsics_matrix(110, 110, 111.5, 85.5).ravel()),
        D=(),
        distortion_model=DistortionModel.NONE,
        T_base_optical=tuple(camera_mount_transform((0, 0, -0.06), math.pi / 2).ravel()),
        rate_hz=15.0,
        depth_min_m=0.5,
        depth_max_m=4.0,
    )
    return SimCameras(ti, fi, FakeRenderer((480, 640), 128, np.uint8), FakeRenderer((172, 224), 2.0, np.float32))


@pytest.fixture
def link():
    lk = InMemoryLink()
    yield lk
    lk.close()


def make_runner(link, world=None, **kw) -> SimRunner:
    settings = SimSettings(mavlink_url=f"udpout:127.0.0.1:{free_udp_port()}", epoch_start_ns=EPOCH, **kw)
    return SimRunner(world or FakeWorld(), link, "d1", settings=settings, cameras=fake_cameras())


def collect(link, pattern="sewerdrone/d1/**"):
    got: list[tuple[str, object]] = []
    link.subscribe(pattern, lambda k, m: got.append((k, m)))
    return got


def test_publishes_images_infos_and_truth_at_their_rates(link):
    got = collect(link)
    alive: list = []
    link.watch_liveliness("sewerdrone/*/alive/**", lambda k, a: alive.append((k, a)))
    r = make_runner(link)
    try:
        assert (key("d1", Keys.ALIVE + "/sim"), True) in alive
        stats = r.run(2.0, realtime=False)
        by_key: dict[str, list] = {}
        for k, m in got:
            by_key.setdefault(k, []).append(m)
        tracking = by_key[key("d1", Keys.TRACKING_IMAGE)]
        tof = by_key[key("d1", Keys.TOF_DEPTH)]
        assert 59 <= len(tracking) <= 61 and 29 <= len(tof) <= 31
        assert stats.tracking_frames == len(tracking) and stats.tof_frames == len(tof)
        assert 19 <= len(by_key[key("d1", Keys.SIM_TRUTH)]) <= 21
        assert 2 <= len(by_key[key("d1", Keys.TRACKING_INFO)]) <= 3
        assert 2 <= len(by_key[key("d1", Keys.TOF_INFO)]) <= 3
        t0, tf0 = tracking[0], tof[0]
        assert isinstance(t0, Image) and t0.encoding == ImageEncoding.MONO8 and (t0.width, t0.height) == (640, 480)
        assert t0.header.frame_id == "tracking_optical" and t0.camera == "tracking"
        assert tf0.encoding == ImageEncoding.DEPTH_MM_U16 and (tf0.width, tf0.height) == (224, 172)
        assert tf0.header.frame_id == "tof_optical"
        assert np.allclose(image_to_array(tf0), 2.0)
        # fast mode: stamps are the simulated epoch clock, 1/30 s apart, increasing
        stamps = [m.header.stamp_ns for m in tracking]
        assert stamps[0] >= EPOCH and stamps[-1] <= EPOCH + 2_000_000_000 + 10_000_000
        assert all(b > a for a, b in zip(stamps, stamps[1:]))
        assert abs(np.median(np.diff(stamps)) - 1e9 / 30) < 1e7
        assert [m.header.seq for m in tracking] == list(range(1, len(tracking) + 1))
        truth = by_key[key("d1", Keys.SIM_TRUTH)][-1]
        assert isinstance(truth, SimTruth) and truth.collisions == 0
        assert math.isclose(truth.sim_time_s, r.sim_time_s, abs_tol=0.11)
        assert np.allclose(truth.position_m, r.vehicle.true_state.position_m, atol=1e-6)
        assert set(stats.timings_ms) >= {"vehicle", "autopilot", "tracking_render", "tof_render"}
    finally:
        r.close()
    assert (key("d1", Keys.ALIVE + "/sim"), False) in alive


def test_cameras_render_at_the_true_pose_times_the_mount(link):
    r = make_runner(link)
    try:
        r.vehicle.place((0.3, -0.2, 1.5))
        r.run(0.05, realtime=False)
        s = r.vehicle.true_state
        expected = T_map_base(s.position_m, s.orientation_wxyz) @ r.cameras.tracking_info.T_base_optical_matrix()
        assert np.allclose(r.cameras.tracking.poses[-1], expected, atol=0.02)  # the body falls a little between frames
        # the ToF looks straight down (optical z = −map z) when the body is level
        assert np.allclose(r.cameras.tof.poses[-1][:3, 2], [0, 0, -1], atol=1e-6)
    finally:
        r.close()


def test_tof_rate_change_publishes_the_new_info(link):
    got = collect(link, key("d1", Keys.TOF_INFO))
    r = make_runner(link)
    try:
        r.run(0.1, realtime=False)
        n = len(got)
        r.set_tof_rate(45.0)
        r.step()
        assert len(got) == n + 1 and got[-1][1].rate_hz == 45.0
        frames = r.stats().tof_frames
        r.run(1.0, realtime=False)
        assert 43 <= r.stats().tof_frames - frames <= 46
        with pytest.raises(SettingsError, match="tof_rate_hz"):
            r.set_tof_rate(100.0)
    finally:
        r.close()


def test_resting_on_the_ground_is_no_collision_but_a_push_into_the_wall_is_one(link):
    r = make_runner(link)
    try:
        r.run(1.0, realtime=False)
        assert r.collisions == []  # the body rests on the street: a contact, not a collision
        r.vehicle.place((0.7, 0.0, 2.0))
        r.run(0.1, realtime=False)
        r.vehicle.push((2.0, 0.0, 0.0))
        r.run(0.5, realtime=False)
        walls = [c for c in r.collisions if c.surface == "wall:fake"]
        assert len(walls) == 1, "one contact episode counts once"
        assert walls[0].speed_m_s > 1.5
        # the wall is solid: the body stays on this side
        assert r.vehicle.true_state.position_m[0] + r.settings.vehicle.width_m / 2 < 1.0 + 0.05
        # it falls (disarmed) onto the street fast: a hard landing is a collision too
        r.run(1.0, realtime=False)
        assert any(c.surface == "ground" for c in r.collisions)
        truths = []
        link.subscribe(key("d1", Keys.SIM_TRUTH), lambda k, m: truths.append(m))
        r.run(0.2, realtime=False)
        assert truths[-1].collisions == len(r.collisions) >= 2
        assert truths[-1].last_collision == r.collisions[-1].surface
    finally:
        r.close()


def test_settings_are_validated():
    with pytest.raises(SettingsError, match="tof_rate_hz"):
        SimSettings(tof_rate_hz=60.0)
    with pytest.raises(SettingsError, match="physics_hz"):
        SimSettings(physics_hz=5.0)
    with pytest.raises(SettingsError, match="mavlink_url"):
        SimSettings(mavlink_url="nowhere")


def test_realtime_run_is_paced_and_stops(link):
    r = make_runner(link)
    try:
        import threading
        import time

        th = threading.Thread(target=r.run, kwargs={"realtime": True})
        wall0 = time.perf_counter()
        th.start()
        time.sleep(0.3)
        r.stop()
        th.join(timeout=5)
        assert not th.is_alive()
        # paced: it cannot have simulated much more than the wall time that passed
        assert r.sim_time_s <= (time.perf_counter() - wall0) + 0.1
    finally:
        r.close()


def test_with_the_real_world_and_cameras_a_push_into_the_shaft_wall_is_a_collision(link):
    scenario = pytest.importorskip("sim.scenario")
    pytest.importorskip("sim.cameras")
    world = scenario.default_scenario()
    shaft = world.shafts[0]
    cx, cy = shaft.center_xy_m
    got = collect(link)
    settings = SimSettings(mavlink_url=f"udpout:127.0.0.1:{free_udp_port()}", epoch_start_ns=EPOCH)
    r = SimRunner(world, link, "d1", settings=settings)
    try:
        r.run(0.2, realtime=False)
        imgs = [m for k, m in got if k == key("d1", Keys.TRACKING_IMAGE)]
        assert imgs and image_to_array(imgs[-1]).std() > 5, "the street is textured"
        r.vehicle.place((cx, cy, -1.0))
        r.vehicle.push((1.5, 0.0, 0.0))
        r.run(0.4, realtime=False)
        assert any(c.surface == f"wall:{shaft.name}" for c in r.collisions)
        depth = [m for k, m in got if k == key("d1", Keys.TOF_DEPTH)]
        assert depth
    finally:
        r.close()


def test_cli_prints_where_it_sends_mavlink_and_stops_cleanly_on_sigterm():
    import os
    import signal
    import subprocess
    import sys

    tcp = socket.socket()
    tcp.bind(("127.0.0.1", 0))
    zport = tcp.getsockname()[1]
    tcp.close()
    url = f"udpout:127.0.0.1:{free_udp_port()}"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "sewerdrone.cli", "sim", "--mavlink", url, "--drone-id", "clitest",
           "--zenoh-listen", f"tcp/127.0.0.1:{zport}", "--zenoh-connect", f"tcp/127.0.0.1:{zport}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = proc.stdout.readline()
        assert url in line, line
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
        assert proc.returncode == 0, err[-2000:]
        assert "simulated" in err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.parametrize("hil", [True, False])
def test_external_autopilot_pose_drives_the_cameras_with_the_world_offset(link, hil):
    from sim.autopilot import AutopilotParams, SimAutopilot
    from sim.vehicle import Quadrotor

    port = free_udp_port()
    ext_vehicle = Quadrotor(seed=4)
    px4 = SimAutopilot(ext_vehicle, f"udpout:127.0.0.1:{port}", settings=AutopilotParams(estimator_init_s=0.0, send_hil_state=hil))
    settings = SimSettings(external_autopilot=f"udpin:127.0.0.1:{port}", world_offset_z_m=3.0, epoch_start_ns=EPOCH)
    r = SimRunner(FakeWorld(), link, "d1", settings=settings, cameras=fake_cameras())
    assert r.vehicle is None and r.autopilot is None
    t = 0.0

    def advance(n):
        nonlocal t
        for _ in range(n):
            t += 0.01
            ext_vehicle.step(0.01)
            px4.update(t)
            r.step()

    try:
        advance(30)
        assert r.external.connected
        ext_vehicle.place((0.5, 2.0, 5.0))
        advance(30)
        p, q, _ = r.true_pose()
        assert r.external.source == ("hil_state" if hil else "local_position")
        expected = np.array(ext_vehicle.true_state.position_m if hil else ext_vehicle.reported_state().position_m)
        # HIL positions are aligned to PX4's local frame at the first fix, so both agree
        assert np.allclose(p, expected - [0, 0, 3.0], atol=0.05)
        assert np.allclose(r.cameras.tof.poses[-1][:3, 3], p + [0, 0, -0.06], atol=0.05)
        # PX4's ground is 3 m below the virtual street: no contacts counted there; above it they are
        assert r.collisions == []
        ext_vehicle.place((0.95, 2.0, 5.0))
        advance(5)
        assert [c.surface for c in r.collisions] == ["wall:fake"]
    finally:
        r.close()
        px4.close()


def test_bench_prints_one_json_object_with_the_real_time_factor(capsys):
    import argparse
    import json

    pytest.importorskip("sim.cameras")
    from evaluation import bench_sim as bench

    parser = argparse.ArgumentParser()
    parser.add_argument("--json", action="store_true")
    bench.configure(parser)
    args = parser.parse_args(["--json", "--duration", "6", "--window", "3", "--cores", "0"])
    assert bench.run(args) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1
    result = json.loads(out[0])
    assert result["real_time_factor"] > 0 and result["windows"] == 2
    assert 29 <= result["tracking_hz"] <= 31 and 14 <= result["tof_hz"] <= 16
    assert {"tracking_render", "tof_render", "vehicle", "autopilot"} <= set(result["part_ms_per_call"])
    assert result["final_mode"] == "OFFBOARD", "the in-process client got the vehicle into OFFBOARD"


class _SeqRenderer:
    """Frames that change every call (a counter pattern), optionally drawn into ``out``."""

    def __init__(self, shape, dtype, *, takes_out):
        self.shape, self.dtype, self.n = shape, dtype, 0
        self.frames: list[np.ndarray] = []
        if takes_out:
            self.render = self._render_out

    def _frame(self):
        self.n += 1
        h, w = self.shape
        if self.dtype == np.uint8:
            a = ((np.arange(h * w).reshape(h, w) + 7 * self.n) % 251).astype(np.uint8)
        else:  # depth with every case of the encoding: NaN, inf, ≤ 0, sub-mm, out of range, halves
            a = (0.5 + (np.arange(h * w).reshape(h, w) % 997) * 0.0037 + 0.001 * self.n).astype(self.dtype)
            a.flat[:8] = [np.nan, np.inf, -1.0, 0.0, 1e-5, 70.0, 1.0005, 2.0015]
        self.frames.append(a.copy())
        return a

    def render(self, T_map_optical):
        return self._frame()

    def _render_out(self, T_map_optical, *, out=None):
        a = self._frame()
        if out is None:
            return a
        out[...] = a
        return out


@pytest.mark.parametrize("takes_out", [True, False])
def test_frames_published_in_place_decode_as_image_from_array(link, takes_out):
    from sewerdrone.messages import image_from_array

    got = collect(link)
    raw: list[bytes | bytearray] = []
    link.subscribe_raw(key("d1", Keys.TRACKING_IMAGE), lambda k, p: raw.append(p))  # held: never reused
    cams = fake_cameras()
    tr = _SeqRenderer((480, 640), np.uint8, takes_out=takes_out)
    tof = _SeqRenderer((172, 224), np.float32, takes_out=False)
    import dataclasses

    cams = dataclasses.replace(cams, tracking=tr, tof=tof)
    settings = SimSettings(mavlink_url=f"udpout:127.0.0.1:{free_udp_port()}", epoch_start_ns=EPOCH)
    r = SimRunner(FakeWorld(), link, "d1", settings=settings, cameras=cams)
    try:
        r.run(0.5, realtime=False)
    finally:
        r.close()
    imgs = [m for k, m in got if k == key("d1", Keys.TRACKING_IMAGE)]
    depths = [m for k, m in got if k == key("d1", Keys.TOF_DEPTH)]
    assert len(imgs) == len(tr.frames) >= 14 and len(depths) == len(tof.frames) >= 7
    for m, a in zip(imgs, tr.frames):
        assert m == image_from_array(a, stamp_ns=m.header.stamp_ns, camera="tracking", frame_id="tracking_optical", seq=m.header.seq)
    for m, a in zip(depths, tof.frames):
        assert m == image_from_array(a, stamp_ns=m.header.stamp_ns, camera="tof", frame_id="tof_optical", seq=m.header.seq)
    # payloads a subscriber holds are never overwritten by later frames
    from sewerdrone.messages import decode

    assert len(raw) == len(imgs)
    for p, m in zip(raw, imgs):
        assert decode(p) == m


def test_payload_buffers_are_reused_once_released(link):
    seen: list[int] = []
    link.subscribe_raw(key("d1", Keys.TRACKING_IMAGE), lambda k, p: seen.append(id(p)))
    r = make_runner(link)
    try:
        r.run(0.5, realtime=False)
    finally:
        r.close()
    assert len(seen) >= 14 and len(set(seen)) <= 2  # released at once: one buffer (or two) serves every frame


def test_encode_head_pads_to_its_size_and_refuses_what_does_not_fit():
    import dataclasses

    from sewerdrone.messages import BlobSpace, decode, encode, encode_head, image_from_array

    a = np.arange(12, dtype=np.uint8).reshape(3, 4)
    img = image_from_array(a, stamp_ns=5, camera="tracking", frame_id="f", seq=3)
    spaced = dataclasses.replace(img, data=BlobSpace(a.size))
    head = encode_head(spaced, head_size=300)
    assert len(head) == 300 and decode(head + a.tobytes()) == img
    assert decode(encode_head(spaced) + a.tobytes()) == img
    with pytest.raises(ValueError, match="head_size"):
        encode_head(spaced, head_size=40)
    with pytest.raises(TypeError):
        encode(spaced)
    with pytest.raises(TypeError):
        encode_head(img)


def test_external_hil_pose_moves_smoothly_between_the_integer_steps_of_lat_lon():
    """HIL_STATE_QUATERNION's lat/lon are integers of 1e-7° (11 mm): the pose the cameras are rendered at
    follows the true track within a few mm instead of jumping by the quantum; a teleport is taken at once."""
    from types import SimpleNamespace

    from sim.runner import ExternalPose

    pose = ExternalPose(f"udpin:127.0.0.1:{free_udp_port()}")
    lat0, lon0 = 47.397742, 8.545594
    r_earth = ExternalPose._EARTH_R
    err_raw, err_smooth = [], []

    def hil(t_s, east_m, north_m, ve, vn):
        lat = lat0 + math.degrees(north_m / r_earth)
        lon = lon0 + math.degrees(east_m / (r_earth * math.cos(math.radians(lat0))))
        return SimpleNamespace(lat=int(lat * 1e7), lon=int(lon * 1e7), alt=int(500_000), vx=int(vn * 100), vy=int(ve * 100), vz=0,
                               attitude_quaternion=(1.0, 0.0, 0.0, 0.0), time_usec=0)  # as PX4 v1.16 sends it

    try:
        east = north = 0.0
        for i in range(400):  # 8 s at 50 Hz: still, then 0.13 m/s east and 0.07 m/s north
            t = i * 0.02
            ve, vn = (0.13, 0.07) if t >= 2.0 else (0.0, 0.0)
            east += ve * 0.02
            north += vn * 0.02
            m = hil(t, east, north, ve, vn)
            pose._on_hil(m, t)
            if pose._origin is None:
                continue
            if t == pytest.approx(1.2, abs=0.01):
                ref = pose.position_m[:2] - (east, north)  # the frame's origin: the first fix
            if t > 3.0:
                lat_f, lon_f = pose._origin[:2]
                fix_n = math.radians(m.lat * 1e-7 - lat_f) * r_earth
                fix_e = math.radians(m.lon * 1e-7 - lon_f) * r_earth * math.cos(math.radians(lat_f))
                err_raw.append((fix_e - east, fix_n - north))
                err_smooth.append(tuple(pose.position_m[:2] - ref - (east, north)))
        # the fixes are floored to the quantum: off by 0-11 mm, changing from message to message; the
        # smoothed pose keeps a steady offset (within one quantum) and moves with the true track
        err_raw, err_smooth = np.array(err_raw), np.array(err_smooth)
        assert np.abs(err_raw).max() > 0.008 and err_raw.std(axis=0).max() > 0.002
        assert np.abs(err_smooth).max() < 0.012
        assert err_smooth.std(axis=0).max() < err_raw.std(axis=0).min() / 2
        assert np.abs(np.diff(err_smooth, axis=0)).max() < 0.003  # no 11 mm jumps from one message to the next
        # a teleport (a reset, a placement) is taken as it is
        pose._on_hil(hil(8.02, east + 1.0, north, 0.0, 0.0), 8.02)
        assert pose.position_m[0] - ref[0] == pytest.approx(east + 1.0, abs=0.012)
    finally:
        pose.close()
