"""PX4 parameters over the bridge: read, set (each read back from its PARAM_VALUE), the set-up on connect,
and setting back on close what the set-up changed.

On connect (:meth:`ParameterManager.configure`): the offboard-loss pair (COM_OF_LOSS_T read,
COM_OBL_RC_ACT set to Hold with ``set_loss_action_hold``), the horizontal position-loop gains MPC_XY_*
(``tune_xy_gains``) and the EKF2 external-vision set-up (``tune_ekf2``; read and logged either way). A
parameter that does not answer is never written (it could not be restored). On close
(:meth:`ParameterManager.restore`): the MPC_XY_* found (``restore_xy_gains``) and every other parameter
changed (``restore_params``), each sent once without waiting (the vehicle may be gone).
"""

from __future__ import annotations

import logging
import math
from typing import Any

from onboard.bridge.link import MavlinkLink
from onboard.bridge.px4 import (
    COM_OBL_RC_ACT_HOLD,
    COM_OBL_RC_ACT_NAMES,
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    decode_param_value,
    encode_int_bytewise,
)
from onboard.bridge.settings import OffboardLossConfig, XyGainsConfig

log = logging.getLogger(__name__)


def _same(a: float, b: float) -> bool:
    """Two parameter values equal as PX4's float32 keeps them."""
    return math.isclose(a, b, rel_tol=1e-5, abs_tol=1e-6)


def _all_applied(requested: dict[str, float], back: dict[str, float | None]) -> bool:
    return all(b is not None and _same(b, requested[k]) for k, b in back.items())


def check_param_name(name: Any) -> None:
    """ValueError naming ``name`` unless it is a PX4 parameter name (1–16 characters)."""
    if not isinstance(name, str) or not 0 < len(name) <= 16:
        raise ValueError(f"name must be a parameter name of 1–16 characters, got {name!r}")


