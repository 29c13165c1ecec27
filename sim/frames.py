"""Camera frames onto the link the cheap way: one payload per frame, written in place.

:class:`FramePublisher` publishes a rendered frame as the raw payload of an
:class:`~sewerdrone.messages.Image` (its head, then the pixels) when the link takes raw video
payloads, in buffers reused once nobody holds them; a renderer that takes ``out=`` draws straight
into the payload. The payload decodes as ``image_from_array``'s message.
"""

from __future__ import annotations

import functools
import logging
from typing import Any, Callable

import numpy as np

from sewerdrone.messages import BlobSpace, Header, Image, ImageEncoding, encode_head

log = logging.getLogger(__name__)

#: bytes reserved for a frame payload's head (prefix, type name, JSON body padded with spaces)
FRAME_HEAD_BYTES = 512


def raw_video_publisher(link: Any) -> Callable[[str, Any], None] | None:
    """``link.publish_raw`` when it may carry camera frames: one with a ``video`` keyword (latest
    frame wins), or the in-process link (nothing to congest); None otherwise (frames go as messages)."""
    import functools
    import inspect

    from sewerdrone.link import InMemoryLink

    fn = getattr(link, "publish_raw", None)
    if fn is None:
        return None
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return None
    if "video" in params:
        return functools.partial(fn, video=True)
    return fn if isinstance(link, InMemoryLink) else None


class PayloadPool:
    """Frame payload buffers per camera, reused once nobody else holds them (a subscriber that
    keeps a payload keeps its buffer out of the pool), and the depth conversion's scratch."""

    MAX_PER_CAMERA = 4

    def __init__(self) -> None:
        self._bufs: dict[str, list[bytearray]] = {}
        self.scratch: dict[tuple, np.ndarray] = {}

    def get(self, cam: str, size: int) -> bytearray:
        import sys

        pool = self._bufs.setdefault(cam, [])
        for b in pool:
            if len(b) == size and sys.getrefcount(b) == 3:  # the list's, the loop variable's, the argument's
                return b
        b = bytearray(size)
        if len(pool) >= self.MAX_PER_CAMERA:
            pool.pop(0)
        pool.append(b)
        return b


def renders_into(renderer: Any) -> bool:
    """Whether ``renderer.render`` takes ``out=`` (a (H, W) uint8 array to draw the frame into)."""
    import inspect

    try:
        return "out" in inspect.signature(renderer.render).parameters
    except (AttributeError, TypeError, ValueError):
        return False


@functools.lru_cache(maxsize=1)
def _depth_mm_kernel():
    """sim._render_c's sd_depth_mm (float32 depth -> uint16 mm, as the NumPy code below), or None."""
    import ctypes

    from sewerdrone import native

    P, I = ctypes.c_void_p, ctypes.c_int
    lib = native.bind("sim._render_c", "the depth encoding", {"sd_depth_mm": ([P, I, P], None)})
    return None if lib is None else lib.sd_depth_mm


def depth_mm_into(depth: np.ndarray, out: np.ndarray, pool: PayloadPool) -> None:
    """``image_from_array``'s depth encoding written into ``out`` (uint16 mm): round(depth · 1000)
    in the depth's own precision, 0 where not finite, not positive or beyond 65535 mm (a float32
    frame through the C kernel when built: the same values)."""
    kernel = _depth_mm_kernel() if depth.dtype == np.float32 else None
    if (kernel is not None and depth.flags.c_contiguous and out.flags.c_contiguous and out.flags.writeable
            and out.dtype == np.dtype("<u2") and out.shape == depth.shape):
        kernel(depth.ctypes.data, depth.size, out.ctypes.data)
        return
    mm = pool.scratch.get((depth.shape, depth.dtype))
    if mm is None:
        mm = pool.scratch[(depth.shape, depth.dtype)] = np.empty(depth.shape, dtype=depth.dtype)
    np.multiply(depth, 1000.0, out=mm)
    np.rint(mm, out=mm)
    with np.errstate(invalid="ignore"):
        mm[~((mm > 0) & (mm <= 65535))] = 0  # NaN, inf, ≤ 0 and out of range
    np.copyto(out, mm, casting="unsafe")


