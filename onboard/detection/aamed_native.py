"""The AAMED C kernel (``onboard/detection/native/aamed.c``) behind ctypes: loading it, its entry
points (Canny's suppression and hysteresis, the edge-chain tracer, the whole detection after Canny) and
the stage that runs a detection through it (:meth:`KernelStage._run_kernel`)."""

from __future__ import annotations

import time

import numpy as np

from onboard.detection.aamed_common import _SCRATCH
from onboard.detection.result import EllipseResult, check_gray, normalize_ellipse

_MAX_ARCS_NATIVE = 8  # MAX_ARCS_NATIVE in aamed.c
# The parameter vector of sd_aamed_find, in the order of its P_* enum.
_NATIVE_PARAMS = (
    "theta_fsa_rad", "length_ratio", "t_val", "dp_epsilon_px", "min_chain_px", "gap_px", "tangent_tol_rad",
    "max_join_turn_rad", "max_arcs", "max_successors", "min_root_segments", "min_single_turn_rad",
    "max_candidates", "fit_tol_px", "min_semi_minor_px", "max_semi_major_px", "min_axis_ratio", "max_samples",
    "cluster_center_frac", "cluster_axis_frac", "cluster_angle_rad", "refine", "shape_index_px",
    "cluster_min_center_px", "cluster_min_axis_px", "gap_chord_factor", "t_val_size_k", "location_radius_px", "superset_margin",
)
_NATIVE_STATUS = ("status", "chains", "points", "arcs", "adjacent", "groups", "fitted", "validated", "found")
_NATIVE_TIMINGS = ("chains", "arcs", "grouping", "fitting", "validation", "clustering")
_NATIVE_ERRORS = {-1: "bad argument", -2: "out of memory", -3: "output buffer too small"}
_lib_state: dict = {}


def _native_lib():
    """The loaded kernel with its argument types declared, or None (see :func:`why_not_native`)."""
    if "lib" not in _lib_state:
        import ctypes

        from sewerdrone import native

        lib = native.load("onboard.detection._aamed_c")
        if lib is not None and not all(hasattr(lib, f) for f in ("sd_aamed_find", "sd_aamed_trace", "sd_canny", "sd_aamed_release")):
            # A library built from an older aamed.c (same ABI number, fewer entry points): rebuild it.
            native._why["onboard.detection._aamed_c"] = "_aamed_c lacks the AAMED entry points (stale build); reinstall"
            lib = None
        if lib is not None:
            vp, i64, dbl, cint = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double, ctypes.c_int
            lib.sd_aamed_find.argtypes = [vp, vp, vp, cint, cint, vp, cint, vp, i64, vp, vp, vp]
            lib.sd_aamed_find.restype = cint
            lib.sd_aamed_trace.argtypes = [vp, cint, cint, dbl, dbl, vp, i64, vp, i64, vp, i64, vp]
            lib.sd_aamed_trace.restype = cint
            lib.sd_canny.argtypes = [vp, vp, cint, cint, dbl, dbl, vp]
            lib.sd_canny.restype = cint
            lib.sd_aamed_release.argtypes = []
            lib.sd_aamed_release.restype = None
        _lib_state["lib"] = lib
    return _lib_state["lib"]


def release_native_buffers() -> None:
    """Free the C kernel's working memory of the calling thread (it keeps its buffers between calls,
    sized by the largest image so far; after a very large image this gives the memory back)."""
    lib = _native_lib()
    if lib is not None:
        lib.sd_aamed_release()


def uses_native() -> bool:
    """Whether :func:`detect_ellipses` runs the C kernel (with the default parameters)."""
    return _native_lib() is not None


def why_not_native() -> str:
    """Why the C kernel is not used ('' when it is)."""
    from sewerdrone import native

    return "" if _native_lib() is not None else native.why_missing("onboard.detection._aamed_c")


def _check_edges(edges: np.ndarray) -> np.ndarray:
    if not isinstance(edges, np.ndarray) or edges.ndim != 2 or edges.dtype != np.uint8:
        raise ValueError(f"edges must be a 2-D uint8 array, got {getattr(edges, 'dtype', type(edges).__name__)} "
                         f"of shape {getattr(edges, 'shape', None)}")
    if edges.shape[0] < 1 or edges.shape[1] < 1:
        raise ValueError(f"edges must not be empty, got shape {edges.shape}")
    return np.ascontiguousarray(edges)


def canny_native(blur: np.ndarray, low: float, high: float) -> np.ndarray:
    """``cv2.Canny(blur, low, high)`` (aperture 3, L1 gradient), with OpenCV's Sobel derivatives and
    the C kernel's non-maximum suppression and hysteresis (equal results, faster on textured images).
    RuntimeError when the kernel is not built."""
    import cv2

    lib = _native_lib()
    if lib is None:
        raise RuntimeError(f"the AAMED C kernel is unavailable: {why_not_native()}")
    blur = check_gray(blur, "blur")
    dx = cv2.Sobel(blur, cv2.CV_16S, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE)
    dy = cv2.Sobel(blur, cv2.CV_16S, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE)
    out = np.empty_like(blur)
    rc = lib.sd_canny(dx.ctypes.data, dy.ctypes.data, blur.shape[0], blur.shape[1], float(low), float(high), out.ctypes.data)
    if rc < 0:
        if rc == -2:
            raise MemoryError("sd_canny: out of memory")
        raise RuntimeError(f"sd_canny failed: {_NATIVE_ERRORS.get(rc, rc)}")
    return out


