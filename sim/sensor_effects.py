"""Field sensor effects applied after rendering: what a real tracking camera and ToF camera add to
the images of :mod:`sim.cameras` (the renderers already draw noise, ToF flying pixels at depth edges and
dropped water returns; the field profile of ``sewerdrone evaluate`` adds these).

Tracking camera
    * :func:`motion_blur_px`: the blur length of one exposure from the body's angular and linear
      velocity (the renderer draws it as a box blur of that length);
    * :class:`ExposureSteps`: auto-exposure that jumps every few seconds (a brightness factor held,
      then stepped), as cameras do when the scene's brightness changes (sun, shade, a dark opening).

ToF camera (depth in metres, NaN = invalid)
    * :func:`multipath`: light scattered by a nearer surface (the wall next to the floor, the ladder
      next to the wall) reaches a pixel by a longer path, so pixels that look past a nearer surface
      read too far: a positive bias ``gain × (d − d_near)``, at most ``max_bias_m``;
    * :func:`wet_floor`: a wet (specular) floor returns little light to the camera: many of its pixels
      give no return, and some read the mirror image of the shaft (deeper than the floor).

Every function is pure given its generator; sizes and sources in ``docs/disturbances.md``.

:class:`TofEffects` applies multipath, the wet floor and the camera's valid range to a frame in place
through the C kernels of ``sim/native/render.c`` when they are built (the same float32 operations and
the same random draws, so the same depths bit for bit as the functions here), else through them.
"""

from __future__ import annotations

import ctypes
import math
from functools import lru_cache

import numpy as np

__all__ = ["ExposureSteps", "TofEffects", "motion_blur_px", "multipath", "wet_floor"]


