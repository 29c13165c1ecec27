import numpy as np
import pytest

from onboard.detection.target import resolve_target
from onboard.detection.tracking import ManholeTracker, TrackerParams
from sewerdrone.messages import Ellipse, Manhole, TargetRequest

K = np.array([[196.0, 0, 319.5], [0, 196.0, 239.5], [0, 0, 1]])


def mh(x, y, cx=300.0, cy=250.0, score=0.9):
    return Manhole(0, Ellipse(cx, cy, 30.0, 18.0, 0.0, score), (x, y, 0.0), (cx, cy - 1.0), 0.7, score)


def test_confirm_after_n_of_m_and_stable_ids_through_misses():
    tr = ManholeTracker(TrackerParams(gate_m=0.3, confirm_hits=3, window=5, max_misses=3))
    out = tr.update([mh(2.0, 0.0), mh(4.0, 1.0)], 1)
    ids = [m.track_id for m in out]
    assert ids == [1, 2] and not any(m.confirmed for m in out)
    tr.update([mh(2.05, 0.02)], 2)  # track 2 missed
    out = tr.update([mh(4.02, 1.01), mh(1.98, -0.03)], 3)
    assert [m.track_id for m in out] == [2, 1]
    assert out[1].confirmed and not out[0].confirmed  # track 1: 3 of 3, track 2: 2 of 3
    for k in range(3):  # three misses: track 1 survives them
        assert tr.update([], 4 + k) == ()
    assert tr.get(1) is not None and tr.get(1).misses == 3 and tr.get(1).confirmed
    out = tr.update([mh(2.1, 0.05)], 10)
    assert out[0].track_id == 1 and out[0].confirmed and out[0].hits == 4
    # The smoothed centre stays near the measurements.
    assert tr.get(1).center_map_m[0] == pytest.approx(2.03, abs=0.05)
    # Track 2 was missed four times: gone. A new detection far away gets a new id.
    assert tr.get(2) is None
    assert tr.update([mh(6.0, 0.0)], 11)[0].track_id == 3


def test_gate_separates_nearby_manholes():
    tr = ManholeTracker(TrackerParams(gate_m=0.3))
    tr.update([mh(0.0, 0.0)], 1)
    out = tr.update([mh(0.5, 0.0)], 2)
    assert out[0].track_id == 2


def test_tracker_params_validate():
    with pytest.raises(ValueError, match="confirm_hits"):
        TrackerParams(confirm_hits=6, window=5)


def confirmed_tracks():
    tr = ManholeTracker(TrackerParams(confirm_hits=2, window=3))
    for s in range(3):
        tr.update([mh(3.0, 0.0, 300, 250), mh(9.5, 2.0, 500, 150), mh(3.0, 60.0, 100, 400)], s)
    tr.update([mh(1.0, 1.0, 80, 80)], 4)  # unconfirmed track 4
    return tr.tracks()


def req(**kw):
    return TargetRequest(request_id="r1", operator="op", **kw)


def resolve(request, vehicle=(0.0, 0.0, 2.0), max_d=10.0, fence=50.0):
    return resolve_target(request, confirmed_tracks(), vehicle_position_m=vehicle, max_distance_m=max_d, geofence_radius_m=fence, K_undistorted=K)


def test_accept_by_track_id_with_goal():
    r = resolve(req(track_id=1))
    assert r.accepted and r.track_id == 1 and r.goal_m == pytest.approx((3.0, 0.0, 0.0))
    assert r.request_id == "r1"


def test_accept_by_pixel_inside_the_ellipse_and_within_margin():
    r = resolve(req(pixel_uv=(310.0, 255.0)))
    assert r.accepted and r.track_id == 1
    r = resolve(req(pixel_uv=(300.0 + 33.0, 250.0)))  # 3 px outside the rim
    assert r.accepted and r.track_id == 1


@pytest.mark.parametrize(
    "request_, kwargs, reason",
    [
        (dict(pixel_uv=(600.0, 20.0)), {}, "no manhole at this pixel"),
        (dict(pixel_uv=(80.0, 80.0)), {}, "no manhole at this pixel"),  # only an unconfirmed one there
        (dict(pixel_uv=(900.0, 20.0)), {}, "outside the 640×480 image"),
        (dict(track_id=42), {}, "track 42 unknown"),
        (dict(track_id=4), {}, "track 4 is not confirmed yet"),
        (dict(track_id=2), dict(vehicle=(-4.0, 0.0, 2.0)), "goal 13.6 m away exceeds max 10 m"),
        (dict(track_id=3), dict(vehicle=(3.0, 57.0, 2.0)), "outside the geofence"),
        (dict(), {}, "names no track and no pixel"),
    ],
)
def test_rejections_say_why(request_, kwargs, reason):
    r = resolve(req(**request_), **kwargs)
    assert not r.accepted
    assert reason in r.reason
    assert r.goal_m is None
