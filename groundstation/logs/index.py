"""A seek index over an MCAP mission log, built once and extended while the file grows.

The index is built from the file's own indexes: one linear pass over the top-level records that reads
each chunk's header (time range, compression, sizes) and the message-index records that follow it
(log time and offset of every message of every channel) and *skips* the chunk data. Channel
definitions live inside chunks, so a chunk is opened only when it introduces a channel. This works the
same for a finished file and for one still being written (or cut by a crash): the pass stops at the
first incomplete record and :meth:`LogIndex.refresh` continues from there later (tailing).

A message is then read by decompressing its chunk (a small LRU cache keeps recent chunks), so a seek
costs one binary search per channel and a few chunk reads.
"""

from __future__ import annotations

import collections
import logging
import os
import struct
import threading
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from groundstation.logs import schemas as S

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_MESSAGE_INDEX = 1, 2, 3, 4, 5, 6, 7
OP_DATA_END = 0x0F
_REC = struct.Struct("<BQ")
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_MSG_HEAD = struct.Struct("<HIQQ")
_MAX_RECORD = 1 << 32


class LogFormatError(ValueError):
    """The file is not an MCAP file (or is damaged before its first message)."""


@dataclass(frozen=True)
class ChannelInfo:
    """One channel of a log: topic, encodings, schema name, metadata and the wire type name."""

    id: int
    topic: str
    message_encoding: str
    schema_name: str
    metadata: dict = field(default_factory=dict)

    @property
    def type_name(self) -> str:
        """The sewerdrone message type (``Image``...), or "" for Foxglove / unknown channels."""
        if self.schema_name.startswith(S.SCHEMA_PREFIX):
            return self.schema_name[len(S.SCHEMA_PREFIX) :]
        return ""

    @property
    def replayable(self) -> bool:
        """True for the project's own channels (codec bytes that replay republishes)."""
        return self.message_encoding == S.SEWERDRONE_ENCODING


@dataclass(frozen=True)
class _Chunk:
    data_offset: int
    data_len: int
    compression: str
    uncompressed_size: int
    start_ns: int
    end_ns: int


