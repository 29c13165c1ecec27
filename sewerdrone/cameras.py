"""The drone's cameras: one description each (intrinsics, distortion, mount), read by everything.

Tracking camera (OV7251): 640×480 mono8, equidistant fisheye (OpenCV ``cv2.fisheye``, k1..k4) from
``sewerdrone/calibration/tracking_fisheye.yaml`` (written as ``cv2.FileStorage`` writes a calibration
result), mounted at the front of the body and tilted 45° down, 30 Hz.

ToF camera (PMD): 224×172 pinhole (f = 110 px, about 91° × 76°) under the body's centre, looking
straight down, depth valid 0.5–4 m, 15 Hz (at most 45 Hz).

Top ToF camera: the same PMD model on top of the body's centre, looking straight up (thesis ch. 2: "the
bottom and top ToF cameras" keep the drone clear of walls and ladder in descent and ascent); it guides
the climb to the opening.

The simulator renders with these and publishes them as the cameras' ``CameraInfo``; the descent and
detection tests, the benchmarks and the evaluation use the same functions, so the camera that is
tested is the camera that flies. Mounts are ``T_base_optical`` (``base_link`` FLU → OpenCV optical).
"""

from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path

import numpy as np

from sewerdrone.errors import SettingsError
from sewerdrone.geometry import camera_mount_transform, intrinsics_matrix
from sewerdrone.messages import CameraInfo, DistortionModel, Header

__all__ = [
    "TOF_FOCAL_PX",
    "TOF_MOUNT_XYZ_M",
    "TOF_SIZE_WH",
    "TOP_TOF_MOUNT_XYZ_M",
    "TRACKING_CALIBRATION",
    "load_fisheye_calibration",
    "tof_camera_info",
    "top_tof_camera_info",
    "tracking_camera_info",
]

TRACKING_CALIBRATION = Path(__file__).resolve().parent / "calibration" / "tracking_fisheye.yaml"

#: ToF mount in base_link (FLU): under the body's centre, pointing straight down.
TOF_MOUNT_XYZ_M = (0.0, 0.0, -0.06)
#: top ToF mount in base_link (FLU): on top of the body's centre, pointing straight up.
TOP_TOF_MOUNT_XYZ_M = (0.0, 0.0, 0.06)
TOF_SIZE_WH = (224, 172)
TOF_FOCAL_PX = 110.0  # ≈ 91° × 76° field of view
TOF_DEPTH_RANGE_M = (0.5, 4.0)


def load_fisheye_calibration(path: str | Path = TRACKING_CALIBRATION) -> dict:
    """Read an OpenCV fisheye calibration (cv2.FileStorage YAML).

    Returns a dict with ``K`` (3, 3), ``D`` (4,), ``width``, ``height``, ``mount_xyz_m`` (3,) and
    ``mount_pitch_down_rad``; a missing file or field raises SettingsError naming it.
    """
    cal = _load_fisheye_calibration(str(Path(path).resolve()))
    return {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in cal.items()}


@lru_cache(maxsize=4)
def _load_fisheye_calibration(path: str) -> dict:
    import cv2

    p = Path(path)
    if not p.is_file():
        raise SettingsError(str(p), "calibration file not found")
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    try:
        if not fs.isOpened():
            raise SettingsError(str(p), "cannot be read as an OpenCV YAML file")

        def mat(name: str, shape: tuple[int, ...]) -> np.ndarray:
            node = fs.getNode(name)
            m = None if node.empty() else node.mat()
            if m is None or m.size != int(np.prod(shape)):
                raise SettingsError(f"{p}:{name}", f"missing or not a matrix of {int(np.prod(shape))} values")
            return np.asarray(m, dtype=float).reshape(shape)

        K = mat("camera_matrix", (3, 3))
        D = mat("distortion_coefficients", (4,))
        model = fs.getNode("distortion_model").string() or "equidistant"
        if model not in ("equidistant", "fisheye"):
            raise SettingsError(f"{p}:distortion_model", f"must be 'equidistant' (OpenCV fisheye), got {model!r}")
        width, height = int(fs.getNode("image_width").real()), int(fs.getNode("image_height").real())
        if width <= 0 or height <= 0:
            raise SettingsError(f"{p}:image_width", "image_width and image_height must be positive")
        node = fs.getNode("mount_xyz_m")
        mount = np.array([node.at(i).real() for i in range(node.size())]) if not node.empty() else np.array([0.09, 0.0, 0.02])
        if mount.shape != (3,):
            raise SettingsError(f"{p}:mount_xyz_m", "must be 3 numbers")
        pitch_node = fs.getNode("mount_pitch_down_deg")
        pitch = math.radians(pitch_node.real()) if not pitch_node.empty() else math.pi / 4
    finally:
        fs.release()
    intrinsics_matrix(K[0, 0], K[1, 1], K[0, 2], K[1, 2])  # validates
    return {"K": K, "D": D, "width": width, "height": height, "mount_xyz_m": mount, "mount_pitch_down_rad": pitch}


