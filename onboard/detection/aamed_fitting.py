"""AAMED stage 4, fitting with the cumulative matrices (a part of ``aamed._Detector``; the method in
:mod:`onboard.detection.aamed`), and the direct least-squares ellipse fits it uses."""

from __future__ import annotations

import numpy as np

from onboard.detection.aamed_common import _SCRATCH
from onboard.detection.result import normalize_ellipse
from sewerdrone.messages import Ellipse

# Monomials x^p y^q with p + q ≤ 4, and where each entry of the 6×6 scatter matrix of
# D = [x², xy, y², x, y, 1] finds its moment.
_D_POW = ((2, 0), (1, 1), (0, 2), (1, 0), (0, 1), (0, 0))
_MONO = [(p, q) for p in range(5) for q in range(5) if p + q <= 4]
_MONO_INDEX = {m: i for i, m in enumerate(_MONO)}
_MONO_P = np.array([m[0] for m in _MONO], dtype=np.intp)
_MONO_Q = np.array([m[1] for m in _MONO], dtype=np.intp)
_S_INDEX = np.array(
    [[_MONO_INDEX[(a[0] + b[0], a[1] + b[1])] for b in _D_POW] for a in _D_POW], dtype=np.intp
)
_C1_INV = np.array([[0.0, 0.0, 0.5], [0.0, -1.0, 0.0], [0.5, 0.0, 0.0]])


class FittingStage:
    """Prefix moments at the arc ends, batched fits of the combinations and their fit error."""

    def _prefix_moments(self) -> None:
        """Cumulative moments of the edge pixels, at the arc ends only: ``self.cum[:, k]`` holds the
        15 moments of the pixels before ``self.cum_at[k]`` (the sorted starts and ends + 1 of all arcs)."""
        s = max(self.w, self.h) / 2.0
        self.norm = (self.w / 2.0, self.h / 2.0, s)
        n = len(self.P)
        x = (self.P[:, 0] - self.norm[0]) / s
        y = (self.P[:, 1] - self.norm[1]) / s
        xp = [None, x, x * x, None, None]
        xp[3] = xp[2] * x
        xp[4] = xp[2] * xp[2]
        yp = [None, y, y * y, None, None]
        yp[3] = yp[2] * y
        yp[4] = yp[2] * yp[2]
        buf = getattr(_SCRATCH, "mono", None)
        if buf is None or buf.shape[1] < n:
            buf = np.empty((len(_MONO), max(n, 4096)))
            _SCRATCH.mono = buf
        m = buf[:, :n]
        for k, (pp, qq) in enumerate(_MONO):
            if pp == 0 and qq == 0:
                m[k] = 1.0
            elif qq == 0:
                m[k] = xp[pp]
            elif pp == 0:
                m[k] = yp[qq]
            else:
                np.multiply(xp[pp], yp[qq], out=m[k])
        # Block sums between consecutive arc ends (one pass of summing), then their running sum: the
        # prefix sums only where arcs start or end.
        at = np.unique(np.r_[0, self.arc_lo, self.arc_hi + 1])
        inner = at[at < n]
        blocks = np.add.reduceat(m, inner, axis=1)
        cum = np.zeros((len(_MONO), len(at)))
        np.cumsum(blocks[:, : len(at) - 1], axis=1, out=cum[:, 1:])
        self.cum = cum
        self.cum_at = at

    def _fit(self, groups: list[tuple[int, ...]]) -> dict[str, np.ndarray]:
        lens = np.fromiter((len(g) for g in groups), dtype=np.intp, count=len(groups))
        flat = np.fromiter((a for g in groups for a in g), dtype=np.intp, count=int(lens.sum()))
        lo, hi = self.arc_lo[flat], self.arc_hi[flat]
        ka = np.searchsorted(self.cum_at, lo)
        kb = np.searchsorted(self.cum_at, hi + 1)
        mom_arc = (self.cum[:, kb] - self.cum[:, ka]).T  # prefix-sum difference: the arc's moments
        starts = np.r_[0, np.cumsum(lens)[:-1]]
        mom = np.add.reduceat(mom_arc, starts, axis=0)
        conic, ok = _direct_fit_fast(mom[:, _S_INDEX])  # (K, 6, 6) scatter matrices
        ell = _conic_to_params(conic, self.norm)
        ell["ok"] = ok & ell["ok"]
        ell["group_len"] = lens
        ell["flat"] = flat
        ell["starts"] = starts
        return ell

    def _fit_error(self, ell: dict[str, np.ndarray]) -> np.ndarray:
        """Mean distance (px) of each combination's DP vertices from its fitted ellipse."""
        flat, lens = ell["flat"], ell["group_len"]
        cand_of_arc = np.repeat(np.arange(len(lens)), lens)
        nv = self.arc_vhi[flat] - self.arc_vlo[flat] + 1
        cand_of_v = np.repeat(cand_of_arc, nv)
        offs = np.arange(int(nv.sum())) - np.repeat(np.cumsum(nv) - nv, nv)
        v_idx = self.V_idx[np.repeat(self.arc_vlo[flat], nv) + offs]
        pts = self.P[v_idx].astype(np.float64)
        d = _ellipse_distance(pts, ell, cand_of_v)
        tot = np.bincount(cand_of_v, weights=d, minlength=len(lens))
        cnt = np.bincount(cand_of_v, minlength=len(lens))
        return tot / np.maximum(cnt, 1)


