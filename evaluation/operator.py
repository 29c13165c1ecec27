"""The scripted operator of ``sewerdrone evaluate``: a person at the ground station's page.

They know which manhole they came for (its position, as a work order gives it), look at the frame
the page shows (the newest tracking frame, undistorted with the camera info the drone publishes and
the detections' ``K_undistorted``, as the page draws it) and click the manhole's centre there: the
true centre projected through the *true* camera at the *true* pose of that frame's capture, then
through the page's undistortion (the drone's calibration, which may be wrong), plus the hand's error
(σ ≈ 4 px; one click in ten lands 10–20 px off). Each click comes 1–3 s after they started looking
(reaction time). The request is the page's: a pixel :class:`~sewerdrone.messages.TargetRequest` with
the frame's stamp, to the mission's ``Keys.TARGET`` queryable. Rejected → they look again and click a
later frame, up to ``max_clicks`` times; then they give up (and land the drone). Accepted, and the
mission later waits for a target again (it found no opening under the goal and asks to choose again) →
they look again too, the clicks counting on towards ``max_clicks``.

Nothing here reads the tracks: the onboard alone decides which manhole the pixel hits.
"""

from __future__ import annotations

import logging
import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["OperatorParams", "PersonOperator", "click_pixel"]


@dataclass(frozen=True)
class OperatorParams:
    """The person: click error σ (px), the share of slips and their size (px), reaction time (s),
    clicks before giving up, and how long they wait in SEARCH for the drone to mark a manhole before
    they click the one they came for themselves (the page takes clicks in SEARCH too)."""

    click_sigma_px: float = 4.0
    slip_prob: float = 0.1
    slip_range_px: tuple[float, float] = (10.0, 20.0)
    reaction_range_s: tuple[float, float] = (1.0, 3.0)
    max_clicks: int = 5
    search_patience_s: float = 8.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.click_sigma_px) and self.click_sigma_px >= 0):
            raise ValueError(f"click_sigma_px must be ≥ 0, got {self.click_sigma_px!r}")
        if not 0 <= self.slip_prob <= 1:
            raise ValueError(f"slip_prob must be within [0, 1], got {self.slip_prob!r}")
        if not 0 <= self.slip_range_px[0] <= self.slip_range_px[1]:
            raise ValueError(f"slip_range_px must be (min, max) with 0 ≤ min ≤ max, got {self.slip_range_px!r}")
        if not 0 <= self.reaction_range_s[0] <= self.reaction_range_s[1]:
            raise ValueError(f"reaction_range_s must be (min, max) with 0 ≤ min ≤ max, got {self.reaction_range_s!r}")
        if not (math.isfinite(self.search_patience_s) and self.search_patience_s >= 0):
            raise ValueError(f"search_patience_s must be ≥ 0, got {self.search_patience_s!r}")
        if isinstance(self.max_clicks, bool) or not isinstance(self.max_clicks, int) or self.max_clicks < 1:
            raise ValueError(f"max_clicks must be a positive integer, got {self.max_clicks!r}")


