"""sewerdrone.px4: PX4's modes, frames and bytewise parameters, the one definition the bridge and the
simulator's PX4 stand-in share."""

from __future__ import annotations

import math
import struct
import sys

import numpy as np
import pytest

from sewerdrone import px4
from sewerdrone.geometry import matrix_to_quat_wxyz, quat_wxyz_to_matrix, rot_x, rot_y, rot_z, yaw_from_quat_wxyz

_rng = np.random.default_rng(12)
_VECTORS = [tuple(v) for v in _rng.normal(0.0, 20.0, size=(8, 3))] + [(0.0, 0.0, 0.0), (1.0, 2.0, 3.0)]
_YAWS = [0.0, 0.3, math.pi / 2, 2.5, math.pi, -math.pi + 1e-9, -1.0, 7.0, -20.0]


def _random_quats(n: int) -> list[np.ndarray]:
    q = _rng.normal(size=(n, 4))
    return list(q / np.linalg.norm(q, axis=1, keepdims=True))


# -- frames ------------------------------------------------------------------------------------


@pytest.mark.parametrize("v", _VECTORS)
def test_vector_swap_is_its_own_inverse(v):
    n = px4.ned_enu(v)
    assert isinstance(n, np.ndarray) and n.shape == (3,)
    assert n.tolist() == [v[1], v[0], -v[2]]
    assert np.array_equal(px4.enu_to_ned(px4.ned_to_enu(v)), np.asarray(v))


def test_vector_axes_and_matrix_agree():
    # north (NED x) is ENU y; down (NED z) is ENU −z
    assert px4.ned_to_enu((1.0, 0.0, 0.0)).tolist() == [0.0, 1.0, 0.0]
    assert px4.ned_to_enu((0.0, 0.0, 1.0)).tolist() == [0.0, 0.0, -1.0]
    for v in _VECTORS:
        assert np.allclose(px4.R_ENU_NED @ np.asarray(v), px4.ned_to_enu(v))


@pytest.mark.parametrize("bad", [(1.0, 2.0), (1.0, 2.0, 3.0, 4.0), []])
def test_vector_of_wrong_size_is_refused(bad):
    with pytest.raises(ValueError, match="v must have 3 elements"):
        px4.ned_enu(bad)
    with pytest.raises(ValueError, match="p_map"):
        px4.map_to_ned(bad, 1.0)


@pytest.mark.parametrize("z_offset_m", [0.0, 8.0, -2.5])
@pytest.mark.parametrize("p", _VECTORS[:4])
def test_position_with_z_offset_round_trips(p, z_offset_m):
    ned = px4.map_to_ned(p, z_offset_m)
    assert ned[2] == pytest.approx(-(p[2] + z_offset_m))  # map z sits z_offset_m below PX4's origin
    assert px4.ned_to_map(ned, z_offset_m) == pytest.approx(p)
    p_in = np.array(p)
    px4.map_to_ned(p_in, z_offset_m)
    assert p_in.tolist() == list(p)  # the caller's array is not changed


@pytest.mark.parametrize("yaw", _YAWS)
def test_heading_round_trips_and_is_wrapped(yaw):
    y = px4.yaw_ned_enu(yaw)
    assert -math.pi < y <= math.pi
    assert math.cos(y - (math.pi / 2 - yaw)) == pytest.approx(1.0)
    back = px4.yaw_ned_to_enu(px4.yaw_enu_to_ned(yaw))
    assert math.cos(back - yaw) == pytest.approx(1.0) and math.sin(back - yaw) == pytest.approx(0.0, abs=1e-9)


def test_heading_axes():
    assert px4.yaw_enu_to_ned(0.0) == pytest.approx(math.pi / 2)  # east is 90° clockwise from north
    assert px4.yaw_enu_to_ned(math.pi / 2) == pytest.approx(0.0)  # north is north
    assert px4.wrap_angle(-math.pi) == pytest.approx(math.pi)  # (−π, π]


@pytest.mark.parametrize("q", _random_quats(12))
def test_attitude_round_trips(q):
    q_ned = px4.quat_enu_flu_to_ned_frd(q)
    assert isinstance(q_ned, np.ndarray) and q_ned.shape == (4,)
    back = px4.quat_ned_frd_to_enu_flu(q_ned)
    assert abs(float(np.dot(back, q))) == pytest.approx(1.0)  # the same rotation (q and −q)
    # the matrices: R_ned_frd = R_ENU_NEDᵀ R_enu_flu R_FRD_FLUᵀ
    R = quat_wxyz_to_matrix(q)
    assert np.allclose(quat_wxyz_to_matrix(q_ned), px4.R_ENU_NED.T @ R @ px4.R_FRD_FLU.T)


