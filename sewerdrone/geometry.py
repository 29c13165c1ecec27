"""Camera and frame geometry: SE(3), pinhole intrinsics, equidistant fisheye, back-projection.

Conventions (docs/conventions.md):

* Transforms are 4×4 homogeneous numpy arrays named ``T_<to>_<from>``: ``T_map_optical @ p_optical``
  gives ``p_map``.
* Quaternions are ``wxyz`` (scalar first), unit norm, Hamilton convention.
* Pixels are ``(u, v)`` = (column, row) with the origin at the top-left pixel's centre; arrays are
  indexed ``[row, col]``.
* The optical frame is OpenCV's: +x right, +y down, +z forward.
* The fisheye model is OpenCV's ``cv2.fisheye`` (equidistant, coefficients ``k1..k4``).

Everything here is a pure function of numpy arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "PlaneHit",
    "T_CAMERA_LINK_OPTICAL",
    "T_map_base",
    "back_project",
    "back_project_many",
    "camera_mount_transform",
    "distort_normalized",
    "fisheye_rectify_maps",
    "fisheye_render_maps",
    "intrinsics_matrix",
    "invert_transform",
    "make_transform",
    "matrix_to_quat_wxyz",
    "pixel_rays",
    "project_points",
    "quat_wxyz_to_matrix",
    "rot_x",
    "rot_y",
    "rot_z",
    "transform_points",
    "undistort_normalized",
    "undistort_pixels",
    "yaw_from_quat_wxyz",
]


# ---------------------------------------------------------------------------------------------
# SE(3)
# ---------------------------------------------------------------------------------------------


def rot_x(angle_rad: float) -> np.ndarray:
    """Rotation matrix (3, 3) about +x by ``angle_rad`` (right-handed)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> np.ndarray:
    """Rotation matrix (3, 3) about +y by ``angle_rad`` (right-handed)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    """Rotation matrix (3, 3) about +z by ``angle_rad`` (right-handed)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_transform(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    """Homogeneous transform (4, 4) from a rotation (3, 3) and a translation (3,) in metres."""
    T = np.eye(4)
    if R is not None:
        R = np.asarray(R, dtype=float)
        if R.shape != (3, 3):
            raise ValueError(f"R must have shape (3, 3), got {R.shape}")
        T[:3, :3] = R
    if t is not None:
        t = np.asarray(t, dtype=float).reshape(-1)
        if t.shape != (3,):
            raise ValueError(f"t must have shape (3,), got {t.shape}")
        T[:3, 3] = t
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (4, 4), using R^T rather than a general inverse."""
    T = _check_transform(T, "T")
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply ``T`` (4, 4) to points (N, 3) or (3,); returns the same shape."""
    T = _check_transform(T, "T")
    p = np.asarray(points, dtype=float)
    single = p.ndim == 1
    p2 = p.reshape(-1, 3)
    out = p2 @ T[:3, :3].T + T[:3, 3]
    return out[0] if single else out


def quat_wxyz_to_matrix(wxyz: np.ndarray | tuple[float, float, float, float]) -> np.ndarray:
    """Rotation matrix (3, 3) of a quaternion ``(w, x, y, z)``; normalises it first."""
    q = np.asarray(wxyz, dtype=float).reshape(-1)
    if q.shape != (4,):
        raise ValueError(f"wxyz must have 4 elements, got shape {q.shape}")
    n = float(np.linalg.norm(q))
    if not math.isfinite(n) or n < 1e-12:
        raise ValueError(f"wxyz must be a non-zero finite quaternion, got {q.tolist()}")
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` with w ≥ 0 of a rotation matrix (3, 3) (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        raise ValueError(f"R must have shape (3, 3), got {R.shape}")
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    qa = np.array(q)
    qa /= np.linalg.norm(qa)
    return -qa if qa[0] < 0 else qa


def yaw_from_quat_wxyz(wxyz: np.ndarray | tuple[float, float, float, float]) -> float:
    """Heading (rad, counter-clockwise from +x of ``map``) of a body quaternion ``wxyz``."""
    w, x, y, z = np.asarray(wxyz, dtype=float)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def T_map_base(position_m, orientation_wxyz) -> np.ndarray:
    """``T_map_base`` (4, 4) of a body at ``position_m`` (map ENU) with body-FLU orientation ``wxyz``."""
    return make_transform(quat_wxyz_to_matrix(orientation_wxyz), np.asarray(position_m, dtype=float))


def _check_transform(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a (4, 4) homogeneous transform, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} must be finite")
    return T


#: ``camera_link`` (x forward, y left, z up) → ``camera_link_optical`` (x right, y down, z forward).
T_CAMERA_LINK_OPTICAL = make_transform(
    np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
)


def camera_mount_transform(
    xyz_base_m: tuple[float, float, float], pitch_down_rad: float, yaw_rad: float = 0.0
) -> np.ndarray:
    """``T_base_optical`` (4, 4) of a camera mounted at ``xyz_base_m`` in ``base_link`` (FLU).

    The camera's ``camera_link`` is the body frame yawed by ``yaw_rad`` and pitched *down* by
    ``pitch_down_rad`` (so 45° is the tracking camera, π/2 the downward ToF camera).
    """
    # Pitch down about +y of FLU is a positive rotation about +y (x forward tips towards -z).
    R_base_link = rot_z(yaw_rad) @ rot_y(pitch_down_rad)
    T_base_link = make_transform(R_base_link, xyz_base_m)
    return T_base_link @ T_CAMERA_LINK_OPTICAL


# ---------------------------------------------------------------------------------------------
# Intrinsics and the equidistant fisheye
# ---------------------------------------------------------------------------------------------


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Pinhole camera matrix ``K`` (3, 3), focal lengths and principal point in pixels."""
    for name, value in (("fx", fx), ("fy", fy), ("cx", cx), ("cy", cy)):
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value}")
    if fx <= 0 or fy <= 0:
        raise ValueError(f"focal lengths must be positive, got fx={fx}, fy={fy}")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _check_K(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.all(np.isfinite(K)):
        raise ValueError("K must be finite with positive focal lengths")
    return K


def _check_D(D: np.ndarray | None) -> np.ndarray | None:
    if D is None:
        return None
    D = np.asarray(D, dtype=float).reshape(-1)
    if D.size == 0:
        return None
    if D.shape != (4,):
        raise ValueError(f"fisheye D must have 4 coefficients (k1..k4), got {D.size}")
    return D


def distort_normalized(xy: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Equidistant fisheye distortion of normalised pinhole coordinates (N, 2) → (N, 2).

    θ = atan(r), θd = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸), (x', y') = (θd / r) (x, y), as
    ``cv2.fisheye``. Points behind the camera must be handled by the caller.
    """
    D = _check_D(D)
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    if D is None:
        return xy.copy()
    r = np.hypot(xy[:, 0], xy[:, 1])
    theta = np.arctan(r)
    t2 = theta * theta
    theta_d = theta * (1 + t2 * (D[0] + t2 * (D[1] + t2 * (D[2] + t2 * D[3]))))
    scale = np.where(r > 1e-12, theta_d / np.maximum(r, 1e-12), 1.0)
    return xy * scale[:, None]


def _theta_from_theta_d(theta_d: np.ndarray, D: np.ndarray, iterations: int = 20) -> np.ndarray:
    # Newton's method on f(θ) = θ(1 + k1θ² + ...) − θd, starting at θ = θd.
    theta = theta_d.copy()
    for _ in range(iterations):
        t2 = theta * theta
        f = theta * (1 + t2 * (D[0] + t2 * (D[1] + t2 * (D[2] + t2 * D[3])))) - theta_d
        df = 1 + t2 * (3 * D[0] + t2 * (5 * D[1] + t2 * (7 * D[2] + t2 * 9 * D[3])))
        step = f / np.where(np.abs(df) > 1e-12, df, 1e-12)
        theta = theta - step
        if np.all(np.abs(step) < 1e-14):
            break
    return theta


def undistort_normalized(xy_d: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Inverse of :func:`distort_normalized`: distorted normalised (N, 2) → pinhole normalised.

    Rays at or beyond 90° from the axis have no pinhole image; they come back as NaN.
    """
    D = _check_D(D)
    xy_d = np.asarray(xy_d, dtype=float).reshape(-1, 2)
    if D is None:
        return xy_d.copy()
    theta_d = np.hypot(xy_d[:, 0], xy_d[:, 1])
    theta = _theta_from_theta_d(theta_d, D)
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.tan(theta)
        scale = np.where(theta_d > 1e-12, r / np.maximum(theta_d, 1e-12), 1.0)
    out = xy_d * scale[:, None]
    out[(theta >= math.pi / 2) | (theta < 0)] = np.nan
    return out


def pixel_rays(uv_px: np.ndarray, K: np.ndarray, D: np.ndarray | None = None) -> np.ndarray:
    """Unit rays (N, 3) in the optical frame of pixels (N, 2); ``D`` is the fisheye model or None."""
    K = _check_K(K)
    uv = np.asarray(uv_px, dtype=float).reshape(-1, 2)
    xy = np.column_stack(((uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1]))
    if _check_D(D) is not None:
        xy_d = xy
        theta_d = np.hypot(xy_d[:, 0], xy_d[:, 1])
        theta = _theta_from_theta_d(theta_d, np.asarray(D, dtype=float).reshape(-1))
        # Build the ray from θ directly so that rays beyond 90° stay valid (fisheye FOV > 180°).
        with np.errstate(invalid="ignore", divide="ignore"):
            dirs = np.where(theta_d[:, None] > 1e-12, xy_d / np.maximum(theta_d, 1e-12)[:, None], 0.0)
        rays = np.column_stack((np.sin(theta)[:, None] * dirs, np.cos(theta)))
        return rays
    rays = np.column_stack((xy, np.ones(len(xy))))
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def undistort_pixels(
    uv_px: np.ndarray, K: np.ndarray, D: np.ndarray, K_new: np.ndarray | None = None
) -> np.ndarray:
    """Fisheye pixels (N, 2) → pixels of the ideal pinhole camera ``K_new`` (default ``K``)."""
    K = _check_K(K)
    K_new = K if K_new is None else _check_K(K_new)
    uv = np.asarray(uv_px, dtype=float).reshape(-1, 2)
    xy_d = np.column_stack(((uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1]))
    xy = undistort_normalized(xy_d, D)
    return np.column_stack((xy[:, 0] * K_new[0, 0] + K_new[0, 2], xy[:, 1] * K_new[1, 1] + K_new[1, 2]))


def project_points(
    points_optical_m: np.ndarray, K: np.ndarray, D: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Forward projection of optical-frame points (N, 3) to pixels (N, 2).

    Returns ``(uv_px, in_front)``; ``in_front`` (N,) is False for points with z ≤ 0, whose pixel
    is NaN. With ``D`` the equidistant fisheye model is applied (as ``cv2.fisheye.projectPoints``).
    """
    K = _check_K(K)
    P = np.asarray(points_optical_m, dtype=float).reshape(-1, 3)
    z = P[:, 2]
    in_front = z > 1e-12
    with np.errstate(invalid="ignore", divide="ignore"):
        xy = P[:, :2] / np.where(in_front, z, np.nan)[:, None]
    if _check_D(D) is not None:
        xy = distort_normalized(xy, D)
    uv = np.column_stack((xy[:, 0] * K[0, 0] + K[0, 2], xy[:, 1] * K[1, 1] + K[1, 2]))
    uv[~in_front] = np.nan
    return uv, in_front


def fisheye_rectify_maps(
    K: np.ndarray, D: np.ndarray, size_wh: tuple[int, int], K_new: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Maps (H, W) float32 for ``cv2.remap`` that turn a fisheye image into a pinhole ``K_new`` one.

    Compute them once per camera info and reuse them for every frame.
    """
    import cv2

    K = _check_K(K)
    D = _check_D(D)
    K_new = K if K_new is None else _check_K(K_new)
    w, h = size_wh
    if D is None:
        D = np.zeros(4)
    map1, map2 = cv2.fisheye.initUndistortRectifyMap(K, D, np.eye(3), K_new, (int(w), int(h)), cv2.CV_32FC1)
    return map1, map2


def fisheye_render_maps(
    K: np.ndarray, D: np.ndarray, size_wh: tuple[int, int], K_pinhole: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Maps (H, W) float32 for ``cv2.remap`` that turn a pinhole ``K_pinhole`` image into the fisheye one.

    The inverse of :func:`fisheye_rectify_maps`, used by the simulator to distort a rendered view.
    Fisheye pixels whose ray has no pinhole image map to -1 (outside; remap fills them with the border).
    """
    w, h = size_wh
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    uv = np.column_stack((u.ravel(), v.ravel()))
    out = undistort_pixels(uv, K, D, K_pinhole)
    out[~np.all(np.isfinite(out), axis=1)] = -1.0
    return out[:, 0].reshape(h, w).astype(np.float32), out[:, 1].reshape(h, w).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# Back-projection onto a horizontal plane (thesis §4.2.3, eqs. 4.1–4.6)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlaneHit:
    """Where a pixel's ray meets the plane ``z = plane_z_m`` of ``map``; falsy when it does not.

    Attributes
    ----------
    point_map_m : ndarray (3,)
        The intersection in ``map`` (metres); NaN when there is none.
    range_m : float
        Distance from the optical centre to the point along the ray; NaN when there is none.
    reason : str
        Empty on success, else why there is no intersection.
    """

    point_map_m: np.ndarray = field(repr=True)
    range_m: float = math.nan
    reason: str = ""

    def __bool__(self) -> bool:
        return not self.reason


def back_project(
    uv_px: tuple[float, float] | np.ndarray,
    K: np.ndarray,
    T_map_optical: np.ndarray,
    plane_z_m: float,
    *,
    D: np.ndarray | None = None,
) -> PlaneHit:
    """Back-project a pixel onto the horizontal plane ``z = plane_z_m`` of ``map``.

    Thesis eqs. 4.1–4.6: normalised coordinates ``x'' = (u − u0)/fx``, ``y'' = (v − v0)/fy``
    (4.1–4.2); the scale ``λ = (Z − t_z) / (R · [x'', y'', 1]^T)_3`` (4.3–4.4); the optical point
    ``λ [x'', y'', 1]`` (4.5) and its map point ``T_map_optical · p`` (4.6).

    Parameters
    ----------
    uv_px : (2,) float
        Pixel (u = column, v = row) of an undistorted (pinhole ``K``) image, or of the fisheye image
        when ``D`` is given.
    K : (3, 3) float
        Camera matrix.
    T_map_optical : (4, 4) float
        Pose of the optical frame in ``map``.
    plane_z_m : float
        Height of the plane in ``map`` (0 for the ground; eq. 4.7 for the descent).
    D : (4,) float, optional
        Equidistant fisheye coefficients when ``uv_px`` is a raw fisheye pixel.

    Returns
    -------
    PlaneHit
        Falsy, with a reason, when the ray is parallel to the plane or meets it behind the camera.
    """
    uv = np.asarray(uv_px, dtype=float).reshape(-1)
    if uv.shape != (2,):
        raise ValueError(f"uv_px must be one pixel (u, v), got shape {uv.shape}")
    hits = back_project_many(uv[None, :], K, T_map_optical, plane_z_m, D=D)
    return hits[0]


def back_project_many(
    uv_px: np.ndarray,
    K: np.ndarray,
    T_map_optical: np.ndarray,
    plane_z_m: float,
    *,
    D: np.ndarray | None = None,
) -> list[PlaneHit]:
    """Vectorised :func:`back_project` for pixels (N, 2); one :class:`PlaneHit` per pixel."""
    K = _check_K(K)
    T = _check_transform(T_map_optical, "T_map_optical")
    if not math.isfinite(plane_z_m):
        raise ValueError(f"plane_z_m must be finite, got {plane_z_m}")
    uv = np.asarray(uv_px, dtype=float).reshape(-1, 2)
    nan3 = np.full(3, np.nan)
    if _check_D(D) is not None:
        rays = pixel_rays(uv, K, D)  # unit rays; scale so that the optical z component plays λ's role
    else:
        rays = np.column_stack(((uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(uv))))
    R, t = T[:3, :3], T[:3, 3]
    dir_map = rays @ R.T
    denom = dir_map[:, 2]  # (R · [x'', y'', 1])_3, eq. 4.4's denominator
    out: list[PlaneHit] = []
    for i in range(len(uv)):
        if not np.all(np.isfinite(uv[i])) or not np.all(np.isfinite(rays[i])):
            out.append(PlaneHit(nan3, reason="pixel is not finite or has no ray through the lens"))
            continue
        if abs(denom[i]) < 1e-12:
            out.append(PlaneHit(nan3, reason="ray is parallel to the plane"))
            continue
        lam = (plane_z_m - t[2]) / denom[i]  # eq. 4.4
        if lam <= 0:
            out.append(PlaneHit(nan3, reason="plane is behind the camera along this ray"))
            continue
        p_map = t + lam * dir_map[i]  # eqs. 4.5–4.6
        out.append(PlaneHit(p_map, range_m=float(lam * np.linalg.norm(rays[i]))))
    return out
