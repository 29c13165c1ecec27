"""ROS 1 bags written by rosbags → this project's MCAP; then re-run detection on the imported log."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from sewerdrone import messages as m

from groundstation.logs.bag_import import BagImportError, TopicChoice, detect_topics, import_bag
from groundstation.logs.index import LogIndex
from groundstation.logs.replay import Replayer

rosbags = pytest.importorskip("rosbags")

T0 = 1_700_000_000_000_000_000
MANHOLE_XY = (2.5, 0.0)


@functools.lru_cache(maxsize=None)
def _rendered(n_frames: int):
    """The tracking camera and ``n_frames`` rendered frames of a 0.7 m manhole ahead (rendered once)."""
    from evaluation.synth_images import marked_street, pose_T_map_optical, tracking_camera_info
    from sim.cameras import TrackingRenderer
    from sim.world import DiscMarking

    info = tracking_camera_info()
    renderer = TrackingRenderer(marked_street((DiscMarking(MANHOLE_XY, 0.7, 55.0),), seed=3), info, seed=3)
    frames = []
    for i in range(n_frames):
        x = 0.01 * (2 + 5 * i)
        frames.append(renderer.render(pose_T_map_optical(info, (x, 0.0, 2.0))))
    return info, tuple(frames)


def _write_bag(path, *, n_frames=6, depth_encoding="32FC1", camera_model="equidistant", compressed=False):
    import cv2
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]

    def hdr(t_ns, frame, seq=0):
        return Header(seq=seq, stamp=Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000), frame_id=frame)

    info, frames = _rendered(max(n_frames, 4))
    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    with Writer(path) as w:
        c_img = w.add_connection("/camera/image_raw" + ("/compressed" if compressed else ""),
                                 "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image", typestore=ts)
        c_info = w.add_connection("/camera/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ts)
        c_depth = w.add_connection("/tof/depth/image_raw", "sensor_msgs/msg/Image", typestore=ts)
        c_dinfo = w.add_connection("/tof/depth/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ts)
        c_odom = w.add_connection("/mavros/local_position/odom", "nav_msgs/msg/Odometry", typestore=ts)
        for k in range(n_frames * 5 + 5):  # odometry at 5× the frame rate, starting before the first frame
            t = T0 + k * 20_000_000
            x = 0.01 * k
            odom = T["nav_msgs/msg/Odometry"](
                header=hdr(t, "map"), child_frame_id="base_link",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](
                    pose=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=x, y=0.0, z=2.0),
                                                     orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)),
                    covariance=np.zeros(36)),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=0.5, y=0.0, z=0.0),
                                                       angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)),
                    covariance=np.zeros(36)))
            w.write(c_odom, t, ts.serialize_ros1(odom, "nav_msgs/msg/Odometry"))
        for i in range(n_frames):
            t = T0 + 40_000_000 + i * 100_000_000
            frame = frames[i]
            if compressed:
                ok, buf = cv2.imencode(".jpg", frame)
                msg = T["sensor_msgs/msg/CompressedImage"](header=hdr(t, "cam", i), format="jpeg", data=buf.ravel())
                w.write(c_img, t, ts.serialize_ros1(msg, "sensor_msgs/msg/CompressedImage"))
            else:
                msg = T["sensor_msgs/msg/Image"](header=hdr(t, "cam", i), height=480, width=640, encoding="mono8",
                                                  is_bigendian=0, step=640, data=frame.ravel())
                w.write(c_img, t, ts.serialize_ros1(msg, "sensor_msgs/msg/Image"))
            cam = T["sensor_msgs/msg/CameraInfo"](
                header=hdr(t, "cam", i), height=480, width=640, distortion_model=camera_model,
                D=np.array(info.D, dtype=float), K=np.array(info.K, dtype=float), R=np.eye(3).ravel(),
                P=np.zeros(12), binning_x=0, binning_y=0, roi=roi)
            w.write(c_info, t, ts.serialize_ros1(cam, "sensor_msgs/msg/CameraInfo"))
            depth_m = np.full((172, 224), 2.0, np.float32)
            depth_m[60:110, 80:140] = np.nan  # the shaft: no return
            if depth_encoding == "32FC1":
                raw, step = depth_m.astype("<f4").tobytes(), 224 * 4
            else:
                raw, step = np.nan_to_num(depth_m * 1000).astype("<u2").tobytes(), 224 * 2
            dmsg = T["sensor_msgs/msg/Image"](header=hdr(t + 5_000_000, "tof", i), height=172, width=224, encoding=depth_encoding,
                                               is_bigendian=0, step=step, data=np.frombuffer(raw, np.uint8))
            w.write(c_depth, t + 5_000_000, ts.serialize_ros1(dmsg, "sensor_msgs/msg/Image"))
            dinfo = T["sensor_msgs/msg/CameraInfo"](
                header=hdr(t + 5_000_000, "tof", i), height=172, width=224, distortion_model="plumb_bob",
                D=np.zeros(5), K=np.array([200.0, 0, 112, 0, 200.0, 86, 0, 0, 1]), R=np.eye(3).ravel(),
                P=np.zeros(12), binning_x=0, binning_y=0, roi=roi)
            w.write(c_dinfo, t + 5_000_000, ts.serialize_ros1(dinfo, "sensor_msgs/msg/CameraInfo"))
    return info


def _decoded(path):
    out = []
    with LogIndex(path) as idx:
        for i in range(len(idx)):
            ch, t, data = idx.read(i)
            out.append((ch.topic, t, m.decode(data)))
    return out


def test_topics_are_detected_by_type(tmp_path):
    bag = tmp_path / "flight.bag"
    _write_bag(bag, n_frames=2)
    t = detect_topics(bag)
    assert t == TopicChoice("/camera/image_raw", "/camera/camera_info", "/tof/depth/image_raw",
                            "/tof/depth/camera_info", "/mavros/local_position/odom")
    with pytest.raises(BagImportError, match="depth topic '/nope'"):
        detect_topics(bag, TopicChoice(depth="/nope"))


@pytest.mark.parametrize("depth_encoding", ["32FC1", "16UC1"])
def test_import_converts_images_infos_depth_and_odometry(tmp_path, depth_encoding):
    bag = tmp_path / "flight.bag"
    info = _write_bag(bag, n_frames=3, depth_encoding=depth_encoding)
    out = tmp_path / "flight.mcap"
    fractions = []
    res = import_bag(bag, out, drone_id="field1", progress=fractions.append)
    assert res, res.reason
    assert fractions[-1] == 1.0
    assert res.counts[m.Keys.TRACKING_IMAGE] == 3 and res.counts[m.Keys.TOF_DEPTH] == 3
    assert res.counts[m.Keys.VEHICLE_STATE] == 20
    assert res.counts[m.Keys.TRACKING_INFO] == 1  # at most one a second
    got = _decoded(out)
    imgs = [(t, x) for k, t, x in got if k == m.key("field1", m.Keys.TRACKING_IMAGE)]
    assert imgs[0][0] == T0 + 40_000_000 == imgs[0][1].header.stamp_ns  # log time = header stamp
    assert imgs[0][1].encoding == m.ImageEncoding.MONO8 and (imgs[0][1].width, imgs[0][1].height) == (640, 480)
    cam = next(x for k, t, x in got if k == m.key("field1", m.Keys.TRACKING_INFO))
    assert cam.distortion_model == m.DistortionModel.EQUIDISTANT
    assert cam.K == info.K and cam.D == info.D
    tof = next(x for k, t, x in got if k == m.key("field1", m.Keys.TOF_INFO))
    assert tof.distortion_model == m.DistortionModel.NONE and tof.depth_max_m == 4.0
    depth = m.image_to_array(next(x for k, t, x in got if k == m.key("field1", m.Keys.TOF_DEPTH)))
    assert depth.shape == (172, 224)
    assert depth[0, 0] == pytest.approx(2.0) and np.isnan(depth[80, 100])
    vs = [x for k, t, x in got if k == m.key("field1", m.Keys.VEHICLE_STATE)]
    assert vs[3].position_m == pytest.approx((0.03, 0.0, 2.0)) and vs[3].orientation_wxyz == (1.0, 0.0, 0.0, 0.0)
    assert vs[3].velocity_m_s == pytest.approx((0.5, 0.0, 0.0))


def test_compressed_images_and_fisheye_name(tmp_path):
    bag = tmp_path / "c.bag"
    _write_bag(bag, n_frames=2, compressed=True, camera_model="fisheye")
    res = import_bag(bag, tmp_path / "c.mcap")
    assert res and res.topics.tracking == "/camera/image_raw/compressed"
    assert res.topics.tracking_info == "/camera/camera_info"
    got = _decoded(tmp_path / "c.mcap")
    img = next(x for k, t, x in got if k.endswith(m.Keys.TRACKING_IMAGE))
    assert img.encoding == m.ImageEncoding.JPEG and m.image_to_array(img).shape == (480, 640)
    cam = next(x for k, t, x in got if k.endswith(m.Keys.TRACKING_INFO))
    assert cam.distortion_model == m.DistortionModel.EQUIDISTANT
    # The bag's JPEG bytes are the log's frame, stored once as a foxglove.CompressedImage; depth as
    # a foxglove.RawImage.
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        conn = [c for c in reader.connections if c.topic == "/camera/image_raw/compressed"]
        bag_jpegs = [bytes(reader.deserialize(raw, c.msgtype).data) for c, _t, raw in reader.messages(connections=conn)]
    assert [x.data for k, t, x in got if k.endswith(m.Keys.TRACKING_IMAGE)] == bag_jpegs
    with LogIndex(tmp_path / "c.mcap") as idx:
        kinds = {ch.topic: ch.schema_name for ch in idx.channels.values() if ch.is_image}
    assert kinds == {m.key("bag", m.Keys.TRACKING_IMAGE): "foxglove.CompressedImage",
                     m.key("bag", m.Keys.TOF_DEPTH): "foxglove.RawImage"}


def test_bad_bags_are_refused_clearly(tmp_path):
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"#ROSBAG V9.9\nnonsense")
    with pytest.raises(BagImportError, match="cannot read the bag"):
        import_bag(junk, tmp_path / "o.mcap")
    bag = tmp_path / "ok.bag"
    _write_bag(bag, n_frames=1)
    with pytest.raises(ValueError, match="drone_id"):
        import_bag(bag, tmp_path / "o.mcap", drone_id="a/b")


def test_imported_bag_replays_and_reruns_detection(tmp_path):
    from groundstation.logs.rerun import rerun_log

    bag = tmp_path / "flight.bag"
    _write_bag(bag, n_frames=4)
    out = tmp_path / "flight.mcap"
    assert import_bag(bag, out, drone_id="field1")
    with Replayer(out, start_thread=False) as r:
        assert r.drone_ids == ("field1",)
        assert r.frame_channel().topic == m.key("field1", m.Keys.TRACKING_IMAGE)
    s = rerun_log(out, "detection", keep_messages=True)
    assert s, s.reason
    assert s.frames == 4 and s.new_results == 4 and s.old_results == 0
    assert s.new_found >= 3, s  # the rendered manhole is found again
    key, det = s.new_messages[0]
    assert key == m.key("field1-rerun", m.Keys.DETECTIONS)
    # Its centre in map lies on the manhole that was rendered.
    best = max((mh for _k, d in s.new_messages for mh in d.manholes), key=lambda mh: mh.confidence)
    assert math.hypot(best.center_map_m[0] - MANHOLE_XY[0], best.center_map_m[1] - MANHOLE_XY[1]) < 0.15


def test_import_bag_cli(tmp_path, capsys):
    from sewerdrone.cli import main

    bag = tmp_path / "flight.bag"
    _write_bag(bag, n_frames=2)
    assert main(["import-bag", str(bag), "-o", str(tmp_path / "o.mcap"), "--drone-id", "f2"]) == 0
    out = capsys.readouterr()
    assert "tracking=/camera/image_raw" in out.out and "importing" in out.err
    assert main(["import-bag", str(bag), "-o", str(tmp_path / "o.mcap"), "--pose-topic", "/missing"]) == 2
