"""The PX4 stand-in's parameter table: PX4's names, defaults, types and documented ranges.

PARAM_REQUEST_READ (by name or index) / PARAM_REQUEST_LIST / PARAM_SET → PARAM_VALUE. Integers are
encoded *bytewise* in the float field, as PX4 does (``MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE``);
REAL32 values are stored as float32, so the value read back is the float32 one. A PARAM_SET outside a
parameter's range is refused (logged) and answered with the unchanged value; an unknown name is not
answered (as PX4). The horizontal position controller's gains (``MPC_XY_*``) start from the vehicle's
tuning and go to the vehicle's controller whenever they change (mc_pos_control's parameter update).
"""

from __future__ import annotations

import logging
import math
import struct
from typing import TYPE_CHECKING, Any

from sewerdrone.px4 import MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32, decode_int_bytewise, encode_int_bytewise

if TYPE_CHECKING:
    from sim.px4.link import MavlinkEndpoint
    from sim.vehicle import Quadrotor

log = logging.getLogger(__name__)

__all__ = ["DEFAULT_PX4_PARAMS", "Parameters"]

_REAL32 = MAV_PARAM_TYPE_REAL32
_INT32 = MAV_PARAM_TYPE_INT32

#: PX4 parameters this vehicle knows: name → (default, MAV_PARAM_TYPE).
DEFAULT_PX4_PARAMS: dict[str, tuple[float, int]] = {
    "COM_OF_LOSS_T": (1.0, _REAL32),
    "COM_OBL_RC_ACT": (0, _INT32),
    "COM_DISARM_LAND": (2.0, _REAL32),
    "COM_DISARM_PRFLT": (10.0, _REAL32),
    "MIS_TAKEOFF_ALT": (2.5, _REAL32),
    "MPC_LAND_SPEED": (0.7, _REAL32),
    "NAV_DLL_ACT": (0, _INT32),
    "COM_RC_IN_MODE": (4, _INT32),
    # the horizontal position controller (mc_pos_control); initialised from the vehicle's gains
    "MPC_XY_P": (0.95, _REAL32),
    "MPC_XY_VEL_P_ACC": (1.8, _REAL32),
    "MPC_XY_VEL_I_ACC": (0.4, _REAL32),
    "MPC_XY_VEL_D_ACC": (0.2, _REAL32),
    # EKF2's aiding sources (PX4 v1.16 defaults: GPS and baro on, external vision off)
    "EKF2_EV_CTRL": (0, _INT32),
    "EKF2_HGT_REF": (1, _INT32),
    "EKF2_GPS_CTRL": (7, _INT32),
    "EKF2_BARO_CTRL": (1, _INT32),
    "EKF2_RNG_CTRL": (1, _INT32),
    "EKF2_MAG_TYPE": (0, _INT32),
    "EKF2_EV_NOISE_MD": (0, _INT32),
    "EKF2_EV_DELAY": (0.0, _REAL32),
    "EKF2_EVP_NOISE": (0.1, _REAL32),
    "EKF2_EVV_NOISE": (0.1, _REAL32),
    "EKF2_EVA_NOISE": (0.1, _REAL32),
    "EKF2_GPS_DELAY": (110.0, _REAL32),
    "EKF2_ASP_DELAY": (100.0, _REAL32),
    "EKF2_OF_DELAY": (20.0, _REAL32),
    "EKF2_DELAY_MAX": (200.0, _REAL32),
}
#: MPC_XY_* parameter → the Quadrotor.set_xy_gains keyword and VehicleParams field it drives
_XY_GAIN_PARAMS = {
    "MPC_XY_P": ("pos_p", "pos_gain_xy"),
    "MPC_XY_VEL_P_ACC": ("vel_p", "vel_gain_xy"),
    "MPC_XY_VEL_I_ACC": ("vel_i", "vel_int_xy"),
    "MPC_XY_VEL_D_ACC": ("vel_d", "vel_deriv_xy"),
}
#: PX4 v1.16's documented ranges (src/modules/*/..._params.c @min/@max); the MPC_XY_* ones are in
#: mc_pos_control/multicopter_position_control_gain_params.c
_PARAM_RANGES = {
    "COM_OF_LOSS_T": (0.0, 60.0),
    "COM_OBL_RC_ACT": (0, 7),
    "COM_DISARM_LAND": (-1.0, 20.0),
    "COM_DISARM_PRFLT": (-1.0, 20.0),
    "MIS_TAKEOFF_ALT": (0.0, 100.0),
    "MPC_LAND_SPEED": (0.2, 3.0),
    "NAV_DLL_ACT": (0, 6),
    "COM_RC_IN_MODE": (0, 4),
    "MPC_XY_P": (0.0, 2.0),
    "MPC_XY_VEL_P_ACC": (1.2, 5.0),
    "MPC_XY_VEL_I_ACC": (0.0, 60.0),
    "MPC_XY_VEL_D_ACC": (0.1, 2.0),
    "EKF2_EV_CTRL": (0, 15),
    "EKF2_HGT_REF": (0, 3),
    "EKF2_GPS_CTRL": (0, 15),
    "EKF2_BARO_CTRL": (0, 1),
    "EKF2_RNG_CTRL": (0, 2),
    "EKF2_MAG_TYPE": (0, 6),
    "EKF2_EV_NOISE_MD": (0, 1),
    "EKF2_EV_DELAY": (0.0, 300.0),
    "EKF2_EVP_NOISE": (0.01, 10.0),
    "EKF2_EVV_NOISE": (0.01, 10.0),
    "EKF2_EVA_NOISE": (0.05, 10.0),
    "EKF2_GPS_DELAY": (0.0, 300.0),
    "EKF2_ASP_DELAY": (0.0, 300.0),
    "EKF2_OF_DELAY": (0.0, 300.0),
    "EKF2_DELAY_MAX": (0.0, 1000.0),
}


