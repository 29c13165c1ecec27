import math

from onboard.detection.node import DetectionNode
from evaluation.synth_images import marked_street, pose_T_map_optical, tracking_camera_info
from sewerdrone.link import InMemoryLink, wait_for
from sim.cameras import TrackingRenderer
from sim.world import DiscMarking
from sewerdrone.messages import (
    Detections,
    Header,
    Health,
    Keys,
    TargetRequest,
    VehicleState,
    image_from_array,
    key,
)

DRONE = "d1"
T0 = 1_700_000_000_000_000_000


def vehicle_state(stamp, position):
    return VehicleState(Header(stamp), tuple(position), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), True, "OFFBOARD", False, True, 0.1, 90.0)


def disc_seen_from(gray: float, position=(-2.0, 0.3, 2.0)):
    """The camera info and the tracking frame of a 0.7 m disc of ``gray`` at the origin, seen from ``position``."""
    ci = tracking_camera_info()
    renderer = TrackingRenderer(marked_street((DiscMarking((0.0, 0.0), 0.7, gray),)), ci, seed=0)
    return ci, renderer.render(pose_T_map_optical(ci, position))


def test_node_end_to_end_over_the_in_memory_link():
    ci, frame = disc_seen_from(60.0)
    position = (-2.0, 0.3, 2.0)
    bus = InMemoryLink()
    ground = bus.peer()
    got: list[Detections] = []
    health: list[Health] = []
    ground.subscribe(key(DRONE, Keys.DETECTIONS), lambda k, m: got.append(m))
    ground.subscribe(key(DRONE, Keys.HEALTH + "/detection"), lambda k, m: health.append(m))
    node = DetectionNode(bus, DRONE, health_period_s=0.1).start()
    try:
        # A frame before any camera info or pose is answered with a reason, not a crash.
        ground.publish(key(DRONE, Keys.TRACKING_IMAGE), image_from_array(frame, stamp_ns=T0 - 10**9, camera="tracking"))
        assert wait_for(lambda: len(got) >= 1, 5.0)
        assert got[0].manholes == () and "camera info" in got[0].reason
        ground.publish(key(DRONE, Keys.TRACKING_INFO), ci)
        for i in range(4):
            stamp = T0 + i * 33_000_000
            ground.publish(key(DRONE, Keys.VEHICLE_STATE), vehicle_state(stamp, position))
            ground.publish(key(DRONE, Keys.TRACKING_IMAGE), image_from_array(frame, stamp_ns=stamp, camera="tracking"))
            n = len(got)
            assert wait_for(lambda: len(got) > n, 10.0)
        last = got[-1]
        assert last.header.stamp_ns == T0 + 3 * 33_000_000
        assert len(last.K_undistorted) == 9 and last.algorithm == "aamed"
        assert len(last.manholes) == 1, last.reason
        m = last.manholes[0]
        assert m.track_id == 1 and m.confirmed
        assert math.hypot(*m.center_map_m[:2]) < 0.03
        # The operator's click on the manhole is accepted, one on empty ground rejected.
        reply = node.resolve_target(TargetRequest("q1", "op", pixel_uv=(m.ellipse.cx_px, m.ellipse.cy_px)))
        assert reply.accepted and reply.track_id == 1 and math.hypot(*reply.goal_m[:2]) < 0.03
        reply = node.resolve_target(TargetRequest("q2", "op", pixel_uv=(600.0, 460.0)))
        assert not reply.accepted and reply.reason.startswith("no ellipse here"), reply.reason
        ground.publish(key(DRONE, Keys.TRACKING_IMAGE), image_from_array(frame, stamp_ns=T0 + 4 * 33_000_000, camera="tracking"))
        assert wait_for(lambda: got[-1].selected_track_id == 1, 5.0)
        assert wait_for(lambda: any(h.ok for h in health), 5.0)
        assert health[-1].node == "detection"
        assert [t.track_id for t in node.tracks()] == [1]
    finally:
        node.close()