def motion_blur_px(focal_px: float, exposure_s: float, angular_rate_rad_s: float, speed_m_s: float, range_m: float) -> float:
    """Blur length (px) over one exposure: ``f · t · (|ω| + |v| / range)``.

    Parameters
    ----------
    focal_px : float
        Focal length of the camera (px).
    exposure_s : float
        Exposure time (s).
    angular_rate_rad_s, speed_m_s : float
        The body's angular rate (rad/s) and speed (m/s).
    range_m : float
        Typical distance to what the camera sees (m).
    """
    for name, v in (("focal_px", focal_px), ("exposure_s", exposure_s), ("range_m", range_m)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be positive and finite, got {v!r}")
    w, s = abs(float(angular_rate_rad_s)), abs(float(speed_m_s))
    if not (math.isfinite(w) and math.isfinite(s)):
        return 0.0
    return float(focal_px * exposure_s * (w + s / range_m))


class ExposureSteps:
    """Auto-exposure steps: a brightness factor held for ``hold_s`` (drawn in ``hold_range_s``), then
    multiplied by a factor drawn log-uniformly in ``step_range``, kept within ``limits``.

    ``factor(t_s)`` returns the brightness factor at simulated time ``t_s`` (non-decreasing times).
    """

    def __init__(self, rng: np.random.Generator, *, hold_range_s: tuple[float, float] = (2.0, 6.0),
                 step_range: tuple[float, float] = (0.7, 1.4), limits: tuple[float, float] = (0.5, 1.8)) -> None:
        if not (0 < hold_range_s[0] <= hold_range_s[1]):
            raise ValueError(f"hold_range_s must be (min, max) with 0 < min ≤ max, got {hold_range_s!r}")
        if not (0 < step_range[0] <= step_range[1]):
            raise ValueError(f"step_range must be (min, max) with 0 < min ≤ max, got {step_range!r}")
        if not (0 < limits[0] <= 1.0 <= limits[1] <= 10.0):
            raise ValueError(f"limits must be (min, max) around 1 within (0, 10], got {limits!r}")
        self._rng = rng
        self.hold_range_s, self.step_range, self.limits = hold_range_s, step_range, limits
        self._value = 1.0
        self._next_s: float | None = None

    def factor(self, t_s: float) -> float:
        if self._next_s is None:
            self._next_s = float(t_s) + float(self._rng.uniform(*self.hold_range_s))
        while t_s >= self._next_s:
            lo, hi = (math.log(x) for x in self.step_range)
            self._value = float(np.clip(self._value * math.exp(self._rng.uniform(lo, hi)), *self.limits))
            self._next_s += float(self._rng.uniform(*self.hold_range_s))
        return self._value


def _local_min(depth: np.ndarray, window_px: int) -> np.ndarray:
    import cv2

    filled = np.where(np.isfinite(depth), depth, np.float32(1e6)).astype(np.float32)
    return cv2.erode(filled, np.ones((window_px, window_px), np.uint8))


def multipath(depth: np.ndarray, *, gain: float = 0.05, max_bias_m: float = 0.03, window_px: int = 9) -> np.ndarray:
    """Depth with multipath bias: each valid pixel reads ``min(gain × (d − d_near), max_bias_m)``
    farther, ``d_near`` the nearest depth within ``window_px`` (a surface that scatters light into it).

    Parameters
    ----------
    depth : (H, W) float32
        Metres, NaN invalid (left NaN).
    gain : float
        Share of the depth difference that becomes bias (0–1).
    max_bias_m : float
        The largest bias (m).
    window_px : int
        Odd neighbourhood size (px).
    """
    d = np.asarray(depth)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {d.shape}")
    if not 0 <= gain <= 1 or not 0 <= max_bias_m <= 1:
        raise ValueError(f"gain and max_bias_m must be within [0, 1], got {gain!r}, {max_bias_m!r}")
    if window_px < 3 or window_px % 2 == 0:
        raise ValueError(f"window_px must be odd and ≥ 3, got {window_px!r}")
    near = _local_min(d, window_px)
    with np.errstate(invalid="ignore"):
        bias = np.clip(gain * (d - near), 0.0, max_bias_m)
    return (d + bias).astype(np.float32)


def wet_floor(depth: np.ndarray, rng: np.random.Generator, *, drop: float = 0.3, mirror: float = 0.03,
              mirror_extra_m: tuple[float, float] = (0.2, 1.0), band_m: float = 0.05) -> np.ndarray:
    """Depth of a wet floor: among the pixels within ``band_m`` of the farthest surface in view (the
    floor, when the camera sees it), a share ``drop`` gives no return (NaN) and a share ``mirror``
    reads the mirror image of the shaft, ``mirror_extra_m`` deeper.

    The floor is taken as the farthest few percent of valid pixels; a frame that does not see a
    floor (all depths alike) is left as it is.
    """
    d = np.array(depth, dtype=np.float32, copy=True)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {d.shape}")
    valid = np.isfinite(d)
    vals = d[valid]
    if len(vals) < 50:
        return d
    near, far = (float(x) for x in np.percentile(vals, [5, 98]))  # one partition for both
    if far - near < 4 * band_m:  # no distinct floor in view
        return d
    with np.errstate(invalid="ignore"):
        floor = valid & (d >= far - band_m)
    idx = np.flatnonzero(floor)
    if not len(idx):
        return d
    u = rng.random(len(idx))
    flat = d.reshape(-1)
    flat[idx[u < drop]] = np.nan
    m = idx[(u >= drop) & (u < drop + mirror)]
    flat[m] += rng.uniform(*mirror_extra_m, len(m)).astype(np.float32)
    return d


# ---------------------------------------------------------------------------------------------
# In place, through the C kernels (the functions above are the reference and the fallback)
# ---------------------------------------------------------------------------------------------

_WET_Q = np.true_divide([5, 98], 100)  # wet_floor's percentiles, as np.percentile takes them


@lru_cache(maxsize=1)
def _effects_lib():
    """sim._render_c with the effects' entry points declared, or None (the NumPy fallback)."""
    from sewerdrone import native

    P, I, F = ctypes.c_void_p, ctypes.c_int, ctypes.c_float
    return native.bind("sim._render_c", "the ToF field effects", {
        "sd_multipath": ([P, I, I, I, F, F, F, I, F, F, P, P], I),
        "sd_select_f32": ([P, I, P, I, P, P], I),
        "sd_ge_index": ([P, I, F, P], I),
        "sd_depth_range": ([P, I, F, F], None),
    })


def _percentile_lerp(below: np.ndarray, above: np.ndarray, gamma: np.ndarray) -> np.ndarray:
    """np.percentile's linear interpolation (numpy's ``_lerp``) between the order statistics
    ``below`` and ``above`` (float32) with weights ``gamma`` (float64): the same operations."""
    diff = above - below
    out = np.add(below, diff * gamma)
    np.subtract(above, diff * (1 - gamma), out=out, where=gamma >= 0.5, casting="unsafe", dtype=type(out.dtype))
    return out


class TofEffects:
    """The field profile's ToF effects on frames of ``shape``, in place: :func:`multipath`, then (with
    ``wet``) :func:`wet_floor` drawing from the generator it is given, then NaN outside the camera's valid
    range ``depth_range_m`` (min, max). :meth:`apply` returns the same values as
    ``in_range(wet_floor(multipath(d), rng))`` with the functions' default parameters (and draws the same
    numbers from ``rng``); ``native`` says whether the C kernels run (False: those functions, and copies)."""

    def __init__(self, shape: tuple[int, int], depth_range_m: tuple[float, float], *, wet: bool) -> None:
        h, w = (int(v) for v in shape)
        lo, hi = (float(v) for v in depth_range_m)
        if h < 1 or not 1 <= w <= 4096:
            raise ValueError(f"shape must be (H, W) with H ≥ 1 and 1 ≤ W ≤ 4096, got {shape!r}")
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise ValueError(f"depth_range_m must be finite (min, max) with min ≤ max, got {depth_range_m!r}")
        self.shape, self.lo, self.hi, self.wet = (h, w), lo, hi, bool(wet)
        self._lib = _effects_lib()
        if self._lib is not None:
            n = h * w
            self._scratch = np.empty(2 * n, dtype=np.float32)
            self._vals = np.empty(n, dtype=np.float32)
            self._keys = np.empty(2 * n, dtype=np.uint32)
            self._idx = np.empty(n, dtype=np.int32)
            self._ks = np.empty(4, dtype=np.int64)
            self._stats = np.empty(4, dtype=np.float32)

    @property
    def native(self) -> bool:
        return self._lib is not None

    def _in_range(self, out: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore"):
            out[~((out >= self.lo) & (out <= self.hi))] = np.nan
        return out

    def apply(self, depth: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """The effects on ``depth`` ((H, W) float32, metres, NaN invalid): written into it when the
        kernels run (and returned), else a new array. ``rng``: the wet floor's generator."""
        if self.wet and rng is None:
            raise ValueError("rng is required for the wet floor")
        if self._lib is None:
            d = multipath(depth)
            if self.wet:
                d = wet_floor(d, rng)
            return self._in_range(d)
        if not (isinstance(depth, np.ndarray) and depth.dtype == np.float32 and depth.shape == self.shape
                and depth.flags.c_contiguous and depth.flags.writeable):
            raise ValueError(f"depth must be a writable C-contiguous float32 array of shape {self.shape}, got "
                             f"{getattr(depth, 'dtype', type(depth).__name__)} {getattr(depth, 'shape', '')}")
        lib = self._lib
        h, w = self.shape
        # multipath's defaults: gain 0.05, max_bias_m 0.03, window_px 9; _local_min's fill 1e6
        n_valid = lib.sd_multipath(depth.ctypes.data, h, w, 4, 1e6, 0.05, 0.03, 0 if self.wet else 1, self.lo, self.hi,
                                   self._scratch.ctypes.data, self._vals.ctypes.data if self.wet else None)
        if n_valid < 0:
            raise ValueError("sd_multipath refused its arguments")
        if not self.wet:
            return depth
        self._wet_floor(depth, n_valid, rng)
        lib.sd_depth_range(depth.ctypes.data, h * w, self.lo, self.hi)
        return depth

    def _wet_floor(self, d: np.ndarray, n: int, rng: np.random.Generator, *, drop: float = 0.3, mirror: float = 0.03,
                   mirror_extra_m: tuple[float, float] = (0.2, 1.0), band_m: float = 0.05) -> None:
        """:func:`wet_floor` in place, its valid values (``n``) already in ``self._vals``."""
        if n < 50:
            return
        virtual = (n - 1) * _WET_Q  # np.percentile's "linear" method: its indexes, weights, order statistics
        below = np.floor(virtual)
        gamma = virtual - below
        ks = self._ks
        ks[0::2] = below
        ks[1::2] = below + 1
        if self._lib.sd_select_f32(self._vals.ctypes.data, n, ks.ctypes.data, 4, self._keys.ctypes.data, self._stats.ctypes.data):
            raise ValueError("sd_select_f32 refused its arguments")
        near, far = (float(x) for x in _percentile_lerp(self._stats[0::2], self._stats[1::2], gamma))
        if far - near < 4 * band_m:  # no distinct floor in view
            return
        flat = d.reshape(-1)
        m_floor = self._lib.sd_ge_index(flat.ctypes.data, flat.size, far - band_m, self._idx.ctypes.data)
        if not m_floor:
            return
        idx = self._idx[:m_floor]
        u = rng.random(m_floor)
        flat[idx[u < drop]] = np.nan
        m = idx[(u >= drop) & (u < drop + mirror)]
        flat[m] += rng.uniform(*mirror_extra_m, len(m)).astype(np.float32)
