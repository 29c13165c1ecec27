"""Synchronous MCAP writing of sewerdrone payloads (the recorder's and the bag importer's one code path).

:class:`LogWriter` registers one channel per Zenoh key on first sight and writes every message with
its own stamp as log time, through the public API of the ``mcap`` library only (``Writer``:
``register_schema``, ``register_channel``, ``add_message``, ``add_metadata``, ``flush``, ``finish``).

Camera frames are stored once, binary, as the Foxglove message that shows them
(:func:`groundstation.logs.schemas.image_record`: ``foxglove.CompressedImage`` for tracking frames,
``foxglove.RawImage`` 16UC1 for depth); every other payload as the codec bytes it came as, plus its
Foxglove JSON view. :meth:`LogWriter.flush` (``mcap.Writer.flush``: closes the open chunk with its
message indexes and flushes the file) bounds what a ``kill -9`` loses.

Frames and the small messages go into separate chunks: frames are written as they come, the small
messages (state, detections, plans, events, Foxglove views) wait in a buffer of at most
``chunk_size // 4`` bytes that :meth:`LogWriter.flush` (or the buffer filling up) writes as a chunk of
its own, the open frame chunk closed first. So the replay timeline, seeks and reports read small
chunks and never decompress a frame to get at a state message; MCAP readers order by log time, not
by chunk.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass, field
from typing import Any, BinaryIO

from sewerdrone import messages as m
from sewerdrone.errors import DecodeError

from groundstation.logs import schemas as S

log = logging.getLogger(__name__)

#: Metadata record name holding what the recorder knows about the mission.
METADATA_NAME = "sewerdrone.mission"


@dataclass
class WriterStats:
    """Counts of one writer: messages per topic, payload bytes as received, bytes stored for them,
    frames stored as Foxglove images, undecodable payloads, Foxglove failures."""

    messages: int = 0
    foxglove_messages: int = 0
    bytes: int = 0
    stored_bytes: int = 0
    images: int = 0
    decode_errors: int = 0
    foxglove_errors: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)
    start_ns: int = 0
    end_ns: int = 0


class LogWriter:
    """Writes sewerdrone payloads to one MCAP file.

    Parameters
    ----------
    path : str or os.PathLike
        The file to create (truncated when it exists).
    chunk_size : int
        Chunk size in bytes (uncompressed). Whatever is in the open chunk is lost on a crash unless
        :meth:`flush` ran since; the recorder flushes at least once a second.
    foxglove : bool
        Also write Foxglove JSON views of the non-image messages on ``foxglove/...`` topics (frames
        are Foxglove messages in any case).
    compression : str
        ``"zstd"``, ``"lz4"`` or ``"none"``.
    metadata : dict of str to str, optional
        Written as a metadata record named :data:`METADATA_NAME`.
    jpeg_quality : int, optional
        Raw mono8 frames are stored as JPEG at this quality (10–100); None: lossless PNG. JPEG
        frames are always kept byte for byte, depth always exact.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        chunk_size: int = 1024 * 1024,
        foxglove: bool = True,
        compression: str = "zstd",
        metadata: dict[str, str] | None = None,
        jpeg_quality: int | None = None,
    ) -> None:
        from mcap.writer import CompressionType, Writer

        if int(chunk_size) < 1024:
            raise ValueError(f"chunk_size must be at least 1024 bytes, got {chunk_size}")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}.get(compression)
        if comp is None:
            raise ValueError(f"compression must be 'zstd', 'lz4' or 'none', got {compression!r}")
        if jpeg_quality is not None and not 10 <= int(jpeg_quality) <= 100:
            raise ValueError(f"jpeg_quality must be within 10–100 or None, got {jpeg_quality}")
        if not callable(getattr(Writer, "flush", None)):
            raise RuntimeError("LogWriter needs mcap >= 1.6 (mcap.writer.Writer.flush)")
        self.path = os.fspath(path)
        self.foxglove = bool(foxglove)
        self.jpeg_quality = None if jpeg_quality is None else int(jpeg_quality)
        self.stats = WriterStats()
        self._file: BinaryIO = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=int(chunk_size), compression=comp)
        self._writer.start(profile=S.PROFILE, library="sewerdrone-recorder")
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple, int] = {}
        self._small: list[tuple[int, int, bytes, int]] = []  # (channel, log time, data, publish time)
        self._small_bytes = 0
        self._small_cap = max(int(chunk_size) // 4, 1024)
        self._closed = False
        meta = {"log_format": str(S.LOG_FORMAT)}
        meta.update({str(k): str(v) for k, v in (metadata or {}).items()})
        self._writer.add_metadata(METADATA_NAME, meta)
        self._file.flush()

    # -- channels ---------------------------------------------------------------------------

    def _schema_id(self, name: str, encoding: str, data: Any) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._writer.register_schema(name=name, encoding=encoding, data=data())
            self._schemas[name] = sid
        return sid

    def _channel_id(self, key: tuple, topic: str, encoding: str, schema: str, schema_encoding: str,
                    schema_data: Any, meta: dict[str, str]) -> int:
        """``schema_data``: a callable giving the schema bytes (only called for a new schema), or
        None for a channel without schema."""
        cid = self._channels.get(key)
        if cid is None:
            sid = self._schema_id(schema, schema_encoding, schema_data) if schema_data is not None else 0
            cid = self._writer.register_channel(topic=topic, message_encoding=encoding, schema_id=sid, metadata=meta)
            self._channels[key] = cid
        return cid

    # -- writing ----------------------------------------------------------------------------

    def write(self, key: str, payload: bytes, *, receive_ns: int, msg: Any = None) -> int:
        """Write one payload as it came on ``key``; returns its log time (ns).

        ``msg`` is the decoded message when the caller has it (saves decoding again). A camera
        frame is stored as its Foxglove image; a payload that does not decode is still written (on a
        channel with no schema, log time = ``receive_ns``) and counted in ``stats.decode_errors``.
        """
        if self._closed:
            raise ValueError("the log writer is closed")
        payload = bytes(payload)
        if msg is None:
            try:
                msg = m.decode(payload)
            except DecodeError as exc:
                self.stats.decode_errors += 1
                log.debug("recording an undecodable payload on %s: %s", key, exc)
                msg = None
        st = self.stats
        stored = None
        if msg is not None:
            t_ns = S.log_time_ns(msg, receive_ns)
            if isinstance(msg, m.Image):
                stored = self._write_image(key, msg, t_ns, receive_ns)
            if stored is None:
                tname = type(msg).TYPE
                cid = self._channel_id(
                    (key, S.SEWERDRONE_ENCODING), key, S.SEWERDRONE_ENCODING, S.schema_name(tname), "jsonschema",
                    lambda: json.dumps(S.json_schema_for(type(msg)), sort_keys=True).encode(),
                    {"type": tname, "schema_version": str(m.SCHEMA_VERSION)},
                )
                self._add_small(cid, t_ns, payload, receive_ns)
                stored = len(payload)
        else:
            t_ns = int(receive_ns)
            cid = self._channel_id((key, S.SEWERDRONE_ENCODING), key, S.SEWERDRONE_ENCODING, "", "", None,
                                   {"type": "", "undecodable": "true"})
            self._add_small(cid, t_ns, payload, receive_ns)
            stored = len(payload)
        st.messages += 1
        st.bytes += len(payload)
        st.stored_bytes += stored
        st.per_topic[key] = st.per_topic.get(key, 0) + 1
        st.start_ns = t_ns if st.start_ns == 0 else min(st.start_ns, t_ns)
        st.end_ns = max(st.end_ns, t_ns)
        if self.foxglove and msg is not None and not isinstance(msg, m.Image):
            try:
                extras = S.foxglove_messages(key, msg, t_ns)
            except Exception:  # a Foxglove view must never lose the original message
                st.foxglove_errors += 1
                log.exception("Foxglove conversion of %s on %s failed", type(msg).__name__, key)
                extras = []
            for fx in extras:
                fcid = self._channel_id(
                    (fx.topic, "json"), fx.topic, "json", fx.schema, "jsonschema",
                    lambda: json.dumps(S.FOXGLOVE_SCHEMAS[fx.schema]).encode(), {"source": key},
                )
                data = fx.encode()
                self._add_small(fcid, t_ns, data, receive_ns)
                st.foxglove_messages += 1
                st.stored_bytes += len(data)
        return t_ns

    def _add_small(self, cid: int, t_ns: int, data: bytes, receive_ns: int) -> None:
        self._small.append((cid, t_ns, data, int(receive_ns)))
        self._small_bytes += len(data) + 31
        if self._small_bytes >= self._small_cap:
            self._write_small()

    def _write_small(self) -> None:
        """Close the open (frame) chunk, write the buffered small messages, close their chunk."""
        if not self._small:
            return
        small, self._small, self._small_bytes = self._small, [], 0
        self._writer.flush()
        for cid, t_ns, data, pub in small:
            self._writer.add_message(channel_id=cid, log_time=t_ns, data=data, publish_time=pub)
        self._writer.flush()

    def _write_image(self, key: str, msg: m.Image, t_ns: int, receive_ns: int) -> int | None:
        """Store a frame as its Foxglove image; the stored size, or None (the caller then stores
        the codec bytes) when it cannot be stored so that it reads back the same."""
        try:
            rec = S.image_record(msg, jpeg_quality=self.jpeg_quality)
        except Exception:
            self.stats.foxglove_errors += 1
            log.exception("storing a frame on %s as a Foxglove image failed; keeping its codec bytes", key)
            return None
        if rec is None:
            return None
        md = rec.metadata
        cid = self._channel_id(
            (key, rec.schema, md["camera"], md["width"], md["height"]), key, S.PROTOBUF_ENCODING, rec.schema,
            "protobuf", lambda: S.protobuf_schema(rec.schema), md,
        )
        self._writer.add_message(channel_id=cid, log_time=t_ns, data=rec.data, publish_time=int(receive_ns),
                                 sequence=rec.sequence)
        self.stats.images += 1
        return len(rec.data)

    def write_message(self, key: str, msg: Any, *, receive_ns: int | None = None) -> int:
        """Encode and write a message (for operator actions and replies the app logs itself)."""
        return self.write(key, m.encode(msg), receive_ns=time.time_ns() if receive_ns is None else receive_ns, msg=msg)

    def flush(self) -> None:
        """Close the open chunk (with its message indexes) and flush the file to the OS
        (``mcap.writer.Writer.flush``)."""
        if self._closed:
            return
        self._write_small()
        self._writer.flush()

    def close(self) -> None:
        """Write the summary and footer and close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._write_small()
            self._writer.finish()
        finally:
            self._file.close()

    def __enter__(self) -> "LogWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
