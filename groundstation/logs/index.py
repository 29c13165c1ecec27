"""A seek index over an MCAP mission log, read with the ``mcap`` library, extended while the file grows.

A finished file is indexed from its summary: ``mcap.reader.SeekingReader.get_summary()`` gives the
schemas, channels and chunk indexes, and each chunk's ``MessageIndex`` records (log time and offset
of every message, read with ``mcap.stream_reader.StreamReader``) are read without touching the
chunk data. A message is read by reading its chunk (``StreamReader`` at the chunk's offset) and
decompressing it (``mcap.stream_reader.get_chunk_data_stream``); a small LRU cache keeps recent chunks.

Following a growing file (live replay of a log being written, a log cut by a crash) needs two things
the library lacks: resuming after an incomplete record, and reading one message by its
``MessageIndex`` offset. Only these are done outside the library, in :mod:`groundstation.logs.chunks`
(which says exactly how), beside :class:`~groundstation.logs.chunks.ChunkStore`, the chunks of the
file with their cache. :class:`_MessageTable` is the index itself: where each message is, sorted by
log time, and every channel's counts and time span.
"""

from __future__ import annotations

import collections
import logging
import os
import threading
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from sewerdrone import messages as m
from sewerdrone.errors import DecodeError

from groundstation.logs import schemas as S
from groundstation.logs.chunks import ChunkStore, LogFormatError, Window, message_at, records