def trace_chains(edges: np.ndarray, min_len: float = 0.0, dp_epsilon_px: float = 1.0):
    """The C kernel's edge chains: every edge pixel (nonzero) is walked once, 8-connected, straight on
    first; a chain is every pixel one walk reaches (both ways from its first pixel in raster order).

    Returns ``(points (N, 2) int32 x, y; chain bounds (C, 2) int64 [lo, hi) into points; DP vertex
    indices (V,) int64 into points, chain by chain)``, chains of at least ``min_len`` pixels only.
    RuntimeError when the kernel is not built."""
    lib = _native_lib()
    if lib is None:
        raise RuntimeError(f"the AAMED C kernel is unavailable: {why_not_native()}")
    edges = _check_edges(edges)
    if not (dp_epsilon_px > 0) or not (min_len >= 0):
        raise ValueError(f"need dp_epsilon_px > 0 and min_len ≥ 0, got {dp_epsilon_px}, {min_len}")
    import ctypes

    n = int(np.count_nonzero(edges))
    pts = np.empty((n + 1, 2), np.int32)
    bounds = np.empty((n + 1, 2), np.int64)
    vidx = np.empty(n + 1, np.int64)
    counts = np.zeros(3, np.int64)
    h, w = edges.shape
    rc = lib.sd_aamed_trace(edges.ctypes.data, h, w, ctypes.c_double(min_len), ctypes.c_double(dp_epsilon_px),
                            pts.ctypes.data, len(pts), bounds.ctypes.data, len(bounds), vidx.ctypes.data, len(vidx),
                            counts.ctypes.data)
    if rc < 0:
        raise RuntimeError(f"sd_aamed_trace failed: {_NATIVE_ERRORS.get(rc, rc)}")
    npts, nch, nv = (int(v) for v in counts)
    return pts[:npts].copy(), bounds[:nch].copy(), vidx[:nv].copy()



class KernelStage:
    """The whole detection after Canny in one call of the C kernel (a part of ``aamed._Detector``)."""

    def _run_kernel(self, lib) -> EllipseResult:
        """Blur, derivatives and thresholds with OpenCV, Canny's suppression and hysteresis in C (the
        same edges as cv2.Canny), every later stage in one call of the C kernel (the same stages as
        :meth:`run`, with the C tracer's chains)."""
        p = self.p
        tm = self.timings
        t0 = time.perf_counter()
        self._edges(native=True)
        t1 = time.perf_counter()
        tm["edges"] = (t1 - t0) * 1e3
        sc = getattr(_SCRATCH, "native", None)
        if sc is None:
            sc = {"params": np.zeros(len(_NATIVE_PARAMS)), "out": np.zeros((256, 6)), "stats": np.zeros(len(_NATIVE_STATUS), np.int64),
                  "timings": np.zeros(len(_NATIVE_TIMINGS)), "best": np.zeros(1)}
            _SCRATCH.native = sc
        par = sc["params"]
        for k, name in enumerate(_NATIVE_PARAMS):
            par[k] = float(getattr(p, name))
        mask_ptr = None
        if self.mask is not None:
            mask_u8 = np.ascontiguousarray(self.mask, dtype=np.uint8)
            mask_ptr = mask_u8.ctypes.data
        blur = np.ascontiguousarray(self.blur)
        edges = np.ascontiguousarray(self.edges)
        while True:
            out = sc["out"]
            rc = lib.sd_aamed_find(blur.ctypes.data, edges.ctypes.data, mask_ptr, self.h, self.w, par.ctypes.data, len(par),
                                   out.ctypes.data, len(out), sc["stats"].ctypes.data, sc["timings"].ctypes.data, sc["best"].ctypes.data)
            if rc < 0:
                if rc == -2:
                    raise MemoryError("AAMED C kernel: out of memory")
                raise RuntimeError(f"AAMED C kernel failed: {_NATIVE_ERRORS.get(rc, rc)}")
            found = int(sc["stats"][_NATIVE_STATUS.index("found")])
            if found <= len(out):
                break
            sc["out"] = np.zeros((2 * found, 6))  # more ellipses than the buffer holds: again, larger
        st = dict(zip(_NATIVE_STATUS, sc["stats"].tolist()))
        for name, v in zip(_NATIVE_TIMINGS, sc["timings"].tolist()):
            if v > 0 or name == "chains":
                tm[name] = v
        status = st["status"]
        if status != 0 or rc == 0:
            if status == 1 or status == 0:
                return self._empty("no edge chains in the image (flat or too smooth)")
            if status == 2:
                return self._empty("no curved arcs among the edges")
            if status == 3:
                return self._empty(f"no arc combination among {st['arcs']} arcs")
            if status == 4:
                return self._empty(f"none of {st['groups']} arc combinations fits an ellipse")
            best_v = float(sc["best"][0])
            best = f"best score {best_v:.2f}" if best_v >= 0 else "none close"
            return self._empty(f"no ellipse passed validation ({best} ≤ T_val {p.t_val:.2f})")
        found_e = [normalize_ellipse(*row) for row in out[:rc].tolist()]
        tm["total"] = (time.perf_counter() - t0) * 1e3
        return EllipseResult(tuple(found_e), "", dict(tm))
