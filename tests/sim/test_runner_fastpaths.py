"""The simulator's shortcuts give what they stand for: the low-texture test of a tracking frame is
NumPy's ``std() < 10`` of its 4×4 subsample, a frame head from its template is ``encode_head``'s."""

from __future__ import annotations

import random

import numpy as np

from sewerdrone.messages import BlobSpace, Header, Image, ImageEncoding, decode, encode_head
from sim.frames import FRAME_HEAD_BYTES, HeadTemplate
from sim.runner import _low_texture


def test_low_texture_is_numpys_std_below_10():
    rng = np.random.default_rng(5)
    seen = set()
    for i in range(3000):
        h, w = (int(v) for v in rng.integers(4, 160, 2))
        kind = i % 4
        if kind == 0:  # noise around a level, std 0..20
            a = np.clip(rng.normal(rng.uniform(0, 255), rng.uniform(0, 20), (h, w)), 0, 255).astype(np.uint8)
        elif kind == 1:  # flat
            a = np.full((h, w), int(rng.integers(0, 256)), np.uint8)
        elif kind == 2:  # two levels 20 apart: std 10 exactly when they are half and half
            m = int(rng.integers(10, 246))
            a = np.where(rng.random((h, w)) < 0.5, m - 10, m + 10).astype(np.uint8)
        else:
            a = np.where(rng.random((h, w)) < rng.random(), 0, 255).astype(np.uint8)
        want = float(a[::4, ::4].std()) < 10.0
        assert _low_texture(a) == want
        seen.add(want)
    tie = np.tile(np.array([[90, 110]], np.uint8).repeat(4, axis=1), (8, 4))  # subsample half 90, half 110
    assert float(tie[::4, ::4].std()) == 10.0 and _low_texture(tie) is False
    assert seen == {True, False}


def test_low_texture_sums_are_exact_at_full_frame_size():
    # the 8-bit sums behind the decision (OpenCV's when it is there) equal NumPy's exact integer sums,
    # up to the largest a 640×480 frame gives (all 255); the decision then is NumPy's std's
    import pytest

    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(7)
    frames = [np.full((480, 640), v, np.uint8) for v in (0, 1, 254, 255)]
    frames += [rng.integers(lo, hi + 1, (480, 640), dtype=np.uint8) for lo, hi in ((0, 255), (100, 130), (250, 255), (0, 3))]
    for a in frames:
        sub = np.ascontiguousarray(a[::4, ::4])
        f = sub.astype(np.float64)
        assert int(cv2.sumElems(sub)[0]) == int(f.sum())
        assert round(cv2.norm(sub, cv2.NORM_L2SQR)) == int((f * f).sum())
        assert _low_texture(a) == (float(a[::4, ::4].std()) < 10.0)


def test_head_template_is_encode_head():
    r = random.Random(3)
    for camera, frame in (("tracking", "tracking_optical"), ("tof", "tof_optical"), ('od"d\\ü', "tab\tframe")):
        for enc, n in ((ImageEncoding.MONO8, 640 * 480), (ImageEncoding.DEPTH_MM_U16, 2 * 240 * 180)):
            t = HeadTemplate(camera, frame, 640, 480, enc, n, FRAME_HEAD_BYTES)
            for _ in range(600):
                stamp = r.choice([0, 7, -3, r.randrange(10**19)])
                seq = r.randrange(10**7)
                msg = Image(Header(stamp_ns=stamp, frame_id=frame, seq=seq), camera, 640, 480, enc, BlobSpace(n))
                head = t.head(stamp, seq)
                assert head == encode_head(msg, head_size=FRAME_HEAD_BYTES)
                assert decode(head + bytes(n)).header == msg.header
    # a head that does not fit: no template, the caller takes the message path (which refuses it too)
    long = HeadTemplate("c" * 400, "f" * 200, 640, 480, ImageEncoding.MONO8, 10, FRAME_HEAD_BYTES)
    assert long.head(1, 1) is None