def test_a_click_chooses_a_manhole_sized_circle_that_does_not_look_open():
    # A light disc of a manhole's size (a far or sunlit opening looks like this, and so does a closed
    # cover): never offered as a manhole, but the operator's click chooses it, and from then on it is
    # one of the manholes, its id kept. (The ToF camera checks for an opening before any descent.)
    ci, frame = disc_seen_from(235.0)
    position = (-2.0, 0.3, 2.0)
    bus = InMemoryLink()
    ground = bus.peer()
    got: list[Detections] = []
    ground.subscribe(key(DRONE, Keys.DETECTIONS), lambda k, m: got.append(m))
    node = DetectionNode(bus, DRONE, threaded=False).start()

    def frame_at(i):
        stamp = T0 + i * 33_000_000
        ground.publish(key(DRONE, Keys.VEHICLE_STATE), vehicle_state(stamp, position))
        ground.publish(key(DRONE, Keys.TRACKING_IMAGE), image_from_array(frame, stamp_ns=stamp, camera="tracking"))
        assert node.process_pending()
        return got[-1]

    try:
        ground.publish(key(DRONE, Keys.TRACKING_INFO), ci)
        for i in range(4):
            last = frame_at(i)
        assert last.manholes == ()  # not offered
        (light,) = node.light_tracker.tracks(confirmed_only=True)
        uv = (light.ellipse.cx_px, light.ellipse.cy_px)
        # where a click's ray meets the ground (the mission flies closer to look at a far miss)
        x, y, z = node.ground_point(light.center_px)
        assert math.hypot(x, y) < 0.05 and z == 0.0
        assert node.ground_point((320.0, 2.0)) is None  # the sky
        assert node.ground_point((-5.0, 100.0)) is None and node.ground_point((float("nan"), 1.0)) is None
        reply = node.resolve_target(TargetRequest("q1", "op", pixel_uv=uv))
        assert reply.accepted and "operator's word" in reply.reason and "dark inside" in reply.reason, reply.reason
        assert math.hypot(*reply.goal_m[:2]) < 0.05
        assert [t.track_id for t in node.tracks(confirmed_only=True)] == [reply.track_id]  # before any new frame
        for i in range(4, 8):
            last = frame_at(i)
        assert [(m.track_id, m.confirmed) for m in last.manholes] == [(reply.track_id, True)]
        assert last.selected_track_id == reply.track_id and node.light_tracker.tracks() == ()
        # a click beside it is still told why
        far = node.resolve_target(TargetRequest("q2", "op", pixel_uv=(600.0, 460.0)))
        assert not far.accepted and far.reason.startswith("no ellipse here"), far.reason
    finally:
        node.close()


def test_trackers_sharing_ids_never_repeat_one_and_a_track_moves_between_them():
    import itertools

    from onboard.detection.tracking import ManholeTracker, TrackerParams
    from sewerdrone.messages import Ellipse, Manhole

    def mh(x):
        return Manhole(0, Ellipse(100.0 + x, 100.0, 20.0, 10.0, 0.0, 0.9), (x, 0.0, 0.0), (100.0 + x, 100.0), 0.7, 0.9)

    ids = itertools.count(1)
    a, b = ManholeTracker(TrackerParams(), ids=ids), ManholeTracker(TrackerParams(), ids=ids)
    (ma,) = a.update([mh(0.0)], 1)
    (mb,) = b.update([mh(5.0)], 1)
    assert (ma.track_id, mb.track_id) == (1, 2)
    t = b.take(2)
    assert t is not None and b.tracks() == () and b.take(2) is None
    a.adopt(t)
    assert [x.track_id for x in a.tracks()] == [1, 2]
    out = a.update([mh(0.01), mh(5.01)], 2)
    assert [x.track_id for x in out] == [1, 2]  # the adopted track is fed by its detections
