"""The mission asks for each camera's standby rate only in states that do not need its frames."""

from __future__ import annotations

from onboard.mission.adapters import CameraStandby
from sewerdrone.messages import MissionStateName as S
from sewerdrone.link import InMemoryLink
from sewerdrone.messages import Keys, key


def _held(link, drone="d1"):
    alive: dict = {}
    link.watch_liveliness(key(drone, "camera") + "/**", lambda k, a: alive.__setitem__(k, a))
    return alive


def test_tokens_follow_the_mission_state():
    link = InMemoryLink()
    alive = _held(link.peer())
    cs = CameraStandby(link, "d1")
    tof, trk = key("d1", Keys.TOF_STANDBY) + "/mission", key("d1", Keys.TRACKING_STANDBY) + "/mission"
    cs.sync(S.IDLE)
    assert alive == {tof: True, trk: True}  # on the ground: both rest
    cs.sync(S.AWAIT_TARGET)
    assert alive[tof] and not alive[trk]  # over the street: the operator and the detector need the tracking camera
    for st in (S.APPROACH, S.ALIGN, S.HOLD, S.FAILSAFE, S.ABORT, S.RETURN, S.LAND):
        cs.sync(st)
        assert not alive[tof] and not alive[trk], st  # whenever the ToF may be needed: full rate
    cs.sync(S.DESCEND)
    assert not alive[tof] and alive[trk]  # in the shaft the tracking camera sees walls
    cs.sync(S.ASCEND)
    assert not alive[tof] and alive[trk]
    cs.close()
    assert not any(alive.values())


def test_every_state_named_in_the_rests_exists():
    names = {s.value for s in S}
    for rests in CameraStandby.RESTS.values():
        assert rests <= names
