"""``sewerdrone bench identify``: the autopilot's responses, recorded and fitted by our vehicle model.

Flies one fixed sequence of setpoints against an external MAVLink autopilot (PX4 SITL with SIH, or the
stand-in ``sewerdrone sim --autopilot-only``) through the onboard bridge, in real time:

* hover 2 m above the take-off point (still air: SIH has no wind) — the wander;
* lateral position steps of 0.05, 0.2 and 1 m and back — rise time, overshoot, settling;
* a lateral velocity step of 0.3 m/s;
* a 1 m descent and climb at the shaft's speed — the vertical profile;
* the landing — the time from LAND to landed and disarmed.

The visual odometry fed to the autopilot (``ODOMETRY``, as the onboard forwards it) is the simulator's
truth, so the identification sees the autopilot's control and estimation, not a VIO's drift. The truth
comes from the autopilot's own HIL_STATE_QUATERNION (:class:`sim.runner.ExternalPose`).

Then our vehicle model (:class:`sim.vehicle.Quadrotor`) flies the same setpoints in simulated time and
:func:`fit` adjusts the parameters that describe a vehicle rather than its autopilot's configuration
(``attitude_tau_s``, ``drag_per_s``, ``vel_gain_xy``'s effective value) to match the recorded truth in
least squares. The controller gains the bridge set (``MPC_XY_*``, read back) are the model's.

``--recording FILE`` fits a recording again without flying. Output: ``identify.npz`` (the recording),
``identify.json`` (per-step figures of the autopilot, of the model before and after the fit, and the
fitted numbers), ``identify.png`` (the autopilot and the model side by side).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["SEGMENTS", "Recording", "Segment", "configure", "fit", "fly", "response_figures", "run", "simulate"]


@dataclass(frozen=True)
class Segment:
    """One part of the sequence: a position offset from the hover point (map ENU, m) or a velocity
    (``kind`` "velocity", m/s), held for ``duration_s``."""

    name: str
    kind: str
    value: tuple[float, float, float]
    duration_s: float


#: the sequence, after the take-off to 2 m and 8 s of settling
SEGMENTS: tuple[Segment, ...] = (
    Segment("hover", "position", (0.0, 0.0, 0.0), 20.0),
    Segment("step 0.05 m", "position", (0.05, 0.0, 0.0), 6.0),
    Segment("step 0.2 m", "position", (0.25, 0.0, 0.0), 6.0),
    Segment("step 1 m", "position", (1.25, 0.0, 0.0), 8.0),
    Segment("step back 1.25 m", "position", (0.0, 0.0, 0.0), 8.0),
    Segment("velocity 0.3 m/s", "velocity", (0.3, 0.0, 0.0), 3.0),
    Segment("stop", "velocity", (0.0, 0.0, 0.0), 3.0),
    Segment("return", "position", (0.0, 0.0, 0.0), 8.0),
    Segment("descend 1 m", "ramp", (0.0, 0.0, -1.0), 8.0),
    Segment("climb 1 m", "ramp", (0.0, 0.0, 0.0), 8.0),
)
TAKEOFF_M = 2.0
RAMP_SPEED_M_S = 0.3  # the shaft's descent speed (MissionSettings.shaft_speed_m_s)
RATE_HZ = 50.0
#: the recording's columns
#: (the setpoint as streamed: position and velocity feed-forward, or a velocity alone with NaN positions)
COLUMNS = ("t", "true_x", "true_y", "true_z", "est_x", "est_y", "est_z", "sp_x", "sp_y", "sp_z", "sp_vx", "sp_vy", "sp_vz",
           "velocity_mode", "segment")


@dataclass
class Recording:
    """What :func:`fly` recorded: ``rows`` (N × len(COLUMNS)), the hover point (map ENU), the segments'
    start times, the landing's duration, the gains the bridge left and who flew it."""

    rows: np.ndarray
    hover_m: tuple[float, float, float]
    starts_s: list[float]
    land_s: float
    gains: dict[str, float]
    autopilot: str

    def col(self, name: str) -> np.ndarray:
        return self.rows[:, COLUMNS.index(name)]

    def save(self, path: str | Path) -> None:
        np.savez(path, rows=self.rows, hover_m=np.array(self.hover_m), starts_s=np.array(self.starts_s),
                 land_s=self.land_s, meta=json.dumps({"gains": self.gains, "autopilot": self.autopilot}))

    @staticmethod
    def load(path: str | Path) -> "Recording":
        try:
            z = np.load(path, allow_pickle=False)
            meta = json.loads(str(z["meta"]))
            rows = np.asarray(z["rows"], dtype=float)
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"{path}: not a recording of bench identify ({exc})") from exc
        if rows.ndim != 2 or rows.shape[1] != len(COLUMNS) or len(rows) < 100:
            raise ValueError(f"{path}: a recording has rows of {len(COLUMNS)} columns, got shape {rows.shape}")
        return Recording(rows, tuple(float(v) for v in z["hover_m"]), [float(v) for v in z["starts_s"]], float(z["land_s"]),
                         {k: float(v) for k, v in meta.get("gains", {}).items()}, str(meta.get("autopilot", "")))