class ParameterManager:
    """The autopilot's parameters over one link.

    :attr:`offboard_loss`, :attr:`xy_gains` and :attr:`ekf2` say what :meth:`configure` found and left.
    """

    def __init__(self, link: MavlinkLink) -> None:
        self._link = link
        self._values: dict[str, tuple[float, float]] = {}  # name → (decoded value, raw float as sent)
        self._restore: dict[str, tuple[float, int]] = {}  # parameters changed on connect: name → (raw, type) found
        self.offboard_loss = OffboardLossConfig(None, None, "unknown")
        self.xy_gains = XyGainsConfig({}, {}, {}, False)
        self.ekf2 = XyGainsConfig({}, {}, {}, False, "tune_ekf2 off")

    # -- the wire -----------------------------------------------------------------------------

    def on_value(self, msg: Any) -> None:
        """A PARAM_VALUE (called under the link's condition)."""
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
        name = name.rstrip("\x00")
        self._values[name] = (decode_param_value(msg.param_value, int(msg.param_type)), float(msg.param_value))

    def _round_trip(self, name: str, fn_name: str, *args: Any) -> tuple[float, float] | None:
        """Send ``fn_name`` for ``name`` (retried) until its PARAM_VALUE comes: (value, raw), or None."""
        link, s = self._link, self._link.settings
        with link.cond:
            self._values.pop(name, None)
        for _ in range(s.param_retries):
            link.send(fn_name, link.target_system, link.target_component, name.encode(), *args)
            deadline = link.clock() + s.param_timeout_s
            with link.cond:
                while name not in self._values and link.wait_step(deadline):
                    pass
                if name in self._values:
                    return self._values[name]
        return None

    def request(self, name: str) -> tuple[float, float] | None:
        """PARAM_REQUEST_READ: (decoded value, raw float as sent), or None when unanswered."""
        return self._round_trip(name, "param_request_read_send", -1)

    def _set(self, name: str, raw: float, param_type: int) -> float | None:
        got = self._round_trip(name, "param_set_send", raw, param_type)
        return None if got is None else float(got[0])

    def _send_once(self, name: str, raw: float, param_type: int) -> bool:
        """PARAM_SET without waiting for the answer (close); False, logged, when the link is dead."""
        link = self._link
        try:
            link.send("param_set_send", link.target_system, link.target_component, name.encode(), float(raw), param_type)
        except Exception as exc:  # a dead link must not raise into shutdown
            log.warning("could not restore %s: %s", name, exc)
            return False
        return True

    # -- the public calls ---------------------------------------------------------------------

    def read(self, name: str) -> float | None:
        """A parameter's value (integer parameters decoded), or None when the autopilot does not answer."""
        check_param_name(name)
        v = self.request(name)
        return None if v is None else v[0]

    def set_int(self, name: str, value: int, *, like_raw: float | None = None) -> int | None:
        """Set an INT32 parameter; the value read back, or None (bytewise unless ``like_raw`` is plain)."""
        plain = like_raw is not None and math.isfinite(like_raw) and like_raw == round(like_raw) and like_raw != 0.0
        raw = float(value) if plain else encode_int_bytewise(value)
        got = self._set(name, raw, MAV_PARAM_TYPE_INT32)
        return None if got is None else int(got)

    def set_float(self, name: str, value: float) -> float | None:
        """Set a REAL32 parameter; the value read back, or None (the caller checks the range)."""
        check_param_name(name)
        v = float(value)
        if not math.isfinite(v):
            raise ValueError(f"value of {name} must be finite, got {value!r}")
        return self._set(name, v, MAV_PARAM_TYPE_REAL32)

    # -- on connect ---------------------------------------------------------------------------

    def configure(self) -> None:
        """The set-up on connect: offboard loss, then MPC_XY_*, then EKF2 (see the module's docstring)."""
        self.offboard_loss = self._configure_offboard_loss()
        self.xy_gains = self._configure_xy_gains()
        self.ekf2 = self._configure_ekf2()

    def _configure_xy_gains(self) -> XyGainsConfig:
        """Read the MPC_XY_* gains, set the configured ones (``tune_xy_gains``), read them back."""
        s = self._link.settings
        if not s.tune_xy_gains:
            log.info("position-loop gains (MPC_XY_*) left as they are (tune_xy_gains off)")
            return XyGainsConfig({}, {}, {}, False)
        requested = s.xy_gains()
        previous: dict[str, float | None] = {}
        back: dict[str, float | None] = {}
        for name, value in requested.items():
            old = self.request(name)
            previous[name] = None if old is None else float(old[0])
            if old is None:
                back[name] = None  # PX4 did not answer: do not write what we could not restore
                continue
            back[name] = old[0] if _same(old[0], value) else self.set_float(name, value)
        cfg = XyGainsConfig(requested, previous, back, _all_applied(requested, back))
        (log.info if cfg.applied else log.warning)("position-loop gains %s", cfg.summary())
        return cfg

    def _configure_ekf2(self) -> XyGainsConfig:
        """Read the EKF2 parameters of :meth:`BridgeSettings.ekf2_params`, log what was found, and with
        ``tune_ekf2`` set them (each read back; remembered for :meth:`restore`)."""
        s = self._link.settings
        wanted = s.ekf2_params()
        raws = {name: self.request(name) for name in wanted}
        previous = {name: None if raw is None else float(raw[0]) for name, raw in raws.items()}
        found = ", ".join(f"{k} {'?' if v is None else f'{v:g}'}" for k, v in previous.items())
        if not s.tune_ekf2:
            log.info("EKF2 left as it is (tune_ekf2 off): %s", found)
            return XyGainsConfig({}, previous, {}, False, "tune_ekf2 off")
        log.info("EKF2 found: %s", found)
        back: dict[str, float | None] = {}
        for name, (value, is_int) in wanted.items():
            old = raws[name]
            if old is None:
                back[name] = None  # not answered (another PX4 version?): do not write what we could not restore
                continue
            if _same(old[0], value):
                back[name] = old[0]
                continue
            got = self.set_int(name, int(value), like_raw=old[1]) if is_int else self.set_float(name, float(value))
            back[name] = None if got is None else float(got)
            if got is not None:
                self._restore.setdefault(name, (old[1], MAV_PARAM_TYPE_INT32 if is_int else MAV_PARAM_TYPE_REAL32))
        requested = {k: float(v) for k, (v, _) in wanted.items()}
        cfg = XyGainsConfig(requested, previous, back, _all_applied(requested, back), "tune_ekf2 off")
        (log.info if cfg.applied else log.warning)("EKF2 for external vision %s", cfg.summary())
        return cfg

    def _configure_offboard_loss(self) -> OffboardLossConfig:
        t = self.request("COM_OF_LOSS_T")
        a = self.request("COM_OBL_RC_ACT")
        timeout_s = None if t is None else t[0]
        action = None if a is None else int(a[0])
        changed = False
        if action is not None and action != COM_OBL_RC_ACT_HOLD and self._link.settings.set_loss_action_hold:
            back = self.set_int("COM_OBL_RC_ACT", COM_OBL_RC_ACT_HOLD, like_raw=a[1] if a else None)
            if back == COM_OBL_RC_ACT_HOLD:
                log.info("offboard-loss action set from %s to hold", COM_OBL_RC_ACT_NAMES.get(action, action))
                self._restore.setdefault("COM_OBL_RC_ACT", (a[1], MAV_PARAM_TYPE_INT32))
                action, changed = back, True
            else:
                log.warning("could not set COM_OBL_RC_ACT to hold (read back %r)", back)
        name = "unknown" if action is None else COM_OBL_RC_ACT_NAMES.get(action, f"value {action}")
        log.info(
            "offboard loss: after COM_OF_LOSS_T = %s s the autopilot will %s (COM_OBL_RC_ACT = %s)",
            "?" if timeout_s is None else f"{timeout_s:.2f}", name, "?" if action is None else action,
        )
        return OffboardLossConfig(timeout_s, action, name, changed)

    # -- on close -----------------------------------------------------------------------------

    def restore(self) -> None:
        """Set back what :meth:`configure` changed (the caller checks that the link was connected)."""
        if self._link.conn is None:
            return
        s = self._link.settings
        cfg = self.xy_gains
        if s.restore_xy_gains and cfg.requested:
            restored = []
            for name, old in cfg.previous.items():
                new = cfg.read_back.get(name)
                if old is None or new is None or _same(old, new):
                    continue
                if self._send_once(name, float(old), MAV_PARAM_TYPE_REAL32):
                    restored.append(f"{name} {old:g}")
            if restored:
                log.info("position-loop gains restored: %s", ", ".join(restored))
        if s.restore_params:
            done = [name for name, (raw, ptype) in list(self._restore.items()) if self._send_once(name, raw, ptype)]
            self._restore.clear()
            if done:
                log.info("parameters restored: %s", ", ".join(done))
