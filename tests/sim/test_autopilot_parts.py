"""The parts of the PX4 stand-in (sim.px4) on their own: parameter table, offboard stream, land detector, clock.

The full vehicle over real UDP is tests/sim/test_autopilot.py; here each part gets real pymavlink
messages and, where it sends, a recording link.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from sim.px4.clock import Clock
from sim.px4.conventions import mavlink_module, ned_enu
from sim.px4.estimator import Estimator
from sim.px4.land_detector import LandDetector
from sim.px4.offboard import OffboardSetpoints
from sim.px4.params import Parameters
from sim.vehicle import Quadrotor, VehicleParams

ml = mavlink_module().mavlink


class RecordingLink:
    """Stands in for the MAVLink endpoint: keeps what would have been sent."""

    def __init__(self) -> None:
        self.sent: list[tuple] = []

    def send(self, fn_name: str, *args) -> None:
        self.sent.append((fn_name, *args))


def _int_as_float(i: int) -> float:
    return struct.unpack("<f", struct.pack("<i", i))[0]


def test_parameters_start_from_the_vehicle_tuning_and_set_its_gains():
    q = Quadrotor(VehicleParams(pos_gain_xy=1.3))
    params = Parameters(q, {"COM_OBL_RC_ACT": 5})
    assert params["MPC_XY_P"] == pytest.approx(1.3) and params["COM_OBL_RC_ACT"] == 5
    link = RecordingLink()
    params.on_set(link, b"MPC_XY_VEL_P_ACC\x00\x00", 4.0)
    assert q.params.vel_gain_xy == pytest.approx(4.0), "a MPC_XY_* change reaches the vehicle's controller"
    (fn, name, value, ptype, count, index), = link.sent
    assert fn == "param_value_send" and name == b"MPC_XY_VEL_P_ACC" and value == pytest.approx(4.0)
    assert ptype == ml.MAV_PARAM_TYPE_REAL32 and 0 <= index < count


def test_integer_parameters_are_bytewise_and_out_of_range_sets_are_refused():
    params = Parameters(Quadrotor())
    link = RecordingLink()
    params.on_set(link, "COM_OBL_RC_ACT", _int_as_float(3))
    assert params["COM_OBL_RC_ACT"] == 3
    params.on_set(link, "COM_OBL_RC_ACT", 3.0)  # a float 3.0 is not the integer 3 bytewise: out of range
    assert params["COM_OBL_RC_ACT"] == 3
    assert [s[2] for s in link.sent] == [_int_as_float(3)] * 2, "both answered with the stored value, bytewise"
    params.on_set(link, "MPC_LAND_SPEED", 0.7)
    assert params["MPC_LAND_SPEED"] == struct.unpack("<f", struct.pack("<f", 0.7))[0], "REAL32 is stored as float32"
    link.sent.clear()
    params.on_set(link, "NOPE", 1.0)
    params.on_request_read(link, b"NOPE", -1)
    assert link.sent == [], "an unknown name is not answered (as PX4)"
    with pytest.raises(ValueError, match="COM_OBL_RC_ACT"):
        Parameters(Quadrotor(), {"COM_OBL_RC_ACT": 9})


def test_parameter_list_and_read_by_index_agree():
    params = Parameters(Quadrotor())
    link = RecordingLink()
    params.on_request_list(link)
    names = [s[1] for s in link.sent]
    assert len(names) == link.sent[0][4] and len(set(names)) == len(names)
    link.sent.clear()
    params.on_request_read(link, b"", 3)
    assert link.sent[0][1] == names[3] and link.sent[0][5] == 3


def _setpoint(mask: int, pos=(1.0, 2.0, -3.0), vel=(0.1, 0.2, 0.3), acc=(0.0, 0.0, 0.0), yaw=0.5, yaw_rate=0.2, frame=ml.MAV_FRAME_LOCAL_NED):
    return ml.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, *pos, *vel, *acc, yaw, yaw_rate)


def test_offboard_setpoint_axes_follow_the_type_mask_in_enu():
    clock = Clock()
    sp = OffboardSetpoints(clock, min_s=1.0, max_gap_s=0.5)
    ignore_vel_yaw_rate = (ml.POSITION_TARGET_TYPEMASK_VX_IGNORE | ml.POSITION_TARGET_TYPEMASK_VY_IGNORE
                           | ml.POSITION_TARGET_TYPEMASK_VZ_IGNORE | ml.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
    sp.on_setpoint(_setpoint(ignore_vel_yaw_rate, acc=(1.0, 0.0, 0.0)), ml)
    assert np.allclose(sp.pos, ned_enu((1.0, 2.0, -3.0))) and np.all(np.isnan(sp.vel))
    assert np.allclose(sp.acc, ned_enu((1.0, 0.0, 0.0)))
    assert sp.yaw == pytest.approx(math.pi / 2 - 0.5) and sp.yaw_rate is None and sp.have
    sp.on_setpoint(_setpoint(ml.POSITION_TARGET_TYPEMASK_YAW_IGNORE | 512), ml)  # 512: forces, not supported
    assert np.all(np.isnan(sp.acc)) and sp.yaw is None and sp.yaw_rate == pytest.approx(-0.2)
    before = sp.pos.copy()
    sp.on_setpoint(_setpoint(0, pos=(9.0, 9.0, 9.0), frame=ml.MAV_FRAME_BODY_NED), ml)
    assert np.allclose(sp.pos, before), "a setpoint in another frame is ignored"


@pytest.mark.parametrize("mask", [0, 1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 0b101_010_101, 0b111_111_111, 0b1001_1111_1000])
def test_offboard_setpoint_each_masked_axis_is_nan_and_the_others_exact(mask):
    sp = OffboardSetpoints(Clock(), min_s=1.0, max_gap_s=0.5)
    pos, vel, acc = (1.5, -2.25, -3.0), (0.125, 0.25, -0.5), (0.75, -1.0, 2.0)
    sp.on_setpoint(_setpoint(mask, pos=pos, vel=vel, acc=acc), ml)
    for got, ned, first_bit in ((sp.pos, pos, 0), (sp.vel, vel, 3), (sp.acc, acc, 6)):
        assert isinstance(got, np.ndarray) and got.shape == (3,) and got.dtype == np.float64
        for axis_ned, axis_enu in ((0, 1), (1, 0), (2, 2)):  # NED x is ENU y, NED z is −ENU z
            ignored = mask & (1 << (first_bit + axis_ned)) or (first_bit == 6 and mask & 512)
            want = -ned[2] if axis_ned == 2 else ned[axis_ned]
            assert math.isnan(got[axis_enu]) if ignored else got[axis_enu] == want, (mask, first_bit, axis_ned)


def test_offboard_stream_is_ok_after_min_s_without_gaps_and_lost_after_the_timeout():
    clock = Clock()
    sp = OffboardSetpoints(clock, min_s=1.0, max_gap_s=0.5)
    assert not sp.stream_ok() and sp.lost(1.0)
    t = 0.0
    while t < 0.95:
        clock.advance(t)
        sp.on_setpoint(_setpoint(0), ml)
        assert not sp.stream_ok()
        t = round(t + 0.05, 6)
    clock.advance(1.0)
    sp.on_setpoint(_setpoint(0), ml)
    assert sp.stream_ok() and not sp.lost(1.0)
    clock.advance(1.6)
    assert not sp.stream_ok() and not sp.lost(1.0)
    clock.advance(2.1)
    assert sp.lost(1.0)
    clock.advance(2.2)
    sp.on_setpoint(_setpoint(0), ml)
    assert not sp.stream_ok(), "after a gap the stream starts again"


def test_land_detector_confirms_the_contact_after_its_time():
    land = LandDetector(0.3)
    assert land.landed, "at boot the vehicle stands on the ground"
    land.update(False, 1.0)
    assert not land.landed and land.landed_for_s(1.0) is None
    land.update(True, 2.0)
    land.update(True, 2.2)
    assert not land.landed and land.landed_for_s(2.2) == pytest.approx(-0.1)
    land.update(True, 2.31)
    assert land.landed and land.landed_for_s(3.3) == pytest.approx(1.0)


def test_clock_never_goes_back_and_the_estimator_waits_its_init_time():
    clock = Clock()
    est = Estimator(Quadrotor(), Parameters(Quadrotor()), clock, init_s=2.0)
    assert not est.valid() and clock.since_boot_s() is None
    clock.advance(10.0)
    clock.advance(9.0)
    assert clock.now_s == 10.0 and clock.boot_ms() == 0
    clock.advance(11.5)
    assert clock.boot_ms() == 1500 and not est.valid()
    clock.advance(12.0)
    assert est.valid()


class _Capture:
    """A MAVLink connection's file: keeps what is written."""

    def __init__(self) -> None:
        self.out: list[bytes] = []

    def write(self, buf) -> None:
        self.out.append(bytes(buf))