# ---------------------------------------------------------------------------------------------
# flying the sequence against an external autopilot
# ---------------------------------------------------------------------------------------------


class IdentifyError(RuntimeError):
    """The autopilot could not be flown through the sequence (no link, refused arming, ...)."""


def _segment_target(seg: Segment, hover: np.ndarray) -> np.ndarray:
    return hover + np.asarray(seg.value, dtype=float)


def _land(bridge: Any, timeout_s: float = 60.0) -> float:
    """Command LAND and wait for the autopilot to disarm; seconds it took (NaN after ``timeout_s``)."""
    t_land = time.monotonic()
    bridge.land()
    while time.monotonic() - t_land < timeout_s:
        if not bridge.armed:
            return time.monotonic() - t_land
        time.sleep(0.1)
    return math.nan


def fly(autopilot_url: str, state_url: str, *, progress: Callable[[str, float], None] | None = None,
        connect_timeout_s: float = 20.0, segments: tuple[Segment, ...] = SEGMENTS) -> Recording:
    """Fly ``segments`` against the autopilot (see the module's docstring) and return the recording.

    Raises :class:`IdentifyError` when there is no heartbeat or pose within ``connect_timeout_s``, when
    arming is refused (with the autopilot's reason) or the vehicle does not take off."""
    from onboard.bridge.settings import BridgeSettings
    from onboard.mavlink_bridge import MavlinkBridge
    from sewerdrone import messages as m
    from sim.runner import ExternalPose

    pose = ExternalPose(state_url)
    bridge = MavlinkBridge(autopilot_url, settings=BridgeSettings(tune_ekf2=True))
    stop = threading.Event()
    lock = threading.Lock()
    rows: list[tuple] = []
    seg_index = [-1]
    t0 = time.monotonic()

    def feed() -> None:
        """Poll the truth, forward it as the VIO's odometry and record a row, at RATE_HZ."""
        period = 1.0 / RATE_HZ
        nxt = time.monotonic()
        while not stop.is_set():
            now = time.monotonic()
            pose.poll(now - t0)
            if pose.has_pose:
                p, q, v = pose.position_m.copy(), tuple(float(c) for c in pose.orientation_wxyz), pose.velocity_m_s.copy()
                odom = m.VisualOdometry(m.Header(m.now_ns(), "odom"), tuple(map(float, p)), q, tuple(map(float, v)),
                                        (0.0, 0.0, 0.0), (1e-4,) * 3, (2.5e-3,) * 3, 1e-4, 0, 100)
                try:
                    bridge.send_odometry(odom)
                except Exception:  # not open yet / closing: the next one
                    pass
                if bridge.connected:
                    st = bridge.state()
                    cur = bridge.streamed_setpoint_map()  # the trajectory's point and feed-forward as sent
                    vmode = 1.0 if cur is not None and cur[0] == "velocity" else 0.0
                    spp, spv = (cur[1], cur[2]) if cur is not None else ((math.nan,) * 3, (math.nan,) * 3)
                    with lock:
                        rows.append((now - t0, *p, *st.position_m, *spp, *spv, vmode, seg_index[0]))
            nxt += period
            time.sleep(max(0.0, nxt - time.monotonic()))

    def say(text: str) -> None:
        if progress is not None:
            progress(text, time.monotonic() - t0)

    feeder = threading.Thread(target=feed, name="identify-feed", daemon=True)
    feeder.start()
    try:
        deadline = time.monotonic() + connect_timeout_s
        while not pose.has_pose and time.monotonic() < deadline:
            time.sleep(0.1)
        if not pose.has_pose:
            raise IdentifyError(f"no pose from {state_url} within {connect_timeout_s:.0f} s (HIL_STATE_QUATERNION or LOCAL_POSITION_NED)")
        say("connecting")
        try:
            bridge.connect(timeout_s=connect_timeout_s)
        except Exception as exc:
            raise IdentifyError(f"no autopilot on {autopilot_url}: {exc}") from exc
        time.sleep(3.0)  # EKF2 takes the odometry in before it allows arming
        start = np.array(bridge.state().position_m, dtype=float)
        bridge.set_position_target(tuple(start), None)
        time.sleep(1.0)
        reason = ""
        for _ in range(20):
            try:
                bridge.set_offboard()
                bridge.arm()
                reason = ""
                break
            except Exception as exc:
                reason = str(exc)
                time.sleep(1.0)
        if reason:
            raise IdentifyError(f"arming refused: {reason}")
        hover = start + (0.0, 0.0, TAKEOFF_M)
        say("take-off")
        bridge.set_position_target(tuple(hover), None, max_speed_m_s=0.5)
        climb_s = 8.0 + TAKEOFF_M / 0.5
        time.sleep(climb_s)
        if float(bridge.state().position_m[2]) < start[2] + 0.5 * TAKEOFF_M:
            raise IdentifyError(f"the vehicle did not take off (at {bridge.state().position_m[2] - start[2]:.2f} m after {climb_s:.0f} s)")
        starts = []
        for i, seg in enumerate(segments):
            say(seg.name)
            with lock:
                seg_index[0] = i
            starts.append(time.monotonic() - t0)
            if seg.kind == "velocity":
                bridge.set_velocity_target(seg.value, None)
            elif seg.kind == "ramp":
                bridge.set_position_target(tuple(_segment_target(seg, hover)), None, max_speed_m_s=RAMP_SPEED_M_S)
            else:
                bridge.set_position_target(tuple(_segment_target(seg, hover)), None)
            time.sleep(seg.duration_s)
        with lock:
            seg_index[0] = len(segments)
        say("landing")
        land_s = _land(bridge)
        xy = bridge.xy_gains
        gains = {k: float(v) for k, v in {**xy.previous, **xy.read_back}.items() if v is not None}
        autopilot = pose.describe()
    except BaseException:
        # an error or Ctrl-C while flying: bring the vehicle down before the link goes
        if bridge.connected and bridge.armed:
            try:
                say("interrupted: landing")
                _land(bridge)
            except Exception:
                log.exception("landing after an interrupted identification failed")
        raise
    finally:
        stop.set()
        feeder.join(2.0)
        bridge.close()
        pose.close()
    with lock:
        arr = np.array(rows, dtype=float)
    return Recording(arr, tuple(float(v) for v in hover), starts, land_s, gains, autopilot)


