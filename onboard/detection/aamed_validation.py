"""AAMED stages 5–7 (a part of ``aamed._Detector``; the method in :mod:`onboard.detection.aamed`):
validation by the location, gradient and weight indexes, duplicate suppression, and the sub-pixel
refinement of the accepted ellipses."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from onboard.detection.aamed_common import _SCRATCH
from onboard.detection.aamed_fitting import _conic_to_params, _direct_fit
from onboard.detection.result import normalize_ellipse
from sewerdrone.messages import Ellipse

if TYPE_CHECKING:
    from onboard.detection.aamed import AamedParams

_CL_ROUND = 0.8  # clustering: angles are not compared when either ellipse has b/a at least this


class ValidationStage:
    """Scores of fitted ellipses on the image (``_validate``), the location index's map and the
    sub-pixel refit of the accepted ellipses."""

    def _validate(self, ell: dict[str, np.ndarray], sel: np.ndarray, max_samples: int | None = None) -> np.ndarray:
        import cv2

        p = self.p
        cx, cy, a, b, th = (ell[k][sel] for k in ("cx", "cy", "a", "b", "angle"))
        perim = np.pi * (3 * (a + b) - np.sqrt((3 * a + b) * (a + 3 * b)))  # Ramanujan
        ns = np.clip(np.round(perim), 16, max_samples or p.max_samples).astype(np.intp)
        cand = np.repeat(np.arange(len(sel)), ns)
        k = np.arange(int(ns.sum())) - np.repeat(np.cumsum(ns) - ns, ns)
        t = 2 * np.pi * k / ns[cand]
        ct, st = np.cos(t), np.sin(t)
        c, s = np.cos(th)[cand], np.sin(th)[cand]
        A, B = a[cand], b[cand]
        ex, ey = A * ct, B * st
        x = cx[cand] + c * ex - s * ey
        y = cy[cand] + s * ex + c * ey
        # Ellipse normal (gradient of the implicit function): R · (cos t / a, sin t / b).
        nx0, ny0 = ct / A, st / B
        nx = c * nx0 - s * ny0
        ny = s * nx0 + c * ny0
        m = np.maximum(B / A, 0.4)
        wgt = m / (m * m * ct * ct + st * st)  # weight index
        xi = np.rint(x).astype(np.intp)
        yi = np.rint(y).astype(np.intp)
        inside = (xi >= 1) & (xi < self.w - 1) & (yi >= 1) & (yi < self.h - 1)
        if self.mask is not None:
            inside &= self.mask[np.clip(yi, 0, self.h - 1), np.clip(xi, 0, self.w - 1)]
        if not hasattr(self, "_edge_dil"):
            self._edge_dil = self._chain_map()
        # Flat indices (one gather per lookup is cheaper than a 2-D fancy index); outside → pixel (1, 1).
        w = self.w
        lin = np.where(inside, yi * w + xi, w + 1)
        near_edge = self._edge_dil.ravel()[lin] > 0  # location index
        bf = self.blur.ravel()
        gx = bf[lin + 1].astype(np.float32) - bf[lin - 1]
        gy = bf[lin + w].astype(np.float32) - bf[lin - w]
        gn = np.hypot(gx, gy) * np.hypot(nx, ny)
        cosang = np.abs(gx * nx + gy * ny) / np.maximum(gn, 1e-9)
        gi = (2 / np.pi) * np.arcsin(np.minimum(cosang, 1.0))  # gradient index |1 − (2/π)·acos|cos||
        if p.location_radius_px > 0:
            # graded location credit: 1 on a chain pixel's centre, 0 at location_radius_px (the 3×3
            # around the rounded sample holds every centre that near)
            raw = self._edge_raw.ravel()
            d2 = np.full(len(lin), np.inf)
            for oy in (-1, 0, 1):
                for ox in (-1, 0, 1):
                    q = (xi + ox - x) ** 2 + (yi + oy - y) ** 2
                    hit = raw[lin + oy * w + ox] > 0
                    d2 = np.where(hit & (q < d2), q, d2)
            loc = np.maximum(1.0 - np.sqrt(d2) / p.location_radius_px, 0.0)
            score_s = np.where(near_edge, 0.5 + (gi - 0.5) * loc, 0.5)
        else:
            score_s = np.where(near_edge, gi, 0.5)
        w_in = np.where(inside, wgt, 0.0)
        num = np.bincount(cand, weights=w_in * score_s, minlength=len(sel))
        den = np.bincount(cand, weights=w_in, minlength=len(sel))
        frac_in = np.bincount(cand, weights=inside.astype(float), minlength=len(sel)) / ns
        score = num / np.maximum(den, 1e-9)
        # An ellipse mostly outside the image cannot be verified.
        return np.where(frac_in >= 0.25, score, 0.0)

    def _chain_map(self) -> np.ndarray:
        """The location index's map: the pixels of the edge chains (those of at least
        ``min_chain_px``), dilated by a 3×3 square. Edge fragments too short to be a chain (texture)
        give no location credit, as in the paper's code (its map holds only the kept contours)."""
        import cv2

        em = np.zeros(self.edges.shape, np.uint8)
        em.ravel()[self.P_lin] = 1
        self._edge_raw = em  # the chain pixels themselves (the graded location index)
        return cv2.dilate(em, np.ones((3, 3), np.uint8))

    def _refine_all(self, found: list[Ellipse]) -> list[Ellipse]:
        """Sub-pixel refit of the accepted ellipses, all at once (see ``AamedParams.refine``): at each
        sample the gradient maximum along the normal (±2.5 px, parabolic interpolation), then a direct
        least-squares fit per ellipse. An ellipse whose refit fails or moves too far is kept as it was."""
        import cv2

        if not found:
            return found
        K = len(found)
        cx = np.array([e.cx_px for e in found])
        cy = np.array([e.cy_px for e in found])
        a = np.array([e.a_px for e in found])
        b = np.array([e.b_px for e in found])
        th = np.array([e.angle_rad for e in found])
        perim = np.pi * (3 * (a + b) - np.sqrt((3 * a + b) * (a + 3 * b)))
        ns = np.clip(np.round(perim), 32, self.p.max_samples).astype(np.intp)
        cand = np.repeat(np.arange(K), ns)
        t = 2 * np.pi * (np.arange(int(ns.sum())) - np.repeat(np.cumsum(ns) - ns, ns)) / ns[cand]
        ct, st = np.cos(t), np.sin(t)
        c, s = np.cos(th)[cand], np.sin(th)[cand]
        A, B = a[cand], b[cand]
        px = cx[cand] + c * A * ct - s * B * st
        py = cy[cand] + s * A * ct + c * B * st
        nx0, ny0 = ct / A, st / B
        nx, ny = c * nx0 - s * ny0, s * nx0 + c * ny0
        nn = np.hypot(nx, ny)
        nx, ny = nx / nn, ny / nn
        offs = np.arange(-2.5, 2.51, 0.5)
        mx = (px[:, None] + offs[None, :] * nx[:, None]).astype(np.float32)
        my = (py[:, None] + offs[None, :] * ny[:, None]).astype(np.float32)
        buf = getattr(_SCRATCH, "blur_f", None)
        if buf is None or buf.shape != self.blur.shape:
            buf = np.empty(self.blur.shape, np.float32)
            _SCRATCH.blur_f = buf
        np.copyto(buf, self.blur, casting="unsafe")
        prof = np.empty(mx.shape, np.float32)
        for lo in range(0, len(mx), 30000):  # remap maps must stay below 32767 rows
            hi = lo + 30000
            prof[lo:hi] = cv2.remap(buf, mx[lo:hi], my[lo:hi], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        d = np.diff(prof, axis=1)  # derivative at offs[:-1] + 0.25
        pol = np.sign(np.bincount(cand, weights=d[:, 4] + d[:, 5], minlength=K))  # edge polarity per ellipse
        g = d * pol[cand][:, None]
        k = np.argmax(g, axis=1)
        rows = np.arange(len(k))
        kc = np.clip(k, 1, g.shape[1] - 2)
        g0, g1, g2 = g[rows, kc - 1], g[rows, kc], g[rows, kc + 1]
        den = g0 - 2 * g1 + g2
        frac = np.where(den < 0, 0.5 * (g0 - g2) / np.where(den < 0, den, -1.0), 0.0)
        s_star = offs[kc] + 0.25 + 0.5 * np.clip(frac, -0.5, 0.5)
        xi = np.clip(np.rint(px).astype(np.intp), 0, self.w - 1)
        yi = np.clip(np.rint(py).astype(np.intp), 0, self.h - 1)
        ok = (k > 0) & (k < g.shape[1] - 1) & (g1 > 2.0) & (self._edge_dil[yi, xi] > 0)
        n_ok = np.bincount(cand, weights=ok.astype(float), minlength=K)
        # Scatter matrices of the sub-pixel points, in coordinates centred and scaled per ellipse.
        qc = cand[ok]
        sc = a[qc]
        qx = (px[ok] + s_star[ok] * nx[ok] - cx[qc]) / sc
        qy = (py[ok] + s_star[ok] * ny[ok] - cy[qc]) / sc
        D = np.column_stack((qx * qx, qx * qy, qy * qy, qx, qy, np.ones_like(qx)))
        outer = (D[:, :, None] * D[:, None, :]).reshape(-1, 36)
        Smat = np.zeros((K, 36))
        if len(qc):
            # qc is sorted (samples are grouped by ellipse), so each ellipse's rows are contiguous.
            starts = np.flatnonzero(np.r_[True, qc[1:] != qc[:-1]])
            Smat[qc[starts]] = np.add.reduceat(outer, starts, axis=0)
        good = n_ok >= np.maximum(12, 0.3 * ns)
        if not good.any():
            return found
        Smat[~good] = np.eye(6).ravel()  # placeholder keeps the batch solvable
        conic, fit_ok = _direct_fit(Smat.reshape(K, 6, 6))
        par = _conic_to_params(conic, (cx, cy, a))
        out = []
        for i, e in enumerate(found):
            if not (good[i] and fit_ok[i] and par["ok"][i]):
                out.append(e)
                continue
            f_cx, f_cy, f_a, f_b = par["cx"][i], par["cy"][i], par["a"][i], par["b"][i]
            if math.hypot(f_cx - e.cx_px, f_cy - e.cy_px) > 2.0 or abs(f_a - e.a_px) > 0.1 * e.a_px + 1 or abs(f_b - e.b_px) > 0.1 * e.b_px + 1:
                out.append(e)
                continue
            out.append(normalize_ellipse(f_cx, f_cy, f_a, f_b, par["angle"][i], e.score))
        return out


def _same_ellipse(e: tuple, k: tuple, p: AamedParams) -> bool:
    """Whether two ellipses ``(cx, cy, a, b, angle, …)`` are one (the clustering tolerances)."""
    if math.hypot(e[0] - k[0], e[1] - k[1]) > max(p.cluster_min_center_px, p.cluster_center_frac * min(e[3], k[3])):
        return False
    if abs(e[2] - k[2]) > max(p.cluster_min_axis_px, p.cluster_axis_frac * max(e[2], k[2])):
        return False
    if abs(e[3] - k[3]) > max(p.cluster_min_axis_px, p.cluster_axis_frac * min(e[3], k[3])):
        return False
    dang = abs((e[4] - k[4] + np.pi / 2) % np.pi - np.pi / 2)
    return dang <= p.cluster_angle_rad or max(e[3] / e[2], k[3] / k[2]) >= _CL_ROUND


def _select(ell: dict[str, np.ndarray], idx: np.ndarray, score: np.ndarray, p: AamedParams) -> list[Ellipse]:
    """Duplicate suppression (best first): by decreasing score, an accepted ellipse is dropped when it
    shares an arc with one kept before it (its edge pixels are already explained) or is the same
    ellipse by the clustering tolerances (:func:`_same_ellipse`); except that one which conflicts with
    a single kept ellipse, holds every arc of it and more, and scores at least
    ``p.superset_margin`` below it replaces it (more of the outline behind the same ellipse: the
    better fit; off when the margin is negative). The result is by decreasing score (stable)."""
    order = np.argsort(-score, kind="stable")
    flat, starts, lens = ell["flat"], ell["starts"], ell["group_len"]
    owner: dict[int, int] = {}  # arc -> position in kept of the ellipse that holds it
    kept: list[tuple[float, float, float, float, float, float]] = []
    kept_len: list[int] = []
    margin = p.superset_margin
    for o in order.tolist():
        i = int(idx[o])
        arcs = flat[starts[i]: starts[i] + lens[i]].tolist()
        e = (float(ell["cx"][i]), float(ell["cy"][i]), float(ell["a"][i]), float(ell["b"][i]), float(ell["angle"][i]), float(score[o]))
        held = [owner[a] for a in arcs if a in owner]
        blockers = set(held) | {q for q, k in enumerate(kept) if _same_ellipse(e, k, p)}
        if not blockers:
            for a in arcs:
                owner[a] = len(kept)
            kept.append(e)
            kept_len.append(len(arcs))
            continue
        if margin < 0 or len(blockers) != 1:
            continue
        q = blockers.pop()
        # a kept ellipse's arcs are exactly those it owns: holding all of them is len(held) == its count
        if len(arcs) > kept_len[q] and len(held) == kept_len[q] and e[5] >= kept[q][5] - margin:
            for a in arcs:
                owner[a] = q
            kept[q] = e
            kept_len[q] = len(arcs)
    kept.sort(key=lambda k: -k[5])
    return [normalize_ellipse(*k) for k in kept]