__all__ = ["ChannelInfo", "LogFormatError", "LogIndex"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ChannelInfo:
    """One channel of a log: topic, encodings, schema name, metadata and the wire type name."""

    id: int
    topic: str
    message_encoding: str
    schema_name: str
    metadata: dict = field(default_factory=dict)

    @property
    def is_image(self) -> bool:
        """A camera frame stored as a Foxglove image (log format 2), replayed as an Image."""
        return S.is_image_channel(self.schema_name, self.message_encoding, self.metadata)

    @property
    def type_name(self) -> str:
        """The sewerdrone message type (``Image``...), or "" for Foxglove views / unknown channels."""
        if self.schema_name.startswith(S.SCHEMA_PREFIX):
            return self.schema_name[len(S.SCHEMA_PREFIX) :]
        if self.is_image:
            return "Image"
        return ""

    @property
    def replayable(self) -> bool:
        """True for the project's own channels (what replay republishes as codec bytes)."""
        return self.message_encoding == S.SEWERDRONE_ENCODING or self.is_image


class _MessageTable:
    """The indexed messages in log-time order (each one's channel, chunk and offset in the chunk's
    records, -1 for a top-level message), and every channel's message count and time span, indexed
    or only counted. Records are added in batches (:meth:`add`) and sorted in by :meth:`merge`."""

    def __init__(self) -> None:
        self._pending: list[tuple[int, int, np.ndarray]] = []  # (channel, chunk, (n, 2) [t, offset])
        self.times_ns = np.zeros(0, np.int64)
        self.channel_ids = np.zeros(0, np.int32)
        self.chunk_of = np.zeros(0, np.int64)
        self.offset_of = np.zeros(0, np.int64)
        self.by_channel: dict[int, np.ndarray] = {}
        self.counts: collections.Counter = collections.Counter()
        self.first_ns: dict[int, int] = {}
        self.last_ns: dict[int, int] = {}

    def add(self, cid: int, k: int, recs) -> None:
        """Messages of channel ``cid`` in chunk ``k``: ``recs`` pairs of (log time ns, offset)."""
        self._pending.append((int(cid), int(k), np.asarray(recs, dtype=np.int64).reshape(-1, 2)))

    def merge(self, accepted: Callable[[int], bool]) -> int:
        """Count everything added since the last merge and sort in the messages of the channels
        ``accepted(cid)`` takes; returns how many were sorted in."""
        if not self._pending:
            return 0
        pending, self._pending = self._pending, []
        lens = np.fromiter((len(a) for _c, _k, a in pending), np.int64, len(pending))
        recs = np.concatenate([a for _c, _k, a in pending]) if pending else np.zeros((0, 2), np.int64)
        cids = np.repeat(np.fromiter((c for c, _k, _a in pending), np.int32, len(pending)), lens)
        ks = np.repeat(np.fromiter((k for _c, k, _a in pending), np.int64, len(pending)), lens)
        t_new = recs[:, 0]
        taken = []
        for cid in np.unique(cids):
            sel = cids == cid
            c = int(cid)
            ts = t_new[sel]
            self.counts[c] += int(sel.sum())
            self.first_ns[c] = min(self.first_ns.get(c, int(ts.min())), int(ts.min()))
            self.last_ns[c] = max(self.last_ns.get(c, int(ts.max())), int(ts.max()))
            if accepted(c):
                taken.append(c)
        keep = np.isin(cids, taken)
        added = int(keep.sum())
        if not added:
            return 0
        t = np.concatenate([self.times_ns, t_new[keep]])
        c = np.concatenate([self.channel_ids, cids[keep]])
        k = np.concatenate([self.chunk_of, ks[keep]])
        o = np.concatenate([self.offset_of, recs[keep, 1]])
        order = np.argsort(t, kind="stable")
        self.times_ns, self.channel_ids, self.chunk_of, self.offset_of = t[order], c[order], k[order], o[order]
        self.by_channel = {int(cid): np.flatnonzero(self.channel_ids == cid) for cid in np.unique(self.channel_ids)}
        return added


class LogIndex:
    """Index of the messages of one MCAP file, in log-time order.

    Parameters
    ----------
    path : str or os.PathLike
        The MCAP file (finished, unfinished or still being written).
    accept : callable, optional
        ``accept(ChannelInfo) -> bool``: channels whose messages are indexed (default: the project's
        own channels, :attr:`ChannelInfo.replayable`). Every channel is still counted in
        :attr:`counts`.
    cache_chunks : int
        How many decompressed chunks to keep (a frame chunk is about a second of frames, ~1.5 MB).

    Attributes
    ----------
    times_ns : (N,) int64 array
        Log time of every indexed message, sorted.
    channel_ids : (N,) int32 array
        Its channel.
    finished : bool
        The data section ended (a complete file); False for a file being written or cut.
    metadata : dict
        Metadata records by name (what the recorder wrote about the mission).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        accept: Callable[[ChannelInfo], bool] | None = None,
        cache_chunks: int = 16,
    ) -> None:
        from mcap.exceptions import McapError
        from mcap.records import Header
        from mcap.stream_reader import MAGIC_SIZE, read_magic
        from mcap.data_stream import ReadDataStream

        self.path = os.fspath(path)
        self._accept = accept or (lambda ch: ch.replayable)
        self._lock = threading.RLock()
        try:
            self._file = open(self.path, "rb")
        except OSError as exc:
            raise LogFormatError(f"cannot open the log {self.path}: {exc}") from exc
        self._fd = self._file.fileno()
        try:
            read_magic(ReadDataStream(Window(self._fd, 0, MAGIC_SIZE)))
        except (McapError, Exception) as exc:
            self._file.close()
            raise LogFormatError(f"{self.path} is not an MCAP file ({exc})") from None
        self._pos = MAGIC_SIZE
        self.finished = False
        self.channels: dict[int, ChannelInfo] = {}
        self.schemas: dict[int, tuple[str, str, bytes]] = {}
        self._raw_channels: dict[int, object] = {}
        self.metadata: dict[str, dict] = {}
        self._table = _MessageTable()
        self.counts, self.first_ns, self.last_ns = self._table.counts, self._table.first_ns, self._table.last_ns
        self._chunks = ChunkStore(self._fd, self.path, cache_chunks)
        self._content_indexed: set[int] = set()  # chunks indexed from their records
        self._has_index: set[int] = set()  # chunks that have message index records
        self.bytes_indexed = 0
        self._header_seen = False
        self._stats_range: tuple[int, int] | None = None
        self._missing: set[int] = set()  # channels whose definition was searched for and not found
        try:
            if not self._from_summary():
                self.refresh()
        except LogFormatError:
            self._file.close()
            raise
        if not self._header_seen and not self.finished and os.fstat(self._fd).st_size > MAGIC_SIZE + 64:
            first = next(records(Window(self._fd, MAGIC_SIZE, os.fstat(self._fd).st_size)), None)
            if not isinstance(first, Header):
                self._file.close()
                raise LogFormatError(f"{self.path} is damaged: no MCAP header after the magic")
        self._check_format()

    # -- building -------------------------------------------------------------------------------

    def _from_summary(self) -> bool:
        """Index a finished file from its summary; False when it has none usable (then the file is
        read record by record)."""
        from mcap.exceptions import McapError
        from mcap.reader import SeekingReader
        from mcap.stream_reader import MAGIC_SIZE, read_magic
        from mcap.data_stream import ReadDataStream

        size = os.fstat(self._fd).st_size
        try:
            read_magic(ReadDataStream(Window(self._fd, size - MAGIC_SIZE, size)))
            self._file.seek(0)
            reader = SeekingReader(self._file)
            summary = reader.get_summary()
        except (McapError, ValueError, EOFError, OSError, Exception) as exc:
            log.debug("%s has no usable summary (%s): reading it record by record", self.path, exc)
            return False
        if summary is None or not summary.chunk_indexes:
            return False
        for s in summary.schemas.values():
            self.schemas[s.id] = (s.name, s.encoding, bytes(s.data))
        for c in summary.channels.values():
            self._raw_channels[c.id] = c
            self._resolve(c.id)
        try:
            for md in reader.iter_metadata():
                self.metadata[md.name] = dict(md.metadata)
        except (McapError, Exception) as exc:
            log.warning("%s: metadata unreadable: %s", self.path, exc)
        from mcap.records import MessageIndex

        # Only the accepted channels' message indexes are read (the chunk index says where each
        # is); the others are counted from the statistics, their time range from their chunks'.
        skipped: dict[int, list[int]] = {}
        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            k = self._chunks.add(ci.chunk_start_offset)
            block_end = ci.chunk_start_offset + ci.chunk_length + ci.message_index_length
            offsets = sorted(ci.message_index_offsets.items(), key=lambda kv: kv[1])
            if not offsets or ci.message_index_length == 0:
                self._index_from_content(k)
                continue
            for j, (cid, off) in enumerate(offsets):
                ch = self.channels.get(cid)
                if ch is None or not self._accept(ch):
                    span = skipped.setdefault(cid, [ci.message_start_time, ci.message_end_time])
                    span[0], span[1] = min(span[0], ci.message_start_time), max(span[1], ci.message_end_time)
                    continue
                end = offsets[j + 1][1] if j + 1 < len(offsets) else block_end
                rec = next(records(Window(self._fd, off, end)), None)
                if isinstance(rec, MessageIndex):
                    self._add_index(rec.channel_id, k, rec.records)
        stats = summary.statistics
        if stats is not None and stats.message_count:
            self._stats_range = (int(stats.message_start_time), int(stats.message_end_time))
        for cid, (lo, hi) in skipped.items():
            n = stats.channel_message_counts.get(cid, 0) if stats is not None else 0
            if n:
                self.counts[cid] += int(n)
                self.first_ns[cid], self.last_ns[cid] = int(lo), int(hi)
        self.finished = True
        self._header_seen = True
        self.bytes_indexed = size
        self._merge()
        return True

    def refresh(self) -> int:
        """Index the complete records added since the last call; returns how many messages were
        added to the index."""
        from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, MessageIndex, Metadata, Schema

        with self._lock:
            if self.finished:
                return 0
            size = os.fstat(self._fd).st_size
            win = Window(self._fd, self._pos, size)
            last_chunk = len(self._chunks) - 1
            for rec in records(win):
                start, self._pos = self._pos, win.pos
                if isinstance(rec, Chunk):
                    if last_chunk >= 0 and last_chunk not in self._has_index:
                        self._index_from_content(last_chunk)  # its message indexes never came
                    last_chunk = self._chunks.add(start)
                elif isinstance(rec, MessageIndex):
                    if last_chunk >= 0 and self._chunks.is_record(last_chunk):
                        if rec.channel_id not in self.channels and rec.channel_id not in self._missing:
                            self._definitions_from(last_chunk, rec.channel_id)
                        self._add_index(rec.channel_id, last_chunk, rec.records)
                elif isinstance(rec, Message):  # an unchunked file
                    self._add_index(rec.channel_id, self._chunks.add(start, top_level_message=True),
                                    [(rec.log_time, -1)])
                    last_chunk = -1
                elif isinstance(rec, (Schema, Channel)):
                    self._definition(rec)
                elif isinstance(rec, Metadata):
                    self.metadata[rec.name] = dict(rec.metadata)
                elif isinstance(rec, Header):
                    self._header_seen = True
                elif isinstance(rec, (DataEnd, Footer)):
                    self.finished = True
                    break
            # A chunk whose indexes have not come yet: index it from its content now, so a log
            # being written shows its newest second without waiting for the next chunk.
            if last_chunk >= 0 and last_chunk not in self._has_index:
                self._index_from_content(last_chunk)
            self.bytes_indexed = self._pos
            return self._merge()

    def _add_index(self, cid: int, k: int, records) -> None:
        if k in self._content_indexed:
            return  # indexed from its records already (its message indexes came late)
        self._has_index.add(k)
        self._table.add(cid, k, records)

    def _index_from_content(self, k: int) -> None:
        """Index chunk ``k`` from its records (no message index for it, or not yet)."""
        self._content_indexed.add(k)
        try:
            messages, definitions = self._chunks.load(k)
        except Exception as exc:
            log.warning("%s: chunk %d unreadable (%s); its messages are not indexed", self.path, k, exc)
            return
        for d in definitions:
            self._definition(d)
        by_channel: dict[int, list] = collections.defaultdict(list)
        for off, msg in messages.items():
            by_channel[msg.channel_id].append((msg.log_time, off))
        for cid, recs in by_channel.items():
            self._table.add(cid, k, recs)

    def _definition(self, rec) -> None:
        from mcap.records import Schema

        if isinstance(rec, Schema):
            self.schemas.setdefault(rec.id, (rec.name, rec.encoding, bytes(rec.data)))
            for cid in list(self._raw_channels):
                self._resolve(cid)
            return
        self._raw_channels.setdefault(rec.id, rec)
        self._resolve(rec.id)

    def _resolve(self, cid: int) -> None:
        raw = self._raw_channels.get(cid)
        if raw is None or cid in self.channels:
            return
        if raw.schema_id and raw.schema_id not in self.schemas:
            return  # its schema is in an earlier chunk
        sname = self.schemas[raw.schema_id][0] if raw.schema_id else ""
        self.channels[cid] = ChannelInfo(cid, raw.topic, raw.message_encoding, sname, dict(raw.metadata))

    def _definitions_from(self, k: int, cid: int) -> None:
        # The channel is registered just before its first message: in this chunk or an earlier one.
        for j in range(k, -1, -1):
            if not self._chunks.is_record(j):
                continue
            try:
                _msgs, definitions = self._chunks.load(j)
            except Exception as exc:
                log.warning("%s: chunk %d unreadable: %s", self.path, j, exc)
                continue
            for d in definitions:
                self._definition(d)
            if cid in self.channels:
                return
        self._missing.add(cid)  # not searched again
        log.warning("%s: channel %d has no definition; its messages are not indexed", self.path, cid)

    def _merge(self) -> int:
        def accepted(cid: int) -> bool:
            ch = self.channels.get(cid)
            return ch is not None and self._accept(ch)

        return self._table.merge(accepted)

    def _check_format(self) -> None:
        meta = self.metadata.get("sewerdrone.mission", {})
        try:
            fmt = int(meta.get("log_format", "1"))
        except ValueError:
            fmt = S.LOG_FORMAT + 1
        if fmt > S.LOG_FORMAT:
            self._file.close()
            raise LogFormatError(f"{self.path} is of log format {meta.get('log_format')!r}, newer than this reader "
                                 f"(log format {S.LOG_FORMAT}): update sewerdrone")

    @property
    def log_format(self) -> int:
        """The log format of the file (1: frames as codec bytes beside base64 JSON copies; 2: each
        frame once, as a Foxglove protobuf image)."""
        if any(ch.is_image for ch in self.channels.values()):
            return S.LOG_FORMAT
        try:
            return int(self.metadata.get("sewerdrone.mission", {}).get("log_format", "1"))
        except ValueError:
            return 1

    # -- reading --------------------------------------------------------------------------------

    @property
    def times_ns(self) -> np.ndarray:
        return self._table.times_ns

    @property
    def channel_ids(self) -> np.ndarray:
        return self._table.channel_ids

    def __len__(self) -> int:
        return len(self.times_ns)

    @property
    def start_ns(self) -> int:
        """Log time of the first indexed message (0 when empty)."""
        return int(self.times_ns[0]) if len(self.times_ns) else 0

    @property
    def end_ns(self) -> int:
        """Log time of the last indexed message (0 when empty)."""
        return int(self.times_ns[-1]) if len(self.times_ns) else 0

    @property
    def time_range_ns(self) -> tuple[int, int]:
        """First and last log time of every message of the file (indexed or only counted; (0, 0)
        when empty)."""
        if self._stats_range is not None:
            return self._stats_range
        if not self.first_ns:
            return (0, 0)
        return (min(self.first_ns.values()), max(self.last_ns.values()))

    def replayable_count(self) -> int:
        """How many messages the project's own channels hold (frames included), indexed or not."""
        return sum(n for cid, n in self.counts.items() if cid in self.channels and self.channels[cid].replayable)

    def channel_positions(self, channel_id: int) -> np.ndarray:
        """Positions (into the sorted index) of one channel's messages."""
        return self._table.by_channel.get(int(channel_id), np.zeros(0, np.int64))

    def position_at(self, t_ns: int) -> int:
        """Index position of the first message with log time > ``t_ns``."""
        return int(np.searchsorted(self.times_ns, int(t_ns), side="right"))

    def latest_at(self, t_ns: int) -> dict[int, int]:
        """Channel id → position of its latest message with log time ≤ ``t_ns`` (channels with none
        are left out)."""
        out = {}
        for cid, pos in self._table.by_channel.items():
            i = int(np.searchsorted(self.times_ns[pos], int(t_ns), side="right")) - 1
            if i >= 0:
                out[cid] = int(pos[i])
        return out

    def read_record(self, i: int):
        """The message at index position ``i`` as stored: its channel and the ``mcap`` Message
        record (``log_time``, ``publish_time``, ``sequence``, ``data``)."""
        with self._lock:
            k = int(self._table.chunk_of[i])
            off = int(self._table.offset_of[i])
            data = self._chunks.cached(k)
            try:
                msg = data if off < 0 else message_at(data, off)
            except Exception as exc:
                raise LogFormatError(f"{self.path}: index entry {i} does not point at a message ({exc})") from None
            if msg is None or getattr(msg, "channel_id", None) not in self.channels:
                raise LogFormatError(f"{self.path}: index entry {i} does not point at a message")
            return self.channels[msg.channel_id], msg

    def payload(self, ch: ChannelInfo, msg) -> bytes:
        """The codec bytes of a stored message: a frame stored as a Foxglove image is rebuilt as its
        :class:`~sewerdrone.messages.Image` and encoded; other channels' bytes as stored."""
        if ch.is_image:
            try:
                return m.encode(S.image_from_record(ch.schema_name, ch.metadata, msg.data, msg.sequence))
            except DecodeError as exc:
                if "newer" in str(exc):
                    raise LogFormatError(f"{self.path}: {exc}") from None
                log.warning("%s: a frame on %s does not decode: %s", self.path, ch.topic, exc)
                return b""
        return bytes(msg.data)

    def read(self, i: int) -> tuple[ChannelInfo, int, bytes]:
        """The message at index position ``i``: its channel, log time (ns) and payload bytes (codec
        bytes for the project's channels, frames included)."""
        ch, t, _pub, data = self.read_full(i)
        return ch, t, data

    def read_full(self, i: int) -> tuple[ChannelInfo, int, int, bytes]:
        """As :meth:`read`, with the publish time too (the recorder's receive time, ns)."""
        ch, msg = self.read_record(i)
        return ch, int(msg.log_time), int(msg.publish_time), self.payload(ch, msg)

    def topics(self) -> dict[str, ChannelInfo]:
        """Topic → channel of every channel seen."""
        return {ch.topic: ch for ch in self.channels.values()}

    def close(self) -> None:
        with self._lock:
            self._chunks.clear()
            self._file.close()

    def __enter__(self) -> "LogIndex":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
