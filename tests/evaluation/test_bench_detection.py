import json

import pytest

from evaluation.bench_detection import overlap_ratio
from sewerdrone.messages import Ellipse


def test_overlap_ratio():
    e = Ellipse(100.0, 100.0, 40.0, 20.0, 0.3)
    assert overlap_ratio(e, e) == pytest.approx(1.0)
    shifted = Ellipse(110.0, 100.0, 40.0, 20.0, 0.3)
    assert 0.5 < overlap_ratio(e, shifted) < 0.8
    assert overlap_ratio(e, Ellipse(300.0, 300.0, 10.0, 5.0, 0.0)) == 0.0


def test_bench_cli_prints_one_json_object(capsys):
    from sewerdrone.cli import main

    assert main(["bench", "detect", "--frames", "3", "--synthetic", "--no-memory", "--synthetic-ellipses", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for k in ("contour_fps", "aamed_fps", "contour_ms_p50", "aamed_ms_p50", "aamed_ms_median", "precision", "recall", "f1",
              "center_error_mm_true", "center_error_mm_ellipse", "peak_rss_mb"):
        assert k in out
    assert out["frames"] == 3 and out["source"] == "synthetic"
    from onboard.detection import aamed

    assert out["aamed_native"] is aamed.uses_native()
    assert out["aamed_native"] or out["aamed_native_reason"]
    from onboard.detection import manhole_native

    assert out["manhole_native"] is manhole_native.uses_native()
    assert out["manhole_native"] or out["manhole_native_reason"]
    assert out["aamed_ms_p50"] > 0
    assert out["synth_ellipses_images"] == 2 and 0 <= out["synth_ellipses_aamed_f1"] <= 1


def test_photos_report_wall_and_cpu_time_per_photo(tmp_path):
    import cv2
    import numpy as np

    from evaluation.bench_detection import _photos

    img = np.full((240, 320), 170, np.uint8)
    cv2.ellipse(img, (160, 120), (70, 40), 20, 0, 360, 60, -1, cv2.LINE_AA)
    cv2.imwrite(str(tmp_path / "one.png"), img)
    (tmp_path / "notes.txt").write_text("not an image")
    out = _photos(str(tmp_path), str(tmp_path / "overlays"))
    assert set(out["photos"]) == {"one.png"}
    one = out["photos"]["one.png"]
    assert one["ellipses"] >= 1 and one["size"] == "320x240"
    assert one["cpu_ms_median"] > 0 and out["photos_cpu_ms_median"] == one["cpu_ms_median"]
    # Timed again resized to 640×480, the size of the speed target.
    assert one["ellipses_640"] >= 1 and one["cpu_ms_median_640"] > 0
    assert out["photos_640_cpu_ms_median"] == one["cpu_ms_median_640"] and out["photos_640_ms_max"] == one["ms_median_640"]
    assert (tmp_path / "overlays" / "one_aamed.png").exists()


# -- labelled photo sets (evaluation.ellipse_dataset) and `bench detection --dataset` -----------------

FIXTURE = __import__("pathlib").Path(__file__).resolve().parents[1] / "data" / "prasad-subset"


def test_overlap_is_exact_for_nested_and_disjoint_ellipses():
    from evaluation.ellipse_dataset import overlap

    assert overlap(Ellipse(0.0, 0.0, 10.0, 10.0, 0.0), Ellipse(0.0, 0.0, 5.0, 5.0, 0.0)) == pytest.approx(0.25, abs=1e-6)
    # A cross of two 40×10 ellipses: the intersection is known in closed form, 4ab·atan(b/a) with a = 40, b = 10.
    import math

    inter = 4 * 40 * 10 * math.atan(10 / 40)
    want = inter / (2 * math.pi * 400 - inter)
    assert overlap(Ellipse(0.0, 0.0, 40.0, 10.0, 0.0), Ellipse(0.0, 0.0, 40.0, 10.0, math.pi / 2)) == pytest.approx(want, abs=1e-4)
    e = Ellipse(50.0, 60.0, 30.0, 12.0, 0.7)
    assert overlap(e, e) == pytest.approx(1.0, abs=1e-9)
    assert overlap(e, Ellipse(200.0, 60.0, 30.0, 12.0, 0.7)) == 0.0
    # Symmetric, and below 1 once shifted.
    f = Ellipse(53.0, 61.0, 29.0, 13.0, 0.6)
    assert overlap(e, f) == pytest.approx(overlap(f, e), abs=1e-6) and 0.5 < overlap(e, f) < 1.0


def test_read_labels_formats(tmp_path):
    import math

    from evaluation.ellipse_dataset import read_labels

    p = tmp_path / "gt_a.jpg.txt"
    p.write_text("2\n11.0\t21.0\t8.0\t4.0\t0.5\n31\t41\t3\t6\t0.0\n")
    a, b = read_labels(p)
    assert (a.cx_px, a.cy_px, a.a_px, a.b_px, a.angle_rad) == (10.0, 20.0, 8.0, 4.0, 0.5)  # 1-based → 0-based
    assert (b.a_px, b.b_px) == (6.0, 3.0) and b.angle_rad == pytest.approx(-math.pi / 2)  # a ≥ b, angle wrapped
    c = tmp_path / "gt_c.txt"
    c.write_text("10 20 7\n30, 40, 9\n")  # circles, no count line, commas allowed
    (r1, r2) = read_labels(c, one_based=False)
    assert (r1.cx_px, r1.a_px, r1.b_px) == (10.0, 7.0, 7.0) and (r2.cy_px, r2.a_px) == (40.0, 9.0)
    for text, word in (("3\n1 2 3 4 5\n", "says 3 rows"), ("1 2 3 4\n", "4 numbers"), ("1 2 -3\n", "positive"), ("1 x 3\n", "not numbers")):
        p.write_text(text)
        with pytest.raises(ValueError, match=word) as err:
            read_labels(p)
        assert str(p) in str(err.value)


def test_score_image_matches_one_to_one_and_duplicates_are_false():
    from evaluation.ellipse_dataset import score_image, totals

    gt = [Ellipse(50.0, 50.0, 20.0, 10.0, 0.0), Ellipse(150.0, 50.0, 20.0, 20.0, 0.0)]
    det = [Ellipse(50.5, 50.0, 20.0, 10.0, 0.0), Ellipse(50.0, 50.4, 20.2, 10.0, 0.0), Ellipse(300.0, 50.0, 9.0, 9.0, 0.0)]
    s = score_image("x", det, gt)
    assert s.true_positives == 1 and len(s.false_detections) == 2 and s.missed_labels == (1,)
    t = totals([s, score_image("y", [], gt[:1])])
    assert (t.labels, t.detections, t.true_positives) == (3, 3, 1)
    assert t.precision == pytest.approx(1 / 3) and t.recall == pytest.approx(1 / 3) and t.f_measure == pytest.approx(1 / 3)


def test_bench_dataset_scores_times_and_draws(tmp_path, capsys):
    from sewerdrone.cli import main

    assert main(["bench", "detection", "--dataset", str(FIXTURE), "--pictures", str(tmp_path), "--time-reps", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    (d,) = out["datasets"]
    assert d["images"] == 8 and d["labels"] == 73
    assert 0 < d["true_positives"] <= min(d["detections"], d["labels"])
    assert d["precision"] == pytest.approx(d["true_positives"] / d["detections"])
    assert d["ms_640_median"] > 0 and d["cpu_ms_640_median"] > 0
    # the even- and odd-indexed photos scored apart (the overfitting guard): they partition the set
    even, odd = d["halves"]["even"], d["halves"]["odd"]
    assert even["images"] == odd["images"] == 4
    for key in ("labels", "detections", "true_positives"):
        assert even[key] + odd[key] == d[key]
    assert even["precision"] == pytest.approx(even["true_positives"] / even["detections"])
    assert "frames" not in out  # no simulator frames unless --frames is given
    assert len(list((tmp_path / "prasad-subset").glob("*.png"))) == 8


def test_bench_dataset_names_a_bad_folder_or_label_file(tmp_path, capsys):
    from sewerdrone.cli import main

    assert main(["bench", "detection", "--dataset", str(tmp_path)]) == 2
    assert "images/ and gt/" in capsys.readouterr().err
    (tmp_path / "images").mkdir()
    (tmp_path / "gt").mkdir()
    import cv2
    import numpy as np

    cv2.imwrite(str(tmp_path / "images" / "a.png"), np.full((40, 40), 128, np.uint8))
    (tmp_path / "gt" / "gt_a.png.txt").write_text("1\n1 2 3 4\n")
    assert main(["bench", "detection", "--dataset", str(tmp_path)]) == 2
    assert "gt_a.png.txt" in capsys.readouterr().err


def test_bench_dataset_diagnosis_accounts_for_every_miss_and_false_detection(tmp_path, capsys):
    from sewerdrone.cli import main

    args = ["bench", "detection", "--dataset", str(FIXTURE), "--diagnose", "--pictures", str(tmp_path), "--time-reps", "1", "--json"]
    assert main(args) == 0
    (d,) = json.loads(capsys.readouterr().out)["datasets"]
    assert len(list((tmp_path / "prasad-subset-diagnosis").glob("*.png"))) == 8 == len(list((tmp_path / "prasad-subset").glob("*.png")))
    g = d["diagnosis"]
    assert g["true_positives"] == d["true_positives"] and g["detections"] == d["detections"]  # the same detections
    assert sum(g["misses"].values()) == d["labels"] - d["true_positives"]
    assert sum(g["false_detections"].values()) == d["detections"] - d["true_positives"]
    assert sum(g["labels_by_size"].values()) == d["labels"] and sum(g["found_by_size"].values()) == d["true_positives"]
    for k, n in g["labels_by_size"].items():
        assert g["found_by_size"][k] + sum(g["misses_by_size"][k].values()) == n
    sc = g["stage_counts"]
    assert sc["fitted"] >= sc["shape"] >= sc["fit_tol"] >= sc["deduped"] >= sc["validated"] >= d["detections"]
    sup = g["outline_support"]
    assert sup["found"]["labels"] > 0 and sup["found"]["labels"] + sup["missed"]["labels"] <= d["labels"]
    for kind in ("found", "missed"):
        assert 0 <= sup[kind]["arcs"] <= sup[kind]["chains"] <= sup[kind]["edges"] <= 1  # arcs ⊂ chains ⊂ edges
    assert main(["bench", "detection", "--diagnose"]) == 2  # needs --dataset


def test_outline_support_counts_the_samples_near_the_pixels():
    import math

    import cv2
    import numpy as np

    from evaluation.ellipse_diagnosis import outline_support

    e = Ellipse(100.0, 80.0, 40.0, 25.0, 0.3)
    full = np.zeros((160, 200), np.uint8)
    cv2.ellipse(full, ((e.cx_px, e.cy_px), (2 * e.a_px, 2 * e.b_px), math.degrees(e.angle_rad)), 1, 1)
    assert outline_support(full > 0, e) == 1.0
    half = full.copy()
    # the half of the outline on one side of the major axis' normal through the centre
    yy, xx = np.mgrid[:160, :200]
    half[(xx - e.cx_px) * math.cos(e.angle_rad) + (yy - e.cy_px) * math.sin(e.angle_rad) < 0] = 0
    assert outline_support(half > 0, e) == pytest.approx(0.5, abs=0.05)
    assert outline_support(np.zeros((160, 200), bool), e) == 0.0
    grown = Ellipse(100.0, 80.0, 44.0, 29.0, 0.3)  # about 4 px outside the drawn outline everywhere
    assert outline_support(full > 0, grown) == 0.0
    assert outline_support(cv2.dilate(full, np.ones((7, 7), np.uint8)) > 0, grown) == 1.0
    assert outline_support(full > 0, Ellipse(500.0, 500.0, 10.0, 10.0, 0.0)) == 0.0  # outside the image


def test_diagnosis_charges_misses_and_sorts_false_detections():
    import numpy as np

    from evaluation.ellipse_diagnosis import diagnose_image
    from tests.onboard.detection.helpers import draw_ellipse, noisy

    drawn = [Ellipse(200.0, 200.0, 80.0, 50.0, 0.4), Ellipse(450.0, 250.0, 60.0, 60.0, 0.0)]
    img = np.full((480, 640), 170, np.uint8)
    for e in drawn:
        draw_ellipse(img, e, 60)
    img = noisy(img, 3.0, seed=2)
    nowhere = Ellipse(560.0, 80.0, 30.0, 20.0, 0.0)  # no edge there: no candidate can fit it
    shrunk = Ellipse(450.0, 250.0, 51.0, 51.0, 0.0)  # IoU (51/60)² ≈ 0.72 with the drawn circle
    score, causes, kinds, counts = diagnose_image(img, [drawn[0], nowhere, shrunk])
    assert score.true_positives == 1 and score.missed_labels == (1, 2)
    assert causes[0] == "no_candidate" and causes[1] in ("no_candidate", "validation")  # the circle's fits are not it
    assert kinds == ["imprecise"]  # the circle, a fit of the shrunk label that is not close enough
    _, _, kinds, _ = diagnose_image(img, [drawn[0]])
    assert kinds == ["unlabelled"]
    _, _, kinds, _ = diagnose_image(img, drawn + [drawn[1]])  # the circle labelled twice: the second is missed
    assert kinds == [] and counts["validated"] >= 2