def click_pixel(
    target_map_m: np.ndarray, T_map_base_true: np.ndarray, true_info: Any, shown_info: Any, K_shown: np.ndarray,
) -> tuple[float, float] | None:
    """Where ``target_map_m`` (3,) appears in the page's undistorted frame, or None when it is not in
    view: through the true camera (``true_info``: mount, K, D) at the true body pose, then undistorted
    as the page does with ``shown_info`` (the published camera info) into ``K_shown``."""
    from sewerdrone.geometry import invert_transform, project_points, transform_points, undistort_pixels

    T_map_opt = np.asarray(T_map_base_true, dtype=float) @ true_info.T_base_optical_matrix()
    p_opt = transform_points(invert_transform(T_map_opt), np.asarray(target_map_m, dtype=float).reshape(1, 3))
    uv_raw, front = project_points(p_opt, true_info.K_matrix(), true_info.D_array())
    if not bool(front[0]):
        return None
    u, v = (float(x) for x in uv_raw[0])
    if not (0 <= u < true_info.width and 0 <= v < true_info.height):
        return None
    D = shown_info.D_array()
    if D is None:
        Ks, Kn = shown_info.K_matrix(), np.asarray(K_shown, dtype=float).reshape(3, 3)
        x, y = (u - Ks[0, 2]) / Ks[0, 0], (v - Ks[1, 2]) / Ks[1, 1]
        uv = (x * Kn[0, 0] + Kn[0, 2], y * Kn[1, 1] + Kn[1, 2])
    else:
        uv = tuple(float(c) for c in undistort_pixels(np.array([[u, v]]), shown_info.K_matrix(), D, np.asarray(K_shown).reshape(3, 3))[0])
    Kn = np.asarray(K_shown, dtype=float).reshape(3, 3)
    w, h = 2 * Kn[0, 2] + 1, 2 * Kn[1, 2] + 1
    if not (math.isfinite(uv[0]) and math.isfinite(uv[1]) and 0 <= uv[0] < w and 0 <= uv[1] < h):
        return None
    return (float(uv[0]), float(uv[1]))


