"""Fault injection for the simulator: the faults the onboard failsafes must survive (docs/failsafes.md).

:data:`FAULTS` maps a fault's name to a factory (no arguments) of a fresh fault object. A fault has

* ``name``: its key in :data:`FAULTS`;
* ``trigger_state``: the :class:`~sewerdrone.messages.MissionStateName` in which it starts (None: any);
* ``trigger_time_s``: seconds after the mission first enters ``trigger_state`` (after the start of the
  run when None) at which the harness calls :meth:`start`;
* ``duration_s``: seconds after :meth:`start` at which the harness calls :meth:`stop` (``math.inf``:
  never; 0: a one-shot event such as an operator's ABORT);
* ``start(h)`` / ``stop(h)``: inject and remove it.

``h`` is the harness (``evaluation/evaluate.py`` or the tests): ``h.runner`` (:class:`sim.runner.SimRunner`),
``h.onboard`` (``.bridge``, ``.mission``, ``.detection``, ``.descent``, ``.link``, ``.drone_id`` as
:class:`onboard.process.OnboardProcess`), ``h.gs_token`` + ``h.declare_gs_token()`` (the ground
station's liveliness token), ``h.link``, ``h.now_s``.

Faults act by composition through public attributes: they wrap the runner's camera renderers, shadow
the autopilot's ``update`` or the vehicle's ``step`` with a wrapper on the instance (removed by
``stop``), close the ground station's token, replace a node, or replace the mission's settings.
Two need state the vehicle keeps private (the battery charge and the VO bias): see
:func:`_set_battery_fraction` and :func:`_add_bias`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from sewerdrone.messages import CommandName, MissionStateName as S

log = logging.getLogger(__name__)

__all__ = ["FAULTS", "Fault"]


@dataclass
class Fault:
    """Base of the faults: timing, and no-op ``start``/``stop``."""

    name: str
    trigger_state: S | None
    trigger_time_s: float = 1.0
    duration_s: float = math.inf
    detail: str = ""
    _saved: dict[str, Any] = field(default_factory=dict, repr=False)

    def start(self, h: Any) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def stop(self, h: Any) -> None:
        pass


# ------------------------------------------------------------------------------------------------
# Cameras
# ------------------------------------------------------------------------------------------------


class _Renderer:
    """Wraps a renderer: ``mode`` "drop" (None: no frame), "nan" (all invalid depth), "black"."""

    def __init__(self, inner: Any, mode: str) -> None:
        self.inner = inner
        self.mode = mode

    def render(self, T_map_optical: np.ndarray, *args: Any, **kwargs: Any) -> np.ndarray | None:
        if self.mode == "drop":
            return None
        arr = self.inner.render(T_map_optical, *args, **kwargs)
        if arr is None:
            return None
        if self.mode == "nan":
            return np.full(arr.shape, np.nan, dtype=np.float32) if arr.dtype.kind == "f" else np.zeros_like(arr)
        return np.zeros_like(arr)  # black


@dataclass
class CameraFault(Fault):
    camera: str = "tof"  # "tof" | "tracking"
    mode: str = "drop"

    def start(self, h: Any) -> None:
        r = h.runner
        inner = getattr(r.cameras, self.camera)
        self._saved["inner"] = inner
        r.cameras = dataclasses.replace(r.cameras, **{self.camera: _Renderer(inner, self.mode)})

    def stop(self, h: Any) -> None:
        inner = self._saved.pop("inner", None)
        if inner is not None:
            h.runner.cameras = dataclasses.replace(h.runner.cameras, **{self.camera: inner})


# ------------------------------------------------------------------------------------------------
# Links
# ------------------------------------------------------------------------------------------------


@dataclass
class GroundStationLost(Fault):
    def start(self, h: Any) -> None:
        tok = getattr(h, "gs_token", None)
        if tok is not None:
            tok.close()
        h.gs_token = None

    def stop(self, h: Any) -> None:
        if getattr(h, "gs_token", None) is None:
            h.declare_gs_token()


@dataclass
class HeartbeatLost(Fault):
    """The autopilot stops talking (and listening): its ``update`` is shadowed by a no-op; the vehicle
    keeps flying its last setpoint, as PX4 would hold it."""

    def start(self, h: Any) -> None:
        ap = h.runner.autopilot
        if ap is not None:
            ap.update = lambda now_s: None  # instance attribute shadows the method

    def stop(self, h: Any) -> None:
        ap = h.runner.autopilot
        if ap is not None and "update" in vars(ap):
            del ap.update


# ------------------------------------------------------------------------------------------------
# Nodes
# ------------------------------------------------------------------------------------------------


@dataclass
class NodeRestart(Fault):
    """A node crashes (closed: its subscriptions and threads end) and a new one starts after
    ``duration_s``; the mission is pointed at the new one."""

    node: str = "descent"  # "descent" | "detection"

    def start(self, h: Any) -> None:
        old = getattr(h.onboard, self.node, None)
        self._saved["old"] = old
        if old is not None:
            old.close()

    def stop(self, h: Any) -> None:
        old = self._saved.pop("old", None)
        if old is None:
            return
        ob = h.onboard
        link = getattr(ob, "link", None) or h.link
        # a lockstep harness's clocks and threading carry over to the new node
        lockstep = {k: getattr(old, f"_{k}") for k in ("clock", "clock_ns", "threaded") if hasattr(old, f"_{k}")}
        if self.node == "descent":
            from onboard.descent.node import DescentNode

            try:
                new = DescentNode(link, ob.drone_id, params=old.params, **lockstep)
            except TypeError:  # a node without the lockstep options
                new = DescentNode(link, ob.drone_id, params=old.params)
        else:
            from onboard.detection.node import DetectionNode

            new = DetectionNode(link, ob.drone_id, algorithm=old.algorithm, params=old.params,
                                max_distance_m=old.max_distance_m, geofence_radius_m=old.geofence_radius_m, **lockstep)
        new.start()
        setattr(ob, self.node, new)
        setattr(ob.mission, self.node, new)


# ------------------------------------------------------------------------------------------------
# Vehicle
# ------------------------------------------------------------------------------------------------


def _set_battery_fraction(vehicle: Any, fraction: float) -> None:
    """The sim vehicle has no public battery setter: set its charge (hook requested for sim/vehicle.py)."""
    setter = getattr(vehicle, "set_battery_fraction", None)
    if setter is not None:
        setter(fraction)
    else:
        vehicle._battery = float(fraction)
        vehicle._cache.clear()


def _add_bias(vehicle: Any, dxyz: np.ndarray) -> None:
    """Shift the VO bias of the estimate (hook requested for sim/vehicle.py)."""
    adder = getattr(vehicle, "add_estimate_bias", None)
    if adder is not None:
        adder(dxyz)
    else:
        vehicle._bias = vehicle._bias + np.asarray(dxyz, dtype=float)
        vehicle._cache.clear()


@dataclass
class BatteryLow(Fault):
    """The battery drops to ``below_need_pct`` under what the mission needs to climb out and return
    (a cell failing, a cold pack)."""

    below_need_pct: float = 2.0

    def start(self, h: Any) -> None:
        need, _ = h.onboard.mission.battery_reserve_pct()
        _set_battery_fraction(h.runner.vehicle, max(0.02, (need - self.below_need_pct) / 100.0))


@dataclass
class DriftRamp(Fault):
    """The autopilot's estimate runs away at ``rate_m_s`` (x) while the shaft stays put: the vehicle's
    ``step`` is shadowed by one that grows the VO bias first."""

    rate_m_s: float = 0.15

    def start(self, h: Any) -> None:
        v = h.runner.vehicle
        inner = v.step
        rate = np.array([self.rate_m_s, 0.0, 0.0])

        def step(dt_s: float, **kw: Any) -> None:
            _add_bias(v, rate * float(dt_s))
            inner(dt_s, **kw)

        v.step = step

    def stop(self, h: Any) -> None:
        v = h.runner.vehicle
        if "step" in vars(v):
            del v.step


@dataclass
class Geofence(Fault):
    """The vehicle is beyond a geofence: the mission's limits are moved in onto it (the same check as
    a vehicle flying out to them)."""

    changes: dict[str, float] = field(default_factory=dict)

    def start(self, h: Any) -> None:
        m = h.onboard.mission
        self._saved["settings"] = m.settings
        ch = dict(self.changes)
        if ch.pop("radius_from_here", None):
            home = np.asarray(m._home[:2]) if hasattr(m, "_home") else np.zeros(2)
            pos = np.asarray(h.onboard.bridge.state().position_m[:2], dtype=float)
            ch["geofence_radius_m"] = max(1.0, float(np.hypot(*(pos - home))) - 0.5)
        m.settings = dataclasses.replace(m.settings, **ch)

    def stop(self, h: Any) -> None:
        pass  # the fence stays where it is: the vehicle must stay inside it


# ------------------------------------------------------------------------------------------------
# The operator
# ------------------------------------------------------------------------------------------------


@dataclass
class OperatorAbort(Fault):
    def start(self, h: Any) -> None:
        ack = h.onboard.mission.command(CommandName.ABORT, request_id=f"fault-{self.name}", operator="fault injection")
        self.detail = ack.reason
        log.info("fault %s: abort %s: %s", self.name, "accepted" if ack.accepted else "rejected", ack.reason)


# ------------------------------------------------------------------------------------------------
# The table
# ------------------------------------------------------------------------------------------------


def _f(cls: type, name: str, state: S | None, t: float, d: float, **kw: Any) -> Callable[[], Fault]:
    return lambda: cls(name=name, trigger_state=state, trigger_time_s=t, duration_s=d, **kw)


FAULTS: dict[str, Callable[[], Fault]] = {
    "gs_lost_search": _f(GroundStationLost, "gs_lost_search", S.SEARCH, 0.5, math.inf),
    "gs_lost_approach": _f(GroundStationLost, "gs_lost_approach", S.APPROACH, 1.0, math.inf),
    "gs_lost_descend": _f(GroundStationLost, "gs_lost_descend", S.DESCEND, 4.0, math.inf),
    "heartbeat_lost": _f(HeartbeatLost, "heartbeat_lost", S.DESCEND, 4.0, 6.0),
    "tof_stop": _f(CameraFault, "tof_stop", S.DESCEND, 5.0, math.inf, camera="tof", mode="drop"),
    "tof_invalid": _f(CameraFault, "tof_invalid", S.DESCEND, 5.0, math.inf, camera="tof", mode="nan"),
    "tof_stop_ascend": _f(CameraFault, "tof_stop_ascend", S.ASCEND, 2.0, math.inf, camera="tof", mode="drop"),
    "tracking_blackout_search": _f(CameraFault, "tracking_blackout_search", S.SEARCH, 0.5, 4.0, camera="tracking", mode="black"),
    "tracking_blackout_approach": _f(CameraFault, "tracking_blackout_approach", S.APPROACH, 1.0, math.inf, camera="tracking", mode="black"),
    "descent_node_restart": _f(NodeRestart, "descent_node_restart", S.DESCEND, 4.0, 2.0, node="descent"),
    "detection_node_restart": _f(NodeRestart, "detection_node_restart", S.SEARCH, 0.5, 3.0, node="detection"),
    "battery_low": _f(BatteryLow, "battery_low", S.DESCEND, 6.0, 0.0),
    "geofence_distance": _f(Geofence, "geofence_distance", S.APPROACH, 2.0, 0.0, changes={"radius_from_here": 1.0}),
    "geofence_altitude": _f(Geofence, "geofence_altitude", S.SEARCH, 0.5, 0.0, changes={"takeoff_altitude_m": 1.5, "max_altitude_m": 1.8}),
    "geofence_depth": _f(Geofence, "geofence_depth", S.DESCEND, 0.5, 0.0, changes={"max_depth_m": 1.0}),
    "drift_ramp": _f(DriftRamp, "drift_ramp", S.DESCEND, 6.0, 3.0, rate_m_s=0.15),
    **{
        f"abort_{st.value.lower()}": _f(OperatorAbort, f"abort_{st.value.lower()}", st, t, 0.0)
        for st, t in (
            (S.TAKEOFF, 1.0), (S.SEARCH, 0.5), (S.APPROACH, 1.0), (S.ALIGN, 0.3), (S.DESCEND, 5.0),
            (S.AT_BOTTOM, 0.5), (S.ASCEND, 3.0), (S.RETURN, 1.0), (S.HOLD, 0.5),
        )
    },
}
