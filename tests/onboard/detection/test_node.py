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


def test_node_end_to_end_over_the_in_memory_link():
    ci = tracking_camera_info()
    renderer = TrackingRenderer(marked_street((DiscMarking((0.0, 0.0), 0.7, 60.0),)), ci, seed=0)
    position = (-2.0, 0.3, 2.0)
    T = pose_T_map_optical(ci, position)
    frame = renderer.render(T)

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