# ---------------------------------------------------------------------------------------------
# the model flying the same setpoints
# ---------------------------------------------------------------------------------------------

#: the parameters :func:`fit` adjusts, with their bounds
FIT_PARAMS: dict[str, tuple[float, float]] = {
    "attitude_tau_s": (0.02, 0.6),
    "drag_per_s": (0.0, 1.5),
    "vel_gain_xy": (0.3, 12.0),
    "estimate_delay_s": (0.0, 0.4),  # the estimate's lag behind the truth that the controller acts on
    # PX4's offboard position control limits the horizontal acceleration only by the tilt, not by
    # MPC_ACC_HOR_MAX as our model's limit does: its effective value
    "xy_acc_max_m_s2": (1.0, 10.0),
}
#: the hover's first seconds left out of its wander's figures (the take-off's last transient)
HOVER_SETTLE_S = 3.0
#: the disturbance correlation times (s) :func:`fit_disturbance` tries
DISTURBANCE_TAUS_S = (0.2, 0.3, 0.45, 0.65, 0.9, 1.3, 1.8, 2.6, 3.6, 5.0)


def model_params(rec: Recording, **overrides: float) -> Any:
    """Our VehicleParams with the gains the bridge left on the autopilot, still air, no drift."""
    from sim.vehicle import VehicleParams

    g = rec.gains
    base: dict[str, float] = dict(wind_sigma_open_m_s2=0.0, wind_sigma_shaft_m_s2=0.0, velocity_noise_m_s=0.0)
    for key, name in (("MPC_XY_P", "pos_gain_xy"), ("MPC_XY_VEL_P_ACC", "vel_gain_xy"), ("MPC_XY_VEL_I_ACC", "vel_int_xy"),
                      ("MPC_XY_VEL_D_ACC", "vel_deriv_xy")):
        if key in g and math.isfinite(g[key]):
            base[name] = g[key]
    base.update(overrides)
    return dataclasses.replace(VehicleParams().without_drift(), **base)