class HeadTemplate:
    """``encode_head`` of a frame's :class:`~sewerdrone.messages.Image` for one camera, frame, size and
    encoding, with only the stamp and the sequence number changing: the JSON body around those two
    integers is taken from ``encode_head`` itself (JSON writes an int as ``str`` does) and kept, so a
    frame's head is a join instead of building and encoding the message. It checks itself against
    ``encode_head`` on its first use and every ``CHECK_EVERY`` frames after; a mismatch (or an
    unexpected layout) makes :meth:`head` return None, and the caller encodes the message instead."""

    CHECK_EVERY = 256
    _STAMP, _SEQ = 918273645546372819, 192837465  # markers found once each in the body

    def __init__(self, camera: str, frame: str, width: int, height: int, encoding: ImageEncoding, nbytes: int,
                 head_size: int) -> None:
        self._args = (camera, width, height, encoding, nbytes, frame)
        self._head_size = head_size
        self._n = 0
        self._parts: tuple[bytes, bytes, bytes, bytes] | None = None
        try:
            ref = self._reference(self._STAMP, self._SEQ)
        except ValueError:
            return
        s, q = str(self._STAMP).encode(), str(self._SEQ).encode()
        if ref.count(s) != 1 or ref.count(q) != 1 or ref.index(s) > ref.index(q):
            return
        a, rest = ref.split(s)
        b, c = rest.split(q)
        self._parts = (a, b, c.rstrip(b" "), b" ")

    def _reference(self, stamp: int, seq: int) -> bytes:
        camera, w, h, enc, n, frame = self._args
        msg = Image(Header(stamp_ns=stamp, frame_id=frame, seq=seq), camera, w, h, enc, BlobSpace(n))
        return encode_head(msg, head_size=self._head_size)

    def head(self, stamp: int, seq: int) -> bytes | None:
        """The head of the frame with ``stamp`` (ns) and ``seq``, or None (encode the message)."""
        if self._parts is None:
            return None
        a, b, c, space = self._parts
        out = b"".join((a, str(stamp).encode(), b, str(seq).encode(), c))
        pad = self._head_size - len(out)
        if pad < 0:
            return None
        out += space * pad
        if self._n % self.CHECK_EVERY == 0:
            try:
                ok = out == self._reference(stamp, seq)
            except ValueError:
                ok = False
            if not ok:
                log.warning("frame head template disagrees with encode_head; encoding frame heads as messages")
                self._parts = None
                return None
        self._n += 1
        return out


class FramePublisher:
    """Publishes the frames of the simulator's cameras on ``link`` as payloads written in place."""

    def __init__(self, link: Any) -> None:
        self._raw_video = raw_video_publisher(link)
        self._payloads = PayloadPool()
        self._into: dict[int, tuple[Any, bool]] = {}
        self._heads: dict[tuple, HeadTemplate] = {}

    def _renders_into(self, renderer: Any) -> bool:
        hit = self._into.get(id(renderer))
        if hit is None or hit[0] is not renderer:
            hit = self._into[id(renderer)] = (renderer, renders_into(renderer))
        return hit[1]

    def target(self, cam: str, renderer: Any, info: Any) -> tuple[bytearray | None, dict[str, np.ndarray]]:
        """Where ``renderer`` may draw camera ``cam``'s next mono8 frame of ``info``'s size: a payload
        buffer and ``{"out": (H, W) uint8 view of it after the head}``, or ``(None, {})`` when the link
        takes no raw payloads or the renderer draws into none."""
        if self._raw_video is None or not self._renders_into(renderer):
            return None, {}
        w, h = int(info.width), int(info.height)
        buf = self._payloads.get(cam, FRAME_HEAD_BYTES + w * h)
        return buf, {"out": np.frombuffer(buf, dtype=np.uint8, count=w * h, offset=FRAME_HEAD_BYTES).reshape(h, w)}

    def publish(self, cam: str, key: str, arr: np.ndarray, stamp: int, seq: int, camera: str, frame: str,
                in_place: bytearray | None = None) -> bool:
        """Publish a frame on ``key`` as one payload written in place: the message's head, then the pixels
        (``in_place``: the payload the renderer drew them into, not copied at all; else mono8
        copied once, depth converted to millimetres once, into it), in a buffer reused once nobody
        holds it: no intermediate ``bytes`` of the pixels and no join. Decodes as
        ``image_from_array``'s message. False when the link takes no raw video payloads or the
        array is not a 2-D uint8 / float frame (publish the message then)."""
        if self._raw_video is None or not isinstance(arr, np.ndarray) or arr.ndim != 2:
            return False
        if arr.dtype == np.uint8:
            enc, itemsize = ImageEncoding.MONO8, 1
        elif arr.dtype in (np.float32, np.float64):
            enc, itemsize = ImageEncoding.DEPTH_MM_U16, 2
        else:
            return False
        h, w = arr.shape
        n = h * w * itemsize
        tk = (camera, frame, w, h, enc, n)
        tmpl = self._heads.get(tk)
        if tmpl is None:
            tmpl = self._heads[tk] = HeadTemplate(camera, frame, w, h, enc, n, FRAME_HEAD_BYTES)
        head = tmpl.head(int(stamp), seq) if type(seq) is int else None
        if head is None:
            msg = Image(Header(stamp_ns=int(stamp), frame_id=frame, seq=seq), camera, w, h, enc, BlobSpace(n))
            try:
                head = encode_head(msg, head_size=FRAME_HEAD_BYTES)
            except ValueError:  # an unusually long camera or frame name: the message path
                return False
        buf = in_place if in_place is not None and len(in_place) == FRAME_HEAD_BYTES + n else self._payloads.get(cam, FRAME_HEAD_BYTES + n)
        buf[:FRAME_HEAD_BYTES] = head
        if buf is in_place:
            pass  # the pixels are there already
        elif enc is ImageEncoding.MONO8:
            np.copyto(np.frombuffer(buf, dtype=np.uint8, count=n, offset=FRAME_HEAD_BYTES).reshape(h, w), arr)
        else:
            depth_mm_into(arr, np.frombuffer(buf, dtype="<u2", count=h * w, offset=FRAME_HEAD_BYTES).reshape(h, w), self._payloads)
        try:
            self._raw_video(key, buf)
        except Exception as exc:  # a link hiccup must not stop the simulation
            log.warning("publishing on %s failed: %s", key, exc)
        return True
