"""Recording: a stream through the link comes back identical; a killed recorder is recovered."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from sewerdrone import messages as m
from sewerdrone.link import InMemoryLink, wait_for

from groundstation.logs import schemas as S
from groundstation.logs.index import LogIndex
from groundstation.logs.recorder import MissionRecorder
from groundstation.logs.recover import recover
from evaluation.synth_logs import SynthParams, synthetic_mission


def _read_all(path: Path, *, replayable: bool = True) -> list[tuple[str, bytes, int]]:
    """(topic, payload, log time) of every message; for the project's channels the payload is the
    codec bytes (frames rebuilt from their Foxglove images), read through the mcap library's
    non-seeking reader (which also reads a recovered or unfinished file)."""
    from groundstation.logs.index import ChannelInfo, LogIndex

    out = []
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, ch, msg in reader.iter_messages(log_time_order=False):
            info = ChannelInfo(ch.id, ch.topic, ch.message_encoding, schema.name if schema else "", dict(ch.metadata))
            if info.replayable == replayable:
                data = msg.data
                if info.is_image:
                    data = m.encode(S.image_from_record(info.schema_name, info.metadata, msg.data, msg.sequence))
                out.append((ch.topic, data, msg.log_time))
    assert LogIndex  # the same rebuild as LogIndex.payload
    return out


def test_recorded_stream_reads_back_identical(tmp_path):
    link = InMemoryLink()
    drone = link.peer()
    path = tmp_path / "rec.mcap"
    rec = MissionRecorder(path)
    rec.attach(link)
    sent = []
    for key, msg, _t in synthetic_mission(SynthParams(duration_s=5.0, seed=3)):
        payload = m.encode(msg)
        drone.publish_raw(key, payload)
        sent.append((key, payload, msg))
    rec.close()
    got = _read_all(path)
    assert sorted((k, p) for k, p, _ in got) == sorted((k, p) for k, p, _ in sent)  # bit-exact, frames too
    # Log time is the capture stamp for stamped messages.
    stamp = {(k, p): msg.header.stamp_ns for k, p, msg in sent if hasattr(msg, "header")}
    for k, p, t in got:
        if (k, p) in stamp:
            assert t == stamp[(k, p)]
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    chans = {c.topic: c for c in summary.channels.values()}
    # Each frame once, as the Foxglove image; no second copy anywhere.
    img = chans[m.key("sim1", m.Keys.TRACKING_IMAGE)]
    depth = chans[m.key("sim1", m.Keys.TOF_DEPTH)]
    assert img.message_encoding == "protobuf" and summary.schemas[img.schema_id].name == "foxglove.CompressedImage"
    assert depth.message_encoding == "protobuf" and summary.schemas[depth.schema_id].name == "foxglove.RawImage"
    assert summary.schemas[img.schema_id].encoding == "protobuf"
    n_frames = sum(isinstance(msg, m.Image) for _k, _p, msg in sent)
    image_channels = [c.id for c in summary.channels.values()
                      if c.schema_id and summary.schemas[c.schema_id].name in ("foxglove.CompressedImage", "foxglove.RawImage")]
    assert sum(summary.statistics.channel_message_counts[c] for c in image_channels) == n_frames
    assert not any(t.startswith("foxglove/") and "camera" in t for t in chans)
    assert summary.schemas[chans[m.key("sim1", m.Keys.VEHICLE_STATE)].schema_id].name == "sewerdrone.VehicleState"
    assert summary.schemas[chans["foxglove/" + m.key("sim1", m.Keys.VEHICLE_STATE) + "/pose"].schema_id].name == "foxglove.PoseInFrame"
    assert rec.stats.decode_errors == 0 and rec.dropped == 0 and rec.stats.images == n_frames


def test_undecodable_payloads_are_kept_and_counted(tmp_path):
    path = tmp_path / "bad.mcap"
    with MissionRecorder(path) as rec:
        rec.write("sewerdrone/d1/junk", b"not a message", receive_ns=1_700_000_000_000_000_000)
        rec.write_message(m.key("d1", m.Keys.COMMAND), m.Command("r", "op", m.CommandName.HOLD), receive_ns=1_700_000_000_100_000_000)
    got = _read_all(path)
    assert ("sewerdrone/d1/junk", b"not a message", 1_700_000_000_000_000_000) in got
    assert rec.stats.decode_errors == 1 and rec.stats.messages == 2


def test_flush_makes_data_readable_while_recording(tmp_path):
    path = tmp_path / "live.mcap"
    rec = MissionRecorder(path, flush_interval_s=5.0)
    try:
        n = 0
        for key, msg, t in synthetic_mission(SynthParams(duration_s=2.0)):
            rec.write(key, m.encode(msg), receive_ns=t)
            n += 1
        assert rec.flush(timeout_s=10.0)
        with LogIndex(path) as idx:
            assert not idx.finished
            assert len(idx) == n
    finally:
        rec.close()
    with LogIndex(path) as idx:
        assert idx.finished and len(idx) == n


def test_recorder_rejects_bad_settings(tmp_path):
    with pytest.raises(ValueError, match="flush_interval_s"):
        MissionRecorder(tmp_path / "x.mcap", flush_interval_s=0.0)


_CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from sewerdrone import messages as m
    from groundstation.logs.recorder import MissionRecorder

    rec = MissionRecorder(sys.argv[1], flush_interval_s=float(sys.argv[2]))
    img = b"\\xff\\xd8" + bytes(np.random.default_rng(0).integers(0, 256, 20000, dtype=np.uint8)) + b"\\xff\\xd9"
    i = 0
    print("started", flush=True)
    while True:
        t = time.time_ns()
        if i % 200 == 0:  # mostly small messages: chunks fill slowly, the flush interval matters
            msg = m.Image(m.Header(t, "cam", i), "tracking", 640, 480, m.ImageEncoding.JPEG, img)
            key = m.key("k1", m.Keys.TRACKING_IMAGE)
        else:
            msg = m.VehicleState(m.Header(t, "map", i), (0.0, 0.0, 2.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0),
                                 True, "OFFBOARD", False, True, 0.1, 90.0)
            key = m.key("k1", m.Keys.VEHICLE_STATE)
        rec.write(key, m.encode(msg), receive_ns=t)
        i += 1
        time.sleep(0.02)
    """
)


