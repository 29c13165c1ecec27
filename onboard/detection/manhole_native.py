"""The manhole detection's per-frame C kernel (``onboard/detection/native/manhole.c``) behind ctypes:
the undistortion's fixed-point remap (:class:`onboard.detection.undistort.Undistorter`) and the manhole
filter's darkness test (:func:`onboard.detection.manhole.interior_ratios`). Both have a fallback that
gives the same result bit for bit (OpenCV's ``cv2.remap``, the NumPy darkness test); the callers use
it when the kernel is not built or ``SEWERDRONE_NO_NATIVE`` names ``onboard.detection._manhole_c``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_NATIVE = "onboard.detection._manhole_c"


def _signatures() -> dict:
    import ctypes

    vp, lg = ctypes.c_void_p, ctypes.c_long
    return {
        "sd_interior_ratios": ([vp, lg, lg, lg, vp, lg, vp, lg, lg, vp, vp, vp], ctypes.c_int),
        "sd_remap_packed": ([vp, lg, lg, vp, lg, vp, lg, vp, vp, lg, vp], ctypes.c_int),
    }


def native_lib():
    """The loaded kernel with its argument types declared, or None (see :func:`why_not_native`); kept
    after the first call (every frame asks)."""
    from sewerdrone import native

    return native.bound(_NATIVE, "the manhole detection", _signatures)


def uses_native() -> bool:
    """Whether the undistortion and the darkness test run in the C kernel."""
    return native_lib() is not None


def why_not_native() -> str:
    """Why the C kernel is not used ('' when it is)."""
    from sewerdrone import native

    return "" if native_lib() is not None else native.why_missing(_NATIVE)


def _rows(image: np.ndarray) -> np.ndarray:
    """A (H, W) ``image`` itself when each row is contiguous and rows follow each other (a crop's row
    stride is fine), else a contiguous copy."""
    ok = image.strides[1] == image.itemsize and image.strides[0] >= image.shape[1] * image.itemsize
    return image if ok else np.ascontiguousarray(image)


@dataclass(frozen=True)
class RemapPlan:
    """Fixed-point remap maps prepared for :func:`remap` (built once per camera by :func:`remap_plan`).

    ``packed`` (h·w,) uint32 holds ``(y · src_w + x) << 10 | fraction`` of each output pixel whose 2×2
    neighbourhood lies inside the source image; ``border`` (int32) lists the others, remapped from the
    maps ``xy`` (h, w, 2) int16 and ``frac`` (h, w) uint16 with OpenCV's border rule."""

    packed: np.ndarray
    border: np.ndarray
    xy: np.ndarray
    frac: np.ndarray
    src_shape: tuple[int, int]
    out_shape: tuple[int, int]


#: A packed offset has 22 bits: larger source images are left to OpenCV.
MAX_SOURCE_PIXELS = 1 << 22


def remap_plan(xy: np.ndarray, frac: np.ndarray, src_shape: tuple[int, int]) -> RemapPlan | None:
    """The :class:`RemapPlan` of fixed-point maps (``cv2.convertMaps`` to CV_16SC2: ``xy`` (h, w, 2)
    int16, ``frac`` (h, w) uint16) onto a source image of ``src_shape`` (H, W); None when the source
    has more than :data:`MAX_SOURCE_PIXELS` pixels."""
    src_h, src_w = (int(v) for v in src_shape)
    if xy.ndim != 3 or xy.shape[2] != 2 or xy.dtype != np.int16 or frac.dtype != np.uint16 or frac.shape != xy.shape[:2]:
        raise ValueError(f"xy must be (h, w, 2) int16 and frac (h, w) uint16, got {xy.dtype} {xy.shape} and {frac.dtype} {frac.shape}")
    if src_h < 2 or src_w < 2:
        raise ValueError(f"src_shape must be at least 2×2, got {src_shape}")
    if src_h * src_w > MAX_SOURCE_PIXELS:
        return None
    x, y = xy[..., 0].astype(np.int64).ravel(), xy[..., 1].astype(np.int64).ravel()
    inner = (x >= 0) & (y >= 0) & (x < src_w - 1) & (y < src_h - 1)
    f = frac.astype(np.int64).ravel() & 1023
    # an entry that is not inner points past the last inner offset: the kernel skips it (the border list has it)
    packed = np.where(inner, ((y * src_w + x) << 10) | f, (src_h * src_w) << 10).astype(np.uint32)
    return RemapPlan(packed, np.flatnonzero(~inner).astype(np.int32), np.ascontiguousarray(xy), np.ascontiguousarray(frac),
                     (src_h, src_w), frac.shape)


def remap(lib, src: np.ndarray, plan: RemapPlan) -> np.ndarray:
    """``cv2.remap(src, xy, frac, INTER_LINEAR, borderMode=BORDER_CONSTANT, borderValue=0)`` of the
    (H, W) uint8 ``src`` through the maps of ``plan``, bit for bit, on this thread: a new uint8 image."""
    if src.ndim != 2 or src.dtype != np.uint8 or src.shape != plan.src_shape:
        raise ValueError(f"src must be a {plan.src_shape} uint8 image, got {src.dtype} of shape {src.shape}")
    src = np.ascontiguousarray(src)
    dst = np.empty(plan.out_shape, np.uint8)
    h, w = plan.src_shape
    rc = lib.sd_remap_packed(src.ctypes.data, h, w, plan.packed.ctypes.data, plan.packed.size, plan.border.ctypes.data,
                             plan.border.size, plan.xy.ctypes.data, plan.frac.ctypes.data, plan.out_shape[1], dst.ctypes.data)
    if rc != 0:
        raise ValueError(f"the remap kernel refused its arguments (code {rc}): src {src.shape}, maps {plan.out_shape}")
    return dst


def interior_ratios(lib, image: np.ndarray, geo: np.ndarray, rho: np.ndarray, n_in: int, n_band: int,
                    cos_t: np.ndarray, sin_t: np.ndarray) -> np.ndarray:
    """The darkness test's ratios (N,) of the ellipses ``geo`` (N, 6: cx, cy, a, b, cos, sin) in the
    (H, W) uint8 ``image``, with the sample pattern's radii ``rho`` (``n_in`` inside, then two bands of
    ``n_band``) and directions' ``cos_t``, ``sin_t`` (64 each)."""
    image = _rows(image)
    geo = np.ascontiguousarray(geo, dtype=float)
    rho, cos_t, sin_t = (np.ascontiguousarray(a, dtype=float).ravel() for a in (rho, cos_t, sin_t))
    if len(rho) != n_in + 2 * n_band or len(cos_t) != 64 or len(sin_t) != 64 or geo.ndim != 2 or geo.shape[1] != 6:
        raise ValueError(f"bad sample pattern or ellipses: rho {rho.shape}, cos {cos_t.shape}, sin {sin_t.shape}, geo {geo.shape}")
    out = np.empty(len(geo))
    h, w = image.shape
    rc = lib.sd_interior_ratios(image.ctypes.data, h, w, image.strides[0], geo.ctypes.data, len(geo), rho.ctypes.data,
                                n_in, n_band, cos_t.ctypes.data, sin_t.ctypes.data, out.ctypes.data)
    if rc != 0:
        raise ValueError(f"the darkness test's kernel refused its arguments (code {rc})")
    return out