def test_fast_pack_writes_the_bytes_pymavlink_writes():
    from sim.px4.link import FastPack

    packers = FastPack.for_dialect(ml)
    assert set(packers) == set(FastPack.MESSAGES)
    ref_file, fast_file = _Capture(), _Capture()
    ref, fast = ml.MAVLink(ref_file, srcSystem=1, srcComponent=1), ml.MAVLink(fast_file, srcSystem=1, srcComponent=1)
    rng = np.random.default_rng(2)
    for i in range(600):
        scale = [0.0, 1e-3, 1.0, 1e4][i % 4]  # zeros: MAVLink 2 cuts the payload's trailing zero bytes
        v = [float(x) for x in rng.normal(0.0, 1.0, 11) * scale]
        if i % 7 == 0:
            v[-1] = -0.0
        boot = int(rng.integers(0, 2**32)) if i % 5 else 0
        calls = [("local_position_ned_send", (boot, *v[:6])),
                 ("attitude_quaternion_send", (boot, *v[:7])),
                 ("attitude_quaternion_send", (boot, *v[:7], [0.0, 0.0, 0.0, 0.0])),
                 ("attitude_quaternion_send", (boot, *v[:7], v[7:11]))]
        for name, args in calls:
            getattr(ref, name)(*args)
            assert packers[name].send(fast, args)
    assert fast_file.out == ref_file.out and len(ref_file.out) == 2400
    assert (fast.seq, fast.total_packets_sent, fast.total_bytes_sent) == (ref.seq, ref.total_packets_sent, ref.total_bytes_sent)
    # what it does not do itself, pymavlink does
    assert not packers["attitude_quaternion_send"].send(fast, (0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, [0.0]))
    fast.set_send_callback(lambda *a: None)
    assert not packers["local_position_ned_send"].send(fast, (0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))