def simulate(rec: Recording, params: Any, *, t_from: float | None = None) -> np.ndarray:
    """Our vehicle model flown through the recording's setpoints (the ones the bridge streamed, at
    their times), from the recorded truth at ``t_from`` (default: the first segment's start) with the
    recorded velocity; returns the model's true positions (N × 3) at the recording's times from then
    (rows before ``t_from``: NaN)."""
    from sim.vehicle import Quadrotor

    t = rec.col("t")
    t_from = rec.starts_s[0] if t_from is None else t_from
    i0 = int(np.searchsorted(t, t_from))
    out = np.full((len(t), 3), np.nan)
    if i0 >= len(t) - 2:
        return out
    true = rec.rows[:, 1:4]
    v0 = (true[min(i0 + 1, len(t) - 1)] - true[max(i0 - 1, 0)]) / max(1e-3, t[min(i0 + 1, len(t) - 1)] - t[max(i0 - 1, 0)])
    q = Quadrotor(params, seed=0, position_m=tuple(true[i0]))
    q.place(tuple(true[i0]), velocity_m_s=tuple(v0))
    q.set_armed(True)
    sp_p, sp_v, vmode = rec.rows[:, 7:10], rec.rows[:, 10:13], rec.col("velocity_mode")
    # the setpoints are in the estimate's frame; the model's estimate is its truth (no drift): shift them
    est_off = rec.rows[:, 4:7] - true
    off = np.nanmedian(est_off[i0:], axis=0)
    out[i0] = true[i0]
    for i in range(i0, len(t) - 1):
        if vmode[i] > 0.5:
            q.set_setpoint(velocity_m_s=tuple(sp_v[i]))
        elif np.all(np.isfinite(sp_p[i])):
            ff = tuple(sp_v[i]) if np.all(np.isfinite(sp_v[i])) else None
            q.set_setpoint(position_m=tuple(sp_p[i] - off), velocity_m_s=ff)
        dt = float(t[i + 1] - t[i])
        if dt > 0:
            q.step(min(dt, 0.2))
        out[i + 1] = q.true_state.position_m
    return out


def _residual_mask(rec: Recording) -> np.ndarray:
    """The rows the fit compares: the steps, the velocity step and the vertical profile (not the hover,
    whose wander in still air is the autopilot's noise, not a response)."""
    seg = rec.col("segment")
    return (seg >= 1) & (seg < len(rec.starts_s))


def fit(rec: Recording, *, names: tuple[str, ...] = tuple(FIT_PARAMS)) -> dict[str, Any]:
    """Least squares of the model's truth against the recorded truth over the response segments; returns
    the fitted values, the RMS difference before (our defaults) and after, and the cost evaluations."""
    from scipy.optimize import least_squares

    mask = _residual_mask(rec)
    true = rec.rows[:, 1:4]
    base = model_params(rec)

    def residual(x: np.ndarray) -> np.ndarray:
        p = model_params(rec, **dict(zip(names, (float(v) for v in x))))
        sim = simulate(rec, p)
        r = (sim[mask] - true[mask]).ravel()
        return np.nan_to_num(r, nan=1.0)

    x0 = np.array([getattr(base, n) for n in names], dtype=float)
    lo = np.array([FIT_PARAMS[n][0] for n in names])
    hi = np.array([FIT_PARAMS[n][1] for n in names])
    r0 = residual(x0)
    sol = least_squares(residual, np.clip(x0, lo, hi), bounds=(lo, hi), diff_step=0.05, max_nfev=60)
    fitted = {n: float(v) for n, v in zip(names, sol.x)}
    wander = response_figures(rec).get("hover", {}).get("wander_rms_mm", math.nan) / 1000.0
    sigma = equivalent_disturbance(model_params(rec, **fitted), wander) if math.isfinite(wander) else math.nan
    hover = recorded_hover(rec)
    still = hover is None or not (hover.rms_m > 1e-4 and math.isfinite(hover.corr_s))
    dist = None if still else fit_disturbance(model_params(rec, **fitted), hover)
    return {
        "params": fitted,
        "defaults": {n: float(v) for n, v in zip(names, x0)},
        "rms_before_m": float(np.sqrt(np.mean(r0**2))),
        "rms_after_m": float(np.sqrt(np.mean(sol.fun**2))),
        "evaluations": int(sol.nfev),
        # the hover's wander in still air (the autopilot's own noise: its IMU, its estimator) as the
        # model's random acceleration that gives the same wander, for a lockstep run that predicts it
        "hover_wander_m": wander,
        "equivalent_disturbance_m_s2": sigma,
        # the same disturbance fitted to the settled hover's RMS and its autocorrelation time both
        # (fit_disturbance); vehicle_overrides prefers it
        "disturbance": dist,
    }


