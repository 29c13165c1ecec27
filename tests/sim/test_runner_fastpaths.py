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