def _direct_fit(Smat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Direct least-squares ellipse fits (Fitzgibbon et al., Halíř–Flusser's stable form) of scatter
    matrices (K, 6, 6) of ``[x², xy, y², x, y, 1]``: conics (K, 6) and which are ellipses (K,)."""
    S1, S2, S3 = Smat[:, :3, :3], Smat[:, :3, 3:], Smat[:, 3:, 3:]
    reg = 1e-12 * np.trace(S3, axis1=1, axis2=2)[:, None, None] * np.eye(3)
    T = -np.linalg.solve(S3 + reg, np.transpose(S2, (0, 2, 1)))
    M = _C1_INV @ (S1 + S2 @ T)
    with np.errstate(all="ignore"):
        w, v = np.linalg.eig(M)
    v = np.real(v)
    cond = 4 * v[:, 0, :] * v[:, 2, :] - v[:, 1, :] ** 2  # (K, 3): the ellipse constraint per eigenvector
    cond = np.where(np.abs(np.imag(w)) > 1e-9, -np.inf, cond)
    best = np.argmax(cond, axis=1)
    rows = np.arange(len(best))
    ok = cond[rows, best] > 0
    a1 = v[rows, :, best]
    a2 = np.einsum("kij,kj->ki", T, a1)
    return np.concatenate([a1, a2], axis=1), ok


def _direct_fit_fast(Smat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_direct_fit` without a general eigen-solver, for the many candidate fits.

    The reduced scatter matrix ``S_r = S1 − S2 S3⁻¹ S2ᵀ`` is symmetric positive definite, so the
    eigenvalues of ``M = C1⁻¹ S_r`` are real and exactly one is positive (``C1⁻¹`` has one positive
    and two negative eigenvalues, Sylvester's law of inertia): that one belongs to the ellipse
    (``4ac − b² > 0``). It is the largest root of M's characteristic cubic (trigonometric form, one
    Newton step), and its eigenvector is the largest cross product of two rows of ``M − λI``."""
    S1, S2, S3 = Smat[:, :3, :3], Smat[:, :3, 3:], Smat[:, 3:, 3:]
    reg = 1e-12 * np.trace(S3, axis1=1, axis2=2)[:, None, None] * np.eye(3)
    T = -np.linalg.solve(S3 + reg, np.transpose(S2, (0, 2, 1)))
    M = _C1_INV @ (S1 + S2 @ T)
    m = M.reshape(-1, 9)
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m.T
    tr = m00 + m11 + m22
    c2 = m00 * m11 - m01 * m10 + m00 * m22 - m02 * m20 + m11 * m22 - m12 * m21
    det = m00 * (m11 * m22 - m12 * m21) - m01 * (m10 * m22 - m12 * m20) + m02 * (m10 * m21 - m11 * m20)
    with np.errstate(all="ignore"):
        # λ³ − tr λ² + c2 λ − det = 0; λ = t + tr/3 gives t³ + p t + q = 0.
        p = c2 - tr * tr / 3.0
        q = -2.0 * tr**3 / 27.0 + tr * c2 / 3.0 - det
        r = np.sqrt(np.maximum(-p / 3.0, 0.0))
        arg = np.clip(np.where(r > 0, -q / (2.0 * r**3), 0.0), -1.0, 1.0)
        lam = 2.0 * r * np.cos(np.arccos(arg) / 3.0) + tr / 3.0  # the largest real root
        f = ((lam - tr) * lam + c2) * lam - det
        fp = (3.0 * lam - 2.0 * tr) * lam + c2
        lam = np.where(np.abs(fp) > 0, lam - f / fp, lam)
    a00, a11, a22 = m00 - lam, m11 - lam, m22 - lam
    # Cross products of the row pairs (0, 1), (0, 2), (1, 2) of M − λI, as (3 candidates, 3, K).
    cands = np.array(
        [
            [m01 * m12 - m02 * a11, m02 * m10 - a00 * m12, a00 * a11 - m01 * m10],
            [m01 * a22 - m02 * m21, m02 * m20 - a00 * a22, a00 * m21 - m01 * m20],
            [a11 * a22 - m12 * m21, m12 * m20 - m10 * a22, m10 * m21 - a11 * m20],
        ]
    )
    nrm = (cands * cands).sum(axis=1)  # (3, K)
    best = np.argmax(nrm, axis=0)
    cols = np.arange(len(M))
    a1 = cands[best, :, cols] / np.sqrt(np.maximum(nrm[best, cols], 1e-300))[:, None]  # (K, 3)
    cond = 4 * a1[:, 0] * a1[:, 2] - a1[:, 1] ** 2
    ok = np.isfinite(cond) & (cond > 0) & (lam > 0)
    a1 = np.nan_to_num(a1)
    a2 = np.einsum("kij,kj->ki", T, a1)
    return np.concatenate([a1, a2], axis=1), ok


def fit_ellipse_points(uv: np.ndarray) -> Ellipse | None:
    """Direct least-squares ellipse (Fitzgibbon / Halíř–Flusser) through points (N ≥ 6, 2); None when
    the points define no ellipse."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if len(uv) < 6:
        return None
    x0, y0 = uv.mean(axis=0)
    s = max(float(np.abs(uv - (x0, y0)).max()), 1e-9)
    x, y = (uv[:, 0] - x0) / s, (uv[:, 1] - y0) / s
    D = np.column_stack((x * x, x * y, y * y, x, y, np.ones_like(x)))
    S = (D.T @ D)[None]
    S1, S2, S3 = S[:, :3, :3], S[:, :3, 3:], S[:, 3:, 3:]
    try:
        T = -np.linalg.solve(S3, np.transpose(S2, (0, 2, 1)))
    except np.linalg.LinAlgError:
        return None
    M = _C1_INV @ (S1 + S2 @ T)
    w, v = np.linalg.eig(M[0])
    v = np.real(v)
    cond = 4 * v[0] * v[2] - v[1] ** 2
    cond = np.where(np.abs(np.imag(w)) > 1e-9, -np.inf, cond)
    k = int(np.argmax(cond))
    if cond[k] <= 0:
        return None
    a1 = v[:, k]
    conic = np.concatenate([a1, T[0] @ a1])[None]
    par = _conic_to_params(conic, (x0, y0, s))
    if not par["ok"][0]:
        return None
    return normalize_ellipse(par["cx"][0], par["cy"][0], par["a"][0], par["b"][0], par["angle"][0], 1.0)


def _dedupe_fits(ell: dict[str, np.ndarray], idx: np.ndarray, err: np.ndarray) -> np.ndarray:
    """Keep one fit per cell of (centre, axes, angle) space, the one with the most arcs and least
    error: the sub-combinations of one ellipse's arcs fit nearly the same ellipse, and validating each
    of them would only cost time (the final clustering still merges neighbours across cells)."""
    if len(idx) <= 1:
        return idx
    q = 3.0  # px
    cell = np.stack(
        [
            np.floor(ell["cx"][idx] / q),
            np.floor(ell["cy"][idx] / q),
            np.floor(ell["a"][idx] / q),
            np.floor(ell["b"][idx] / q),
            np.where(ell["b"][idx] < 0.9 * ell["a"][idx], np.floor(ell["angle"][idx] / 0.15), 0.0),
        ],
        axis=1,
    )
    order = np.lexsort((err, -ell["group_len"][idx]))
    _, first = np.unique(cell[order], axis=0, return_index=True)
    return idx[np.sort(order[first])]


def _subset(ell: dict[str, np.ndarray], idx: np.ndarray) -> dict[str, np.ndarray]:
    """The fitted ellipses ``idx`` with their arcs (re-indexed ``flat``/``group_len``)."""
    lens = ell["group_len"]
    starts = ell["starts"]
    out = {k: ell[k][idx] for k in ("cx", "cy", "a", "b", "angle")}
    sub_lens = lens[idx]
    pos = np.repeat(starts[idx], sub_lens) + (np.arange(int(sub_lens.sum())) - np.repeat(np.cumsum(sub_lens) - sub_lens, sub_lens))
    out["flat"] = ell["flat"][pos]
    out["group_len"] = sub_lens
    out["starts"] = np.r_[0, np.cumsum(sub_lens)[:-1]]
    return out


def _conic_to_params(conic: np.ndarray, norm: tuple[float, float, float]) -> dict[str, np.ndarray]:
    """Centre, semi-axes and angle (pixels) of conics (K, 6) fitted in normalised coordinates."""
    A, B, C, D, E, F = conic.T
    det = 4 * A * C - B * B
    with np.errstate(all="ignore"):
        xc = (B * E - 2 * C * D) / det
        yc = (B * D - 2 * A * E) / det
        F0 = F + 0.5 * (D * xc + E * yc)
        root = np.sqrt(((A - C) / 2) ** 2 + (B / 2) ** 2)
        lam_big = (A + C) / 2 + root
        lam_small = (A + C) / 2 - root
        # Direction θ = ½ atan2(B, A − C) carries the eigenvalue lam_big (see the docstring maths).
        theta = 0.5 * np.arctan2(B, A - C)
        ax_theta = np.sqrt(-F0 / lam_big)
        ax_perp = np.sqrt(-F0 / lam_small)
    ok = (det > 0) & np.isfinite(ax_theta) & np.isfinite(ax_perp) & (ax_theta > 0) & (ax_perp > 0)
    # Make a the major semi-axis.
    swap = ax_theta < ax_perp
    a = np.where(swap, ax_perp, ax_theta)
    b = np.where(swap, ax_theta, ax_perp)
    ang = np.where(swap, theta + np.pi / 2, theta)
    ang = (ang + np.pi / 2) % np.pi - np.pi / 2
    x0, y0, s = norm
    return {
        "cx": xc * s + x0,
        "cy": yc * s + y0,
        "a": np.nan_to_num(a * s, nan=0.0),
        "b": np.nan_to_num(b * s, nan=0.0),
        "angle": np.nan_to_num(ang),
        "ok": ok,
    }


def _ellipse_distance(pts: np.ndarray, ell: dict[str, np.ndarray], cand: np.ndarray) -> np.ndarray:
    """Approximate distance (px) of points (N, 2) from ellipse ``cand[n]`` (radial approximation)."""
    c, s = np.cos(ell["angle"][cand]), np.sin(ell["angle"][cand])
    dx = pts[:, 0] - ell["cx"][cand]
    dy = pts[:, 1] - ell["cy"][cand]
    u = c * dx + s * dy
    v = -s * dx + c * dy
    a, b = ell["a"][cand], ell["b"][cand]
    rho = np.sqrt((u / a) ** 2 + (v / b) ** 2)
    r = np.hypot(u, v)
    return np.abs(rho - 1) * r / np.maximum(rho, 1e-9)


