"""Camera frames as the browser sees them: the tracking image undistorted, the ToF depth colourised,
both JPEG-encoded behind a frame header (:func:`groundstation.wire.frame_message`).

:class:`FrameEncoder` is called from the ground station's processing thread only (it keeps the
undistortion maps of the cameras it has seen, unguarded).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from sewerdrone import messages as m
from groundstation.wire import frame_message

log = logging.getLogger(__name__)

_MAPS_KEPT = 8


@dataclass(frozen=True)
class EncodedFrame:
    """One frame ready for browsers.

    Attributes
    ----------
    jpeg : bytes
        The encoded image (``GET .../frame.jpg``).
    message : bytes
        The binary websocket message (header + ``jpeg``).
    stamp_ns : int
        The frame's capture stamp, ns.
    size : tuple of int
        (width, height) of the encoded image, px.
    undistorted : bool
        True when the image is free of lens distortion (undistorted here, or a pinhole camera).
    depth_m : (H, W) float32 ndarray or None
        The decoded depth, m (ToF frames only; for the 3D scene).
    """

    jpeg: bytes
    message: bytes
    stamp_ns: int
    size: tuple[int, int]
    undistorted: bool = False
    depth_m: np.ndarray | None = None


def colorise_depth(depth_m: np.ndarray, lo_m: float = 0.5, hi_m: float = 4.0) -> np.ndarray:
    """(H, W) depth in metres (NaN invalid) → (H, W, 3) BGR uint8, near = warm, invalid = black."""
    import cv2

    d = np.nan_to_num(depth_m, nan=0.0)
    valid = d > 0
    scaled = np.clip((d - lo_m) / max(hi_m - lo_m, 1e-6), 0.0, 1.0)
    u8 = (255 - scaled * 255).astype(np.uint8)
    bgr = cv2.applyColorMap(u8, cv2.COLORMAP_TURBO)
    bgr[~valid] = 0
    return bgr


class FrameEncoder:
    """Undistorts and JPEG-encodes the frames of every drone served (one thread calls it)."""

    def __init__(self) -> None:
        self._maps: dict[Any, tuple[np.ndarray, np.ndarray]] = {}

    def _rectify_maps(self, info: m.CameraInfo, K_new: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from sewerdrone.geometry import fisheye_rectify_maps

        k = (info.K, info.D, info.width, info.height, tuple(np.round(K_new.ravel(), 6)))
        maps = self._maps.get(k)
        if maps is None:
            if len(self._maps) > _MAPS_KEPT:
                self._maps.clear()
            maps = fisheye_rectify_maps(info.K_matrix(), info.D_array(), (info.width, info.height), K_new)
            self._maps[k] = maps
        return maps

    def tracking(self, drone_id: str, msg: m.Image, info: m.CameraInfo | None, det: m.Detections | None,
                 jpeg_quality: int) -> EncodedFrame | None:
        """The tracking frame undistorted to the detector's camera matrix (``det.K_undistorted``, else the
        camera's own) when ``info`` describes a distorted lens of this size; None (logged) when the
        frame does not decode or encode."""
        import cv2

        try:
            img = m.image_to_array(msg)
        except m.DecodeError as exc:
            log.warning("tracking frame of %s dropped: %s", drone_id, exc)
            return None
        undistorted = False
        if info is not None and info.D_array() is not None and (info.width, info.height) == (msg.width, msg.height):
            K_new = np.asarray(det.K_undistorted, dtype=float).reshape(3, 3) if det is not None and len(det.K_undistorted) == 9 else info.K_matrix()
            map1, map2 = self._rectify_maps(info, K_new)
            img = cv2.remap(img, map1, map2, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            undistorted = True
        elif info is not None and info.D_array() is None:
            undistorted = True  # a pinhole camera: the image is already undistorted
        ok, buf = cv2.imencode(".jpg", img, [int(cv2.IMWRITE_JPEG_QUALITY), int(jpeg_quality)])
        if not ok:
            log.warning("JPEG encoding of a tracking frame of %s failed", drone_id)
            return None
        jpeg = buf.tobytes()
        stamp = int(msg.header.stamp_ns)
        size = (int(img.shape[1]), int(img.shape[0]))
        header = {"type": "frame", "camera": "tracking", "drone": drone_id, "stamp": str(stamp),
                  "stamp_ms": stamp / 1e6, "seq": msg.header.seq, "w": size[0], "h": size[1],
                  "undistorted": undistorted}
        return EncodedFrame(jpeg, frame_message(header, jpeg), stamp, size, undistorted)

    def tof(self, drone_id: str, msg: m.Image, info: m.CameraInfo | None, jpeg_quality: int) -> EncodedFrame | None:
        """The ToF depth colourised over the camera's range (``info``, else 0.5–4 m); None when the
        frame does not decode (logged), is not float32 depth, or does not encode."""
        import cv2

        try:
            depth = m.image_to_array(msg)
        except m.DecodeError as exc:
            log.warning("ToF frame of %s dropped: %s", drone_id, exc)
            return None
        if depth.dtype != np.float32:
            return None
        lo, hi = (info.depth_min_m or 0.5, info.depth_max_m or 4.0) if info is not None else (0.5, 4.0)
        bgr = colorise_depth(depth, lo, hi)
        ok, buf = cv2.imencode(".jpg", bgr, [int(cv2.IMWRITE_JPEG_QUALITY), int(jpeg_quality)])
        if not ok:
            return None
        jpeg = buf.tobytes()
        stamp = int(msg.header.stamp_ns)
        header = {"type": "frame", "camera": "tof", "drone": drone_id, "stamp": str(stamp), "stamp_ms": stamp / 1e6,
                  "w": msg.width, "h": msg.height, "depth_min_m": lo, "depth_max_m": hi}
        return EncodedFrame(jpeg, frame_message(header, jpeg), stamp, (int(msg.width), int(msg.height)),
                            depth_m=depth)
