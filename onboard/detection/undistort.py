"""Undistortion of the fisheye tracking frames into an ideal pinhole image (thesis §4.2.1)."""

from __future__ import annotations

import math

import numpy as np

from onboard.detection import manhole_native
from sewerdrone.geometry import fisheye_rectify_maps, intrinsics_matrix
from sewerdrone.messages import CameraInfo


class Undistorter:
    """Remaps raw frames of one camera into the pinhole image of :attr:`K_undistorted`.

    The maps are computed once, here, and reused for every frame.

    ``K_undistorted`` keeps the frame size and the principal point at the image centre, with the focal
    length ``focal_scale`` × the fisheye one: a pinhole image cannot hold the fisheye's whole field of
    view, and 0.7 keeps about ±58° horizontally and ±50° vertically, so the ground right below the
    45°-tilted camera (45° below its axis) and manholes 1–6 m ahead and ±3 m aside stay in frame.

    Parameters
    ----------
    camera_info : CameraInfo
        Intrinsics of the raw camera (equidistant fisheye or pinhole).
    focal_scale : float
        Focal length of the undistorted image relative to the raw one, in (0, 2].
    size_wh : (int, int), optional
        Size of the undistorted image (default: the raw size). With ``focal_scale`` 1 and a size of
        the raw size / 0.7, the same field of view keeps the fisheye's full resolution at the centre
        (manholes 5–6 m away stay above the detector's size limit) at twice the pixels to process.
    """

    def __init__(self, camera_info: CameraInfo, *, focal_scale: float = 0.7, size_wh: tuple[int, int] | None = None) -> None:
        import cv2  # fail here, not on the first frame

        if not isinstance(camera_info, CameraInfo):
            raise ValueError(f"camera_info must be a CameraInfo, got {type(camera_info).__name__}")
        if not (math.isfinite(focal_scale) and 0 < focal_scale <= 2):
            raise ValueError(f"focal_scale must be in (0, 2], got {focal_scale}")
        self.camera_info = camera_info
        self.raw_width, self.raw_height = int(camera_info.width), int(camera_info.height)
        if size_wh is None:
            size_wh = (self.raw_width, self.raw_height)
        if len(size_wh) != 2 or min(size_wh) < 8 or max(size_wh) > 8192:
            raise ValueError(f"size_wh must be (width, height) within 8–8192 px, got {size_wh}")
        self.width, self.height = int(size_wh[0]), int(size_wh[1])
        K = camera_info.K_matrix()
        self.K = K
        self.D = camera_info.D_array()
        self.K_undistorted = intrinsics_matrix(
            K[0, 0] * focal_scale, K[1, 1] * focal_scale, (self.width - 1) / 2.0, (self.height - 1) / 2.0
        )
        self._identity = self.D is None and (self.width, self.height) == (self.raw_width, self.raw_height) and np.allclose(K, self.K_undistorted)
        self.map_x, self.map_y = fisheye_rectify_maps(
            K, self.D if self.D is not None else np.zeros(4), (self.width, self.height), self.K_undistorted
        )
        # Fixed-point maps, with 1/32-pixel precision: what the detector was tuned on (OpenCV 5's remap of the
        # float maps is as fast, but its pixels differ by up to 4 grey levels, and F and the centre error with
        # them); remapped by the C kernel (manhole_native.remap) when it is built, else by OpenCV.
        self._m1, self._m2 = cv2.convertMaps(self.map_x, self.map_y, cv2.CV_16SC2)
        self._plan = manhole_native.remap_plan(self._m1, self._m2, (self.raw_height, self.raw_width)) if manhole_native.uses_native() else None

    def matches(self, camera_info: CameraInfo) -> bool:
        """True when ``camera_info`` has the intrinsics these maps were built for."""
        return (
            camera_info.width == self.raw_width
            and camera_info.height == self.raw_height
            and tuple(camera_info.K) == tuple(self.camera_info.K)
            and tuple(camera_info.D) == tuple(self.camera_info.D)
            and camera_info.distortion_model == self.camera_info.distortion_model
        )

    def apply(self, gray: np.ndarray) -> np.ndarray:
        """The undistorted image (H, W) uint8 of a raw frame (H, W) uint8 of this camera."""
        import cv2

        if not isinstance(gray, np.ndarray) or gray.ndim != 2:
            raise ValueError(f"gray must be a 2-D (H, W) array, got {getattr(gray, 'shape', type(gray).__name__)}")
        if gray.shape != (self.raw_height, self.raw_width):
            raise ValueError(f"gray must have shape {(self.raw_height, self.raw_width)} for this camera, got {gray.shape}")
        if gray.dtype != np.uint8:
            raise ValueError(f"gray must have dtype uint8, got {gray.dtype}")
        if self._identity:
            return gray
        lib = manhole_native.native_lib() if self._plan is not None else None
        if lib is not None:  # the same pixels as OpenCV's, with about 2/3 of its CPU time, on this thread
            return manhole_native.remap(lib, gray, self._plan)
        return cv2.remap(gray, self._m1, self._m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def valid_mask(self) -> np.ndarray:
        """(H, W) bool: undistorted pixels that come from inside the raw frame."""
        return (self.map_x >= 0) & (self.map_x <= self.raw_width - 1) & (self.map_y >= 0) & (self.map_y <= self.raw_height - 1)
