"""Where AAMED loses the labelled ellipses of a photo set, and what its false detections are.

For every photograph of a dataset (:mod:`evaluation.ellipse_dataset`) the detector runs with its
candidates kept after each stage (:func:`onboard.detection.aamed.candidates_by_stage`). A missed label
is charged to the stage after the last one that still held a candidate overlapping it by more than the
matching threshold (IoU 0.8):

- ``no_candidate``: no arc combination fits it (the edges, chains, arcs or grouping lost it);
- ``shape``: only fits the size rules refuse (the paper code's shape index, b/a ≥ 0.2, centre);
- ``fit_tol``: only fits whose DP vertices stray more than ``fit_tol_px``;
- ``deduped``: its fit lost the one-fit-per-cell pruning to another combination;
- ``validation``: its fits score ≤ ``t_val``;
- ``selection``: a fit of it passed validation, yet the result holds none (duplicate suppression kept
  another ellipse, or the kept one is matched to another label).

The stages are the full-resolution pass's; a label that only the half-scale pass finds
(``AamedParams.half_scale_pass``) counts as found, not as a miss.

A false detection is ``duplicate`` (IoU > 0.8 with a label another detection matched), ``near_duplicate``
(0.5–0.8 with a matched label), ``imprecise`` (0.5–0.8 with an unmatched label: a fit of it, not close
enough) or ``unlabelled`` (below 0.5 with every label: a non-ellipse, or an ellipse nobody labelled).

Outline support (where the evidence of a label is lost before any candidate): for every label of
semi-minor axis at least :data:`SUPPORT_MIN_B_PX` (smaller ones the shape index refuses anyway), the
fraction of its outline (one sample a pixel of perimeter, inside the image) with a pixel of the
full-resolution pass's Canny edges, edge chains or arcs in the sample's 3×3
(:attr:`onboard.detection.aamed.StageCandidates.pixels`); the medians over the found and over the
missed labels. On prasad-dev at 7dd4113 the missed ones keep 0.83 of their outline in edges, 0.67 in
chains and 0.52 in arcs (found: 0.94, 0.87, 0.82): the edges are there more often than the arcs.

``python -m evaluation.ellipse_diagnosis DIR [--json] [--pictures OUT]`` prints the counts, also by the
label's semi-minor axis; with ``--pictures`` each photo is drawn as by ``bench detection --pictures``
with a tag beside every miss (its cause) and every false detection (its kind): :data:`TAGS`.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections import Counter
from dataclasses import dataclass

from evaluation import ellipse_dataset as ds

log = logging.getLogger(__name__)

__all__ = ["Diagnosis", "MISS_CAUSES", "FALSE_KINDS", "TAGS", "SUPPORT_MIN_B_PX", "diagnose", "diagnose_image",
           "draw_diagnosis", "outline_support", "main"]

MISS_CAUSES = ("no_candidate", "shape", "fit_tol", "deduped", "validation", "selection")
FALSE_KINDS = ("duplicate", "near_duplicate", "imprecise", "unlabelled")
#: Semi-minor axis bins (px) of the per-size counts: below ~6.8 px the shape index refuses every ellipse.
SIZE_BINS = (0.0, 7.0, 10.0, 15.0, 25.0, 40.0, 70.0, 120.0, float("inf"))
#: The one-letter tags of the pictures: causes of misses (upper case), kinds of false detections (lower).
TAGS = {"no_candidate": "N", "shape": "S", "fit_tol": "T", "deduped": "D", "validation": "V", "selection": "X",
        "duplicate": "d", "near_duplicate": "n", "imprecise": "i", "unlabelled": "u"}
#: Labels with a smaller semi-minor axis (px) are left out of the outline support medians.
SUPPORT_MIN_B_PX = 10.0
_NEXT_LOSS = {None: "no_candidate", "fitted": "shape", "shape": "fit_tol", "fit_tol": "deduped", "deduped": "validation",
              "validated": "selection"}


@dataclass(frozen=True)
class Diagnosis:
    """Counts over a set: misses by cause, false detections by kind, and both by size.

    ``labels_by_size`` / ``found_by_size`` / ``misses_by_size`` are keyed ``"lo-hi"`` (semi-minor px);
    ``outline_support`` is ``{"found" | "missed": {"labels": n, "edges" | "chains" | "arcs": median}}``
    (:func:`outline_support`, labels of semi-minor axis ≥ :data:`SUPPORT_MIN_B_PX`; NaN when n is 0)."""

    totals: ds.Totals
    misses: dict
    false_detections: dict
    labels_by_size: dict
    found_by_size: dict
    misses_by_size: dict
    stage_counts: dict
    outline_support: dict

    def as_dict(self) -> dict:
        return {**self.totals.as_dict(), "misses": self.misses, "false_detections": self.false_detections,
                "labels_by_size": self.labels_by_size, "found_by_size": self.found_by_size,
                "misses_by_size": self.misses_by_size, "stage_counts": self.stage_counts,
                "outline_support": self.outline_support}


def _size_key(b: float) -> str:
    for lo, hi in zip(SIZE_BINS[:-1], SIZE_BINS[1:]):
        if lo <= b < hi:
            return f"{lo:g}-{hi:g}"
    return f"{SIZE_BINS[-2]:g}-inf"


def outline_support(pixels, e) -> float:
    """The fraction of ellipse ``e``'s outline (one sample a pixel of perimeter, at least 16; those
    inside the image) with a True pixel of ``pixels`` ((H, W) bool) in the sample's 3×3; 0 when no
    sample is inside."""
    import math

    import numpy as np

    pixels = np.asarray(pixels, dtype=bool)
    h, w = pixels.shape
    a, b = e.a_px, e.b_px
    n = max(16, int(round(math.pi * (3 * (a + b) - math.sqrt((3 * a + b) * (a + 3 * b))))))
    t = np.arange(n) * (2 * math.pi / n)
    c, s = math.cos(e.angle_rad), math.sin(e.angle_rad)
    x = np.rint(e.cx_px + c * a * np.cos(t) - s * b * np.sin(t)).astype(np.intp)
    y = np.rint(e.cy_px + s * a * np.cos(t) + c * b * np.sin(t)).astype(np.intp)
    inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    if not inside.any():
        return 0.0
    x, y = x[inside], y[inside]
    near = np.zeros(len(x), dtype=bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            xx, yy = x + dx, y + dy
            ok = (xx >= 0) & (xx < w) & (yy >= 0) & (yy < h)
            near[ok] |= pixels[yy[ok], xx[ok]]
    return float(near.mean())


def _best_iou(cands, g) -> float:
    best = 0.0
    for e in cands:
        if ds._could_overlap(e, g, ds.IOU_THRESHOLD):
            best = max(best, ds.overlap(e, g))
    return best


def diagnose_image(gray, labels, params=None, *, name: str = "") -> tuple[ds.ImageScore, list[str], list[str], dict]:
    """One photograph: its score, the cause of each missed label (in ``score.missed_labels`` order), the
    kind of each false detection (in ``score.false_detections`` order) and the candidate counts by stage."""
    return _diagnose_image(gray, labels, params, name)[:4]


def _diagnose_image(gray, labels, params, name):
    from onboard.detection.aamed import STAGES, candidates_by_stage, detect_ellipses

    sc_all = candidates_by_stage(gray, params)
    # the detections scored are the detector's own, as the bench scores them (the C kernel where it is
    # built); the stages that account for a miss are the Python stages' of the same image, whose
    # validation can differ from the kernel's by a borderline score (one ellipse in the 8-photo fixture)
    found = list(detect_ellipses(gray, params).ellipses)
    score = ds.score_image(name, found, labels)
    causes = []
    for j in score.missed_labels:
        last = None
        for stage in STAGES:
            if _best_iou(sc_all.by_stage[stage], labels[j]) > ds.IOU_THRESHOLD:
                last = stage
            else:
                break
        causes.append(_NEXT_LOSS[last])
    matched = {m[1] for m in score.matches}
    kinds = []
    for i in score.false_detections:
        e = found[i]
        ious = [ds.overlap(e, g) if ds._could_overlap(e, g, 0.5) else 0.0 for g in labels]
        best = max(ious, default=0.0)
        j = ious.index(best) if ious else -1
        if best > ds.IOU_THRESHOLD:
            kinds.append("duplicate")
        elif best > 0.5:
            kinds.append("near_duplicate" if j in matched else "imprecise")
        else:
            kinds.append("unlabelled")
    counts = dict(sc_all.counts, **{k: len(v) for k, v in sc_all.by_stage.items()})
    support = [{k: outline_support(m, g) for k, m in sc_all.pixels.items()} for g in labels]
    return score, causes, kinds, counts, found, support


def draw_diagnosis(image_bgr, detections, labels, score: ds.ImageScore, causes, kinds):
    """:func:`evaluation.ellipse_dataset.draw_score` with each miss tagged by its cause and each false
    detection by its kind (:data:`TAGS`), the tag at the ellipse's top."""
    import math

    import cv2

    vis = ds.draw_score(image_bgr, detections, labels, score)

    def tag(e, text, colour):
        top = (int(e.cx_px), int(e.cy_px - math.hypot(e.a_px * math.sin(e.angle_rad), e.b_px * math.cos(e.angle_rad))) - 2)
        cv2.putText(vis, text, top, cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(vis, text, top, cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)

    for j, c in zip(score.missed_labels, causes):
        tag(labels[j], TAGS[c], (0, 220, 255))
    for i, k in zip(score.false_detections, kinds):
        tag(detections[i], TAGS[k], (0, 0, 255))
    return vis


def diagnose(items, params=None, *, progress=None, pictures=None) -> Diagnosis:
    """:func:`diagnose_image` over labelled photographs (:func:`evaluation.ellipse_dataset.load_dataset`);
    with ``pictures`` (a folder, made if missing) each photo drawn by :func:`draw_diagnosis` as PNG."""
    from pathlib import Path

    import cv2

    if pictures is not None:
        Path(pictures).mkdir(parents=True, exist_ok=True)

    scores, misses, false_kinds = [], Counter(), Counter()
    labels_by, found_by, misses_by = Counter(), Counter(), {}
    stage_counts: Counter = Counter()
    supports: dict = {"found": [], "missed": []}
    for k, it in enumerate(items):
        colour = cv2.imread(str(it.image_path), cv2.IMREAD_COLOR)
        if colour is None:
            log.warning("unreadable photograph %s", it.image_path)
            continue
        gray = cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY)
        score, causes, kinds, counts, found, support = _diagnose_image(gray, it.labels, params, it.name)
        if pictures is not None:
            cv2.imwrite(str(Path(pictures) / f"{Path(it.name).stem}.png"), draw_diagnosis(colour, found, it.labels, score, causes, kinds))
        scores.append(score)
        misses.update(causes)
        false_kinds.update(kinds)
        stage_counts.update(counts)
        missed = dict(zip(score.missed_labels, causes))
        for j, g in enumerate(it.labels):
            key = _size_key(g.b_px)
            labels_by[key] += 1
            if j in missed:
                misses_by.setdefault(key, Counter())[missed[j]] += 1
            else:
                found_by[key] += 1
            if g.b_px >= SUPPORT_MIN_B_PX:
                supports["missed" if j in missed else "found"].append(support[j])
        if progress is not None and ((k + 1) % 25 == 0 or k + 1 == len(items)):
            progress(f"  {k + 1}/{len(items)} photos")
    order = [_size_key(lo) for lo in SIZE_BINS[:-1]]
    return Diagnosis(ds.totals(scores), {c: misses[c] for c in MISS_CAUSES}, {c: false_kinds[c] for c in FALSE_KINDS},
                     {k: labels_by[k] for k in order}, {k: found_by[k] for k in order},
                     {k: {c: misses_by.get(k, Counter())[c] for c in MISS_CAUSES} for k in order}, dict(stage_counts),
                     {kind: _support_medians(rows) for kind, rows in supports.items()})