_CHILD_JPEG = b"\xff\xd8" + bytes(np.random.default_rng(0).integers(0, 256, 20000, dtype=np.uint8)) + b"\xff\xd9"


def test_sigkill_loses_at_most_the_last_second_and_recover_reads_the_rest(tmp_path):
    path = tmp_path / "killed.mcap"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[3]))
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(path), "0.5"], stdout=subprocess.PIPE, env=env)
    try:
        assert proc.stdout.readline().strip() == b"started"
        assert wait_for(lambda: path.exists() and path.stat().st_size > 20_000, timeout_s=30.0)
        time.sleep(2.5)  # several flush intervals, less than one chunk's worth of small messages
        kill_ns = time.time_ns()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    # The unfinished file does not open with a seeking reader's summary, but recover reads it to the cut.
    with open(path, "rb") as f, pytest.raises(Exception):
        if make_reader(f).get_summary() is None:
            raise LookupError("no summary")
    res = recover(path)
    assert res, res.reason
    assert not res.was_complete
    got = [(m.decode(p).header.seq, t) for _k, p, t in _read_all(Path(res.output))]
    seqs = sorted(s for s, _ in got)
    assert seqs == list(range(len(seqs))), "messages before the cut are all there, in order, no holes"
    last_t = max(t for _, t in got)
    assert kill_ns - last_t <= 1_000_000_000, f"lost {(kill_ns - last_t) / 1e9:.2f} s before the kill"
    # The recovered file is complete: summary, statistics, frames and Foxglove channels survive too.
    with open(res.output, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == res.messages
    assert any(c.topic.startswith("foxglove/") for c in summary.channels.values())
    frames = [m.decode(p) for k, p, _t in _read_all(Path(res.output)) if k.endswith(m.Keys.TRACKING_IMAGE)]
    assert frames and all(f.data == _CHILD_JPEG for f in frames)  # the JPEG bytes as they were sent
    # The unfinished file itself is read up to the cut by the index (tailing), with the same messages.
    with LogIndex(path) as idx:
        assert not idx.finished and sum(idx.counts.values()) == res.messages


def test_recover_refuses_what_is_not_a_log(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello world, not mcap")
    res = recover(junk)
    assert not res and "not an MCAP file" in res.reason
    assert not recover(tmp_path / "missing.mcap")
    with pytest.raises(ValueError, match="output"):
        recover(junk, junk)


def test_logs_cli_recover_and_info(tmp_path, make_log, capsys):
    from sewerdrone.cli import main

    wl = make_log(tmp_path / "cut.mcap", SynthParams(duration_s=3.0), finish=False)
    out = tmp_path / "fixed.mcap"
    assert main(["logs", "recover", str(wl.path), "-o", str(out)]) == 0
    assert "was cut" in capsys.readouterr().out
    assert main(["logs", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "complete" in text and "sewerdrone/sim1/vehicle/state" in text and "foxglove.PoseInFrame" in text
    assert main(["logs", "info", str(tmp_path / "nope.mcap")]) == 1
