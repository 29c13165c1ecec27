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
