"""The lockstep link's ledger: a receive waits for a datagram the other end has sent but the kernel has not
delivered yet, and only then."""

from __future__ import annotations

import socket
import threading
import time
import types

import pytest

from evaluation.lockstep_udp import DatagramLedger


def _conn(sock: socket.socket) -> types.SimpleNamespace:
    sock.setblocking(False)
    return types.SimpleNamespace(port=sock)


@pytest.fixture
def pair():
    """Two datagram sockets as the sim's and the bridge's connections, and a way to attach a ledger."""
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    sim, bridge = _conn(a), _conn(b)

    def attach(timeout_s: float) -> DatagramLedger:
        ledger = DatagramLedger(timeout_s=timeout_s)
        ledger.attach(sim, bridge)
        return ledger

    yield a, b, sim, bridge, attach
    a.close()
    b.close()


def test_a_receive_waits_for_a_datagram_sent_but_not_yet_delivered(pair):
    a, _b, _sim, bridge, attach = pair
    ledger = attach(2.0)
    # nothing sent: an empty socket says so at once
    with pytest.raises(BlockingIOError):
        bridge.port.recvfrom(100)
    assert ledger.waits == 0
    # the sim "sent" 5 bytes that the kernel delivers 0.1 s later (as a deferred loopback delivery)
    ledger.sent["sim"] += 5
    threading.Timer(0.1, lambda: a.send(b"hello")).start()
    t0 = time.monotonic()
    data, _ = bridge.port.recvfrom(100)
    assert data == b"hello" and time.monotonic() - t0 >= 0.09
    assert ledger.waits == 1 and ledger.read["bridge"] == 5 and not ledger.behind("bridge")
    # caught up: empty again means empty
    with pytest.raises(BlockingIOError):
        bridge.port.recvfrom(100)
    assert ledger.waits == 1


def test_what_never_arrives_is_counted_lost_after_the_timeout(pair):
    _a, b, sim, _bridge, attach = pair
    ledger = attach(0.05)
    ledger.sent["bridge"] += 7  # the bridge "sent" 7 bytes that are lost
    with pytest.raises(BlockingIOError):
        sim.port.recvfrom(100)
    assert ledger.lost_bytes == 7 and not ledger.behind("sim")
    # a later datagram is read at once and does not wait (the lost bytes are written off)
    b.send(b"late")
    assert sim.port.recvfrom(100)[0] == b"late" and ledger.waits == 1


def test_sendto_counts_bytes_for_the_other_end():
    ra = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rb = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ra.bind(("127.0.0.1", 0))
    rb.bind(("127.0.0.1", 0))
    ledger = DatagramLedger(timeout_s=2.0)
    sim, bridge = _conn(ra), _conn(rb)
    ledger.attach(sim, bridge)
    try:
        sim.port.sendto(b"0123456789", rb.getsockname())
        assert ledger.sent["sim"] == 10 and ledger.behind("bridge")
        data, _ = bridge.port.recvfrom(100)  # arrives (maybe after a wait): read and caught up
        assert data == b"0123456789" and not ledger.behind("bridge")
    finally:
        ra.close()
        rb.close()