class PersonOperator:
    """The person at the page for one mission (see the module docstring).

    Parameters
    ----------
    gs_link : Link
        The ground station's peer on the bus (subscriptions and requests as the page's server).
    drone_id : str
    work_order_xy_m : (float, float)
        The manhole they came for (``map``).
    true_tracking_info : CameraInfo
        The camera as it really is (the renderer's).
    pose_at : callable
        ``pose_at(stamp_ns) -> T_map_base (4, 4)`` of the true body at a frame's capture, or None.
    rng : numpy.random.Generator
    params : OperatorParams
    """

    def __init__(self, gs_link: Any, drone_id: str, work_order_xy_m: tuple[float, float], true_tracking_info: Any,
                 pose_at: Any, rng: np.random.Generator, params: OperatorParams = OperatorParams()) -> None:
        from sewerdrone.messages import Keys, key

        self.link = gs_link
        self.drone_id = drone_id
        self.target = np.array([float(work_order_xy_m[0]), float(work_order_xy_m[1]), 0.0])
        self.true_info = true_tracking_info
        self.pose_at = pose_at
        self.rng = rng
        self.params = params
        self.shown_info: Any = None
        self.K_shown: np.ndarray | None = None
        self.frame_stamp_ns = 0
        self.clicks: list[dict] = []
        self.accepted: Any = None
        self.gave_up = False
        self.asked_again = 0  # times the mission came back for a target after accepting one
        self._left_wait = False  # the mission has left the waiting state since the last accepted click
        self._click_at: float | None = None
        self._handles = [
            gs_link.subscribe(key(drone_id, Keys.TRACKING_INFO), self._on_info),
            gs_link.subscribe(key(drone_id, Keys.DETECTIONS), self._on_detections),
            gs_link.subscribe(key(drone_id, Keys.TRACKING_IMAGE), self._on_image),
        ]

    # what the page has
    def _on_info(self, _k: str, msg: Any) -> None:
        self.shown_info = msg

    def _on_detections(self, _k: str, msg: Any) -> None:
        K = getattr(msg, "K_undistorted", ())
        if len(K) == 9:
            self.K_shown = np.asarray(K, dtype=float).reshape(3, 3)

    def _on_image(self, _k: str, msg: Any) -> None:
        self.frame_stamp_ns = int(msg.header.stamp_ns)

    def close(self) -> None:
        for h in self._handles:
            try:
                h.close() if hasattr(h, "close") else h.undeclare()
            except Exception:
                pass

    @property
    def done(self) -> bool:
        return self.accepted is not None or self.gave_up

    def step(self, now_s: float, awaiting_target: bool) -> None:
        """Called every tick with the simulated time (s) and whether the page shows the mission
        waiting for a target."""
        if self.accepted is not None and not self.gave_up:
            if not awaiting_target:
                self._left_wait = True
            elif self._left_wait:  # the mission asks again (no opening under the goal): they look again
                self.accepted, self._left_wait = None, False
                self.asked_again += 1
                if len(self.clicks) >= self.params.max_clicks:
                    self.gave_up = True
                    log.info("operator gave up: asked for a target again after %d clicks", len(self.clicks))
                    return
                log.info("the mission asks for a target again: the operator looks again")
        if self.done or not awaiting_target:
            self._click_at = None if not awaiting_target else self._click_at
            return
        P = self.params
        if self._click_at is None:  # starts looking at the page
            self._click_at = now_s + float(self.rng.uniform(*P.reaction_range_s))
            return
        if now_s < self._click_at:
            return
        if self.shown_info is None or self.K_shown is None or not self.frame_stamp_ns:
            self._click_at = now_s + float(self.rng.uniform(*P.reaction_range_s))
            return
        stamp = self.frame_stamp_ns
        T = self.pose_at(stamp)
        uv = None if T is None else click_pixel(self.target, T, self.true_info, self.shown_info, self.K_shown)
        if uv is None:  # not in the frame: they keep looking (no click)
            self._click_at = now_s + float(self.rng.uniform(*P.reaction_range_s))
            return
        err = self.rng.normal(0.0, P.click_sigma_px, 2)
        slip = bool(self.rng.random() < P.slip_prob)
        if slip:
            ang = self.rng.uniform(-math.pi, math.pi)
            r = self.rng.uniform(*P.slip_range_px)
            err = np.array([r * math.cos(ang), r * math.sin(ang)])
        u, v = float(uv[0] + err[0]), float(uv[1] + err[1])
        reply = self._send(u, v, stamp, now_s)
        self.clicks.append({"t_s": now_s, "pixel_uv": (u, v), "aim_uv": uv, "slip": slip, "image_stamp_ns": stamp,
                            "accepted": bool(getattr(reply, "accepted", False)), "reason": getattr(reply, "reason", "no reply")})
        if getattr(reply, "accepted", False):
            self.accepted, self._left_wait = reply, False
            return
        if len(self.clicks) >= P.max_clicks:
            self.gave_up = True
            log.info("operator gave up after %d clicks: %s", len(self.clicks), self.clicks[-1]["reason"])
            return
        self._click_at = now_s + float(self.rng.uniform(*P.reaction_range_s))

    def _send(self, u: float, v: float, stamp: int, now_s: float) -> Any:
        from sewerdrone.messages import Keys, TargetRequest, key

        req = TargetRequest(request_id=f"op-{len(self.clicks) + 1}-{int(now_s * 10)}", operator="evaluate",
                            pixel_uv=(u, v), image_stamp_ns=stamp)
        try:
            return self.link.request(key(self.drone_id, Keys.TARGET), req, timeout_s=2.0)
        except Exception as exc:
            log.warning("target request failed: %s", exc)
            return None


class PoseHistory:
    """The true body pose by capture stamp (ns), the last ``keep`` physics steps. A pose is added as a
    transform ``T`` (4, 4) or as ``(position_m, orientation_wxyz)``, which becomes ``T_map_base`` of
    them only when :meth:`at` asks for it (most are never asked for: the operator looks at a few frames)."""

    def __init__(self, keep: int = 400) -> None:
        self._d: OrderedDict[int, Any] = OrderedDict()
        self.keep = keep

    def add(self, stamp_ns: int, T: Any) -> None:
        self._d[int(stamp_ns)] = T
        while len(self._d) > self.keep:
            self._d.popitem(last=False)

    def at(self, stamp_ns: int) -> np.ndarray | None:
        if stamp_ns not in self._d:
            if not self._d:
                return None
            best = min(self._d, key=lambda s: abs(s - stamp_ns))
            if abs(best - stamp_ns) >= 20_000_000:
                return None
            stamp_ns = best
        T = self._d[stamp_ns]
        if isinstance(T, tuple):
            from sewerdrone.geometry import T_map_base

            T = self._d[stamp_ns] = T_map_base(*T)
        return T
