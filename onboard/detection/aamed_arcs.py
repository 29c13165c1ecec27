"""AAMED stage 1, arc extraction (a part of ``aamed._Detector``; the method in
:mod:`onboard.detection.aamed`): blur, adaptive Canny, non-branching edge chains, Douglas–Peucker
polygons and their segmentation into arcs by convexity and curvature."""

from __future__ import annotations

import math

import numpy as np

from onboard.detection.aamed_common import _scratch_index_image
from onboard.detection.aamed_native import canny_native, trace_chains


class ArcStage:
    """Edges → chains → polygons → arcs; fills ``edges``, ``blur``, ``P``, ``chain_lo/hi``, ``V_idx``,
    ``V_chain``, ``arc_*``, ``S``, ``E``, ``ds``, ``de``, ``turn`` on the detector."""

    def _edges(self, native: bool = False) -> None:
        import cv2

        p = self.p
        blur = cv2.GaussianBlur(self.gray, (p.blur_ksize, p.blur_ksize), p.blur_sigma)
        small = cv2.resize(blur, (max(self.w // 10, 8), max(self.h // 10, 8)), interpolation=cv2.INTER_LINEAR)
        dx = cv2.Sobel(small, cv2.CV_16S, 1, 0)
        dy = cv2.Sobel(small, cv2.CV_16S, 0, 1)
        mag = (np.abs(dx.astype(np.int32)) + np.abs(dy.astype(np.int32))).ravel()
        # 64-bin histogram of |dx|+|dy| (bins of about max/64); the high threshold is the number of
        # bins holding the lowest 70 % of the pixels, scaled from 64 bins to 0–255.
        bin_size = int(math.floor(int(mag.max()) / 64.0 + 0.5)) + 1
        hist = np.bincount(np.minimum(mag // bin_size, 63), minlength=64)
        k = int(np.searchsorted(np.cumsum(hist), p.canny_percentile * mag.size)) + 1
        high = max(float(int(k * 255.0 / 64.0)), float(p.canny_min_high))
        low = p.canny_low_ratio * high
        self.canny_high = high
        self.blur = blur
        self.edges = canny_native(blur, low, high) if native else cv2.Canny(blur, low, high, L2gradient=False)
        if self.mask is not None:
            self.edges[~self.mask] = 0

    def _chains(self) -> bool:
        import cv2

        contours, _ = cv2.findContours(self.edges, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
        if not contours:
            return False
        lens = np.fromiter(map(len, contours), dtype=np.intp, count=len(contours))
        pts = np.concatenate(contours).reshape(-1, 2)
        n_pts = len(pts)
        # Contour boundaries (a walk restarts at each).
        cstart = np.zeros(n_pts, dtype=bool)
        cstart[np.cumsum(lens[:-1])] = True
        cstart[0] = True
        # findContours walks an open chain out and back: keep each pixel at its first visit only, and
        # cut the walk wherever it revisits pixels, so every run is a non-branching chain.
        lin = pts[:, 1] * self.w + pts[:, 0]  # int32 (images are far below 2³¹ pixels)
        order = np.arange(n_pts, dtype=np.int32)
        first_img = _scratch_index_image(self.h * self.w)
        # Assigning in reverse order leaves each pixel's first visit (numpy writes repeated indices in
        # order, the last one staying).
        first_img[lin[::-1]] = order[::-1]
        keep = first_img[lin] == order
        kept = np.flatnonzero(keep)
        if len(kept) == 0:
            return False
        # A kept point starts a run when the walk skipped points before it or a new contour begins.
        run_start = np.ones(len(kept), dtype=bool)
        run_start[1:] = (np.diff(kept) != 1) | cstart[kept[1:]]
        b = np.flatnonzero(run_start)
        run_len = np.diff(np.r_[b, len(kept)])
        good_run = run_len >= self.p.min_chain_px
        if not good_run.any():
            return False
        chosen = kept[np.repeat(good_run, run_len)]
        self.P = pts[chosen]
        self.P_lin = lin[chosen]  # flat pixel index of each point of P
        good_len = run_len[good_run]
        self.chain_hi = np.cumsum(good_len)  # exclusive
        self.chain_lo = self.chain_hi - good_len
        return True

    def _polygons(self) -> None:
        import cv2

        P = self.P
        # Only pixels of P are written and read back, so the scratch buffer needs no clearing.
        idx_img = _scratch_index_image(self.h * self.w)
        idx_img[self.P_lin] = np.arange(len(P), dtype=np.int32)
        eps = self.p.dp_epsilon_px
        P3 = P.reshape(-1, 1, 2)
        verts = [
            cv2.approxPolyDP(P3[lo:hi], eps, False)
            for lo, hi in zip(self.chain_lo.tolist(), self.chain_hi.tolist())
        ]
        nv = np.fromiter(map(len, verts), dtype=np.intp, count=len(verts))
        V = np.concatenate(verts).reshape(-1, 2)
        self.V_idx = idx_img[V[:, 1] * self.w + V[:, 0]].astype(np.intp)
        self.V_chain = np.repeat(np.arange(len(verts), dtype=np.int32), nv)

    def _arcs(self) -> bool:
        p = self.p
        P = self.P.astype(np.float64)
        vi, vc = self.V_idx, self.V_chain
        # Segments between consecutive DP vertices of the same chain.
        seg_ok = vc[1:] == vc[:-1]
        seg_from = np.flatnonzero(seg_ok)
        if len(seg_from) < 2:
            return False
        a = P[vi[seg_from]]
        b = P[vi[seg_from + 1]]
        vec = b - a
        length = np.hypot(vec[:, 0], vec[:, 1])
        sch = vc[seg_from]
        # Junction j joins segment j and segment j + 1 (same chain, sharing a vertex).
        jn_ok = (sch[1:] == sch[:-1]) & (seg_from[1:] == seg_from[:-1] + 1)
        v0, v1 = vec[:-1], vec[1:]
        cross = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]
        dot = (v0 * v1).sum(axis=1)
        phi = np.arctan2(cross, dot)
        l0, l1 = length[:-1], length[1:]
        ratio = np.maximum(l0, l1) / np.maximum(np.minimum(l0, l1), 1e-9)
        hard = ~jn_ok | (np.abs(phi) > p.theta_fsa_rad) | (ratio > p.length_ratio)
        # Convexity: a turn against the arc's running sign (the last clear turn since the last hard
        # break) ends the arc. Tiny turns (DP noise on nearly straight runs) carry no sign.
        sgn = np.where(np.abs(phi) >= 0.02, np.sign(phi), 0.0)
        sgn[hard] = 0.0
        nj = len(phi)
        hard_run = np.cumsum(hard) - hard  # junctions after the k-th hard break share a run id
        pos = np.where(sgn != 0, np.arange(nj), -1)
        last = np.maximum.accumulate(np.r_[-1, pos[:-1]]) if nj else pos
        prev_sgn = np.where(last >= 0, sgn[np.maximum(last, 0)], 0.0)
        same_run = (last >= 0) & (hard_run[np.maximum(last, 0)] == hard_run)
        conflict = same_run & (sgn != 0) & (prev_sgn != 0) & (sgn != prev_sgn)
        brk = hard | conflict
        # Arcs are runs of segments between breaks.
        start = np.r_[True, brk]
        arc_first = np.flatnonzero(start)
        arc_last = np.r_[arc_first[1:] - 1, len(seg_from) - 1]
        nseg = arc_last - arc_first + 1
        good = nseg >= 2
        arc_first, arc_last = arc_first[good], arc_last[good]
        if len(arc_first) == 0:
            return False
        cphi = np.r_[0.0, np.cumsum(np.where(jn_ok, phi, 0.0))]
        turn = cphi[arc_last] - cphi[arc_first]  # sum of φ over junctions first..last-1
        keep = np.abs(turn) > 0.05
        arc_first, arc_last, turn = arc_first[keep], arc_last[keep], turn[keep]
        if len(arc_first) == 0:
            return False
        # Point ranges [lo, hi] of each arc in P, and its DP vertices [vlo, vhi] in V.
        vlo = seg_from[arc_first]
        vhi = seg_from[arc_last] + 1
        self.arc_lo = vi[vlo]
        self.arc_hi = vi[vhi]
        self.arc_vlo, self.arc_vhi = vlo, vhi
        ds = vec[arc_first] / np.maximum(length[arc_first], 1e-9)[:, None]
        de = vec[arc_last] / np.maximum(length[arc_last], 1e-9)[:, None]
        S = P[self.arc_lo]
        E = P[self.arc_hi]
        neg = turn < 0
        # Orient every arc to turn with a positive cross product.
        S2 = np.where(neg[:, None], E, S)
        E2 = np.where(neg[:, None], S, E)
        ds2 = np.where(neg[:, None], -de, ds)
        de2 = np.where(neg[:, None], -ds, de)
        self.S, self.E, self.ds, self.de = S2, E2, ds2, de2
        self.turn = np.abs(turn)
        return True

    def _native_front(self) -> bool:
        """Chains and DP vertices from the C tracer instead of findContours + approxPolyDP (tests run
        the Python stages on them to check the C port of the later stages)."""
        pts, bounds, vidx = trace_chains(self.edges, self.p.min_chain_px, self.p.dp_epsilon_px)
        if len(bounds) == 0:
            return False
        self.P = pts
        self.P_lin = pts[:, 1] * self.w + pts[:, 0]
        self.chain_lo, self.chain_hi = bounds[:, 0], bounds[:, 1]
        self.V_idx = vidx.astype(np.intp)
        self.V_chain = (np.searchsorted(self.chain_hi, vidx, side="right")).astype(np.int32)
        return True

