"""The parts of the MAVLink bridge (onboard/bridge/) one by one, on a real MavlinkLink whose pymavlink
connection is a recorder (no socket): what each part sends, parses and raises."""

from __future__ import annotations

import math
import threading
import time
from types import SimpleNamespace

import pytest

from onboard.bridge import frames, px4
from onboard.bridge.commands import CommandClient
from onboard.bridge.link import MavlinkLink
from onboard.bridge.odometry import OdometryForwarder
from onboard.bridge.params import ParameterManager, check_param_name
from onboard.bridge.setpoints import SetpointStreamer
from onboard.bridge.settings import BridgeSettings, XyGainsConfig
from onboard.bridge.telemetry import TelemetryTracker
from sewerdrone import messages
from sewerdrone.errors import CommandDenied, VehicleError, VehicleTimeout


class _Mav:
    """Records every ``*_send`` call; ``on`` maps a call's name to a reaction (args → None)."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, tuple]] = []
        self.on: dict[str, object] = {}
        self.dead = False

    def __getattr__(self, name: str):
        def send(*args):
            if self.dead:
                raise OSError("socket closed")
            self.calls.append((name, args))
            react = self.on.get(name)
            if react is not None:
                react(*args)

        return send

    def named(self, name: str) -> list[tuple]:
        return [a for n, a in self.calls if n == name]


def _link(clock=time.monotonic, **settings) -> tuple[MavlinkLink, _Mav]:
    link = MavlinkLink("udpin:127.0.0.1:1", BridgeSettings(**settings), clock=clock, threaded=False, on_message=lambda m: None)
    mav = _Mav()
    link.conn = SimpleNamespace(mav=mav, close=lambda: None)
    return link, mav


def _msg(**fields):
    return SimpleNamespace(get_srcComponent=lambda: 1, **fields)


# -- frames -----------------------------------------------------------------------------------


def test_map_offset_round_trip_and_sign():
    p = (1.0, 2.0, -3.5)
    ned = frames.map_to_ned(p, 8.0)
    assert ned == pytest.approx((2.0, 1.0, -4.5))  # map z −3.5 is 4.5 m above the autopilot's ground
    assert frames.ned_to_map(ned, 8.0) == pytest.approx(p)


@pytest.mark.parametrize("bad", [True, "1", float("nan"), math.inf])
def test_yaw_argument_is_checked(bad):
    with pytest.raises(ValueError, match="yaw_rad"):
        frames.yaw_arg_to_ned(bad)
    assert frames.yaw_arg_to_ned(None) is None
    assert frames.yaw_arg_to_ned(0.0) == pytest.approx(math.pi / 2)


def test_int_parameters_round_trip_bytewise():
    for v in (0, 1, 5, 15, -3, 2**31 - 1):
        assert px4.decode_param_value(px4.encode_int_bytewise(v), px4.MAV_PARAM_TYPE_INT32) == v
    assert px4.decode_param_value(5.0, px4.MAV_PARAM_TYPE_INT32) == 5.0  # a peer sending plain floats


# -- link -------------------------------------------------------------------------------------


def test_wait_step_stops_at_the_deadline_and_when_closed():
    t = [10.0]
    link, _ = _link(clock=lambda: t[0])
    with link.cond:
        assert link.wait_step(10.02, 0.01)  # waited (nobody notifies), deadline not yet passed
        t[0] = 10.03
        assert not link.wait_step(10.02)
        link.closed.set()
        assert not link.wait_step(99.0)


def test_lockstep_workers_act_only_at_the_pumps_whatever_the_scheduling():
    # A vehicle job (here: a command nobody acknowledges) on a lockstep worker thread: it sends at the
    # step it starts, then acts only after a pump, at the pump's simulated time; the wall clock moves
    # nothing. That is what makes a seeded evaluation repeat exactly on a loaded machine.
    t = [0.0]
    link, mav = _link(clock=lambda: t[0], command_timeout_s=0.3, command_retries=2)
    link.conn.recv_match = lambda **kw: None
    cc = CommandClient(link, TelemetryTracker(link, lambda: 0))
    sent_at: list[float] = []
    mav.on["command_long_send"] = lambda *a: sent_at.append(t[0])
    ended: list[tuple[float, str]] = []

    def job():
        try:
            cc.command("arm", px4.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        except VehicleTimeout as exc:
            ended.append((t[0], str(exc)))

    link.spawn(job, "job")
    assert link.settle(5.0)
    assert sent_at == [0.0]
    time.sleep(0.3)  # 0.3 s of wall time, none of the simulated clock
    assert sent_at == [0.0] and not ended
    for k in range(1, 80):
        t[0] = round(k * 0.01, 2)
        link.pump(None)
        assert link.settle(5.0)
        if k == 29:
            assert sent_at == [0.0]  # the retry waits for the deadline of simulated time
    assert sent_at == [0.0, 0.3]
    assert [e[0] for e in ended] == [0.6] and "no COMMAND_ACK" in ended[0][1]
    assert not link._workers  # the ended thread left the link's workers


def test_lockstep_sleep_follows_the_simulated_clock_and_settle_reports_a_stuck_worker():
    t = [0.0]
    link, _ = _link(clock=lambda: t[0])
    link.conn.recv_match = lambda **kw: None
    woke: list[float] = []
    link.spawn(lambda: (link.sleep(0.5), woke.append(t[0])), "sleeper")
    for k in range(1, 60):
        t[0] = round(k * 0.01, 2)
        link.pump(None)
        assert link.settle(5.0)
    assert woke == [0.5]
    stop = threading.Event()
    link.spawn(stop.wait, "stuck")  # blocked outside the link
    assert not link.settle(0.2)
    stop.set()
    assert link.settle(5.0)
    # threaded links have no workers to wait for
    threaded = MavlinkLink("udpin:127.0.0.1:1", BridgeSettings(), clock=time.monotonic, threaded=True, on_message=lambda m: None)
    assert threaded.settle(0.0)


def test_send_before_open_names_the_cause():
    link = MavlinkLink("udpin:127.0.0.1:1", BridgeSettings(), clock=time.monotonic, threaded=False, on_message=print)
    with pytest.raises(VehicleError, match="not open"):
        link.send("heartbeat_send")
    assert link.pump(None) == 0


def test_pump_sends_heartbeat_and_setpoints_on_the_injected_clock():
    t = [0.0]
    link, mav = _link(clock=lambda: t[0], setpoint_rate_hz=25.0, heartbeat_rate_hz=1.0)
    got = [SimpleNamespace(get_type=lambda: "X")]
    link.conn.recv_match = lambda blocking: got.pop() if got else None
    seen, dts = [], []
    link._on_message = seen.append
    stream = SimpleNamespace(streaming=True, send=dts.append)
    assert link.pump(None) == 1 and not mav.calls  # not connected: received, nothing sent
    for i in range(200):  # 2 s at 100 Hz
        t[0] = i * 0.01
        link.pump(stream)
    assert len(seen) == 1
    assert len(mav.named("heartbeat_send")) == 2  # 1 Hz
    assert 49 <= len(dts) <= 51 and dts[0] == 0.0  # 25 Hz, each dt since the last
    assert all(0.029 < d < 0.051 for d in dts[1:])
    stream.streaming = False
    n = len(dts)
    t[0] = 2.5
    link.pump(stream)
    assert len(dts) == n


# -- telemetry --------------------------------------------------------------------------------


def test_telemetry_in_map_terms():
    link, _ = _link(map_z_offset_m=8.0)
    tel = TelemetryTracker(link, lambda: 123)
    assert not tel.heard and tel.mode() == "" and tel.heartbeat_age_s() == math.inf
    now = link.clock()
    tel.on_heartbeat(_msg(base_mode=px4.MAV_MODE_FLAG_SAFETY_ARMED, custom_mode=px4.px4_custom_mode(6), system_status=4), now)
    assert tel.handle("LOCAL_POSITION_NED", _msg(x=1.0, y=2.0, z=-10.0, vx=0.5, vy=0.0, vz=-1.0), 1, now)
    assert tel.handle("ATTITUDE_QUATERNION", _msg(q1=0.0, q2=0.0, q3=0.0, q4=0.0), 1, now)  # degenerate: kept as it was
    assert tel.handle("SYS_STATUS", _msg(voltage_battery=15800, battery_remaining=70), 1, now)
    assert not tel.handle("PARAM_VALUE", _msg(), 1, now)
    st = tel.state(ready=True)
    assert st.position_m == pytest.approx((2.0, 1.0, 2.0)) and st.velocity_m_s == pytest.approx((0.0, 0.5, 1.0))
    assert st.orientation_wxyz == pytest.approx(frames.quat_ned_frd_to_enu_flu((1.0, 0.0, 0.0, 0.0)))
    assert st.armed and st.mode == "OFFBOARD" and not st.landed and st.connected
    assert st.battery_v == pytest.approx(15.8) and st.battery_pct == 70.0 and st.header.stamp_ns == 123
    assert not tel.state(ready=False).connected
    link.closed.set()
    assert not tel.state(ready=True).connected


# -- parameters -------------------------------------------------------------------------------


def test_parameter_names_are_checked():
    for bad in ("", "X" * 17, 5, None):
        with pytest.raises(ValueError, match="name"):
            check_param_name(bad)
    link, _ = _link()
    with pytest.raises(ValueError, match="finite"):
        ParameterManager(link).set_float("MPC_XY_P", float("nan"))


def _answering(link: MavlinkLink, mav: _Mav, values: dict[str, tuple[float, int]]) -> ParameterManager:
    """A ParameterManager whose peer answers requests and sets from ``values`` (name → (raw, type))."""
    pm = ParameterManager(link)

    def answer(name_b: bytes) -> None:
        name = name_b.decode()
        if name in values:
            raw, ptype = values[name]
            with link.cond:
                pm.on_value(_msg(param_id=name, param_value=raw, param_type=ptype))
                link.cond.notify_all()

    mav.on["param_request_read_send"] = lambda ts, tc, name, idx: answer(name)

    def set_(ts, tc, name, raw, ptype):
        values[name.decode()] = (raw, ptype)
        answer(name)

    mav.on["param_set_send"] = set_
    return pm


def test_configure_and_restore_change_back_only_what_was_changed():
    link, mav = _link(param_timeout_s=0.05, param_retries=1)
    bw = px4.encode_int_bytewise
    values = {
        "COM_OF_LOSS_T": (1.0, px4.MAV_PARAM_TYPE_REAL32),
        "COM_OBL_RC_ACT": (bw(4), px4.MAV_PARAM_TYPE_INT32),  # land
        "MPC_XY_P": (0.95, px4.MAV_PARAM_TYPE_REAL32),
        "MPC_XY_VEL_P_ACC": (4.0, px4.MAV_PARAM_TYPE_REAL32),  # already what is wanted
        "MPC_XY_VEL_I_ACC": (0.4, px4.MAV_PARAM_TYPE_REAL32),
        # MPC_XY_VEL_D_ACC does not answer: never written
    }
    pm = _answering(link, mav, values)
    pm.configure()
    assert pm.offboard_loss.action == px4.COM_OBL_RC_ACT_HOLD and pm.offboard_loss.changed_to_hold
    assert pm.offboard_loss.timeout_s == pytest.approx(1.0)
    assert pm.xy_gains.previous["MPC_XY_P"] == pytest.approx(0.95) and pm.xy_gains.read_back["MPC_XY_P"] == pytest.approx(1.8)
    assert pm.xy_gains.read_back["MPC_XY_VEL_D_ACC"] is None and not pm.xy_gains.applied
    assert not pm.ekf2.requested  # tune_ekf2 off: read only
    set_names = [a[2].decode() for a in mav.named("param_set_send")]
    assert set_names == ["COM_OBL_RC_ACT", "MPC_XY_P", "MPC_XY_VEL_I_ACC"]
    mav.calls.clear()
    pm.restore()
    restored = {a[2].decode(): (a[3], a[4]) for a in mav.named("param_set_send")}
    assert restored == {
        "MPC_XY_P": (pytest.approx(0.95), px4.MAV_PARAM_TYPE_REAL32),
        "MPC_XY_VEL_I_ACC": (pytest.approx(0.4), px4.MAV_PARAM_TYPE_REAL32),
        "COM_OBL_RC_ACT": (bw(4), px4.MAV_PARAM_TYPE_INT32),  # as it was sent: bytewise
    }


def test_restore_on_a_dead_link_does_not_raise():
    link, mav = _link()
    pm = ParameterManager(link)
    pm.xy_gains = XyGainsConfig({"MPC_XY_P": 1.8}, {"MPC_XY_P": 0.95}, {"MPC_XY_P": 1.8}, True)
    mav.dead = True
    pm.restore()  # the socket raises on send: logged, not raised
    assert mav.named("param_set_send") == []
    mav.dead = False
    pm.restore()  # alive again: the gain is set back
    sent = mav.named("param_set_send")
    assert len(sent) == 1 and sent[0][2] == b"MPC_XY_P" and sent[0][3] == pytest.approx(0.95)
    link.conn = None
    pm.restore()  # no connection at all: nothing is sent
    assert len(mav.named("param_set_send")) == 1


# -- commands ---------------------------------------------------------------------------------


def _acking(link: MavlinkLink, mav: _Mav, results: list[int]) -> CommandClient:
    tel = TelemetryTracker(link, lambda: 0)
    cc = CommandClient(link, tel)

    def ack(ts, tc, command, attempt, *p):
        def later():
            time.sleep(0.01)
            for r in results:
                with link.cond:
                    cc.on_ack(_msg(command=command, result=r), link.clock())
                    link.cond.notify_all()

        threading.Thread(target=later, daemon=True).start()

    mav.on["command_long_send"] = ack
    return cc


def test_command_waits_through_in_progress_to_accepted():
    link, mav = _link(command_timeout_s=0.5)
    cc = _acking(link, mav, [px4.MAV_RESULT_IN_PROGRESS, px4.MAV_RESULT_ACCEPTED])
    assert cc.command("land", px4.MAV_CMD_NAV_LAND) == px4.MAV_RESULT_ACCEPTED
    assert len(mav.named("command_long_send")) == 1


def test_a_refusal_carries_the_autopilots_reason():
    link, mav = _link(command_timeout_s=0.5)
    cc = _acking(link, mav, [2])
    cc._telemetry.statustext(_msg(text="Arming denied: no position", id=0, severity=3), 1, link.clock())
    with pytest.raises(CommandDenied, match="no position"):
        cc.command("arm", px4.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)


def test_no_answer_is_retried_then_a_timeout():
    link, mav = _link(command_timeout_s=0.05, command_retries=3)
    cc = CommandClient(link, TelemetryTracker(link, lambda: 0))
    with pytest.raises(VehicleTimeout, match="no COMMAND_ACK"):
        cc.command("arm", px4.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    assert [a[3] for a in mav.named("command_long_send")] == [0, 1, 2]  # confirmation counts the attempts


# -- setpoints --------------------------------------------------------------------------------


def test_stream_holds_then_flies_a_speed_limited_trajectory():
    link, mav = _link()
    tel = TelemetryTracker(link, lambda: 0)
    sp = SetpointStreamer(link, tel)
    sp.send(0.04)  # nothing known: zero velocity, position ignored
    mask = mav.named("set_position_target_local_ned_send")[-1][4]
    assert mask & px4.IGNORE_POS == px4.IGNORE_POS
    tel.data.position_ned = (1.0, 2.0, -3.0)
    sp.send(0.04)  # hold where the vehicle is
    assert mav.named("set_position_target_local_ned_send")[-1][5:8] == (1.0, 2.0, -3.0)
    sp.set_position_target((2.0, 1.0, 13.0), max_speed_m_s=0.5)  # 10 m up
    zs = []
    for _ in range(250):  # 10 s at 25 Hz
        sp.send(0.04)
        args = mav.named("set_position_target_local_ned_send")[-1]
        zs.append(-args[7])
        assert abs(args[10]) <= 0.5 + 1e-6  # the feed-forward speed stays within the limit
    assert all(b >= a - 1e-9 for a, b in zip(zs, zs[1:])) and 6.0 < zs[-1] < 8.0 + 1e-6  # 3 m + at most 0.5 m/s × 10 s
    assert sp.sent == 252
    assert sp.current_setpoint_map() == ("position", pytest.approx((2.0, 1.0, 13.0)))


def test_setpoint_arguments_are_checked():
    link, _ = _link()
    sp = SetpointStreamer(link, TelemetryTracker(link, lambda: 0))
    with pytest.raises(ValueError, match="position_map_m"):
        sp.set_position_target((0.0, math.nan, 1.0))
    with pytest.raises(ValueError, match="velocity_map_m_s"):
        sp.set_position_target((0.0, 0.0, 1.0), velocity_map_m_s=(1.0, 2.0))
    with pytest.raises(ValueError, match="vel_map_m_s"):
        sp.set_velocity_target((1.0,))
    assert sp.current_setpoint_map() is None


# -- odometry ---------------------------------------------------------------------------------


def _odom(**kw) -> messages.VisualOdometry:
    base = dict(
        header=messages.Header(stamp_ns=2_000_000_123, frame_id="odom"), position_m=(1.0, 2.0, 3.0),
        orientation_wxyz=(1.0, 0.0, 0.0, 0.0), velocity_m_s=(0.1, 0.2, 0.3), angular_velocity_rad_s=(0.0, 0.0, 0.1),
        position_variance_m2=(0.01, 0.02, 0.03), velocity_variance_m2_s2=(0.04, 0.05, 0.06), yaw_variance_rad2=0.07,
        reset_counter=3, quality_pct=150,
    )
    base.update(kw)
    return messages.VisualOdometry(**base)


def test_odometry_in_ned_with_the_variances_on_the_diagonal():
    link, mav = _link()
    fwd = OdometryForwarder(link, lambda: 0)
    fwd.send(_odom(), offset_map_m=(0.0, 0.0, 0.5), reset_counter=4)
    (args,) = mav.named("odometry_send")
    assert args[0] == 2_000_000 and args[1] == args[2] == px4.MAV_FRAME_LOCAL_NED
    assert args[3:6] == pytest.approx((2.0, 1.0, -3.5))
    assert args[7:10] == pytest.approx((0.2, 0.1, -0.3)) and args[12] == pytest.approx(-0.1)  # yaw rate FLU → FRD
    pose_cov, vel_cov = args[13], args[14]
    assert [pose_cov[i] for i in (0, 6, 11, 15, 18, 20)] == pytest.approx([0.02, 0.01, 0.03, 0.07, 0.07, 0.07])
    assert [vel_cov[i] for i in (0, 6, 11)] == pytest.approx([0.05, 0.04, 0.06])
    assert sum(pose_cov) == pytest.approx(0.02 + 0.01 + 0.03 + 3 * 0.07)  # the cross terms are 0
    assert args[15:] == (4, px4.MAV_ESTIMATOR_TYPE_VIO, 100) and fwd.sent == 1
    with pytest.raises(ValueError, match="position"):
        fwd.send(_odom(position_m=(math.nan, 0.0, 0.0)))
    with pytest.raises(ValueError, match="VisualOdometry"):
        fwd.send("odom")  # type: ignore[arg-type]


def test_timesync_answers_only_requests_and_only_when_asked_to():
    link, mav = _link()  # the default: no answers (PX4 stamps the odometry on arrival)
    OdometryForwarder(link, lambda: 5_000).on_timesync(_msg(tc1=0, ts1=76))
    assert mav.named("timesync_send") == []
    link, mav = _link(answer_timesync=True)
    fwd = OdometryForwarder(link, lambda: 5_000)
    fwd.on_timesync(_msg(tc1=0, ts1=77))
    fwd.on_timesync(_msg(tc1=9, ts1=78))  # an answer, not a request
    assert mav.named("timesync_send") == [(5_000, 77)]
    mav.dead = True
    fwd.on_timesync(_msg(tc1=0, ts1=79))  # a closing link: logged, not raised

