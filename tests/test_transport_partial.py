"""TCP sends to a peer that stops reading: never blocking, never splitting or repeating a frame.

Real loopback TCP pairs (127.0.0.1, port 0). The peer is a plain socket with a small receive buffer
that stops reading; the transport sends batches of real MAVLink frames (one ``send`` per batch, as the
HIL loop sends a block's messages) until the kernel's buffers are full and its own backlog has
refused some batches whole; then the peer reads again. The reference for what the peer must receive
is the concatenation of exactly the batches ``send`` accepted (returned True), in order: compared
byte for byte, then parsed by pymavlink's framer with zero garbage and zero errors.
"""

from __future__ import annotations

import socket
import time

import numpy as np

from mavsitl.link import hil
from mavsitl.link.transport import open_transport
from mavsitl.sensors.samples import ImuSample

RCVBUF = 4096  # the stalled peer's receive buffer (the kernel doubles it)
BACKLOG = 8192  # the transport's bound for bytes the kernel has not taken
MAX_SEND_S = 0.05  # "never blocks": the slowest single send() allowed (a blocking one takes 1 s)


class _Batches:
    """Batches of 1..12 HIL_SENSOR frames, each frame numbered by its time_usec."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.codec = hil.HilCodec(1, 51)
        self.t_us = 0

    def next(self) -> tuple[bytes, list[int]]:
        out, times = b"", []
        for _ in range(int(self.rng.integers(1, 13))):
            self.t_us += 4000
            imu = ImuSample(self.t_us, self.rng.normal(0, 1, 3), self.rng.normal(0, 1, 3))
            out += self.codec.pack_hil_sensor(self.t_us, imu)
            times.append(self.t_us)
        return out, times


def _stall_then_drain(tr, peer: socket.socket, batches: _Batches, min_drops: int = 20):
    """Send until ``min_drops`` batches were refused with the peer not reading, then read while still
    sending. Returns (accepted bytes, their frame times, the bytes the peer read, slowest send)."""
    accepted, times = [], []
    dropped = 0
    slowest = 0.0
    t_end = time.monotonic() + 30.0
    while dropped < min_drops:
        assert time.monotonic() < t_end, "the kernel buffers never filled"
        data, ts = batches.next()
        t0 = time.perf_counter()
        ok = tr.send(data)
        slowest = max(slowest, time.perf_counter() - t0)
        if ok:
            accepted.append(data)
            times += ts
        else:
            dropped += 1
    assert tr.counters.send_dropped == dropped
    assert 0 < tr.pending_bytes <= BACKLOG
    assert tr.counters.send_backlogged > 0 and tr.counters.backlog_peak_bytes <= BACKLOG
    # The peer reads again; the loop keeps sending (and receiving: recv flushes the backlog).
    peer.setblocking(False)
    got = bytearray()
    for _ in range(200):
        data, ts = batches.next()
        t0 = time.perf_counter()
        if tr.send(data):
            accepted.append(data)
            times += ts
        else:
            dropped += 1
        slowest = max(slowest, time.perf_counter() - t0)
        tr.recv(0.0)
        got += _read_some(peer)
    expected = sum(len(a) for a in accepted)
    t_end = time.monotonic() + 30.0
    while len(got) < expected and time.monotonic() < t_end:
        tr.recv(0.001)
        got += _read_some(peer)
    assert tr.counters.send_dropped == dropped
    return b"".join(accepted), times, bytes(got), slowest


def _read_some(peer: socket.socket) -> bytes:
    out = b""
    while True:
        try:
            chunk = peer.recv(65536)
        except BlockingIOError:
            return out
        if not chunk:
            return out
        out += chunk


def _check_stream(want: bytes, times: list[int], got: bytes) -> None:
    assert len(got) == len(want)
    assert got == want  # exactly the accepted batches: nothing split, repeated or lost
    stream = hil.MavlinkStream(hil.new_mavlink(2, 2))
    msgs = stream.feed(got)
    assert [m.time_usec for m in msgs] == times
    c = stream.counters
    assert (c.errors, c.garbage_bytes) == (0, 0)


def test_tcp_server_partial_sends_keep_frames_whole():
    tr = open_transport("tcpin:127.0.0.1:0", max_backlog_bytes=BACKLOG)
    peer = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        peer.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF)  # before connect: the window
        peer.connect(tr.local_address)
        t_end = time.monotonic() + 5.0
        while not tr.connected and time.monotonic() < t_end:
            tr.recv(0.02)
        assert tr.connected
        want, times, got, slowest = _stall_then_drain(tr, peer, _Batches(1))
        _check_stream(want, times, got)
        assert tr.pending_bytes == 0 and tr.counters.bytes_out == len(want)
        assert slowest < MAX_SEND_S, slowest
        assert tr.counters.send_failures == 0 and tr.counters.disconnects == 0
    finally:
        peer.close()
        tr.close()


def test_tcp_client_partial_sends_keep_frames_whole():
    listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    conn = None
    tr = None
    try:
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF)  # inherited by the accept
        listener.bind(("127.0.0.1", 0))
        listener.listen(1)
        tr = open_transport(f"tcp:127.0.0.1:{listener.getsockname()[1]}", max_backlog_bytes=BACKLOG)
        listener.settimeout(5.0)
        conn, _ = listener.accept()
        assert tr.connected
        want, times, got, slowest = _stall_then_drain(tr, conn, _Batches(2))
        _check_stream(want, times, got)
        assert tr.pending_bytes == 0 and tr.counters.bytes_out == len(want)
        assert slowest < MAX_SEND_S, slowest
        assert tr.counters.send_failures == 0 and tr.counters.disconnects == 0
    finally:
        if conn is not None:
            conn.close()
        if tr is not None:
            tr.close()
        listener.close()


def test_tcp_server_lost_peer_takes_its_backlog_and_the_next_starts_on_a_frame():
    tr = open_transport("tcpin:127.0.0.1:0", max_backlog_bytes=BACKLOG)
    peers = []
    try:
        first = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        peers.append(first)
        first.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF)
        first.connect(tr.local_address)
        t_end = time.monotonic() + 5.0
        while not tr.connected and time.monotonic() < t_end:
            tr.recv(0.02)
        batches = _Batches(3)
        while tr.pending_bytes == 0:  # the peer never reads: a partly sent batch waits
            assert time.monotonic() < t_end + 25.0
            tr.send(batches.next()[0])
        first.close()  # with unread data: a reset
        t_end = time.monotonic() + 5.0
        while tr.connected and time.monotonic() < t_end:
            tr.send(batches.next()[0])
            tr.recv(0.01)
        assert not tr.connected and tr.pending_bytes == 0
        assert tr.counters.backlog_discarded_bytes > 0
        second = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        peers.append(second)
        second.connect(tr.local_address)
        t_end = time.monotonic() + 5.0
        while not tr.connected and time.monotonic() < t_end:
            tr.recv(0.02)
        assert tr.connected and tr.generation == 2
        sent, times = [], []
        for _ in range(50):
            data, ts = batches.next()
            assert tr.send(data)
            sent.append(data)
            times += ts
        want = b"".join(sent)
        second.settimeout(5.0)
        got = b""
        while len(got) < len(want):
            chunk = second.recv(65536)
            assert chunk
            got += chunk
        _check_stream(want, times, got)  # the new peer's stream starts on a frame, not mid-batch
    finally:
        for p in peers:
            p.close()
        tr.close()