class Parameters:
    """PX4 parameters by name, in PX4's order (the PARAM_VALUE index).

    Parameters
    ----------
    vehicle : Quadrotor
        Its tuning is where the MPC_XY_* gains start; they are set on it whenever they change.
    overrides : dict, optional
        Values to start with (``{"COM_OBL_RC_ACT": 5}``); an unknown name or a value outside PX4's
        range raises ``ValueError``.
    """

    def __init__(self, vehicle: Quadrotor, overrides: dict[str, float] | None = None) -> None:
        self._vehicle = vehicle
        self._params: dict[str, list] = {k: [v, t] for k, (v, t) in DEFAULT_PX4_PARAMS.items()}
        for k, (_, field_name) in _XY_GAIN_PARAMS.items():  # the vehicle's tuning is the stored value
            self._params[k][0] = float(getattr(vehicle.params, field_name))
        for k, v in (overrides or {}).items():
            if k not in self._params:
                raise ValueError(f"params: unknown PX4 parameter {k!r}; known: {sorted(self._params)}")
            self._check(k, v)
            self._params[k][0] = int(v) if self._params[k][1] == _INT32 else float(v)
        self._apply_xy_gains()

    def __contains__(self, name: str) -> bool:
        return name in self._params

    def __getitem__(self, name: str) -> float:
        """The value of a known parameter (int for INT32, float for REAL32)."""
        return self._params[name][0]

    # ------------------------------------------------------------------------------- messages

    def on_request_read(self, link: MavlinkEndpoint, raw_id: Any, index: int) -> None:
        """PARAM_REQUEST_READ: the PARAM_VALUE of ``index`` if ≥ 0, else of the name ``raw_id``."""
        names = list(self._params)
        if index is not None and index >= 0:
            if index < len(names):
                self._send(link, names[index], index)
            return
        name = self._name(raw_id)
        if name in self._params:
            self._send(link, name, names.index(name))
        else:
            log.info("PARAM_REQUEST_READ for unknown parameter %r (PX4 does not answer)", name)

    def on_request_list(self, link: MavlinkEndpoint) -> None:
        """PARAM_REQUEST_LIST: every PARAM_VALUE in order."""
        for i, name in enumerate(self._params):
            self._send(link, name, i)

    def on_set(self, link: MavlinkEndpoint, raw_id: Any, raw_value: float) -> None:
        """PARAM_SET: store the value if within range and answer with the PARAM_VALUE now stored."""
        name = self._name(raw_id)
        if name not in self._params:
            log.info("PARAM_SET for unknown parameter %r ignored", name)
            return
        ptype = self._params[name][1]
        if ptype == _INT32:
            value: float = decode_int_bytewise(raw_value)
        else:
            value = float(raw_value)
        try:
            self._check(name, value)
        except ValueError:
            hint = " (PX4 encodes integer parameters bytewise in the float field)" if ptype == _INT32 else ""
            log.warning("PARAM_SET %s = %r refused: outside its range%s", name, value, hint)
        else:
            # PX4 stores REAL32 parameters as float32: the value read back is the float32 one
            self._params[name][0] = int(value) if ptype == _INT32 else struct.unpack("<f", struct.pack("<f", value))[0]
            log.info("parameter %s set to %r", name, self._params[name][0])
            if name in _XY_GAIN_PARAMS:
                self._apply_xy_gains()
        self._send(link, name, list(self._params).index(name))

    # ------------------------------------------------------------------------------- helpers

    @staticmethod
    def _name(raw: Any) -> str:
        if isinstance(raw, bytes):
            raw = raw.decode("ascii", "replace")
        return str(raw).split("\x00", 1)[0]

    def _encode(self, name: str) -> float:
        value, ptype = self._params[name]
        if ptype == _INT32:  # bytewise, as PX4
            return encode_int_bytewise(value)
        return float(value)

    def _send(self, link: MavlinkEndpoint, name: str, index: int) -> None:
        link.send("param_value_send", name.encode(), self._encode(name), self._params[name][1], len(self._params), index)

    @staticmethod
    def _check(name: str, value: float) -> None:
        lo, hi = _PARAM_RANGES[name]
        if not (isinstance(value, (int, float)) and math.isfinite(value) and lo <= value <= hi):
            raise ValueError(f"params[{name!r}] must be within [{lo}, {hi}], got {value!r}")

    def _apply_xy_gains(self) -> None:
        """mc_pos_control's parameter update: the MPC_XY_* gains go to the vehicle's controller."""
        self._vehicle.set_xy_gains(**{kw: float(self._params[name][0]) for name, (kw, _) in _XY_GAIN_PARAMS.items()})