@pytest.mark.parametrize("yaw_ned", _YAWS[:6])
def test_attitude_heading_matches_the_heading_conversion(yaw_ned):
    q_ned = matrix_to_quat_wxyz(rot_z(yaw_ned))  # a level FRD body heading yaw_ned in NED
    q_enu = px4.quat_ned_frd_to_enu_flu(q_ned)
    assert math.cos(yaw_from_quat_wxyz(q_enu) - px4.yaw_ned_to_enu(yaw_ned)) == pytest.approx(1.0)


def test_attitude_level_and_pitched_bodies():
    # level, nose north in NED = level, nose north in ENU (yaw π/2)
    q = px4.quat_ned_frd_to_enu_flu((1.0, 0.0, 0.0, 0.0))
    assert np.allclose(quat_wxyz_to_matrix(q), rot_z(math.pi / 2))
    # nose up 0.3 rad (FRD: positive pitch about y right) is nose up in FLU (negative about y left)
    q = px4.quat_ned_frd_to_enu_flu(matrix_to_quat_wxyz(rot_y(0.3)))
    nose = quat_wxyz_to_matrix(q) @ np.array([1.0, 0.0, 0.0])
    assert nose[2] == pytest.approx(math.sin(0.3))
    # right wing down (FRD roll +) is the FLU left wing up: its y axis points up
    q = px4.quat_ned_frd_to_enu_flu(matrix_to_quat_wxyz(rot_x(0.2)))
    left = quat_wxyz_to_matrix(q) @ np.array([0.0, 1.0, 0.0])
    assert left[2] == pytest.approx(math.sin(0.2))

def _attitude_quats() -> list[tuple[float, ...]]:
    """Random, unnormalised and axis-aligned quaternions (exact and signed zeros: every branch of Shepperd's
    method and the zero entries of the rotation matrix)."""
    import itertools

    out = [tuple(q) for q in _rng.normal(size=(400, 4)).tolist()]
    vals = (0.0, -0.0, 1.0, -1.0, math.sqrt(0.5), -0.5, 1e-9)
    out += [c for c in itertools.product(vals, repeat=4) if any(c)]
    for t in _rng.uniform(-4.0, 4.0, 50).tolist():  # single-axis rotations, either sign of w
        c, s = math.cos(t / 2), math.sin(t / 2)
        out += [(c, 0.0, 0.0, s), (c, s, 0.0, 0.0), (c, 0.0, s, 0.0), (s, 0.0, 0.0, c), (c, -0.0, 0.0, s)]
    return out


def test_attitude_conversions_are_the_matrix_products_bit_for_bit():
    # the fast conversion computes the same floats as the rotation-matrix path it stands for
    for q in _attitude_quats():
        want_ned = matrix_to_quat_wxyz(px4.R_ENU_NED.T @ quat_wxyz_to_matrix(q) @ px4.R_FRD_FLU.T)
        want_enu = matrix_to_quat_wxyz(px4.R_ENU_NED @ quat_wxyz_to_matrix(q) @ px4.R_FRD_FLU)
        for given in (q, np.array(q)):
            got_ned, got_enu = px4.quat_enu_flu_to_ned_frd(given), px4.quat_ned_frd_to_enu_flu(given)
            assert isinstance(got_ned, np.ndarray) and got_ned.shape == (4,) and got_ned.dtype == np.float64
            assert got_ned.tobytes() == want_ned.tobytes(), q
            assert got_enu.tobytes() == want_enu.tobytes(), q


@pytest.mark.parametrize("bad", [(0.0, 0.0, 0.0, 0.0), (1.0, math.nan, 0.0, 0.0), (1.0, 0.0, 0.0), (math.inf, 0.0, 0.0, 0.0)])
def test_attitude_of_a_bad_quaternion_is_refused(bad):
    with pytest.raises(ValueError, match="wxyz"):
        px4.quat_enu_flu_to_ned_frd(bad)
    with pytest.raises(ValueError, match="wxyz"):
        quat_wxyz_to_matrix(bad)  # as the matrix path refuses it



# -- modes -------------------------------------------------------------------------------------

_KNOWN = [(main, 0, name) for main, name in px4.MAIN_MODES.items() if main != px4.MAIN_MODE_AUTO] + [
    (px4.MAIN_MODE_AUTO, sub, f"AUTO.{name}") for sub, name in px4.AUTO_SUB_MODES.items()
]