def tracking_camera_info(*, stamp_ns: int = 0, calibration: str | Path = TRACKING_CALIBRATION) -> CameraInfo:
    """The tracking camera: 640×480 equidistant fisheye, front, 45° down, 30 Hz."""
    cal = load_fisheye_calibration(calibration)
    T = camera_mount_transform(tuple(cal["mount_xyz_m"]), cal["mount_pitch_down_rad"])
    return CameraInfo(
        header=Header(stamp_ns=int(stamp_ns), frame_id="tracking_optical"),
        camera="tracking",
        width=cal["width"],
        height=cal["height"],
        K=tuple(float(v) for v in cal["K"].ravel()),
        D=tuple(float(v) for v in cal["D"]),
        distortion_model=DistortionModel.EQUIDISTANT,
        T_base_optical=tuple(float(v) for v in T.ravel()),
        rate_hz=30.0,
    )


def tof_camera_info(*, stamp_ns: int = 0, rate_hz: float = 15.0) -> CameraInfo:
    """The ToF camera: 224×172 pinhole pointing straight down, valid 0.5–4 m, 15 Hz (≤ 45 Hz)."""
    return _pmd_camera_info("tof", TOF_MOUNT_XYZ_M, math.pi / 2, stamp_ns=stamp_ns, rate_hz=rate_hz)


def top_tof_camera_info(*, stamp_ns: int = 0, rate_hz: float = 15.0) -> CameraInfo:
    """The top ToF camera: the same 224×172 pinhole model on top of the body, pointing straight up
    (optical z = map up for a level drone), valid 0.5–4 m, 15 Hz (≤ 45 Hz); ``camera="tof_top"``."""
    return _pmd_camera_info("tof_top", TOP_TOF_MOUNT_XYZ_M, -math.pi / 2, stamp_ns=stamp_ns, rate_hz=rate_hz)


def _pmd_camera_info(camera: str, mount_xyz_m: tuple[float, float, float], pitch_down_rad: float, *, stamp_ns: int,
                     rate_hz: float) -> CameraInfo:
    if isinstance(rate_hz, bool) or not (isinstance(rate_hz, (int, float)) and 0 < rate_hz <= 45):
        raise ValueError(f"rate_hz must be within (0, 45], got {rate_hz!r}")
    w, h = TOF_SIZE_WH
    K = intrinsics_matrix(TOF_FOCAL_PX, TOF_FOCAL_PX, (w - 1) / 2, (h - 1) / 2)
    T = camera_mount_transform(mount_xyz_m, pitch_down_rad)
    return CameraInfo(
        header=Header(stamp_ns=int(stamp_ns), frame_id=f"{camera}_optical"),
        camera=camera,
        width=w,
        height=h,
        K=tuple(float(v) for v in K.ravel()),
        D=(),
        distortion_model=DistortionModel.NONE,
        T_base_optical=tuple(float(v) for v in T.ravel()),
        rate_hz=float(rate_hz),
        depth_min_m=TOF_DEPTH_RANGE_M[0],
        depth_max_m=TOF_DEPTH_RANGE_M[1],
    )
