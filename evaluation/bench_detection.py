"""``sewerdrone bench detection``: speed and accuracy of AAMED (and the contour baseline), on the
simulator's frames and on labelled photographs.

Frames come from the simulator's tracking renderer (``sim.cameras.TrackingRenderer``) over
``sim.scenario.random_scenario`` worlds, or with ``--synthetic`` over plain streets with a painted
lid in a frame ring and painted distractors (:func:`evaluation.synth_images.random_marked_street`).
Start positions cover 1–6 m behind a shaft and ±3 m aside at 2 m altitude. Per frame: the whole
per-frame detection of the AAMED path as the detection node runs it (undistortion, ground mask and
ellipses, manhole filter, tracker), timed in total and by stage (one thread), the contour baseline's
time on the same undistorted image, and the manholes each yields after the metric filter, matched to
the true shaft openings with the ellipse literature's protocol (overlap ratio > 0.8; duplicates are
false positives). Goal error: the map distance of the true-centre estimate and of the thesis's
ellipse-centre back-projection from the true centre. ``--goal-accuracy`` adds the tracked goal over
a grid of start positions; ``--photos DIR`` runs AAMED on photographs (timed at their own size and
resized to 640×480) and writes overlays (not scored). ``--dataset DIR`` (repeatable) scores AAMED on
labelled photographs with the AAMED paper's rule (:mod:`evaluation.ellipse_dataset`) and times it
per photo at 640×480, and also scores the even- and odd-indexed photos apart (``halves``: a change
tuned on the set should help both, a guard against overfitting); ``--pictures OUT`` draws each photo's misses and false detections;
``--diagnose`` charges each missed label to the stage that lost it and sorts the false detections by
kind (:mod:`evaluation.ellipse_diagnosis`).
``aamed_native`` says whether AAMED ran its C kernel or the slower Python/OpenCV fallback,
``manhole_native`` the same of the undistortion's remap and the manhole filter's darkness test (their
OpenCV and NumPy fallbacks give the same pixels and ratios).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=None,
                        help="number of simulator frames (default 200; with --dataset none unless given)")
    parser.add_argument("--dataset", metavar="DIR", action="append", default=[],
                        help="score AAMED on a labelled photo set (images/ and gt/, see evaluation/ellipse_dataset.py); repeatable")
    parser.add_argument("--zero-based", action="store_true", help="the --dataset labels are 0-based (default: 1-based, as MATLAB)")
    parser.add_argument("--pictures", metavar="OUT", default=None,
                        help="with --dataset: write each photo with its misses (yellow) and false detections (red) to OUT")
    parser.add_argument("--diagnose", action="store_true",
                        help="with --dataset: misses by the stage that lost them, false detections by kind, by size (evaluation/ellipse_diagnosis.py)")
    parser.add_argument("--time-reps", type=int, default=3, metavar="N",
                        help="with --dataset: timed runs per photo at 640×480 (the median counts; default 3)")
    parser.add_argument("--seed", type=int, default=0, help="random seed")
    parser.add_argument("--synthetic", action="store_true", help="plain streets with a painted lid and distractors (evaluation.synth_images), not random scenarios")
    parser.add_argument("--goal-accuracy", action="store_true", help="also measure the tracked goal's error over a grid of start positions")
    parser.add_argument("--photos", metavar="DIR", default=None, help="run AAMED on the photographs in DIR and write overlays")
    parser.add_argument("--out", metavar="DIR", default="bench-detect-out", help="where --photos writes its overlays")
    parser.add_argument("--no-memory", action="store_true", help="skip the memory probe (a child process)")
    parser.add_argument("--synthetic-ellipses", type=int, default=100, metavar="N",
                        help="also score both detectors on N synthesized images of known ellipses (default 100, 0 = skip)")


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------
# Scenes
# ---------------------------------------------------------------------------------------------


class _Source:
    """Frames with truth: each shaft's opening and frame-ring ellipses in the undistorted image."""

    def __init__(self, synthetic: bool, seed: int) -> None:
        import numpy as np

        from onboard.detection.undistort import Undistorter
        from sim.cameras import tracking_camera_info

        self.rng = np.random.default_rng(seed)
        self.seed = seed
        self.use_sim = not synthetic
        self.camera_info = tracking_camera_info()
        self.undistorter = Undistorter(self.camera_info)
        self._world_index = -1
        self._world: Any = None
        self._manholes: tuple = ()
        self._renderer: Any = None

    @property
    def name(self) -> str:
        return "sim" if self.use_sim else "synthetic"

    def world(self, index: int) -> None:
        if index == self._world_index:
            return
        self._world_index = index
        from sim.cameras import TrackingRenderer

        if self.use_sim:
            from sim.scenario import random_scenario

            self._world = random_scenario(self.seed * 1000 + index)
        else:
            from evaluation.synth_images import random_marked_street

            street = random_marked_street(self.rng, seed=index)
            self._world, self._manholes = street.world, street.manholes
        self._renderer = TrackingRenderer(self._world, self.camera_info, seed=index)

    def shafts(self) -> list[tuple[tuple[float, float], float, float]]:
        """(centre_xy_m, opening diameter, frame outer diameter) of every shaft in the world."""
        if self.use_sim:
            return [(tuple(s.center_xy_m), 2 * s.opening_radius_m, 2 * (s.opening_radius_m + s.rim_width_m)) for s in self._world.shafts]
        return [(d.center_xy_m, d.diameter_m, d.diameter_m + 2 * d.ring_m) for d in self._manholes]

    def render(self, T_map_optical):
        return self._renderer.render(T_map_optical)

    def pose(self, shaft_xy, dx: float, dy: float, yaw: float):
        import numpy as np

        from evaluation.synth_images import pose_T_map_optical

        c, s = math.cos(yaw), math.sin(yaw)
        pos = np.array([shaft_xy[0] - (c * dx - s * dy), shaft_xy[1] - (s * dx + c * dy), 2.0])
        return pose_T_map_optical(self.camera_info, pos, yaw), pos

    def truth(self, T) -> list[dict]:
        """Visible shafts: their ellipses (opening, frame) and centres, for this pose."""
        from evaluation.synth_images import disc_truth

        K = self.undistorter.K_undistorted
        w, h = self.undistorter.width, self.undistorter.height
        out = []
        for center, d_open, d_frame in self.shafts():
            try:
                e_open, c_px = disc_truth(center, d_open, K, T)
                e_frame, _ = disc_truth(center, d_frame, K, T)
            except ValueError:
                continue
            if e_open.cx_px - e_open.a_px < 2 or e_open.cx_px + e_open.a_px > w - 2:
                continue
            if e_open.cy_px - e_open.a_px < 2 or e_open.cy_px + e_open.a_px > h - 2:
                continue
            if e_open.b_px < 4.0:
                continue  # below any detector's size limit
            out.append({"center": center, "ellipses": (e_open, e_frame), "center_px": c_px})
        return out