@pytest.mark.parametrize("main, sub, name", _KNOWN)
def test_every_known_mode_encodes_decodes_and_is_named(main, sub, name):
    cm = px4.px4_custom_mode(main, sub)
    assert cm == main << 16 | sub << 24
    assert px4.decode_px4_custom_mode(cm) == (main, sub)
    assert px4.mode_name(main, sub) == name
    assert px4.custom_mode_name(cm) == name
    assert px4.custom_mode_name(cm | 0x1234) == name  # the low 16 bits are not the mode's


def test_mode_tables_are_consistent():
    assert px4.MAIN_MODES[px4.MAIN_MODE_OFFBOARD] == "OFFBOARD" and px4.MAIN_MODE_NUMBERS["OFFBOARD"] == 6
    assert px4.AUTO_SUB_MODE_NUMBERS["LAND"] == px4.SUB_MODE_AUTO_LAND == 6
    assert {v: k for k, v in px4.MAIN_MODE_NUMBERS.items()} == px4.MAIN_MODES
    assert {v: k for k, v in px4.AUTO_SUB_MODE_NUMBERS.items()} == px4.AUTO_SUB_MODES
    assert px4.px4_custom_mode(4, 6) == 0x06040000 == 100925440


def test_unknown_modes_are_named_not_raised():
    assert px4.mode_name(99, 3) == "UNKNOWN(99.3)"
    assert px4.custom_mode_name(99 << 16) == "UNKNOWN(99.0)"
    assert px4.mode_name(px4.MAIN_MODE_AUTO, 7) == "AUTO.UNKNOWN7"
    assert px4.mode_name(px4.MAIN_MODE_POSCTL, 5) == "POSCTL"  # a sub-mode counts only in AUTO


def test_custom_mode_keeps_8_bits_each():
    assert px4.decode_px4_custom_mode(px4.px4_custom_mode(0x1FF, 0x102)) == (0xFF, 0x02)


# -- parameters --------------------------------------------------------------------------------

_INTS = [0, 1, 5, 15, -1, -3, -4194304, -8388608, -(2**31), 2**31 - 1, 2**30, 2**24 + 1, 1_000_000_007]


@pytest.mark.parametrize("v", _INTS)
def test_int_parameters_round_trip_bytewise(v):
    f = px4.encode_int_bytewise(v)
    assert struct.pack("<f", f) == struct.pack("<i", v)  # the int's bits are the float's
    assert px4.decode_int_bytewise(f) == v
    assert isinstance(px4.decode_int_bytewise(f), int)


@pytest.mark.parametrize("v", [i for i in _INTS if not (math.isfinite(px4.encode_int_bytewise(i)) and px4.encode_int_bytewise(i) == round(px4.encode_int_bytewise(i)))])
def test_param_value_decodes_bytewise_ints(v):
    assert px4.decode_param_value(px4.encode_int_bytewise(v), px4.MAV_PARAM_TYPE_INT32) == v


def test_param_value_plain_floats_and_reals():
    assert px4.decode_param_value(5.0, px4.MAV_PARAM_TYPE_INT32) == 5.0  # a peer sending plain floats
    assert px4.decode_param_value(0.25, px4.MAV_PARAM_TYPE_REAL32) == 0.25
    bits = px4.encode_int_bytewise(-3)  # a NaN as a float
    assert math.isnan(px4.decode_param_value(bits, px4.MAV_PARAM_TYPE_REAL32))
    # the documented ambiguity: an int whose bits are an integral float reads as that float
    assert px4.decode_param_value(px4.encode_int_bytewise(2**30), px4.MAV_PARAM_TYPE_INT32) == 2.0


@pytest.mark.parametrize("v", [2**31, -(2**31) - 1, 2**40])
def test_out_of_int32_is_refused(v):
    with pytest.raises(ValueError, match="value must be an int32"):
        px4.encode_int_bytewise(v)


@pytest.mark.parametrize("v", [0x7F800001, 0x7FBFFFFF, -8388607, -4194305])
def test_signalling_nan_bits_are_refused_or_exact(v):
    # CPython before 3.14 quiets a signalling NaN on the way through a float: such an int would arrive
    # as another int, so it is refused rather than sent wrong
    try:
        f = px4.encode_int_bytewise(v)
    except ValueError as exc:
        assert "value" in str(exc) and sys.version_info < (3, 14)
    else:
        assert px4.decode_int_bytewise(f) == v


# -- pymavlink ---------------------------------------------------------------------------------


def test_mavutil_speaks_mavlink2():
    mavutil = px4.import_mavutil("common")
    assert mavutil.mavlink20()
    assert mavutil.mavlink.WIRE_PROTOCOL_VERSION == "2.0"
    assert mavutil.current_dialect == "common"
    assert px4.import_mavutil() is mavutil