def hover_track(params: Any, sigma_m_s2: float, *, seconds: float = 120.0, seed: int = 0, tau_s: float | None = None,
                dt_s: float = 0.02) -> np.ndarray:
    """The model's horizontal true position (N × 2, m, every ``dt_s``, after 10 s) hovering on a fixed
    setpoint with a random acceleration of ``sigma_m_s2`` (the OU disturbance of the open air; its
    correlation time ``tau_s``, default the params'), no drift."""
    from sim.vehicle import Quadrotor

    over: dict[str, float] = {"wind_sigma_open_m_s2": float(sigma_m_s2)}
    if tau_s is not None:
        over["wind_tau_s"] = float(tau_s)
    q = Quadrotor(dataclasses.replace(params, **over), seed=seed, position_m=(0.0, 0.0, 2.0))
    q.place((0.0, 0.0, 2.0))
    q.set_armed(True)
    q.set_setpoint(position_m=(0.0, 0.0, 2.0))
    xy = []
    for i in range(int(seconds / dt_s)):
        q.step(dt_s)
        if i * dt_s > 10.0:
            xy.append(q.true_state.position_m[:2])
    return np.asarray(xy, dtype=float).reshape(-1, 2)


def hover_wander(params: Any, sigma_m_s2: float, *, seconds: float = 120.0, seed: int = 0) -> float:
    """The model's horizontal wander (RMS from the mean, m) hovering on a fixed setpoint with a random
    acceleration of ``sigma_m_s2`` (the OU disturbance of the open air), no drift."""
    a = hover_track(params, sigma_m_s2, seconds=seconds, seed=seed)
    a = a - np.mean(a, axis=0)
    return float(np.sqrt(np.mean(np.sum(a**2, axis=1))))


def correlation_time(xy: np.ndarray, dt_s: float) -> float:
    """Where the autocorrelation of each axis of ``xy`` (N × k, its mean removed) first falls below 1/e
    (s), the mean over the axes; NaN for a track without motion."""
    xy = np.asarray(xy, dtype=float)
    xy = xy.reshape(len(xy), -1) - np.mean(xy.reshape(len(xy), -1), axis=0)
    out = []
    for y in xy.T:
        e = float(y @ y)
        if e <= 0:
            continue
        ac = np.correlate(y, y, "full")[len(y) - 1:] / e
        below = np.nonzero(ac < math.exp(-1.0))[0]
        out.append(below[0] * dt_s if len(below) else len(y) * dt_s)
    return float(np.mean(out)) if out else math.nan


@dataclass(frozen=True)
class HoverStats:
    """The settled hover of a recording: horizontal wander ``rms_m`` (RMS from the mean over both axes)
    and ``corr_s`` (:func:`correlation_time`), from ``duration_s`` of samples every ``dt_s``;
    ``axis_ratio``: the wander's standard deviation along its minor principal axis over its major one."""

    rms_m: float
    corr_s: float
    duration_s: float
    dt_s: float
    axis_ratio: float = 1.0


