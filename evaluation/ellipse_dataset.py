"""Labelled ellipse datasets of real photographs and their scoring with the ellipse-detection
literature's rule (as in the AAMED paper, Meng, Li et al., IEEE TIP 2020, section IV).

Layout of a dataset folder (the one of ``/work/shared/data/prasad-dev``)::

    DIR/images/<name>.jpg            the photographs (any format OpenCV reads)
    DIR/gt/gt_<name>.jpg.txt         the labels of one photograph

A label file's first line may hold the number of rows (it does in the Prasad layout); then one shape a
row, separated by tabs, spaces or commas:

- an ellipse ``xc yc a b theta``: centre, semi-axes (px) and the angle of ``a`` in radians from +x
  towards +y (x right, y down);
- a circle ``xc yc r``.

Label coordinates are **1-based** (MATLAB, as in the AAMED paper's dataset package) unless the caller
says they are 0-based; they are returned 0-based, in the detectors' convention.

Scoring (:func:`score_image`, :func:`totals`): a detection matches a label when the intersection over
union of the two filled ellipses exceeds 0.8; each label is matched at most once and each detection
at most once (a maximum one-to-one matching), so a second detection of a labelled ellipse is a false
positive; precision ``P = ΣTP / Σdetections``, recall ``R = ΣTP / Σlabels``, ``F = 2PR / (P + R)``,
the sums over the whole set.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sewerdrone.messages import Ellipse

__all__ = ["LabelledImage", "ImageScore", "Totals", "load_dataset", "read_labels", "overlap", "score_image", "totals"]

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
IOU_THRESHOLD = 0.8


@dataclass(frozen=True)
class LabelledImage:
    """One photograph and its labelled ellipses (0-based pixel coordinates)."""

    name: str
    image_path: Path
    labels: tuple[Ellipse, ...]


@dataclass(frozen=True)
class ImageScore:
    """The outcome of one image: matched pairs (detection index, label index), misses, false detections."""

    name: str
    detections: int
    labels: int
    matches: tuple[tuple[int, int], ...]
    false_detections: tuple[int, ...]
    missed_labels: tuple[int, ...]

    @property
    def true_positives(self) -> int:
        return len(self.matches)


@dataclass(frozen=True)
class Totals:
    """Precision, recall and F over a set (sums of true positives, detections and labels)."""

    images: int
    labels: int
    detections: int
    true_positives: int

    @property
    def precision(self) -> float:
        return self.true_positives / self.detections if self.detections else 0.0

    @property
    def recall(self) -> float:
        return self.true_positives / self.labels if self.labels else 0.0

    @property
    def f_measure(self) -> float:
        p, r = self.precision, self.recall
        return 2 * p * r / (p + r) if p + r > 0 else 0.0

    def as_dict(self) -> dict:
        return {"images": self.images, "labels": self.labels, "detections": self.detections,
                "true_positives": self.true_positives, "precision": self.precision, "recall": self.recall,
                "f_measure": self.f_measure}


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------


def read_labels(path: str | Path, *, one_based: bool = True) -> tuple[Ellipse, ...]:
    """The ellipses of one label file (see the module docstring), in 0-based pixel coordinates.

    Raises
    ------
    ValueError
        Naming the file and line when a row is neither an ellipse (5 numbers) nor a circle (3), a
        size is not positive, or the count on the first line disagrees with the rows.
    """
    path = Path(path)
    rows: list[list[float]] = []
    for k, line in enumerate(path.read_text().splitlines(), 1):
        text = line.replace(",", " ").split()
        if not text:
            continue
        try:
            rows.append([float(v) for v in text] + [float(k)])
        except ValueError:
            raise ValueError(f"{path}: line {k} is not numbers: {line!r}") from None
    count = None
    if rows and len(rows[0]) == 2:  # a count line (one number and the line number)
        count = rows.pop(0)[0]
        if count != int(count) or count < 0:
            raise ValueError(f"{path}: the first line must be the number of rows, got {count}")
    shift = 1.0 if one_based else 0.0
    out = []
    for r in rows:
        vals, line_no = r[:-1], int(r[-1])
        if len(vals) == 5:
            xc, yc, a, b, theta = vals
        elif len(vals) == 3:
            xc, yc, a = vals
            b, theta = a, 0.0
        else:
            raise ValueError(f"{path}: line {line_no} has {len(vals)} numbers; want 'xc yc a b theta' or 'xc yc r'")
        if not all(math.isfinite(v) for v in vals) or a <= 0 or b <= 0:
            raise ValueError(f"{path}: line {line_no}: sizes must be positive and finite, got {vals}")
        if b > a:
            a, b, theta = b, a, theta + math.pi / 2
        theta = (theta + math.pi / 2) % math.pi - math.pi / 2
        out.append(Ellipse(xc - shift, yc - shift, a, b, theta, 1.0))
    if count is not None and int(count) != len(out):
        raise ValueError(f"{path}: the first line says {int(count)} rows, the file has {len(out)}")
    return tuple(out)


def load_dataset(directory: str | Path, *, one_based: bool = True) -> list[LabelledImage]:
    """Every photograph of a dataset folder with its labels, sorted by name.

    A photograph without a label file has no labelled ellipse (its detections are all false). Raises
    ValueError naming the folder when it lacks ``images/`` or ``gt/``, or holds no photograph."""
    d = Path(directory)
    img_dir, gt_dir = d / "images", d / "gt"
    if not img_dir.is_dir() or not gt_dir.is_dir():
        raise ValueError(f"dataset {d}: want the folders images/ and gt/ (see evaluation/ellipse_dataset.py)")
    paths = sorted(p for p in img_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise ValueError(f"dataset {d}: no photographs in {img_dir}")
    out = []
    for p in paths:
        gt = gt_dir / f"gt_{p.name}.txt"
        if not gt.exists():
            gt = gt_dir / f"gt_{p.stem}.txt"
        labels = read_labels(gt, one_based=one_based) if gt.exists() else ()
        out.append(LabelledImage(p.name, p, labels))
    return out


# ---------------------------------------------------------------------------------------------
# Overlap and matching
# ---------------------------------------------------------------------------------------------


def _x_range(e: Ellipse, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The x interval of the filled ellipse on each horizontal line y (empty: lo > hi)."""
    c, s = math.cos(e.angle_rad), math.sin(e.angle_rad)
    a2, b2 = e.a_px**2, e.b_px**2
    # Implicit form A x² + B x y + C y² = 1 around the centre.
    A = c * c / a2 + s * s / b2
    B = 2 * c * s * (1 / a2 - 1 / b2)
    C = s * s / a2 + c * c / b2
    dy = y - e.cy_px
    disc = (B * dy) ** 2 - 4 * A * (C * dy * dy - 1)
    root = np.sqrt(np.maximum(disc, 0.0))
    lo = (-B * dy - root) / (2 * A) + e.cx_px
    hi = (-B * dy + root) / (2 * A) + e.cx_px
    empty = disc <= 0
    return np.where(empty, 1.0, lo), np.where(empty, 0.0, hi)


