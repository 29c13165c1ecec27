"""Turn an unfinished mission log (recorder killed, disk full, power cut) into a complete MCAP file.

An unfinished file has no summary or footer, so seeking readers refuse it; a non-seeking read gets
every complete record up to the cut. :func:`recover` reads that way and writes the schemas, channels
and messages again into a new file with chunk indexes, statistics and a footer. Both sides are the
``mcap`` library's public API (``StreamReader`` with CRC checks, so a chunk cut short fails its CRC
instead of passing as data; ``Writer``); frames stay the Foxglove images they were, channel metadata
and message sequence numbers included, so the recovered log replays like the original.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RecoverResult:
    """What :func:`recover` did; falsy (``ok`` False) with ``reason`` when nothing could be saved."""

    ok: bool
    reason: str
    output: str
    messages: int
    channels: int
    start_ns: int
    end_ns: int
    was_complete: bool
    cut_reason: str

    def __bool__(self) -> bool:
        return self.ok


def default_output(path: str | os.PathLike) -> str:
    """``<stem>.recovered.mcap`` beside ``path``."""
    p = os.fspath(path)
    stem = p[:-5] if p.endswith(".mcap") else p
    return stem + ".recovered.mcap"


def recover(path: str | os.PathLike, output: str | os.PathLike | None = None) -> RecoverResult:
    """Read ``path`` up to its cut with a non-seeking reader and rewrite it complete into ``output``.

    Parameters
    ----------
    path : str or os.PathLike
        The unfinished (or finished) MCAP file.
    output : str or os.PathLike, optional
        Where to write; default :func:`default_output`. Must differ from ``path``.

    Returns
    -------
    RecoverResult
        Counts and time range of what was saved; falsy when the file is not MCAP or holds no
        complete record.
    """
    from mcap.records import Channel, DataEnd, Footer, Message, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    src = os.fspath(path)
    out = os.fspath(output) if output is not None else default_output(src)
    if os.path.abspath(out) == os.path.abspath(src):
        raise ValueError(f"output must differ from path, got {out!r} for both")
    if not os.path.isfile(src):
        return RecoverResult(False, f"no such file: {src}", out, 0, 0, 0, 0, False, "")
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    schema_map: dict[int, int] = {}
    channel_map: dict[int, int] = {}
    count = 0
    t_lo, t_hi = 0, 0
    complete = False
    cut = ""
    tmp = out + ".part"
    with open(src, "rb") as f, open(tmp, "wb") as g:
        writer = Writer(g, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
        started = False
        try:
            for rec in StreamReader(f, validate_crcs=True).records:
                if not started:
                    writer.start(profile=getattr(rec, "profile", "") or "sewerdrone", library="sewerdrone-recover")
                    started = True
                if isinstance(rec, Schema):
                    if rec.id not in schema_map:
                        schemas[rec.id] = rec
                        schema_map[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    if rec.id not in channel_map:
                        channels[rec.id] = rec
                        channel_map[rec.id] = writer.register_channel(
                            rec.topic, rec.message_encoding, schema_map.get(rec.schema_id, 0), dict(rec.metadata)
                        )
                elif isinstance(rec, Message):
                    cid = channel_map.get(rec.channel_id)
                    if cid is None:
                        continue
                    writer.add_message(cid, rec.log_time, rec.data, rec.publish_time, rec.sequence)
                    t_lo = rec.log_time if count == 0 else min(t_lo, rec.log_time)
                    t_hi = max(t_hi, rec.log_time)
                    count += 1
                elif isinstance(rec, (DataEnd, Footer)):
                    complete = True
                    break
        except Exception as exc:  # the cut: EndOfFile, a CRC mismatch, a truncated zstd frame, ...
            cut = f"{type(exc).__name__}: {exc}"
            log.info("%s ends at a cut (%s); saving what came before", src, cut)
        if not started:
            g.close()
            os.unlink(tmp)
            return RecoverResult(False, f"{src} is not an MCAP file or holds no complete record ({cut})", out, 0, 0, 0, 0, False, cut)
        writer.finish()
    os.replace(tmp, out)
    if count == 0:
        return RecoverResult(False, f"no complete message before the cut ({cut or 'empty log'})", out, 0, len(channels), 0, 0, complete, cut)
    return RecoverResult(True, "", out, count, len(channels), t_lo, t_hi, complete, cut)