def overlap_ratio(e1, e2) -> float:
    """area(E1 ∩ E2) / area(E1 ∪ E2) of two filled ellipses (one definition:
    :func:`evaluation.ellipse_dataset.overlap`)."""
    from evaluation.ellipse_dataset import overlap

    return overlap(e1, e2)


def _match(manholes, truth: list[dict]) -> tuple[int, int, list[tuple[Any, dict]]]:
    """(true positives, false positives, matched pairs) with the overlap > 0.8 protocol."""
    used: set[int] = set()
    tp = fp = 0
    pairs = []
    for m in manholes:
        hit = None
        for i, t in enumerate(truth):
            if i in used:
                continue
            if any(overlap_ratio(m.ellipse, e) > 0.8 for e in t["ellipses"]):
                hit = i
                break
        if hit is None:
            fp += 1
        else:
            used.add(hit)
            tp += 1
            pairs.append((m, truth[hit]))
    return tp, fp, pairs


def _synthetic_ellipse_images(n: int, rng) -> list:
    """Images (480×640 uint8) with known ellipses: filled or stroked (2 px), 1–5 per image, semi-minor axes
    8–100 px, axis ratios 0.3–1, on a smooth textured background with lines, rectangles (some of
    them occluding), and noise σ 1–5. Returns ``[(image, [Ellipse, ...]), ...]``."""
    import cv2
    import numpy as np

    from sewerdrone.messages import Ellipse

    out = []
    for _ in range(n):
        h, w = 480, 640
        bg = cv2.GaussianBlur(rng.normal(0, 1, (h // 8, w // 8)), (0, 0), 2)
        img = np.clip(128 + 40 * cv2.resize(bg / (np.abs(bg).max() + 1e-9), (w, h)), 0, 255).astype(np.uint8)
        for _ in range(int(rng.integers(2, 6))):  # clutter: lines
            p0 = tuple(int(v) for v in rng.integers(0, (w, h)))
            p1 = tuple(int(v) for v in rng.integers(0, (w, h)))
            cv2.line(img, p0, p1, int(rng.integers(0, 255)), int(rng.integers(1, 4)), cv2.LINE_AA)
        truth = []
        for _ in range(int(rng.integers(1, 6))):
            b = float(rng.uniform(8, 100))
            a = b / float(rng.uniform(0.3, 1.0))
            a = min(a, 220.0)
            e = Ellipse(float(rng.uniform(a * 0.5, w - a * 0.5)), float(rng.uniform(b * 0.5, h - b * 0.5)), a, b, float(rng.uniform(-1.57, 1.57)), 1.0)
            if any(math.hypot(e.cx_px - t.cx_px, e.cy_px - t.cy_px) < 0.5 * (e.a_px + t.a_px) for t in truth):
                continue
            s = 16
            thick = -1 if rng.random() < 0.6 else 2
            value = int(rng.integers(0, 90)) if rng.random() < 0.5 else int(rng.integers(170, 255))
            cv2.ellipse(img, (int(e.cx_px * s), int(e.cy_px * s)), (int(e.a_px * s), int(e.b_px * s)), math.degrees(e.angle_rad), 0, 360, value, thick, cv2.LINE_AA, 4)
            truth.append(e)
        for _ in range(int(rng.integers(0, 3))):  # rectangles, some over the ellipses (occlusion)
            x0, y0 = (int(v) for v in rng.integers(0, (w, h)))
            cv2.rectangle(img, (x0, y0), (x0 + int(rng.integers(20, 90)), y0 + int(rng.integers(20, 90))), int(rng.integers(0, 255)), -1)
        sigma = float(rng.uniform(1, 5))
        img = np.clip(img + rng.normal(0, sigma, img.shape), 0, 255).astype(np.uint8)
        out.append((img, truth))
    return out


def _ellipse_prf(images) -> dict:
    """Ellipse-level precision/recall/F (overlap > 0.8; duplicates are false positives) and time."""
    from onboard.detection.aamed import detect_ellipses
    from onboard.detection.contour import detect_ellipses_contour

    out = {}
    for algo in ("aamed", "contour"):
        tp = ndet = ngt = 0
        ts = []
        for img, truth in images:
            t0 = time.perf_counter()
            res = detect_ellipses(img) if algo == "aamed" else detect_ellipses_contour(img)
            ts.append((time.perf_counter() - t0) * 1e3)
            used: set[int] = set()
            for e in res.ellipses:
                for i, t in enumerate(truth):
                    if i not in used and overlap_ratio(e, t) > 0.8:
                        used.add(i)
                        tp += 1
                        break
            ndet += len(res.ellipses)
            ngt += len(truth)
        p = tp / ndet if ndet else 0.0
        r = tp / ngt if ngt else 0.0
        out[f"synth_ellipses_{algo}_precision"] = p
        out[f"synth_ellipses_{algo}_recall"] = r
        out[f"synth_ellipses_{algo}_f1"] = 2 * p * r / (p + r) if p + r else 0.0
        out[f"synth_ellipses_{algo}_ms_p50"] = _pct(ts, 50)
    out["synth_ellipses_images"] = len(images)
    out["synth_ellipses_ground_truth"] = sum(len(t) for _, t in images)
    return out


def _pct(values, q: float) -> float:
    import numpy as np

    return float(np.percentile(values, q)) if len(values) else math.nan


# ---------------------------------------------------------------------------------------------
# The benchmark
# ---------------------------------------------------------------------------------------------


def _bench_frames(src: _Source, n_frames: int) -> tuple[dict, list]:
    """Per frame, AAMED's path as it flies (``detect_manholes``: undistortion, ground mask and ellipses,
    the manhole filter; then the tracker's update, as the detection node does), timed as a whole and
    by stage; the contour baseline on the same undistorted image, with the same filter."""
    import numpy as np

    from onboard.detection.aamed import detect_ellipses
    from onboard.detection.contour import detect_ellipses_contour
    from onboard.detection.manhole import ManholeParams, detect_manholes, filter_manholes
    from onboard.detection.tracking import ManholeTracker
    from sewerdrone.geometry import back_project

    params = ManholeParams()
    K = src.undistorter.K_undistorted
    times = {"aamed": [], "contour": []}
    cpu = {"aamed": [], "contour": []}
    split: dict[str, list[float]] = {"undistort": [], "ellipses": [], "filter": [], "tracker": [], "total": []}
    pipe_cpu: list[float] = []
    aamed_cpu: list[float] = []
    counts = {a: {"tp": 0, "fp": 0, "gt": 0} for a in times}
    err_true: list[float] = []
    err_ell: list[float] = []
    kept_frames = []
    rng = src.rng
    frames_per_world = 10
    tracker = ManholeTracker()
    for i in range(n_frames):
        if i % frames_per_world == 0:
            tracker = ManholeTracker()  # a new world: a new flight
        src.world(i // frames_per_world)
        shafts = src.shafts()
        if not shafts:
            continue
        center = shafts[int(rng.integers(len(shafts)))][0]
        T, _ = src.pose(center, float(rng.uniform(1.0, 6.0)), float(rng.uniform(-3.0, 3.0)), float(rng.uniform(-0.3, 0.3)))
        raw = src.render(T)
        truth = src.truth(T)
        # AAMED: the whole per-frame detection.
        t0, c0 = time.perf_counter(), time.thread_time()
        res = detect_manholes(raw, src.camera_info, T, undistorter=src.undistorter, params=params)
        t1 = time.perf_counter()
        tracker.update(res.manholes, i * 33_000_000)
        t2, c2 = time.perf_counter(), time.thread_time()
        tm = res.timings_ms
        split["undistort"].append(tm.get("undistort", 0.0))
        split["ellipses"].append(tm.get("detect", 0.0))
        split["filter"].append(tm.get("filter", 0.0))
        split["tracker"].append((t2 - t1) * 1e3)
        split["total"].append((t2 - t0) * 1e3)
        pipe_cpu.append((c2 - c0) * 1e3)
        times["aamed"].append(tm.get("detect", 0.0))
        img = res.undistorted
        if len(kept_frames) < 400:
            kept_frames.append(img)
        per_algo = {"aamed": res.manholes}
        # The ellipse stage alone again, in thread CPU time (a busy machine inflates wall time).
        c0 = time.thread_time()
        detect_ellipses(img, params.aamed)
        aamed_cpu.append((time.thread_time() - c0) * 1e3)
        t0, c0 = time.perf_counter(), time.thread_time()
        found = detect_ellipses_contour(img, params=params.contour)
        times["contour"].append((time.perf_counter() - t0) * 1e3)
        cpu["contour"].append((time.thread_time() - c0) * 1e3)
        per_algo["contour"], _ = filter_manholes(found.ellipses, K, T, params=params, image=img)
        for algo, manholes in per_algo.items():
            tp, fp, pairs = _match(manholes, truth)
            counts[algo]["tp"] += tp
            counts[algo]["fp"] += fp
            counts[algo]["gt"] += len(truth)
            if algo == "aamed":
                for m, t in pairs:
                    cx, cy = t["center"]
                    err_true.append(1e3 * math.hypot(m.center_map_m[0] - cx, m.center_map_m[1] - cy))
                    hit = back_project((m.ellipse.cx_px, m.ellipse.cy_px), K, T, 0.0)
                    if hit:
                        err_ell.append(1e3 * math.hypot(hit.point_map_m[0] - cx, hit.point_map_m[1] - cy))
        if (i + 1) % 20 == 0:
            _progress(f"  {i + 1}/{n_frames} frames: per-frame detection median {np.median(split['total']):.2f} ms "
                      f"(AAMED {np.median(times['aamed']):.2f} ms), contour {np.median(times['contour']):.2f} ms")
    out: dict[str, Any] = {"frames": len(times["aamed"]), "source": src.name, "undistort_ms_p50": _pct(split["undistort"], 50)}
    for algo, ts in times.items():
        p50 = _pct(ts, 50)
        out[f"{algo}_ms_p50"] = p50
        out[f"{algo}_ms_median"] = p50
        out[f"{algo}_ms_p95"] = _pct(ts, 95)
        out[f"{algo}_fps"] = 1e3 / p50 if p50 > 0 else math.nan
        c = counts[algo]
        prec = c["tp"] / (c["tp"] + c["fp"]) if c["tp"] + c["fp"] else 0.0
        rec = c["tp"] / c["gt"] if c["gt"] else 0.0
        f1 = 2 * prec * rec / (prec + rec) if prec + rec else 0.0
        prefix = "" if algo == "aamed" else "contour_"
        out[f"{prefix}precision"] = prec
        out[f"{prefix}recall"] = rec
        out[f"{prefix}f1"] = f1
        out[f"{algo}_true_positives"] = c["tp"]
        out[f"{algo}_false_positives"] = c["fp"]
        out[f"{algo}_ground_truth"] = c["gt"]
    out["contour_cpu_ms_p50"] = _pct(cpu["contour"], 50)  # CPU time: less sensitive to a busy machine
    out["aamed_cpu_ms_p50"] = _pct(aamed_cpu, 50)
    out["aamed_cpu_fps"] = 1e3 / out["aamed_cpu_ms_p50"] if out["aamed_cpu_ms_p50"] > 0 else math.nan
    # The whole per-frame detection of the AAMED path (what the detection node does per frame).
    out["pipeline_ms_p50"] = _pct(split["total"], 50)
    out["pipeline_ms_p95"] = _pct(split["total"], 95)
    out["pipeline_cpu_ms_p50"] = _pct(pipe_cpu, 50)
    out["pipeline_fps"] = 1e3 / out["pipeline_ms_p50"] if out["pipeline_ms_p50"] > 0 else math.nan
    out["pipeline_split_ms_p50"] = {k: _pct(v, 50) for k, v in split.items()}
    out["center_error_mm_true"] = _pct(err_true, 50)
    out["center_error_mm_true_p95"] = _pct(err_true, 95)
    out["center_error_mm_ellipse"] = _pct(err_ell, 50)
    out["center_error_mm_ellipse_p95"] = _pct(err_ell, 95)
    return out, kept_frames


def _goal_accuracy(src: _Source, frames_per_start: int = 5) -> dict:
    import numpy as np

    from onboard.detection.manhole import detect_manholes
    from onboard.detection.tracking import ManholeTracker

    errors: list[float] = []
    errors_inner: list[float] = []
    starts = found = 0
    for wi in range(3):
        src.world(10_000 + wi)
        for center, _, _ in src.shafts()[:1]:
            for dx in (1.0, 2.0, 3.0, 4.0, 5.0, 6.0):
                for dy in (-3.0, -1.5, 0.0, 1.5, 3.0):
                    starts += 1
                    tracker = ManholeTracker()
                    T, _ = src.pose(center, dx, dy, 0.0)
                    for k in range(frames_per_start):
                        res = detect_manholes(src.render(T), src.camera_info, T, undistorter=src.undistorter)
                        tracker.update(res.manholes, k)
                    tracks = [t for t in tracker.tracks(confirmed_only=True)]
                    near = [t for t in tracks if math.hypot(t.center_map_m[0] - center[0], t.center_map_m[1] - center[1]) < 0.3]
                    if not near:
                        continue
                    found += 1
                    t = near[0]
                    e = math.hypot(t.center_map_m[0] - center[0], t.center_map_m[1] - center[1])
                    errors.append(e)
                    if dx <= 4.0 and abs(dy) <= 1.5:
                        errors_inner.append(e)
        _progress(f"  goal accuracy: world {wi + 1}/3, {found}/{starts} starts with a confirmed goal")
    return {
        "goal_error_p95_m": _pct(errors, 95),
        "goal_error_p50_m": _pct(errors, 50),
        "goal_error_max_m": float(np.max(errors)) if errors else math.nan,
        "goal_error_p95_m_x1_4_y1_5": _pct(errors_inner, 95),
        "goal_found_fraction": found / starts if starts else 0.0,
        "goal_starts": starts,
    }


def _status_mb(field: str) -> float:
    import re

    with open("/proc/self/status") as f:
        m = re.search(field + r":\s+(\d+)", f.read())
    return int(m.group(1)) / 1024.0 if m else math.nan


def _memory_probe(path: str) -> dict:
    """Child process: peak RSS above the interpreter with its libraries loaded while AAMED runs over
    the frames in ``path`` (Linux: the high-water mark is reset after the imports and one warm-up
    frame; the frames' own bytes are subtracted)."""
    import cv2
    import numpy as np
    import scipy.spatial  # noqa: F401  (the detector's library: part of the baseline)

    cv2.setNumThreads(1)
    from onboard.detection import aamed

    frames = np.load(path)
    aamed.detect_ellipses(frames[0])
    base = _status_mb("VmRSS")
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # reset VmHWM to the current RSS
    except OSError:
        pass
    for f in frames:
        aamed.detect_ellipses(f)
    peak = _status_mb("VmHWM")
    return {"interpreter_rss_mb": base, "detector_peak_rss_mb": max(0.0, peak - base)}


def _memory(frames: list) -> dict:
    """Run :func:`_memory_probe` in a fresh interpreter (so the benchmark's own memory is not counted)."""
    import subprocess
    import tempfile

    import numpy as np

    with tempfile.TemporaryDirectory() as d:
        path = str(Path(d) / "frames.npy")
        np.save(path, np.array(frames[:50]))
        code = f"import json; from evaluation.bench_detection import _memory_probe; print(json.dumps(_memory_probe({path!r})))"
        try:
            proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
        except subprocess.TimeoutExpired:
            return {"memory_probe": "timed out"}
    if proc.returncode != 0:
        return {"memory_probe": f"failed: {proc.stderr.strip().splitlines()[-1:]}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _time_aamed(gray, reps: int = 20) -> tuple[Any, float, float]:
    """(result, median wall ms, median thread CPU ms) of AAMED on ``gray`` (one warm-up call first)."""
    import numpy as np

    from onboard.detection.aamed import detect_ellipses

    res = detect_ellipses(gray)
    ts, cpu = [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.thread_time()
        detect_ellipses(gray)
        ts.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.thread_time() - c0) * 1e3)
    return res, float(np.median(ts)), float(np.median(cpu))


def _photos(directory: str, out_dir: str) -> dict:
    """AAMED on every photograph in ``directory``: at its own size and resized to 640×480 (the size
    the speed target is stated at), with overlays of the native-size detections."""
    import cv2
    import numpy as np

    paths = sorted(p for p in Path(directory).iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png", ".bmp"))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    per = {}
    for p in paths:
        gray = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            _progress(f"  {p.name}: not an image, skipped")
            continue
        res, ms, cpu = _time_aamed(gray)
        g640 = gray if gray.shape == (480, 640) else cv2.resize(gray, (640, 480), interpolation=cv2.INTER_AREA)
        res640, ms640, cpu640 = _time_aamed(g640)
        vis = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
        for e in res.ellipses:
            cv2.ellipse(vis, ((e.cx_px, e.cy_px), (2 * e.a_px, 2 * e.b_px), math.degrees(e.angle_rad)), (0, 0, 255), 2, cv2.LINE_AA)
        cv2.imwrite(str(out / f"{p.stem}_aamed.png"), vis)
        per[p.name] = {"ms_median": ms, "cpu_ms_median": cpu, "ellipses": len(res.ellipses), "size": f"{gray.shape[1]}x{gray.shape[0]}",
                       "ms_median_640": ms640, "cpu_ms_median_640": cpu640, "ellipses_640": len(res640.ellipses)}
        _progress(f"  {p.name} ({gray.shape[1]}×{gray.shape[0]}): {len(res.ellipses)} ellipses, {ms:.2f} ms median ({cpu:.2f} ms CPU); "
                  f"at 640×480: {len(res640.ellipses)} ellipses, {ms640:.2f} ms ({cpu640:.2f} ms CPU)")
    out_d = {"photos": per, "photos_overlays": str(out)}
    # Wall time and the thread's CPU time (less sensitive to a busy machine), medians over the photos.
    for key, field in (("photos_ms_median", "ms_median"), ("photos_cpu_ms_median", "cpu_ms_median"),
                       ("photos_640_ms_median", "ms_median_640"), ("photos_640_cpu_ms_median", "cpu_ms_median_640")):
        out_d[key] = float(np.median([v[field] for v in per.values()])) if per else math.nan
    out_d["photos_640_ms_max"] = float(max(v["ms_median_640"] for v in per.values())) if per else math.nan
    return out_d


def _diagnosis_tags() -> dict:
    from evaluation.ellipse_diagnosis import TAGS

    return TAGS


def _dataset(directory: str, *, one_based: bool, pictures: str | None, reps: int) -> dict:
    """AAMED (default parameters) on a labelled photo set: P, R and F with the AAMED paper's rule
    (:mod:`evaluation.ellipse_dataset`), each photo detected at its own size; the time per photo
    resized to 640×480 (the tracking camera's size; median of ``reps`` runs after a warm-up); the
    same totals of the even- and of the odd-indexed photos (``halves``, indices in the set's order by
    name); with ``pictures`` an image per photo with its misses and false detections drawn."""
    import cv2
    import numpy as np

    from evaluation import ellipse_dataset as ds
    from onboard.detection.aamed import detect_ellipses

    items = ds.load_dataset(directory, one_based=one_based)
    name = Path(directory).resolve().name
    out_dir = None
    if pictures is not None:
        out_dir = Path(pictures) / name
        out_dir.mkdir(parents=True, exist_ok=True)
    scores, parity = [], []  # parity: the photo's index in the set (sorted by name) mod 2
    wall, cpu, native_ms = [], [], []
    unreadable = []
    t_start = time.perf_counter()
    for k, item in enumerate(items):
        colour = cv2.imread(str(item.image_path), cv2.IMREAD_COLOR)
        if colour is None:
            unreadable.append(item.name)
            continue
        gray = cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY)
        t0 = time.perf_counter()
        found = detect_ellipses(gray).ellipses
        native_ms.append((time.perf_counter() - t0) * 1e3)
        score = ds.score_image(item.name, found, item.labels)
        scores.append(score)
        parity.append(k % 2)
        g640 = gray if gray.shape == (480, 640) else cv2.resize(gray, (640, 480), interpolation=cv2.INTER_LINEAR)
        detect_ellipses(g640)  # warm-up (buffers sized for this image)
        ts, cs = [], []
        for _ in range(max(reps, 1)):
            t0, c0 = time.perf_counter(), time.thread_time()
            detect_ellipses(g640)
            ts.append((time.perf_counter() - t0) * 1e3)
            cs.append((time.thread_time() - c0) * 1e3)
        wall.append(float(np.median(ts)))
        cpu.append(float(np.median(cs)))
        if out_dir is not None:
            cv2.imwrite(str(out_dir / f"{Path(item.name).stem}.png"), ds.draw_score(colour, found, item.labels, score))
        if (k + 1) % 25 == 0 or k + 1 == len(items):
            t = ds.totals(scores)
            _progress(f"  {name}: {k + 1}/{len(items)} photos, F {t.f_measure:.3f} (P {t.precision:.3f}, R {t.recall:.3f}), "
                      f"{np.median(wall):.2f} ms median at 640×480, {time.perf_counter() - t_start:.0f} s")
    t = ds.totals(scores)
    halves = {half: ds.totals(s for s, q in zip(scores, parity) if q == r).as_dict() for half, r in (("even", 0), ("odd", 1))}
    out = {"dataset": str(directory), **t.as_dict(), "halves": halves,
           "ms_640_median": _pct(wall, 50), "ms_640_p95": _pct(wall, 95), "ms_640_max": float(max(wall)) if wall else math.nan,
           "cpu_ms_640_median": _pct(cpu, 50), "ms_own_size_median": _pct(native_ms, 50)}
    if unreadable:
        out["unreadable"] = unreadable
    if out_dir is not None:
        out["pictures"] = str(out_dir)
    return out


def run(args: argparse.Namespace) -> int:
    import resource

    import cv2

    cv2.setNumThreads(1)  # one thread, as the target is stated
    frames = args.frames if args.frames is not None else (0 if args.dataset else 200)
    if frames < 0 or (args.frames is not None and args.frames < 1):
        print("--frames must be ≥ 1", file=sys.stderr)
        return 2
    if args.photos is not None and not Path(args.photos).is_dir():
        print(f"--photos: {args.photos} is not a directory", file=sys.stderr)
        return 2
    for d in args.dataset:
        if not (Path(d) / "images").is_dir() or not (Path(d) / "gt").is_dir():
            print(f"--dataset: {d} needs the folders images/ and gt/ (see evaluation/ellipse_dataset.py)", file=sys.stderr)
            return 2
    if args.pictures is not None and not args.dataset:
        print("--pictures needs --dataset", file=sys.stderr)
        return 2
    if args.diagnose and not args.dataset:
        print("--diagnose needs --dataset", file=sys.stderr)
        return 2
    from onboard.detection import aamed

    native = {"aamed_native": aamed.uses_native()}  # so that no figure silently comes from the fallback
    if not native["aamed_native"]:
        native["aamed_native_reason"] = aamed.why_not_native()
        _progress(f"  AAMED runs its Python/OpenCV fallback: {native['aamed_native_reason']}")
    from onboard.detection import manhole_native

    native["manhole_native"] = manhole_native.uses_native()  # the undistortion's remap, the darkness test
    if not native["manhole_native"]:
        native["manhole_native_reason"] = manhole_native.why_not_native()
        _progress(f"  undistortion and darkness test run in OpenCV and NumPy: {native['manhole_native_reason']}")
    out: dict[str, Any] = {}
    if args.dataset:
        sets = []
        for d in args.dataset:
            _progress(f"detection benchmark: labelled photos in {d}")
            try:
                sets.append(_dataset(d, one_based=not args.zero_based, pictures=args.pictures, reps=args.time_reps))
                if args.diagnose:
                    from evaluation import ellipse_dataset, ellipse_diagnosis

                    _progress("  diagnosis: the candidates of every stage (Python stages, slower)")
                    items = ellipse_dataset.load_dataset(d, one_based=not args.zero_based)
                    pics = None if args.pictures is None else Path(args.pictures) / f"{Path(d).resolve().name}-diagnosis"
                    sets[-1]["diagnosis"] = ellipse_diagnosis.diagnose(items, progress=_progress, pictures=pics).as_dict()
                    if pics is not None:
                        sets[-1]["diagnosis_pictures"] = str(pics)
            except ValueError as exc:  # a malformed label file: name it, no traceback
                print(f"--dataset {d}: {exc}", file=sys.stderr)
                return 2
        out["datasets"] = sets
    out.update(native)
    if frames > 0:
        _progress(f"detection benchmark: {frames} frames")
        src = _Source(args.synthetic, args.seed)
        _progress(f"  frames of {src.name} scenes by the simulator's tracking renderer")
        res, kept = _bench_frames(src, frames)
        out.update(res)
        if args.synthetic_ellipses > 0:
            import numpy as np

            _progress(f"  {args.synthetic_ellipses} synthesized images of known ellipses")
            out.update(_ellipse_prf(_synthetic_ellipse_images(args.synthetic_ellipses, np.random.default_rng(args.seed + 7))))
        if not args.no_memory and kept:
            _progress("  memory probe (child process)")
            out.update(_memory(kept))
        if args.goal_accuracy:
            out.update(_goal_accuracy(src))
    if args.photos is not None:
        out.update(_photos(args.photos, args.out))
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    out["load_average_1min"] = os.getloadavg()[0]  # timings are wall clock: a busy machine inflates them
    if args.json:
        print(json.dumps(out, default=float))
        return 0
    for d in out.pop("datasets", []):
        print(f"dataset {d['dataset']}: {d['images']} photos, {d['labels']} labelled ellipses, {d['detections']} detections")
        print(f"  F {d['f_measure']:.3f}  P {d['precision']:.3f}  R {d['recall']:.3f}  (TP {d['true_positives']})")
        print("  halves: " + ", ".join(f"{h} photos F {v['f_measure']:.3f} (P {v['precision']:.3f}, R {v['recall']:.3f}, {v['images']} photos)"
                                       for h, v in d["halves"].items()))
        print(f"  time per photo at 640×480: median {d['ms_640_median']:.2f} ms (CPU {d['cpu_ms_640_median']:.2f} ms), "
              f"p95 {d['ms_640_p95']:.2f} ms, max {d['ms_640_max']:.2f} ms")
        if "pictures" in d:
            print(f"  pictures: {d['pictures']}")
        if "diagnosis" in d:
            g = d["diagnosis"]
            if "diagnosis_pictures" in d:
                print(f"  diagnosis pictures (tags: {' '.join(f'{v}={k}' for k, v in _diagnosis_tags().items())}): {d['diagnosis_pictures']}")
            print("  missed labels by cause: " + ", ".join(f"{k} {v}" for k, v in g["misses"].items()))
            print("  false detections by kind: " + ", ".join(f"{k} {v}" for k, v in g["false_detections"].items()))
            print("  outline support of labels with b >= 10 px (median fraction near edges / chains / arcs): " + "; ".join(
                f"{kind} {v['labels']}: {v['edges']:.2f} / {v['chains']:.2f} / {v['arcs']:.2f}" for kind, v in g["outline_support"].items()))
            for k, n in g["labels_by_size"].items():
                m = ", ".join(f"{c} {v}" for c, v in g["misses_by_size"][k].items() if v)
                print(f"    semi-minor {k:>8} px: {n:4d} labels, {g['found_by_size'][k]:4d} found; missed: {m or '-'}")
    split = out.pop("pipeline_split_ms_p50", None)
    for k, v in out.items():
        if isinstance(v, float):
            print(f"{k:32s} {v:10.3f}")
        elif not isinstance(v, dict):
            print(f"{k:32s} {v}")
        else:
            print(f"{k:32s} {json.dumps(v)}")
    if split:
        print("per-frame detection (median ms): " + ", ".join(f"{k} {v:.2f}" for k, v in split.items()))
    return 0