def overlap(e1: Ellipse, e2: Ellipse) -> float:
    """Intersection over union of two filled ellipses: the intersection by scan lines (exact x-ranges on
    at least 400 lines, or one per 0.2 px, across the common height), the areas πab exactly."""
    h1 = math.hypot(e1.a_px * math.sin(e1.angle_rad), e1.b_px * math.cos(e1.angle_rad))
    h2 = math.hypot(e2.a_px * math.sin(e2.angle_rad), e2.b_px * math.cos(e2.angle_rad))
    y0 = max(e1.cy_px - h1, e2.cy_px - h2)
    y1 = min(e1.cy_px + h1, e2.cy_px + h2)
    if y1 <= y0:
        return 0.0
    w1 = math.hypot(e1.a_px * math.cos(e1.angle_rad), e1.b_px * math.sin(e1.angle_rad))
    w2 = math.hypot(e2.a_px * math.cos(e2.angle_rad), e2.b_px * math.sin(e2.angle_rad))
    if max(e1.cx_px - w1, e2.cx_px - w2) >= min(e1.cx_px + w1, e2.cx_px + w2):
        return 0.0
    n = max(int(math.ceil((y1 - y0) / 0.2)), 400)
    # Lines spaced as y = y0 + (y1 − y0)(1 − cos u)/2, u uniform (midpoint rule in u): dense near the
    # ends, where the chord length has its square-root singularities.
    u = (np.arange(n) + 0.5) * (math.pi / n)
    y = y0 + (y1 - y0) * 0.5 * (1.0 - np.cos(u))
    dy = (y1 - y0) * 0.5 * np.sin(u) * (math.pi / n)
    l1, r1 = _x_range(e1, y)
    l2, r2 = _x_range(e2, y)
    inter = float((np.maximum(np.minimum(r1, r2) - np.maximum(l1, l2), 0.0) * dy).sum())
    union = math.pi * (e1.a_px * e1.b_px + e2.a_px * e2.b_px) - inter
    return min(inter / union, 1.0) if union > 0 else 0.0


