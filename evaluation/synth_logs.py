"""A synthetic mission as the link would carry it, for tests, the replay benchmark and report demos.

Not a simulator: the vehicle follows a fixed script (take off to 2 m, search, target selected,
approach the manhole, align, descend the shaft, hold at the bottom) with a little seeded wobble, and
every stream is produced at its rate with the right message type, so logs made from it exercise the
recorder, replay, events and report like a real mission.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from sewerdrone import messages as m
from sewerdrone.messages import Keys, MissionStateName as S

#: (state, start fraction of the mission) in order.
SCRIPT = (
    (S.IDLE, 0.0),
    (S.TAKEOFF, 0.02),
    (S.SEARCH, 0.08),
    (S.AWAIT_TARGET, 0.2),
    (S.APPROACH, 0.25),
    (S.ALIGN, 0.42),
    (S.DESCEND, 0.48),
    (S.AT_BOTTOM, 0.9),
)


@dataclass(frozen=True)
class SynthParams:
    """What to synthesise.

    ``image_hw``/``depth_hw`` are the frame sizes; ``jpeg_bytes`` > 0 sends tracking frames as real
    640×480 JPEGs of about that size (a noisy texture at the quality that comes closest), else as
    mono8 frames drawn with the manhole's ellipse. ``collision_at`` and
    ``hold_at`` (fractions of the mission) add a collision (SimTruth) and an operator HOLD.
    """

    duration_s: float = 20.0
    drone_id: str = "sim1"
    start_ns: int = 0
    tracking_hz: float = 30.0
    tof_hz: float = 15.0
    state_hz: float = 50.0
    truth_hz: float = 10.0
    image_hw: tuple[int, int] = (48, 64)
    depth_hw: tuple[int, int] = (43, 56)
    jpeg_bytes: int = 0
    manhole_xy_m: tuple[float, float] = (3.0, 1.0)
    manhole_diameter_m: float = 0.7
    shaft_depth_m: float = 4.5
    collision_at: float | None = None
    hold_at: float | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.duration_s > 0:
            raise ValueError(f"duration_s must be positive, got {self.duration_s}")
        for name in ("tracking_hz", "tof_hz", "state_hz", "truth_hz"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")


def state_at(frac: float) -> m.MissionStateName:
    """The scripted mission state at a fraction of the mission."""
    cur = SCRIPT[0][0]
    for st, f0 in SCRIPT:
        if frac >= f0:
            cur = st
    return cur


def position_at(p: SynthParams, frac: float, rng_phase: float = 0.0) -> np.ndarray:
    """The scripted vehicle position in ``map`` (ENU, metres) at a fraction of the mission."""
    mx, my = p.manhole_xy_m
    wob = 0.03 * np.array([math.sin(40 * frac + rng_phase), math.cos(33 * frac + rng_phase), 0.0])
    if frac < 0.02:
        return np.zeros(3)
    if frac < 0.08:
        return np.array([0.0, 0.0, 2.0 * (frac - 0.02) / 0.06]) + wob * 0.2
    if frac < 0.25:
        return np.array([0.3 * math.sin(20 * frac), 0.0, 2.0]) + wob
    if frac < 0.42:
        s = (frac - 0.25) / 0.17
        return np.array([mx * s, my * s, 2.0]) + wob
    if frac < 0.48:
        return np.array([mx, my, 2.0]) + wob * 0.5
    if frac < 0.9:
        s = (frac - 0.48) / 0.42
        return np.array([mx, my, 2.0 - s * (2.0 + p.shaft_depth_m - 0.7)]) + wob * 0.6
    return np.array([mx, my, -(p.shaft_depth_m - 0.7)]) + wob * 0.3


def _tracking_info(p: SynthParams, stamp: int) -> m.CameraInfo:
    h, w = p.image_hw
    f = 0.45 * w
    from sewerdrone.geometry import camera_mount_transform

    T = camera_mount_transform((0.1, 0.0, 0.0), math.radians(45.0))
    return m.CameraInfo(
        m.Header(stamp, "tracking_optical"),
        "tracking",
        w,
        h,
        (f, 0.0, w / 2, 0.0, f, h / 2, 0.0, 0.0, 1.0),
        (0.0, 0.0, 0.0, 0.0),
        m.DistortionModel.EQUIDISTANT,
        tuple(float(x) for x in np.asarray(T).ravel()),
        rate_hz=p.tracking_hz,
    )


def _tof_info(p: SynthParams, stamp: int) -> m.CameraInfo:
    h, w = p.depth_hw
    f = 0.9 * w
    T = np.array([[0, -1, 0, 0], [-1, 0, 0, 0], [0, 0, -1, -0.05], [0, 0, 0, 1]], dtype=float)
    return m.CameraInfo(
        m.Header(stamp, "tof_optical"),
        "tof",
        w,
        h,
        (f, 0.0, w / 2, 0.0, f, h / 2, 0.0, 0.0, 1.0),
        (),
        m.DistortionModel.NONE,
        tuple(float(x) for x in T.ravel()),
        rate_hz=p.tof_hz,
        depth_min_m=0.5,
        depth_max_m=4.0,
    )


def _jpeg_near(rng: np.random.Generator, n_bytes: int, hw: tuple[int, int] = (480, 640)) -> bytes:
    """A decodable JPEG of a noisy grey texture, at the quality whose size comes closest to
    ``n_bytes``."""
    import cv2

    h, w = hw
    yy, xx = np.mgrid[0:h, 0:w]
    base = 100 + 40 * np.sin(xx / 23.0) * np.cos(yy / 17.0)
    img = np.clip(base + rng.normal(0, 12, (h, w)), 0, 255).astype(np.uint8)
    best = b""
    lo, hi = 5, 100
    while lo <= hi:
        q = (lo + hi) // 2
        ok, buf = cv2.imencode(".jpg", img, [int(cv2.IMWRITE_JPEG_QUALITY), q])
        data = buf.tobytes()
        if not best or abs(len(data) - n_bytes) < abs(len(best) - n_bytes):
            best = data
        if len(data) < n_bytes:
            lo = q + 1
        else:
            hi = q - 1
    return best


def synthetic_mission(p: SynthParams = SynthParams()) -> Iterator[tuple[str, m.Message, int]]:
    """Yield ``(key, message, t_ns)`` of a scripted mission in time order.

    ``t_ns`` is the message's stamp (capture time) and also when it "arrives".
    """
    rng = np.random.default_rng(p.seed)
    t0 = p.start_ns or (time.time_ns() // 1_000_000_000) * 1_000_000_000
    d = p.drone_id
    dur_ns = int(p.duration_s * 1e9)
    streams = {
        "tracking": int(1e9 / p.tracking_hz),
        "tof": int(1e9 / p.tof_hz),
        "state": int(1e9 / p.state_hz),
        "truth": int(1e9 / p.truth_hz),
        "mission": 500_000_000,
        "info": 1_000_000_000,
        "health": 1_000_000_000,
    }
    nxt = {k: t0 for k in streams}
    seq = {k: 0 for k in streams}
    last_state = None
    held = False
    collided = False
    target_sent = False
    descent_ack = False
    jpeg_pool = []
    if p.jpeg_bytes > 0:
        jpeg_pool = [_jpeg_near(rng, p.jpeg_bytes) for _ in range(4)]
    h, w = p.image_hw
    dh, dw = p.depth_hw
    yy, xx = np.mgrid[0:dh, 0:dw]
    phase = float(rng.uniform(0, 6.28))
    r_px = np.hypot(xx - dw / 2, yy - dh / 2)
    depth_pool = [  # a few noisy depth frames, reused: synthesising noise per frame dominates long logs
        np.where(r_px < dw * 0.3, 3.9, 2.0 + 0.3 * np.sin(xx / 9.0) + 0.002 * rng.standard_normal((dh, dw))).astype(np.float32)
        for _ in range(8)
    ]
    ty, tx = np.mgrid[0:h, 0:w]
    manhole_mask = (tx - w * 0.5) ** 2 / (0.2 * w) ** 2 + (ty - h * 0.6) ** 2 / (0.12 * w) ** 2 <= 1
    while True:
        name = min(nxt, key=nxt.get)
        t = nxt[name]
        if t >= t0 + dur_ns:
            return
        nxt[name] = t + streams[name]
        seq[name] += 1
        frac = (t - t0) / dur_ns
        state = state_at(frac)
        if p.hold_at is not None and p.hold_at <= frac < p.hold_at + 0.03:
            state = S.HOLD
        pos = position_at(p, frac, phase)
        hdr = m.Header(t, "map", seq[name])
        if name == "state":
            yield m.key(d, Keys.VEHICLE_STATE), m.VehicleState(
                hdr, tuple(pos), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), state != S.IDLE, "OFFBOARD",
                state == S.IDLE, True, 0.05, 95.0 - 30.0 * frac, 15.8,
            ), t
        elif name == "tracking":
            if jpeg_pool:
                img = m.Image(m.Header(t, "tracking_optical", seq[name]), "tracking", 640, 480, m.ImageEncoding.JPEG, jpeg_pool[seq[name] % len(jpeg_pool)])
            else:
                frame = np.full((h, w), 90, np.uint8)
                frame += rng.integers(0, 20, size=(h, w), dtype=np.uint8)
                frame[manhole_mask] = 30
                col = (seq[name] * 3) % max(w - 4, 1)  # a bright stripe sweeping across: frames differ visibly
                frame[:, col : col + 4] = 220
                img = m.Image(m.Header(t, "tracking_optical", seq[name]), "tracking", w, h, m.ImageEncoding.MONO8, frame.tobytes())
            yield m.key(d, Keys.TRACKING_IMAGE), img, t
            if state in (S.SEARCH, S.AWAIT_TARGET, S.APPROACH, S.ALIGN):
                ell = m.Ellipse(w * 0.5 + rng.normal(0, 0.5), h * 0.6 + rng.normal(0, 0.5), 0.2 * w, 0.12 * w, 0.0, 0.9)
                mh = m.Manhole(
                    1, ell, (p.manhole_xy_m[0] + rng.normal(0, 0.01), p.manhole_xy_m[1] + rng.normal(0, 0.01), 0.0),
                    (ell.cx_px, ell.cy_px + 1.0), p.manhole_diameter_m, 0.9, seq[name] > 10, seq[name],
                )
                sel = 1 if state in (S.APPROACH, S.ALIGN) else 0
                yield m.key(d, Keys.DETECTIONS), m.Detections(
                    m.Header(t, "tracking_optical", seq[name]), "contour", (ell,), (mh,), (), 4.0 + rng.uniform(0, 2), sel
                ), t + 5_000_000
        elif name == "tof":
            depth = depth_pool[seq[name] % len(depth_pool)]
            yield m.key(d, Keys.TOF_DEPTH), m.image_from_array(depth, stamp_ns=t, camera="tof", frame_id="tof_optical", seq=seq[name]), t
            if state == S.DESCEND:
                mx, my = p.manhole_xy_m
                wps = tuple((mx, my, float(pos[2] - k * 0.5)) for k in range(1, 5))
                iv = m.IntervalCenter(0.5, 1.0, (dw / 2, dh / 2), 10.0, 0.2, True, "", (mx, my, float(pos[2] - 0.75)))
                yield m.key(d, Keys.DESCENT_PLAN), m.DescentPlan(
                    hdr, True, "", wps, (iv,), tuple(pos), 0.05, 3.0, 3.0 + rng.uniform(0, 2)
                ), t + 8_000_000
                yield m.key(d, Keys.SHAFT_ESTIMATE), m.ShaftEstimate(
                    hdr, True, "", p.manhole_xy_m, (p.manhole_xy_m[0] - pos[0], p.manhole_xy_m[1] - pos[1]),
                    p.manhole_diameter_m / 2, 0.9,
                ), t + 9_000_000
        elif name == "truth":
            if p.collision_at is not None and frac >= p.collision_at and not collided:
                collided = True
            yield m.key(d, Keys.SIM_TRUTH), m.SimTruth(
                hdr, tuple(pos), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1 if collided else 0,
                "shaft wall" if collided else "", (t - t0) / 1e9,
            ), t
        elif name == "mission":
            prev = last_state or S.IDLE
            yield m.key(d, Keys.MISSION_STATE), m.MissionState(
                hdr, state, prev, "scripted", (p.manhole_xy_m[0], p.manhole_xy_m[1], 0.0) if frac >= 0.25 else None,
                1 if frac >= 0.25 else 0,
            ), t
            if state != last_state:
                yield m.key(d, Keys.LOG), m.LogEvent(hdr, m.LogLevel.INFO, "mission", "transition", f"{prev.value} → {state.value}"), t
            if state == S.APPROACH and not target_sent:
                target_sent = True
                yield m.key(d, Keys.TARGET), m.TargetReply("req-1", True, "", 1, (p.manhole_xy_m[0], p.manhole_xy_m[1], 0.0)), t
            if state == S.DESCEND and not descent_ack:
                descent_ack = True
                yield m.key(d, Keys.COMMAND), m.CommandAck("req-2", m.CommandName.START_DESCENT, True, "", S.DESCEND), t
            if state == S.HOLD and not held:
                held = True
                yield m.key(d, Keys.COMMAND), m.CommandAck("req-3", m.CommandName.HOLD, True, "", S.HOLD), t
            last_state = state
        elif name == "info":
            yield m.key(d, Keys.TRACKING_INFO), _tracking_info(p, t), t
            yield m.key(d, Keys.TOF_INFO), _tof_info(p, t), t
        elif name == "health":
            streams_stat = (
                m.StreamStat("tracking", p.tracking_hz, 12.0 + rng.uniform(0, 5)),
                m.StreamStat("tof", p.tof_hz, 20.0 + rng.uniform(0, 5)),
                m.StreamStat("vehicle", p.state_hz, 3.0 + rng.uniform(0, 2)),
            )
            yield m.key(d, f"{Keys.HEALTH}/detection"), m.Health(hdr, "detection", True, "ok", streams_stat), t