def recorded_hover(rec: Recording, settle_s: float = HOVER_SETTLE_S) -> HoverStats | None:
    """The recorded truth's hover after ``settle_s`` (None without 5 s of it)."""
    t, seg = rec.col("t"), rec.col("segment")
    sel = (seg == 0) & (t >= rec.starts_s[0] + settle_s) & np.all(np.isfinite(rec.rows[:, 1:3]), axis=1)
    if sel.sum() < 10 or np.ptp(t[sel]) < 5.0:
        return None
    xy = rec.rows[sel, 1:3] - rec.rows[sel, 1:3].mean(axis=0)
    dt = float(np.median(np.diff(t[sel])))
    lam = np.linalg.eigvalsh(np.cov(xy.T))
    ratio = float(math.sqrt(max(lam[0], 0.0) / lam[1])) if lam[1] > 0 else 1.0
    return HoverStats(float(np.sqrt(np.mean(np.sum(xy**2, axis=1)))), correlation_time(xy, dt), float(np.ptp(t[sel])), dt, ratio)


def fit_disturbance(params: Any, hover: HoverStats, *, taus_s: tuple[float, ...] = DISTURBANCE_TAUS_S, seconds: float = 400.0,
                    seed: int = 0) -> dict[str, Any]:
    """The OU disturbance (correlation time ``tau_s`` and σ) with which the model hovers with the
    recorded wander's RMS and autocorrelation time. The model's autocorrelation time is measured the way
    the recording's is (windows of the recording's length, their median), for each of ``taus_s``; τ is
    interpolated where it equals the recording's (clamped to the grid), σ then scales the wander (linear
    in σ). The wander's principal axes' ratio is taken as the disturbance's along the body's axes
    (``body_x_ratio``: SIH's noisier axis is the body's y, and PX4 hovers facing north, so the recorded
    wander's major axis is the map's x; the recording has no heading to check it by). Returns tau_s,
    sigma_m_s2, body_x_ratio, the model's correlation time per τ tried and the target's."""
    if not (math.isfinite(hover.rms_m) and math.isfinite(hover.corr_s) and hover.rms_m > 0):
        raise ValueError(f"hover must have a finite wander and correlation time, got {hover}")
    params = dataclasses.replace(params, wind_body_x_ratio=float(hover.axis_ratio))
    n = max(10, int(round(hover.duration_s / hover.dt_s)))
    corr = []
    for tau in taus_s:
        xy = hover_track(params, 0.1, seconds=seconds, seed=seed, tau_s=tau, dt_s=hover.dt_s)
        corr.append(float(np.median([correlation_time(xy[i:i + n], hover.dt_s) for i in range(0, len(xy) - n + 1, n)])))
    c = np.asarray(corr)
    order = np.argsort(c)
    tau = float(np.interp(hover.corr_s, c[order], np.asarray(taus_s)[order]))
    xy = hover_track(params, 0.1, seconds=seconds, seed=seed, tau_s=tau, dt_s=hover.dt_s)
    xy = xy - xy.mean(axis=0)
    w01 = float(np.sqrt(np.mean(np.sum(xy**2, axis=1))))
    sigma = float(0.1 * hover.rms_m / w01) if w01 > 0 else math.nan
    return {"tau_s": tau, "sigma_m_s2": sigma, "body_x_ratio": float(hover.axis_ratio), "target_rms_m": hover.rms_m,
            "target_corr_s": hover.corr_s,
            "model_corr_s": dict(zip((f"{t:g}" for t in taus_s), corr))}


def equivalent_disturbance(params: Any, wander_m: float) -> float:
    """The open-air disturbance σ (m/s²) with which the model hovers with ``wander_m`` of RMS wander
    (the wander is linear in σ: one run at 0.1 m/s² scales)."""
    ref = hover_wander(params, 0.1)
    return float(0.1 * wander_m / ref) if ref > 0 else math.nan


