"""The log format: mcap's public API only, old logs still open, newer ones refused by name, cut files
read to the cut, and the recorder keeps up with the demo's rates."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from sewerdrone import messages as m

from evaluation.synth_logs import SynthParams, synthetic_mission
from groundstation.logs import schemas as S
from groundstation.logs.index import LogFormatError, LogIndex
from groundstation.logs.replay import Replayer

ROOT = Path(__file__).resolve().parents[3]


def test_no_private_mcap_api_and_no_mcap_parser_of_our_own():
    """No name-mangled or underscore mcap API anywhere in the product or the harnesses, and the
    index does not decode MCAP's binary records itself (no magic bytes, no opcode tables)."""
    private = re.compile(r"_Writer__|_Reader__|\bmcap\._\w+|from mcap(\.\w+)? import [^\n]*\b_\w+")
    hits = []
    for part in ("sewerdrone", "onboard", "groundstation", "sim", "evaluation"):
        for py in (ROOT / part).rglob("*.py"):
            text = py.read_text(encoding="utf-8")
            for mt in private.finditer(text):
                hits.append(f"{py.relative_to(ROOT)}: {mt.group(0)}")
    assert not hits, hits
    for part in ("index.py", "chunks.py"):  # the index and the records it reads where the library lacks
        src = (ROOT / "groundstation/logs" / part).read_text(encoding="utf-8")
        assert "MCAP0" not in src and "\\x89MCAP" not in src, part
        assert "struct.Struct" not in src and "unpack_from" not in src, part
    assert "from mcap.reader import SeekingReader" in (ROOT / "groundstation/logs/index.py").read_text(encoding="utf-8")


def _write_format1(path: Path, items) -> list[tuple[str, bytes, int]]:
    """A log as the recorder wrote them before log format 2: every payload as codec bytes (frames
    too) plus a base64 JSON copy of each frame for Foxglove."""
    import base64

    from mcap.writer import Writer

    written = []
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=32 * 1024)
        w.start(profile="sewerdrone", library="sewerdrone-recorder")
        w.add_metadata("sewerdrone.mission", {"schema_version": str(m.SCHEMA_VERSION)})
        schemas, chans = {}, {}
        for key, msg, t in items:
            tname = type(msg).TYPE
            if tname not in schemas:
                schemas[tname] = w.register_schema(S.schema_name(tname), "jsonschema",
                                                   json.dumps(S.json_schema_for(type(msg))).encode())
            if key not in chans:
                chans[key] = w.register_channel(key, "sewerdrone", schemas[tname], {"type": tname})
            payload = m.encode(msg)
            w.add_message(chans[key], t, payload, t)
            written.append((key, payload, t))
            if isinstance(msg, m.Image):
                fk = "foxglove/" + key
                if fk not in chans:
                    sid = w.register_schema("foxglove.CompressedImage", "jsonschema", b"{}")
                    chans[fk] = w.register_channel(fk, "json", sid, {"source": key})
                w.add_message(chans[fk], t, json.dumps({"data": base64.b64encode(msg.data).decode()}).encode(), t)
        w.finish()
    return written


def test_a_log_of_the_old_format_still_replays(tmp_path):
    items = list(synthetic_mission(SynthParams(duration_s=3.0, seed=8)))
    path = tmp_path / "old.mcap"
    written = _write_format1(path, items)
    with LogIndex(path) as idx:
        assert idx.log_format == 1 and not any(ch.is_image for ch in idx.channels.values())
        assert sorted((idx.read(i)[0].topic, idx.read(i)[2]) for i in range(len(idx))) == sorted((k, p) for k, p, _ in written)
    with Replayer(path, start_thread=False) as r:
        frames = []
        r.link.subscribe("sewerdrone/*/" + m.Keys.TRACKING_IMAGE, lambda k, img: frames.append(img))
        r.step(3)
        assert frames and isinstance(frames[-1], m.Image)


def test_a_newer_log_format_is_refused_by_name(tmp_path):
    from groundstation.logs.writer import LogWriter

    path = tmp_path / "future.mcap"
    with LogWriter(path, metadata={"log_format": "7"}) as w:
        w.write_message(m.key("d1", m.Keys.LOG), m.LogEvent(m.Header(5), m.LogLevel.INFO, "n", "e", "x"), receive_ns=5)
    with pytest.raises(LogFormatError, match="log format '7'.*newer than this reader.*log format 2"):
        LogIndex(path)
    from sewerdrone.cli import main

    assert main(["logs", "info", str(path)]) == 1


