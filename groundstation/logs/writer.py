"""Synchronous MCAP writing of sewerdrone payloads (the recorder's and the bag importer's one code path).

:class:`LogWriter` registers one channel per Zenoh key on first sight (schema from the payload's type
name), writes the payload bytes unchanged with the message's own stamp as log time, and writes the
Foxglove well-known messages beside it. :meth:`LogWriter.flush` closes the open chunk and flushes the
file, so whatever was written before survives a ``kill -9``.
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
    """Counts of one writer: messages per topic, bytes, undecodable payloads, Foxglove failures."""

    messages: int = 0
    foxglove_messages: int = 0
    bytes: int = 0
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
        Chunk size in bytes; small chunks lose little on a crash.
    foxglove : bool
        Also write Foxglove well-known messages on ``foxglove/...`` topics.
    compression : str
        ``"zstd"``, ``"lz4"`` or ``"none"``.
    metadata : dict of str to str, optional
        Written as a metadata record named :data:`METADATA_NAME`.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        chunk_size: int = 32 * 1024,
        foxglove: bool = True,
        compression: str = "zstd",
        metadata: dict[str, str] | None = None,
    ) -> None:
        from mcap.writer import CompressionType, Writer

        if int(chunk_size) < 1024:
            raise ValueError(f"chunk_size must be at least 1024 bytes, got {chunk_size}")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}.get(compression)
        if comp is None:
            raise ValueError(f"compression must be 'zstd', 'lz4' or 'none', got {compression!r}")
        self.path = os.fspath(path)
        self.foxglove = bool(foxglove)
        self.stats = WriterStats()
        self._file: BinaryIO = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=int(chunk_size), compression=comp)
        # The mcap writer has no public "close this chunk now"; flush() needs it to bound crash loss.
        self._finalize_chunk = getattr(self._writer, "_Writer__finalize_chunk", None)
        if self._finalize_chunk is None:
            raise RuntimeError("this mcap version has no chunk finalizer; LogWriter needs mcap 1.x")
        self._writer.start(profile=S.PROFILE, library="sewerdrone-recorder")
        self._schemas: dict[str, int] = {}
        self._large_bytes = max(int(chunk_size) // 4, 1024)
        self._channels: dict[tuple[str, str], int] = {}
        self._closed = False
        if metadata:
            self._writer.add_metadata(METADATA_NAME, {str(k): str(v) for k, v in metadata.items()})
        self._file.flush()

    # -- channels ---------------------------------------------------------------------------

    def _schema_id(self, name: str, data: bytes, encoding: str = "jsonschema") -> int:
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._writer.register_schema(name=name, encoding=encoding, data=data)
            self._schemas[name] = sid
        return sid

    def _channel_id(self, topic: str, encoding: str, schema: str, schema_data: Any, meta: dict[str, str]) -> int:
        """``schema_data``: a callable giving the schema bytes (only called for a new channel), or
        None for a channel without schema."""
        cid = self._channels.get((topic, encoding))
        if cid is None:
            sid = self._schema_id(schema, schema_data()) if schema_data is not None else 0
            cid = self._writer.register_channel(topic=topic, message_encoding=encoding, schema_id=sid, metadata=meta)
            self._channels[(topic, encoding)] = cid
        return cid

    # -- writing ----------------------------------------------------------------------------

    def write(self, key: str, payload: bytes, *, receive_ns: int, msg: Any = None) -> int:
        """Write one payload as it came on ``key``; returns its log time (ns).

        ``msg`` is the decoded message when the caller has it (saves decoding again). A payload that
        does not decode is still written (on a channel with no schema, log time = ``receive_ns``) and
        counted in ``stats.decode_errors``.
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
        if msg is not None:
            tname = type(msg).TYPE
            t_ns = S.log_time_ns(msg, receive_ns)
            cid = self._channel_id(
                key,
                S.SEWERDRONE_ENCODING,
                S.schema_name(tname),
                lambda: json.dumps(S.json_schema_for(type(msg)), sort_keys=True).encode(),
                {"type": tname, "schema_version": str(m.SCHEMA_VERSION)},
            )
        else:
            t_ns = int(receive_ns)
            cid = self._channel_id(key, S.SEWERDRONE_ENCODING, "", None, {"type": "", "undecodable": "true"})
        self._add(cid, t_ns, payload, receive_ns)
        st = self.stats
        st.messages += 1
        st.bytes += len(payload)
        st.per_topic[key] = st.per_topic.get(key, 0) + 1
        st.start_ns = t_ns if st.start_ns == 0 else min(st.start_ns, t_ns)
        st.end_ns = max(st.end_ns, t_ns)
        if self.foxglove and msg is not None:
            try:
                extras = S.foxglove_messages(key, msg, t_ns)
            except Exception:  # a Foxglove view must never lose the original message
                st.foxglove_errors += 1
                log.exception("Foxglove conversion of %s on %s failed", type(msg).__name__, key)
                extras = []
            for fx in extras:
                fcid = self._channel_id(
                    fx.topic, "json", fx.schema, lambda: json.dumps(S.FOXGLOVE_SCHEMAS[fx.schema]).encode(), {"source": key}
                )
                self._add(fcid, t_ns, fx.encode(), receive_ns)
                st.foxglove_messages += 1
        return t_ns

    def _add(self, cid: int, t_ns: int, data: bytes, receive_ns: int) -> None:
        # Large messages (frames) get chunks of their own, so the small ones (state, events) share
        # small chunks: seeking and building the timeline then never decompress a frame to read them.
        large = len(data) >= self._large_bytes
        if large:
            self._finalize_chunk()
        self._writer.add_message(channel_id=cid, log_time=t_ns, data=data, publish_time=int(receive_ns))
        if large:
            self._finalize_chunk()

    def write_message(self, key: str, msg: Any, *, receive_ns: int | None = None) -> int:
        """Encode and write a message (for operator actions and replies the app logs itself)."""
        return self.write(key, m.encode(msg), receive_ns=time.time_ns() if receive_ns is None else receive_ns, msg=msg)

    def flush(self) -> None:
        """Close the open chunk (with its message indexes) and flush the file to the OS."""
        if self._closed:
            return
        self._finalize_chunk()
        self._file.flush()

    def close(self) -> None:
        """Write the summary and footer and close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()

    def __enter__(self) -> "LogWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