def vehicle_overrides(path: str | Path) -> dict[str, float]:
    """The VehicleParams fields an identification (``identify.json``) fitted: the dynamics and, as both
    the open-air and the shaft disturbance, the equivalent of the autopilot's own hover wander (σ and
    correlation time of ``fit.disturbance`` when the file has it, else σ of
    ``equivalent_disturbance_m_s2`` at the params' correlation time). ValueError naming the file and
    what is missing."""
    tau = ratio = None
    try:
        report = json.loads(Path(path).read_text())
        f = report["fit"]
        out = {k: float(v) for k, v in f["params"].items()}
        dist = f.get("disturbance")
        if dist:
            sigma, tau = float(dist["sigma_m_s2"]), float(dist["tau_s"])
            ratio = float(dist["body_x_ratio"]) if "body_x_ratio" in dist else None
        else:
            sigma = float(f["equivalent_disturbance_m_s2"])
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ValueError(f"{path}: not the identify.json of a fitted bench identify ({exc})") from exc
    for k, v in out.items():
        if k not in FIT_PARAMS or not math.isfinite(v):
            raise ValueError(f"{path}: fitted {k} = {v} is not one of {sorted(FIT_PARAMS)} with a finite value")
    if not math.isfinite(sigma) or sigma < 0:
        raise ValueError(f"{path}: equivalent_disturbance_m_s2 must be finite and ≥ 0, got {sigma}")
    if tau is not None and not (math.isfinite(tau) and tau > 0):
        raise ValueError(f"{path}: disturbance tau_s must be finite and > 0, got {tau}")
    out["wind_sigma_open_m_s2"] = sigma
    out["wind_sigma_shaft_m_s2"] = sigma
    if ratio is not None and not (math.isfinite(ratio) and ratio >= 0):
        raise ValueError(f"{path}: disturbance body_x_ratio must be finite and ≥ 0, got {ratio}")
    if tau is not None:
        out["wind_tau_s"] = tau
    if ratio is not None:
        out["wind_body_x_ratio"] = ratio
    return out


# ---------------------------------------------------------------------------------------------
# figures of a response
# ---------------------------------------------------------------------------------------------


def _step_figures(t: np.ndarray, x: np.ndarray, x0: float, x1: float) -> dict[str, float]:
    """Rise time 10→90 %, overshoot (% of the step), settling time (within 5 % of the step or 1 cm)."""
    step = x1 - x0
    if abs(step) < 1e-6 or len(t) < 3:
        return {}
    frac = (x - x0) / step
    t_rel = t - t[0]
    i10 = np.argmax(frac >= 0.1) if np.any(frac >= 0.1) else None
    i90 = np.argmax(frac >= 0.9) if np.any(frac >= 0.9) else None
    rise = float(t_rel[i90] - t_rel[i10]) if i10 is not None and i90 is not None else math.nan
    overshoot = float(max(0.0, np.nanmax(frac) - 1.0) * 100.0)
    band = max(0.05 * abs(step), 0.01)
    outside = np.where(np.abs(x - x1) > band)[0]
    settle = float(t_rel[outside[-1] + 1]) if len(outside) and outside[-1] + 1 < len(t) else (0.0 if not len(outside) else math.nan)
    return {"rise_s": rise, "overshoot_pct": overshoot, "settling_s": settle}


def response_figures(rec: Recording, true: np.ndarray | None = None) -> dict[str, Any]:
    """Per segment figures of ``true`` (default: the recorded truth; pass a model's to compare): the
    hover's wander (RMS from its mean, mm), each step's rise, overshoot and settling, the velocity step's
    speed reached, the vertical profile's mean speed."""
    t = rec.col("t")
    true = rec.rows[:, 1:4] if true is None else true
    seg = rec.col("segment")
    hover = np.asarray(rec.hover_m)
    out: dict[str, Any] = {}
    for i, s in enumerate(SEGMENTS[: len(rec.starts_s)]):
        sel = (seg == i) & np.all(np.isfinite(true), axis=1)
        if sel.sum() < 5:
            continue
        ts, xs = t[sel], true[sel]
        if s.name == "hover":
            xy = xs[:, :2] - xs[:, :2].mean(axis=0)
            out[s.name] = {"wander_rms_mm": float(np.sqrt(np.mean(np.sum(xy**2, axis=1))) * 1000),
                           "z_rms_mm": float(np.std(xs[:, 2]) * 1000)}
        elif s.kind == "position" and i > 0:
            prev = _segment_target(SEGMENTS[i - 1], hover) if SEGMENTS[i - 1].kind != "velocity" else xs[0]
            tgt = _segment_target(s, hover)
            out[s.name] = _step_figures(ts, xs[:, 0], float(prev[0]), float(tgt[0]))
        elif s.kind == "velocity":
            v = np.gradient(xs[:, 0], ts)
            out[s.name] = {"speed_end_m_s": float(np.median(v[-25:]))}
        elif s.kind == "ramp":
            v = np.gradient(xs[:, 2], ts)
            moving = np.abs(v) > 0.05
            out[s.name] = {"mean_speed_m_s": float(np.mean(np.abs(v[moving]))) if moving.any() else 0.0,
                           "duration_s": float(np.ptp(ts[moving])) if moving.any() else 0.0}
    out["land_s"] = rec.land_s
    return out


