"""AAMED stages 2 and 3, the arc adjacency matrix and the candidate combinations (a part of
``aamed._Detector``; the method in :mod:`onboard.detection.aamed`)."""

from __future__ import annotations

import math

import numpy as np

_CHORD_TOL_PX = 2.0  # slack of the chord-side test (pixel quantisation of arc ends)


class GroupingStage:
    """Successor lists of the arcs (region and curvature constraints) and the posterior/anterior search
    with bidirectional verification; fills ``succ`` and ``n_adjacent`` on the detector."""

    def _adjacency(self) -> None:
        from scipy.spatial import cKDTree

        p = self.p
        n = len(self.S)
        S, E = self.S, self.E
        tree_s = cKDTree(S)
        tree_e = cKDTree(E)
        # A gap is bridged when it is within the L1 chords of both arcs (the paper's code searches
        # within the first arc's chord; a short arc may not jump a long gap), or within gap_px.
        chord = p.gap_chord_factor * np.abs(E - S).sum(axis=1)
        pairs = tree_e.sparse_distance_matrix(tree_s, float(max(p.gap_px, chord.max())), output_type="ndarray")
        i = pairs["i"].astype(np.intp)
        j = pairs["j"].astype(np.intp)
        gap = pairs["v"]
        ok = (i != j) & (gap <= np.maximum(p.gap_px, np.minimum(chord[i], chord[j])))
        i, j, gap = i[ok], j[ok], gap[ok]
        ok = self._pair_ok(i, j, gap)
        i, j, gap = i[ok], j[ok], gap[ok]
        order = np.lexsort((j, gap, i))  # ties in gap: the lower index first (as the C kernel)
        i, j = i[order], j[order]
        self.n_adjacent = len(i)
        # Successor lists, nearest first; only the first ``max_successors`` of each are ever followed.
        first = np.flatnonzero(np.r_[True, i[1:] != i[:-1]]) if len(i) else np.zeros(0, np.intp)
        cnt = np.diff(np.r_[first, len(i)])
        rank = np.arange(len(i)) - np.repeat(first, cnt)
        near = rank < p.max_successors
        i, j = i[near], j[near]
        succ: list[list[int]] = [[] for _ in range(n)]
        for a, b in zip(i.tolist(), j.tolist()):
            succ[a].append(b)
        self.succ = succ

    def _columns(self) -> tuple[np.ndarray, ...]:
        """Arc ends and end directions as contiguous 1-D arrays (Sx, Sy, Ex, Ey, dsx, dsy, dex, dey):
        gathering from them is cheaper than from the (n, 2) arrays."""
        cols = getattr(self, "_cols", None)
        if cols is None:
            cols = tuple(np.ascontiguousarray(v[:, k]) for v in (self.S, self.E, self.ds, self.de) for k in (0, 1))
            self._cols = cols
        return cols

    def _pair_ok(self, i: np.ndarray, j: np.ndarray, gap: np.ndarray) -> np.ndarray:
        """Region and curvature constraints for ``j`` following ``i`` (vectorised over pairs). The
        tests run cheapest first, each on the pairs the previous ones left."""
        p = self.p
        Sx, Sy, Ex, Ey, dsx, dsy, dex, dey = self._columns()
        sin_tol = math.sin(p.tangent_tol_rad)
        out = np.zeros(len(i), dtype=bool)
        # Curvature: the junction turns the arcs' way (convex) and by a bounded angle, and the two arcs
        # with the junction turn at most once around.
        dxi, dyi = dex[i], dey[i]
        psi = np.arctan2(dxi * dsy[j] - dyi * dsx[j], dxi * dsx[j] + dyi * dsy[j])
        ok = (psi >= -p.tangent_tol_rad) & (psi <= p.max_join_turn_rad)
        ok &= self.turn[i] + self.turn[j] + np.maximum(psi, 0) <= 2 * math.pi + p.tangent_tol_rad
        k = np.flatnonzero(ok)
        i, j, gap = i[k], j[k], gap[k]
        # The gap leaves arc i on its inner side.
        gx, gy = Sx[j] - Ex[i], Sy[j] - Ey[i]
        gn = np.maximum(np.hypot(gx, gy), 1e-9)
        m = (gap < 3.0) | ((dex[i] * gy - dey[i] * gx) / gn >= -sin_tol)
        k, i, j = k[m], i[m], j[m]
        # Region constraint, both ways (the costlier test).
        m = self._region_ok(i, j)
        k, i, j = k[m], i[m], j[m]
        m = self._region_ok(j, i)
        out[k[m]] = True
        return out

    def _region_ok(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Arc ``j``'s ends lie on the inner side of arc ``i``'s chord and of its two end tangents.
        Each of the six tests runs on the pairs the previous ones left."""
        Sx, Sy, Ex, Ey, dsx, dsy, dex, dey = self._columns()
        sin_tol = math.sin(self.p.tangent_tol_rad)
        out = np.zeros(len(i), dtype=bool)
        k = np.arange(len(i))
        # Chord side, for both ends of j.
        chx, chy = Ex[i] - Sx[i], Ey[i] - Sy[i]
        chn = np.maximum(np.hypot(chx, chy), 1e-9)
        for Xs, Ys in ((Sx, Sy), (Ex, Ey)):
            X, Y = Xs[j], Ys[j]
            m = (chx * (Y - Sy[i]) - chy * (X - Sx[i])) / chn >= -_CHORD_TOL_PX
            k, i, j, chx, chy, chn = k[m], i[m], j[m], chx[m], chy[m], chn[m]
        # End tangents of i (at its end, then at its start), for both ends of j.
        for Xs, Ys in ((Sx, Sy), (Ex, Ey)):
            for Tx, Ty, Qx, Qy in ((dex, dey, Ex, Ey), (dsx, dsy, Sx, Sy)):
                rx, ry = Xs[j] - Qx[i], Ys[j] - Qy[i]
                rn = np.hypot(rx, ry)
                m = (rn < 3.0) | (Tx[i] * ry - Ty[i] * rx >= -sin_tol * rn)
                k, i, j = k[m], i[m], j[m]
        out[k] = True
        return out

    def _region_scalar(self):
        """``region(i, j)``: :meth:`_region_ok` for one pair, in pure Python (numpy's per-call cost
        dwarfs one pair's arithmetic in the candidate search). Kept equal to it by a test."""
        Sx, Sy = self.S[:, 0].tolist(), self.S[:, 1].tolist()
        Ex, Ey = self.E[:, 0].tolist(), self.E[:, 1].tolist()
        dsx, dsy = self.ds[:, 0].tolist(), self.ds[:, 1].tolist()
        dex, dey = self.de[:, 0].tolist(), self.de[:, 1].tolist()
        sin_tol = math.sin(self.p.tangent_tol_rad)
        hypot = math.hypot

        def region(i: int, j: int) -> bool:
            cx, cy = Ex[i] - Sx[i], Ey[i] - Sy[i]
            cn = hypot(cx, cy) or 1e-9
            for X, Y in ((Sx[j], Sy[j]), (Ex[j], Ey[j])):
                if (cx * (Y - Sy[i]) - cy * (X - Sx[i])) / cn < -_CHORD_TOL_PX:
                    return False
                rx, ry = X - Ex[i], Y - Ey[i]
                rn = hypot(rx, ry)
                if rn >= 3.0 and dex[i] * ry - dey[i] * rx < -sin_tol * rn:
                    return False
                rx, ry = X - Sx[i], Y - Sy[i]
                rn = hypot(rx, ry)
                if rn >= 3.0 and dsx[i] * ry - dsy[i] * rx < -sin_tol * rn:
                    return False
            return True

        return region

    # -- 3. candidates: posterior/anterior arc search with bidirectional verification ------

    def _candidates(self) -> list[tuple[int, ...]]:
        p = self.p
        n = len(self.S)
        memo: dict[tuple[int, int], bool] = {}
        region = self._region_scalar()

        def compat(a: int, b: int) -> bool:
            k = (a, b) if a < b else (b, a)
            v = memo.get(k)
            if v is None:
                v = region(a, b) and region(b, a)
                memo[k] = v
            return v

        turn = self.turn.tolist()
        limit = p.max_candidates
        max_turn = 2 * math.pi + p.tangent_tol_rad
        min_turn = p.min_single_turn_rad  # too flat a combination cannot pin down an ellipse
        max_arcs = p.max_arcs
        succ = self.succ  # already cut to the nearest max_successors
        # As the paper's code: arcs of fewer than three DP segments do not start a search (nor stand
        # alone), they only join one; most texture arcs are that short.
        root_ok = ((self.arc_vhi - self.arc_vlo) >= p.min_root_segments).tolist()
        out: list[tuple[int, ...]] = [(a,) for a in range(n) if turn[a] >= min_turn and root_ok[a]]
        seen: set[frozenset] = set()
        # Posterior arc search from every arc (depth first, explicit stack). Starting at every arc
        # also yields every anterior combination: the anterior search from an arc is the posterior
        # search from the combination's first arc. A combination reached twice is expanded once.
        for a in range(n):
            if not succ[a] or not root_ok[a]:
                continue
            stack = [((a,), turn[a])]
            while stack:
                group, total = stack.pop()
                if len(group) >= 2:
                    key = frozenset(group)
                    if key in seen:
                        continue
                    seen.add(key)
                    if total >= min_turn:
                        out.append(group)
                        if len(out) >= limit:
                            return out
                if len(group) >= max_arcs:
                    continue
                for c in succ[group[-1]]:
                    if c in group:
                        continue
                    t = total + turn[c]
                    if t > max_turn:
                        continue
                    # Bidirectional verification: the new arc against every arc of the combination,
                    # both ways (each on the inner side of the other's chord and end tangents).
                    ok = True
                    for g in group[:-1]:
                        if not compat(c, g):
                            ok = False
                            break
                    if ok:
                        stack.append((group + (c,), t))
        return out