def _could_overlap(d: Ellipse, g: Ellipse, threshold: float) -> bool:
    """Cheap necessary condition for IoU > threshold: areas within the threshold's ratio and centres
    closer than the larger semi-major axis."""
    ad, ag = d.a_px * d.b_px, g.a_px * g.b_px
    if min(ad, ag) < threshold * max(ad, ag):
        return False
    return math.hypot(d.cx_px - g.cx_px, d.cy_px - g.cy_px) < max(d.a_px, g.a_px)


def score_image(name: str, detections, labels, *, threshold: float = IOU_THRESHOLD) -> ImageScore:
    """Match detections to labels one to one (IoU > ``threshold``), the most matches possible (ties:
    the larger summed IoU)."""
    from scipy.optimize import linear_sum_assignment

    detections, labels = list(detections), list(labels)
    nd, ng = len(detections), len(labels)
    matches: list[tuple[int, int]] = []
    if nd and ng:
        iou = np.zeros((nd, ng))
        for i, d in enumerate(detections):
            for j, g in enumerate(labels):
                if _could_overlap(d, g, threshold):
                    iou[i, j] = overlap(d, g)
        ok = iou > threshold
        if ok.any():
            # Each match is worth 1 plus a little of its IoU: the most matches, then the best fits.
            rows, cols = linear_sum_assignment(-(ok * (1.0 + 1e-3 * iou)))
            matches = [(int(r), int(c)) for r, c in zip(rows, cols) if ok[r, c]]
    md = {m[0] for m in matches}
    mg = {m[1] for m in matches}
    return ImageScore(name, nd, ng, tuple(sorted(matches)), tuple(i for i in range(nd) if i not in md),
                      tuple(j for j in range(ng) if j not in mg))


def totals(scores) -> Totals:
    scores = list(scores)
    return Totals(len(scores), sum(s.labels for s in scores), sum(s.detections for s in scores),
                  sum(s.true_positives for s in scores))


def draw_score(image_bgr: np.ndarray, detections, labels, score: ImageScore) -> np.ndarray:
    """The photograph with its outcome drawn: matched labels green, missed labels yellow (dashed look:
    thick), false detections red, and a legend line with the counts."""
    import cv2

    vis = image_bgr.copy()

    def draw(e: Ellipse, colour, thick):
        cv2.ellipse(vis, ((float(e.cx_px), float(e.cy_px)), (2 * float(e.a_px), 2 * float(e.b_px)), math.degrees(e.angle_rad)),
                    colour, thick, cv2.LINE_AA)

    for i, _ in score.matches:
        draw(detections[i], (0, 200, 0), 1)
    for j in score.missed_labels:
        draw(labels[j], (0, 220, 255), 2)
    for i in score.false_detections:
        draw(detections[i], (0, 0, 255), 1)
    text = f"TP {score.true_positives}  miss {len(score.missed_labels)}  false {len(score.false_detections)}"
    cv2.putText(vis, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(vis, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return vis
