"""End to end in the simulator's world: the open shafts are found, distractors rejected, the operator's
click on a shaft gives a goal within tolerance and a click on empty ground is rejected."""

import math

import pytest

pytest.importorskip("sim.cameras")

from onboard.detection.manhole import detect_manholes  # noqa: E402
from evaluation.synth_images import pose_T_map_optical  # noqa: E402
from onboard.detection.target import resolve_target  # noqa: E402
from onboard.detection.tracking import ManholeTracker  # noqa: E402
from onboard.detection.undistort import Undistorter  # noqa: E402
from sewerdrone.messages import TargetRequest  # noqa: E402


@pytest.fixture(scope="module")
def sim_view():
    from sim.cameras import TrackingRenderer, tracking_camera_info
    from sim.scenario import default_scenario

    world = default_scenario()
    ci = tracking_camera_info()
    renderer = TrackingRenderer(world, ci, seed=3)
    und = Undistorter(ci)
    position = (1.2, -0.4, 2.0)  # ~3 m behind the main shaft, take-off height
    T = pose_T_map_optical(ci, position)
    tracker = ManholeTracker()
    last = None
    for k in range(5):
        last = detect_manholes(renderer.render(T), ci, T, undistorter=und)
        tracker.update(last.manholes, k)
    return world, tracker, und, position, last


def test_open_shafts_found_and_distractors_rejected(sim_view):
    world, tracker, _, _, last = sim_view
    tracks = tracker.tracks(confirmed_only=True)
    main = world.shafts[0]
    near_main = [t for t in tracks if math.dist(t.center_map_m[:2], main.center_xy_m) < 0.05]
    assert len(near_main) == 1, (tracks, last.rejections)
    for t in tracks:
        assert any(math.dist(t.center_map_m[:2], s.center_xy_m) < 0.1 for s in world.shafts), f"{t} is not a shaft"
    for d in world.distractors:
        assert all(math.dist(t.center_map_m[:2], d.center_xy_m) > d.diameter_m / 2 for t in tracks), d


def test_click_on_the_shaft_is_accepted_and_empty_ground_rejected(sim_view):
    world, tracker, und, position, _ = sim_view
    main = world.shafts[0]
    track = next(t for t in tracker.tracks(confirmed_only=True) if math.dist(t.center_map_m[:2], main.center_xy_m) < 0.1)
    kw = dict(vehicle_position_m=position, max_distance_m=10.0, geofence_radius_m=50.0, K_undistorted=und.K_undistorted)
    reply = resolve_target(TargetRequest("a", "op", pixel_uv=track.center_px), tracker.tracks(), **kw)
    assert reply.accepted, reply.reason
    assert math.dist(reply.goal_m[:2], main.center_xy_m) < 0.05
    reply = resolve_target(TargetRequest("b", "op", pixel_uv=(600.0, 470.0)), tracker.tracks(), **kw)
    assert not reply.accepted and reply.reason == "no manhole at this pixel"