def plot(rec: Recording, models: dict[str, np.ndarray], path: str | Path) -> None:
    """The recorded truth and each model's, per axis, with the setpoints and the segments marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = rec.col("t")
    t0 = rec.starts_s[0]
    fig, axes = plt.subplots(3, 1, figsize=(13, 9), sharex=True)
    hover = np.asarray(rec.hover_m)
    for k, ax in enumerate(axes):
        ax.plot(t - t0, rec.rows[:, 7 + k] - hover[k], color="0.6", lw=0.8, label="setpoint")
        ax.plot(t - t0, rec.rows[:, 1 + k] - hover[k], color="k", lw=1.2, label=f"{rec.autopilot or 'autopilot'} (truth)")
        for (name, sim), c in zip(models.items(), ("tab:orange", "tab:blue", "tab:green")):
            ax.plot(t - t0, sim[:, k] - hover[k], color=c, lw=1.0, ls="--", label=name)
        for s, st in zip(SEGMENTS, rec.starts_s):
            ax.axvline(st - t0, color="0.85", lw=0.6)
            if k == 0:
                ax.text(st - t0, 1.02, s.name, transform=ax.get_xaxis_transform(), fontsize=7, rotation=30)
        ax.set_ylabel(("x", "y", "z")[k] + " from the hover point (m)")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time from the first segment (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
# the command
# ---------------------------------------------------------------------------------------------


def configure(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__.split("\n\n")[0]
    parser.add_argument("--autopilot", default="udpin:127.0.0.1:14540", metavar="URL",
                        help="the bridge's pymavlink URL (PX4 SITL's offboard link; default udpin:127.0.0.1:14540)")
    parser.add_argument("--autopilot-state", default="udpin:127.0.0.1:14550", metavar="URL",
                        help="the autopilot's stream with HIL_STATE_QUATERNION, for the truth (default udpin:127.0.0.1:14550)")
    parser.add_argument("--recording", default="", metavar="NPZ", help="fit this recording again instead of flying")
    parser.add_argument("--out", default="identify", help="directory for identify.npz/.json/.png (default ./identify)")
    parser.add_argument("--no-fit", action="store_true", help="record and plot only")


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.recording:
        try:
            rec = Recording.load(args.recording)
        except ValueError as exc:
            print(f"--recording: {exc}", file=sys.stderr)
            return 2
    else:
        last = [""]

        def progress(text: str, t_s: float) -> None:
            if text != last[0]:
                last[0] = text
                print(f"[{t_s:6.1f} s] {text}", file=sys.stderr, flush=True)

        total = sum(s.duration_s for s in SEGMENTS) + 8.0 + TAKEOFF_M / 0.5 + 10.0
        print(f"flying the identification sequence against {args.autopilot} (about {total:.0f} s)", file=sys.stderr)
        try:
            rec = fly(args.autopilot, args.autopilot_state, progress=progress)
        except IdentifyError as exc:
            print(f"identify: {exc}", file=sys.stderr)
            return 1
        rec.save(out / "identify.npz")
    report: dict[str, Any] = {"autopilot": rec.autopilot, "gains": rec.gains, "recording": str(out / "identify.npz"),
                              "autopilot_figures": response_figures(rec)}
    base = model_params(rec)
    models = {"our model (defaults)": simulate(rec, base)}
    report["model_figures"] = response_figures(rec, models["our model (defaults)"])
    if not args.no_fit:
        print("fitting the model ...", file=sys.stderr, flush=True)
        f = fit(rec)
        report["fit"] = f
        fitted = simulate(rec, model_params(rec, **f["params"]))
        models["our model (fitted)"] = fitted
        report["fitted_figures"] = response_figures(rec, fitted)
    plot(rec, models, out / "identify.png")
    report["plot"] = str(out / "identify.png")
    (out / "identify.json").write_text(json.dumps(report, indent=2, default=float))
    if getattr(args, "json", False):
        print(json.dumps(report, default=float))
    else:
        print(json.dumps(report, indent=2, default=float))
    return 0