def test_receive_skips_only_empty_polls_and_handles_what_pymavlink_would():
    """The endpoint's shortcut for an empty UDP socket: the same messages handled, in the same updates,
    as polling every time (two messages in one datagram, garbage, an ICMP error from a closed peer)."""
    import socket

    from sim.px4.link import MavlinkEndpoint

    mavutil = mavlink_module()
    got: dict[str, list] = {"fast": [], "poll": []}
    eps, peers = {}, {}
    for name in got:
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rx.bind(("127.0.0.1", 0))
        port = rx.getsockname()[1]
        rx.close()
        eps[name] = MavlinkEndpoint(f"udpin:127.0.0.1:{port}", sysid=1, compid=1, clock=Clock(),
                                    duplicate_ack_delay_s=0.1, max_messages_per_update=50)
        peers[name] = (mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, dialect="common"), port)
    assert eps["fast"]._poller is not None
    eps["poll"]._poller = None  # poll every update, as before the shortcut
    mav = ml.MAVLink(None, srcSystem=255, srcComponent=190)
    hb = mav.heartbeat_encode(ml.MAV_TYPE_GCS, ml.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mav)
    sp = mav.set_position_target_local_ned_encode(0, 1, 1, 1, 0, 1.0, 2.0, -3.0, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav)
    datagrams = [None, hb, None, hb + sp, b"\x01\x02garbage", None, sp, b"\xfe", None, None, sp + b"\x00" * 3, None]
    for step, data in enumerate(datagrams):
        for name, ep in eps.items():
            conn, port = peers[name]
            if data is not None:
                conn.port.sendto(data, ("127.0.0.1", port))
            ep.receive(lambda mtype, msg, src, name=name, step=step: got[name].append((step, mtype, src)))
            got[name].append((step, "state", ep._conn.mav.have_prefix_error, ep._conn.mav.buf_len(), ep.messages_in))
    assert got["fast"] == got["poll"]
    # the third setpoint follows a lone 0xFE (a MAVLink 1 start byte): pymavlink waits on it, both alike
    assert sum(1 for g in got["fast"] if g[1] == "SET_POSITION_TARGET_LOCAL_NED") == 2
    assert got["fast"][-1][3] > 0  # ... with bytes left in the parse buffer (the poll path)
    for name in eps:
        eps[name].close()
        peers[name][0].close()
