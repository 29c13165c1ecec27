"""AAMED on real photographs: a regression floor on the eight labelled photos of tests/data/prasad-subset
(scored with the AAMED paper's rule, evaluation.ellipse_dataset). Not a tuning target: the floors are the
F-measures the detector reached on them, and a change that loses any of it fails here."""

from pathlib import Path

import cv2
import pytest

from evaluation.ellipse_dataset import load_dataset, score_image, totals
from onboard.detection import aamed
from onboard.detection.aamed import AamedParams

FIXTURE = Path(__file__).resolve().parents[2] / "data" / "prasad-subset"

# F reached on the fixture (default parameters), by path: the C kernel and the NumPy/OpenCV fallback
# trace different edge chains, so each has its own. The half-scale pass moved them from 0.582 and 0.615:
# the kernel gained a true rim (218_0059), the fallback one false ellipse (097_0065) while it gained on
# prasad-dev (F 0.513 -> 0.526); the graded location index then raised both.
F_REACHED = {"native": 0.656, "fallback": 0.630}


def _score(native: bool):
    items = load_dataset(FIXTURE)
    scores = []
    for it in items:
        gray = cv2.imread(str(it.image_path), cv2.IMREAD_GRAYSCALE)
        assert gray is not None, it.image_path
        scores.append(score_image(it.name, aamed._run(gray, AamedParams(), native=native).ellipses, it.labels))
    return totals(scores)


def test_the_fixture_is_complete():
    items = load_dataset(FIXTURE)
    assert len(items) == 8 and sum(len(it.labels) for it in items) == 73


@pytest.mark.skipif(aamed._native_lib() is None, reason="AAMED C kernel not built")
def test_kernel_keeps_its_f_measure_on_the_photos():
    t = _score(native=True)
    assert t.f_measure >= F_REACHED["native"] - 1e-9, t.as_dict()


def test_fallback_keeps_its_f_measure_on_the_photos():
    t = _score(native=False)
    assert t.f_measure >= F_REACHED["fallback"] - 1e-9, t.as_dict()