def test_a_file_cut_anywhere_reads_up_to_the_cut(tmp_path, make_log):
    """Cut a log (chunks of 32 KiB, frames in them) at many byte positions: the index never fails,
    reads every message that lies wholly before the cut, bit-exact, and follows the file as it is
    appended again."""
    from groundstation.logs.writer import LogWriter

    full = tmp_path / "full.mcap"
    items = []
    w = LogWriter(full, chunk_size=32 * 1024)
    for key, msg, t in synthetic_mission(SynthParams(duration_s=4.0, seed=9)):
        payload = m.encode(msg)
        items.append((key, payload, w.write(key, payload, receive_ns=t, msg=msg)))
    w.flush()
    data = full.read_bytes()  # unfinished: no summary yet
    w.close()
    expected = {(k, p) for k, p, _ in items}
    n_prev = 0
    cut = tmp_path / "cut.mcap"
    for frac in np.linspace(0.02, 1.0, 23):
        cut.write_bytes(data[: int(len(data) * frac)])
        with LogIndex(cut) as idx:
            got = [(idx.read(i)[0].topic, idx.read(i)[2]) for i in range(len(idx))]
            assert set(got) <= expected and len(set(got)) == len(got)
            assert len(got) >= n_prev
            n_prev = len(got)
            assert not idx.finished
    assert n_prev == len(items)  # the whole (flushed) file
    # Tailing: a file growing under the index.
    cut.write_bytes(data[: len(data) // 3])
    with LogIndex(cut) as idx:
        n0 = len(idx)
        with open(cut, "ab") as f:
            f.write(data[len(data) // 3 :])
        assert idx.refresh() == len(items) - n0 and len(idx) == len(items)


def test_not_an_mcap_file_is_a_clear_error(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x00" * 100)
    with pytest.raises(LogFormatError, match="not an MCAP file"):
        LogIndex(junk)
    with pytest.raises(LogFormatError, match="cannot open"):
        LogIndex(tmp_path / "missing.mcap")


def test_recorder_drops_nothing_at_the_demo_rates():
    """Simulator-rendered 640×480 frames at 30 Hz, depth at 15 Hz and the rest of a mission, in
    real time through a link into the recorder with the ground station's JPEG quality: nothing is
    dropped and every message is written."""
    from evaluation.bench_replay import record_at_demo_rates

    r = record_at_demo_rates(4.0)
    assert r["record_dropped"] == 0 and r["record_write_errors"] == 0
    assert r["record_messages_written"] == r["record_messages_sent"] > 4 * (30 + 15 + 50)
    assert r["record_tracking_frames"] >= 4 * 30 - 1 and r["record_tof_frames"] >= 4 * 15 - 1


def test_recorded_jpeg_frames_keep_their_bytes_and_depth_its_millimetres(tmp_path):
    """Through the recorder (JPEG quality set, as in the ground station): a JPEG frame comes back
    byte for byte, a raw frame as one JPEG, depth exact in mm (the index all of them read, the
    replay steps to them)."""
    import cv2

    from groundstation.logs.recorder import MissionRecorder

    rng = np.random.default_rng(2)
    arr = rng.integers(0, 256, (480, 640), dtype=np.uint8)
    jpg = cv2.imencode(".jpg", arr, [int(cv2.IMWRITE_JPEG_QUALITY), 85])[1].tobytes()
    t = 1_700_000_000_000_000_000
    jpeg = m.Image(m.Header(t, "tracking_optical", 1), "tracking", 640, 480, m.ImageEncoding.JPEG, jpg)
    raw = m.image_from_array(arr, stamp_ns=t + 33_000_000, camera="tracking", frame_id="tracking_optical", seq=2)
    mm = rng.integers(1, 4000, (172, 224)).astype(np.uint16)
    depth = m.image_from_array(mm, stamp_ns=t + 1, camera="tof", frame_id="tof_optical", seq=9)
    path = tmp_path / "r.mcap"
    with MissionRecorder(path, jpeg_quality=60) as rec:
        for img, suffix in ((jpeg, m.Keys.TRACKING_IMAGE), (raw, m.Keys.TRACKING_IMAGE), (depth, m.Keys.TOF_DEPTH)):
            rec.write(m.key("d1", suffix), m.encode(img), receive_ns=img.header.stamp_ns)
    assert rec.stats.images == 3
    with LogIndex(path) as idx:
        by_seq = {g.header.seq: g for g in (m.decode(idx.read(i)[2]) for i in range(len(idx)))}
    with Replayer(path, start_thread=False) as r:  # stepping shows the raw frame's JPEG
        shown = []
        r.link.subscribe("sewerdrone/*/" + m.Keys.TRACKING_IMAGE, lambda k, img: shown.append(img))
        r.step(1)
        assert shown[-1] == by_seq[2]
    assert by_seq[1] == jpeg  # byte for byte
    assert by_seq[2].encoding == m.ImageEncoding.JPEG and by_seq[2].header == raw.header
    assert np.abs(m.image_to_array(by_seq[2]).astype(int) - arr).mean() < 40
    assert by_seq[9] == depth
    assert np.array_equal(np.frombuffer(by_seq[9].data, "<u2").reshape(172, 224), mm)


def test_the_mission_list_reads_counts_and_times_from_the_summary(mission_log):
    """The mission list does not index the messages of a finished log: its counts and time range come
    from the summary's statistics, and they are the log's."""
    from groundstation.logs.catalog import summarize

    s = summarize(mission_log.path)
    times = [t for _k, _p, t in mission_log.items]
    assert s.finished and s.messages == len(mission_log.items)
    assert s.start_ns == min(times) and s.duration_s == pytest.approx((max(times) - min(times)) / 1e9)
    with LogIndex(mission_log.path, accept=lambda ch: False) as idx:
        assert len(idx) == 0 and idx.replayable_count() == len(mission_log.items)
