"""The records of an MCAP file, growing or finished, read with the ``mcap`` library where it reaches,
and the two things it lacks for following a growing file, kept minimal here:

1. **Resuming after an incomplete record.** The library's readers need the summary (``SeekingReader``)
   or read a stream once from its start (``StreamReader``, ``NonSeekingReader``); none reports where a
   record ends, and ``ReadDataStream`` accepts a short read at the end of the file as if it were the
   whole record. :class:`Window` is the file object handed to ``StreamReader``: it reads with
   ``os.pread`` and returns either all the bytes asked for or none (so the library raises
   ``EndOfFile`` at a record still being written), and its position after each record is where the
   next :meth:`groundstation.logs.index.LogIndex.refresh` starts a new ``StreamReader``.
2. **Reading one message by its ``MessageIndex`` offset.** The library only iterates all of a
   chunk's records (``breakup_chunk``) and drops their offsets. :func:`message_at` reads the one
   record at a message index's offset in the chunk's uncompressed records with the library's
   ``ReadDataStream`` and ``Message.read`` (record framing: opcode u8, length u64); a chunk that lost
   its message indexes (a kill between the chunk and its indexes) is walked record by record the
   same way (:func:`chunk_records`, with ``Schema.read`` / ``Channel.read`` for its definitions).

:class:`ChunkStore` numbers the chunks of one file (and, in an unchunked file, its top-level
messages), reads them on demand and keeps the newest few decompressed.
"""

from __future__ import annotations

import collections
import io
import logging
import os
import struct

log = logging.getLogger(__name__)


class LogFormatError(ValueError):
    """The file is not an MCAP file (or is damaged before its first message), or is of a log format
    this reader does not know."""


class Window:
    """A read-only view of ``fd`` from ``pos`` to ``end`` that returns whole reads or nothing.

    Deliberately not an ``io.RawIOBase``: ``StreamReader`` would wrap that in a ``BufferedReader``,
    whose read-ahead hides where a record ends. It reads ahead itself (``os.pread`` of up to 256 KiB,
    never past ``end``) but counts ``pos`` by what it handed out.
    """

    _AHEAD = 256 * 1024

    def __init__(self, fd: int, pos: int, end: int) -> None:
        self.fd, self.pos, self.end = fd, int(pos), int(end)
        self._buf = b""
        self._buf_at = self.pos

    def read(self, n: int = -1) -> bytes:
        if n is None or n < 0:
            n = self.end - self.pos
        if self.pos + n > self.end:
            return b""  # a record still being written: the library raises EndOfFile
        lo = self.pos - self._buf_at
        if lo < 0 or lo + n > len(self._buf):
            size = min(max(n, self._AHEAD), self.end - self.pos)
            self._buf = os.pread(self.fd, size, self.pos)
            self._buf_at, lo = self.pos, 0
            if len(self._buf) < n:
                return b""
        data = self._buf[lo : lo + n]
        self.pos += n
        return data


def records(stream, *, on_error: str = "stop"):
    """Top-level records of ``stream`` (no magic) until its end or an incomplete record."""
    from mcap.exceptions import EndOfFile, McapError
    from mcap.stream_reader import StreamReader

    it = StreamReader(stream, skip_magic=True, emit_chunks=True).records
    while True:
        try:
            rec = next(it)
        except (StopIteration, EndOfFile):
            return
        except (McapError, struct.error, UnicodeDecodeError) as exc:
            if on_error == "raise":
                raise
            log.warning("stopped reading at a damaged record: %s", exc)
            return
        yield rec


def chunk_data(chunk) -> bytes:
    """The uncompressed records of a chunk (decompressed by the library)."""
    from mcap.stream_reader import get_chunk_data_stream

    stream, n = get_chunk_data_stream(chunk)
    return stream.read(n)


def message_at(data: bytes, offset: int):
    """The message record at ``offset`` of a chunk's uncompressed records (``Message.read``)."""
    from mcap.data_stream import ReadDataStream
    from mcap.opcode import Opcode
    from mcap.records import Message

    buf = io.BytesIO(data)
    buf.seek(offset)
    stream = ReadDataStream(buf)
    if stream.read1() != Opcode.MESSAGE:
        return None
    return Message.read(stream, stream.read8())


def chunk_records(data: bytes) -> tuple[dict[int, object], list]:
    """Messages of a chunk's uncompressed records by offset, and its schema/channel records."""
    from mcap.data_stream import ReadDataStream
    from mcap.opcode import Opcode
    from mcap.records import Channel, Message, Schema

    stream, n = ReadDataStream(io.BytesIO(data)), len(data)
    messages: dict[int, object] = {}
    definitions: list = []
    while stream.count < n:
        off = stream.count
        opcode = stream.read1()
        length = stream.read8()
        if opcode == Opcode.MESSAGE:
            messages[off] = Message.read(stream, length)
        elif opcode == Opcode.SCHEMA:
            definitions.append(Schema.read(stream))
        elif opcode == Opcode.CHANNEL:
            definitions.append(Channel.read(stream))
        else:
            stream.read(length)
    return messages, definitions


class ChunkStore:
    """The chunks of one MCAP file by number ``k`` (in file order), read on demand.

    In an unchunked file each top-level message stands for a chunk of its own (:meth:`is_record`
    is False for it). The callers hold the index's lock.

    Parameters
    ----------
    fd : int
        The open file.
    path : str
        Its name (for errors).
    cache_chunks : int
        How many decompressed chunks to keep (at least 2).
    """

    def __init__(self, fd: int, path: str, cache_chunks: int) -> None:
        self.fd, self.path = fd, path
        self.offsets: list[int] = []  # file offset of each chunk record (or of a top-level message)
        self._top: set[int] = set()  # "chunks" that are top-level messages (unchunked files)
        self._cache: collections.OrderedDict[int, object] = collections.OrderedDict()
        self._cache_size = max(2, int(cache_chunks))

    def __len__(self) -> int:
        return len(self.offsets)

    def add(self, offset: int, *, top_level_message: bool = False) -> int:
        """Number the chunk record (or top-level message) at file ``offset``; returns its ``k``."""
        self.offsets.append(int(offset))
        k = len(self.offsets) - 1
        if top_level_message:
            self._top.add(k)
        return k

    def is_record(self, k: int) -> bool:
        """True when ``k`` is a chunk record (not a top-level message)."""
        return k not in self._top

    def read(self, k: int):
        """Chunk ``k`` uncompressed (bytes), or the top-level Message record it stands for."""
        from mcap.records import Chunk, Message

        off = self.offsets[k]
        rec = next(records(Window(self.fd, off, os.fstat(self.fd).st_size), on_error="raise"), None)
        if isinstance(rec, Message):
            return rec
        if not isinstance(rec, Chunk):
            raise LogFormatError(f"{self.path}: no chunk at offset {off}")
        return chunk_data(rec)

    def load(self, k: int) -> tuple[dict, list]:
        """Every message (by offset) and definition of chunk ``k``."""
        data = self.read(k)
        if not isinstance(data, (bytes, bytearray, memoryview)):
            return {-1: data}, []
        return chunk_records(data)

    def cached(self, k: int):
        """As :meth:`read`, through the cache of recent chunks."""
        data = self._cache.get(k)
        if data is not None:
            self._cache.move_to_end(k)
            return data
        data = self.read(k)
        self._cache[k] = data
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return data

    def clear(self) -> None:
        self._cache.clear()