def _read_str(buf: bytes | memoryview, off: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, off)
    off += 4
    return bytes(buf[off : off + n]).decode("utf-8", errors="replace"), off + n


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise LogFormatError(f"unsupported chunk compression {compression!r}")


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
        How many decompressed chunks to keep.

    Attributes
    ----------
    times_ns : (N,) int64 array
        Log time of every indexed message, sorted.
    channel_ids : (N,) int32 array
        Its channel.
    finished : bool
        The data section ended (a complete file); False for a file being written or cut.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        accept: Callable[[ChannelInfo], bool] | None = None,
        cache_chunks: int = 48,
    ) -> None:
        self.path = os.fspath(path)
        self._accept = accept or (lambda ch: ch.replayable)
        self._lock = threading.RLock()
        try:
            self._file = open(self.path, "rb")
        except OSError as exc:
            raise LogFormatError(f"cannot open the log {self.path}: {exc}") from exc
        head = self._file.read(len(MAGIC))
        if head != MAGIC:
            self._file.close()
            raise LogFormatError(f"{self.path} is not an MCAP file (bad magic {head[:8]!r})")
        self._pos = len(MAGIC)
        self.finished = False
        self.channels: dict[int, ChannelInfo] = {}
        self.schemas: dict[int, tuple[str, str, bytes]] = {}
        self._raw_channels: dict[int, tuple] = {}
        self.counts: collections.Counter = collections.Counter()
        self.first_ns: dict[int, int] = {}
        self.last_ns: dict[int, int] = {}
        self._chunks: list[_Chunk] = []
        self._cache: collections.OrderedDict[int, bytes] = collections.OrderedDict()
        self._cache_size = max(2, int(cache_chunks))
        self._pending: list[tuple[int, int, bytes]] = []
        self.times_ns = np.zeros(0, np.int64)
        self.channel_ids = np.zeros(0, np.int32)
        self._chunk_of = np.zeros(0, np.int64)
        self._offset_of = np.zeros(0, np.int64)
        self._by_channel: dict[int, np.ndarray] = {}
        self.bytes_indexed = 0
        self.refresh()

    # -- building -------------------------------------------------------------------------------

    def refresh(self) -> int:
        """Index the complete records added since the last call; returns how many messages were
        added to the index."""
        with self._lock:
            if self.finished:
                return 0
            fd = self._file.fileno()
            size = os.fstat(fd).st_size
            pos = self._pos
            # pread of exact sizes: buffered reads would fetch 8 KiB at every record and re-read the
            # frames that the index skips.
            while True:
                if pos + _REC.size > size:
                    break
                op, length = _REC.unpack(os.pread(fd, _REC.size, pos))
                if length > _MAX_RECORD:
                    log.warning("%s: implausible record length %d at %d; stopping there", self.path, length, pos)
                    self.finished = True
                    break
                body = pos + _REC.size
                end = body + length
                if end > size:
                    break  # incomplete record: the writer is still at it (or was cut here)
                if op == OP_CHUNK:
                    head = os.pread(fd, min(length, 28 + 4 + 64), body)
                    start_ns, end_ns, usize, _crc = struct.unpack_from("<QQQI", head, 0)
                    comp, off = _read_str(head, 28)
                    (rlen,) = _U64.unpack_from(head, off)
                    self._chunks.append(_Chunk(body + off + 8, rlen, comp, usize, start_ns, end_ns))
                elif op == OP_MESSAGE_INDEX:
                    self._message_index(os.pread(fd, length, body))
                elif op == OP_MESSAGE:
                    content = os.pread(fd, min(length, _MSG_HEAD.size), body)
                    cid, _seq, t, _pub = _MSG_HEAD.unpack_from(content, 0)
                    self._pending.append((cid, -1, struct.pack("<QQ", t, pos)))
                elif op in (OP_SCHEMA, OP_CHANNEL):
                    self._definition(op, os.pread(fd, length, body))
                elif op in (OP_DATA_END, OP_FOOTER):
                    self.finished = True
                    pos = end
                    break
                pos = end
            self._pos = pos
            self.bytes_indexed = pos
            return self._merge()

    def _message_index(self, content: bytes) -> None:
        if not self._chunks:
            return
        (cid,) = _U16.unpack_from(content, 0)
        (n,) = _U32.unpack_from(content, 2)
        k = len(self._chunks) - 1
        if cid not in self.channels:
            self._find_definitions(k, cid)
        # Kept as raw (log time u64, offset u64) records; turned into arrays once per refresh.
        self._pending.append((cid, k, content[6 : 6 + (n // 16) * 16]))

    def _definition(self, op: int, content: bytes | memoryview) -> None:
        if op == OP_SCHEMA:
            (sid,) = _U16.unpack_from(content, 0)
            name, off = _read_str(content, 2)
            enc, off = _read_str(content, off)
            (n,) = _U32.unpack_from(content, off)
            self.schemas[sid] = (name, enc, bytes(content[off + 4 : off + 4 + n]))
            return
        cid, sid = struct.unpack_from("<HH", content, 0)
        topic, off = _read_str(content, 4)
        enc, off = _read_str(content, off)
        (mlen,) = _U32.unpack_from(content, off)
        off += 4
        stop = off + mlen
        meta = {}
        while off < stop:
            k, off = _read_str(content, off)
            v, off = _read_str(content, off)
            meta[k] = v
        self._raw_channels.setdefault(cid, (sid, topic, enc, meta))
        self._resolve(cid)

    def _resolve(self, cid: int) -> None:
        raw = self._raw_channels.get(cid)
        if raw is None or cid in self.channels:
            return
        sid, topic, enc, meta = raw
        if sid and sid not in self.schemas:
            return  # its schema is in an earlier chunk
        sname = self.schemas[sid][0] if sid else ""
        self.channels[cid] = ChannelInfo(cid, topic, enc, sname, meta)

    def _find_definitions(self, k: int, cid: int) -> None:
        # The channel is registered just before its first message: in this chunk or an earlier one.
        for j in range(k, -1, -1):
            for op, content in self._records(self._chunk_data(j)):
                if op in (OP_SCHEMA, OP_CHANNEL):
                    self._definition(op, content)
            self._resolve(cid)
            if cid in self.channels:
                return
        log.warning("%s: channel %d has no definition; its messages are not indexed", self.path, cid)

    @staticmethod
    def _records(data: bytes):
        mv = memoryview(data)
        off = 0
        while off + _REC.size <= len(mv):
            op, length = _REC.unpack_from(mv, off)
            start = off + _REC.size
            if start + length > len(mv):
                return
            yield op, mv[start : start + length]
            off = start + length

    def _merge(self) -> int:
        if not self._pending:
            return 0
        pending, self._pending = self._pending, []
        lens = np.fromiter((len(r) // 16 for _c, _k, r in pending), np.int64, len(pending))
        recs = np.frombuffer(b"".join(r for _c, _k, r in pending), dtype=[("t", "<u8"), ("o", "<u8")])
        cids = np.repeat(np.fromiter((c for c, _k, _r in pending), np.int32, len(pending)), lens)
        ks = np.repeat(np.fromiter((k for _c, k, _r in pending), np.int64, len(pending)), lens)
        t_new = recs["t"].astype(np.int64)
        accepted = []
        for cid in np.unique(cids):
            sel = cids == cid
            c = int(cid)
            ts = t_new[sel]
            self.counts[c] += int(sel.sum())
            self.first_ns[c] = min(self.first_ns.get(c, int(ts.min())), int(ts.min()))
            self.last_ns[c] = max(self.last_ns.get(c, int(ts.max())), int(ts.max()))
            ch = self.channels.get(c)
            if ch is not None and self._accept(ch):
                accepted.append(c)
        keep = np.isin(cids, accepted)
        added = int(keep.sum())
        if not added:
            return 0
        t = np.concatenate([self.times_ns, t_new[keep]])
        c = np.concatenate([self.channel_ids, cids[keep]])
        k = np.concatenate([self._chunk_of, ks[keep]])
        o = np.concatenate([self._offset_of, recs["o"][keep].astype(np.int64)])
        order = np.argsort(t, kind="stable")
        self.times_ns, self.channel_ids, self._chunk_of, self._offset_of = t[order], c[order], k[order], o[order]
        self._by_channel = {int(cid): np.flatnonzero(self.channel_ids == cid) for cid in np.unique(self.channel_ids)}
        return added

    # -- reading --------------------------------------------------------------------------------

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

    def channel_positions(self, channel_id: int) -> np.ndarray:
        """Positions (into the sorted index) of one channel's messages."""
        return self._by_channel.get(int(channel_id), np.zeros(0, np.int64))

    def position_at(self, t_ns: int) -> int:
        """Index position of the first message with log time > ``t_ns``."""
        return int(np.searchsorted(self.times_ns, int(t_ns), side="right"))

    def latest_at(self, t_ns: int) -> dict[int, int]:
        """Channel id → position of its latest message with log time ≤ ``t_ns`` (channels with none
        are left out)."""
        out = {}
        for cid, pos in self._by_channel.items():
            i = int(np.searchsorted(self.times_ns[pos], int(t_ns), side="right")) - 1
            if i >= 0:
                out[cid] = int(pos[i])
        return out

    def _chunk_data(self, k: int) -> bytes:
        data = self._cache.get(k)
        if data is not None:
            self._cache.move_to_end(k)
            return data
        ch = self._chunks[k]
        data = _decompress(ch.compression, os.pread(self._file.fileno(), ch.data_len, ch.data_offset), ch.uncompressed_size)
        self._cache[k] = data
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return data

    def read(self, i: int) -> tuple[ChannelInfo, int, bytes]:
        """The message at index position ``i``: its channel, log time (ns) and payload bytes."""
        ch, t, _pub, data = self.read_full(i)
        return ch, t, data

    def read_full(self, i: int) -> tuple[ChannelInfo, int, int, bytes]:
        """As :meth:`read`, with the publish time too (the recorder's receive time, ns)."""
        with self._lock:
            k = int(self._chunk_of[i])
            off = int(self._offset_of[i])
            if k < 0:
                fd = self._file.fileno()
                op, length = _REC.unpack(os.pread(fd, _REC.size, off))
                content = os.pread(fd, length, off + _REC.size)
                base = 0
            else:
                content = self._chunk_data(k)
                op, length = _REC.unpack_from(content, off)
                base = off + _REC.size
            if op != OP_MESSAGE:
                raise LogFormatError(f"{self.path}: index entry {i} does not point at a message")
            cid, _seq, t, pub = _MSG_HEAD.unpack_from(content, base)
            data = bytes(content[base + _MSG_HEAD.size : base + length])
            return self.channels[cid], int(t), int(pub), data

    def topics(self) -> dict[str, ChannelInfo]:
        """Topic → channel of every channel seen."""
        return {ch.topic: ch for ch in self.channels.values()}

    def close(self) -> None:
        with self._lock:
            self._cache.clear()
            self._file.close()

    def __enter__(self) -> "LogIndex":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
