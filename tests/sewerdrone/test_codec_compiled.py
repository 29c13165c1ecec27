"""The codec's fast paths against the reference they replace.

Encoding: the field names kept per class and the plain-scalar shortcut build the same JSON tree as the
generic walk (kept here as the reference), so the bytes are the same. Decoding: the compiled decoder per
message class returns what ``_from_json`` returns, and a payload it refuses gets ``_from_json``'s error.
The in-memory link decodes a payload once and hands that message to every subscriber; its per-key
routes follow subscriptions as they come and go.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import random
import struct

import numpy as np
import pytest

from sewerdrone import messages as m
from sewerdrone.errors import DecodeError
from sewerdrone.link import InMemoryLink
from tests.sewerdrone.test_messages import examples


def _reference_body(msg) -> bytes:
    """The JSON body as the generic walk built it before the fast paths (blob-free messages)."""

    def to_json(value):
        if dataclasses.is_dataclass(value):
            return {f.name: to_json(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, enum.Enum):
            return value.value
        if isinstance(value, (tuple, list)):
            return [to_json(v) for v in value]
        if isinstance(value, dict):
            return {str(k): to_json(v) for k, v in value.items()}
        if isinstance(value, (np.floating, np.integer, np.bool_)):
            return value.item()
        return value

    return json.dumps(to_json(msg), separators=(",", ":")).encode()


def _body(payload: bytes) -> bytes:
    _, _, tlen, jlen = struct.unpack_from("<4sHHI", payload)
    return payload[12 + tlen : 12 + tlen + jlen]


def _jitter(v, rng: random.Random):
    """The same message with some values as numpy scalars, lists for tuples, ints for floats."""
    r = rng.random()
    if isinstance(v, bool):
        return np.bool_(v) if r < 0.3 else v
    if isinstance(v, float):
        return [v, np.float64(v), np.float32(v), rng.uniform(-1e6, 1e6), float("nan")][rng.randrange(5)]
    if isinstance(v, int) and not isinstance(v, enum.Enum):
        return np.int64(v) if r < 0.3 else v
    if isinstance(v, tuple):
        return tuple(_jitter(x, rng) for x in v) if r < 0.7 else [_jitter(x, rng) for x in v]
    if dataclasses.is_dataclass(v):
        return dataclasses.replace(v, **{f.name: _jitter(getattr(v, f.name), rng) for f in dataclasses.fields(v)})
    return v


@pytest.mark.parametrize("name", sorted(set(m.MESSAGE_TYPES) - {"Image"}))
def test_encoded_body_is_the_generic_walks(name):
    rng = random.Random(name)
    for _ in range(200):
        try:
            msg = _jitter(examples()[name], rng)
        except (TypeError, ValueError):  # a jitter the message refuses (e.g. a list for K)
            continue
        assert _body(m.encode(msg)) == _reference_body(msg)


def _mutate(body: dict, rng: random.Random) -> None:
    junk = [None, 1, 2.5, True, "x", [], [1.0], [1, 2, 3], {}, {"a": 1}]
    choice = rng.randrange(5)
    keys = list(body)
    if choice == 0:
        body[rng.choice(keys)] = rng.choice(junk)
    elif choice == 1:
        body.pop(rng.choice(keys))
    elif choice == 2:
        body["surprise"] = 1
    else:  # one level down: a field of a nested object or an element of a list
        for v in body.values():
            if isinstance(v, dict) and v:
                v[rng.choice(list(v))] = rng.choice(junk)
                return
            if isinstance(v, list) and v:
                i = rng.randrange(len(v))
                if isinstance(v[i], dict) and v[i]:
                    v[i][rng.choice(list(v[i]))] = rng.choice(junk)
                else:
                    v[i] = rng.choice(junk)
                return


def _generic(payload: bytes):
    name, body, blobs = m._split(payload)
    try:
        return "ok", m._from_json(m.MESSAGE_TYPES[name], json.loads(body), name, blobs)
    except DecodeError as exc:
        return "error", str(exc)


@pytest.mark.parametrize("name", sorted(m.MESSAGE_TYPES))
def test_compiled_decoder_agrees_with_from_json(name):
    rng = random.Random(name)
    payload = m.encode(examples()[name])
    _, _, tlen, jlen = struct.unpack_from("<4sHHI", payload)
    outcomes = set()
    for _ in range(300):
        body = json.loads(_body(payload))
        _mutate(body, rng)
        nb = json.dumps(body).encode()
        bad = struct.pack("<4sHHI", m.MAGIC, m.SCHEMA_VERSION, tlen, len(nb)) + payload[12 : 12 + tlen] + nb + payload[12 + tlen + jlen :]
        want = _generic(bad)
        try:
            got = "ok", m.decode(bad)
        except DecodeError as exc:
            got = "error", str(exc)
        assert got == want
        assert got[0] == "error" or type(got[1]) is type(want[1])
        outcomes.add(got[0])
    assert outcomes == {"ok", "error"}  # both paths were exercised


def test_link_decodes_once_and_routes_follow_subscriptions():
    a = InMemoryLink()
    b, c = a.peer(), a.peer()
    got_b, got_c, got_late = [], [], []
    hb = b.subscribe("sewerdrone/d/**", lambda k, msg: got_b.append(msg))
    c.subscribe("sewerdrone/d/vio/*", lambda k, msg: got_c.append(msg))
    vo = examples()["VisualOdometry"]
    a.publish("sewerdrone/d/vio/odometry", vo)
    assert got_b == [vo] and got_c[0] is got_b[0]  # one decoded message for both subscribers
    late = c.subscribe("sewerdrone/*/vio/odometry", lambda k, msg: got_late.append(msg))
    a.publish("sewerdrone/d/vio/odometry", vo)
    assert len(got_b) == 2 and len(got_c) == 2 and got_late == [vo]
    hb.close()
    late.close()
    a.publish("sewerdrone/d/vio/odometry", vo)
    assert len(got_b) == 2 and len(got_c) == 3 and len(got_late) == 1
    a.publish_raw("sewerdrone/d/vio/odometry", b"SDRN garbage")
    assert len(got_c) == 3 and c.decode_errors == 1 and b.decode_errors == 0