def _support_medians(rows: list) -> dict:
    import math

    import numpy as np

    out: dict = {"labels": len(rows)}
    for key in ("edges", "chains", "arcs"):
        out[key] = float(np.median([r[key] for r in rows])) if rows else math.nan
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m evaluation.ellipse_diagnosis", description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", help="a folder with images/ and gt/ (evaluation/ellipse_dataset.py)")
    ap.add_argument("--zero-based", action="store_true", help="the labels are 0-based (default 1-based, as MATLAB)")
    ap.add_argument("--json", action="store_true", help="print the counts as JSON")
    ap.add_argument("--pictures", metavar="OUT", default=None, help="draw each photo with its tagged misses and false detections into OUT")
    args = ap.parse_args(argv)
    try:
        items = ds.load_dataset(args.dataset, one_based=not args.zero_based)
    except ValueError as exc:
        print(exc, file=sys.stderr)
        return 2
    d = diagnose(items, progress=lambda m: print(m, file=sys.stderr, flush=True), pictures=args.pictures)
    if args.json:
        print(json.dumps(d.as_dict(), indent=1))
        return 0
    t = d.totals
    print(f"F {t.f_measure:.3f} (P {t.precision:.3f}, R {t.recall:.3f}): {t.true_positives} of {t.labels} labels, "
          f"{t.detections} detections")
    print("missed labels by cause:", ", ".join(f"{k} {v}" for k, v in d.misses.items()))
    print("false detections by kind:", ", ".join(f"{k} {v}" for k, v in d.false_detections.items()))
    print("by semi-minor axis (px): labels / found / misses by cause")
    for k in d.labels_by_size:
        m = d.misses_by_size[k]
        print(f"  {k:>8}: {d.labels_by_size[k]:4d} / {d.found_by_size[k]:4d} / " + ", ".join(f"{c} {m[c]}" for c in MISS_CAUSES if m[c]))
    print("candidates summed over the photos:", ", ".join(f"{k} {v}" for k, v in d.stage_counts.items()))
    print(f"outline support (median, labels of b >= {SUPPORT_MIN_B_PX:g} px): " + "; ".join(
        f"{kind} {v['labels']}: edges {v['edges']:.2f}, chains {v['chains']:.2f}, arcs {v['arcs']:.2f}" for kind, v in d.outline_support.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
