"""Transports by URI: parsing, clear errors, TCP one-peer policy and reconnect, UDP peers."""

from __future__ import annotations

import socket
import time

import pytest

from mavsitl.link.transport import LinkUri, TransportError, UriError, open_transport, parse_uri


@pytest.mark.parametrize(
    "uri, expected",
    [
        ("tcpin:127.0.0.1:4560", LinkUri("tcpin", "127.0.0.1", 4560)),
        ("udpout:127.0.0.1:14560", LinkUri("udpout", "127.0.0.1", 14560)),
        ("udpin:0.0.0.0:14560", LinkUri("udpin", "0.0.0.0", 14560)),
        ("tcp:localhost:4561", LinkUri("tcp", "localhost", 4561)),
    ],
)
def test_parse_uri(uri, expected):
    assert parse_uri(uri) == expected
    assert str(parse_uri(uri)) == uri


@pytest.mark.parametrize(
    "uri, words",
    [
        ("tcpin:127.0.0.1", "SCHEME:HOST:PORT"),
        ("serial:/dev/ttyUSB0:57600", "unknown scheme 'serial'"),
        ("tcpin:127.0.0.1:port", "'port' is not an integer"),
        ("udpin:127.0.0.1:70000", "outside 0..65535"),
        ("udpout:127.0.0.1:0", "needs a real port"),
        ("tcpin::4560", "empty host"),
    ],
)
def test_parse_uri_errors_name_the_problem(uri, words):
    with pytest.raises(UriError) as e:
        parse_uri(uri)
    assert words in str(e.value) and repr(uri) in str(e.value)


def test_instance_offset():
    assert parse_uri("tcpin:127.0.0.1:4560").with_port_offset(3).port == 4563
    assert parse_uri("tcpin:127.0.0.1:0").with_port_offset(3).port == 0


@pytest.mark.parametrize("scheme", ["tcpin", "udpin"])
def test_busy_port_is_one_clear_error(scheme):
    kind = socket.SOCK_STREAM if scheme == "tcpin" else socket.SOCK_DGRAM
    blocker = socket.socket(socket.AF_INET, kind)
    try:
        blocker.bind(("127.0.0.1", 0))
        if kind == socket.SOCK_STREAM:
            blocker.listen(1)
        port = blocker.getsockname()[1]
        with pytest.raises(TransportError) as e:
            open_transport(f"{scheme}:127.0.0.1:{port}")
        assert (
            str(e.value) == f"cannot open {scheme}:127.0.0.1:{port}: the port is already in use "
            "(another simulator or PX4 instance?)"
        )
    finally:
        blocker.close()


def test_unresolvable_host():
    with pytest.raises(TransportError, match="does not resolve"):
        open_transport("tcpin:no-such-host.invalid:4560")


def _recv_until(t, pred, timeout_s=2.0):
    deadline = time.monotonic() + timeout_s
    data = b""
    while time.monotonic() < deadline:
        data += t.recv(0.02)
        if pred(t, data):
            return data
    raise AssertionError("condition not reached")


def test_tcp_server_one_peer_refuses_second_and_accepts_next():
    srv = open_transport("tcpin:127.0.0.1:0")
    clients = []
    try:
        port = srv.local_address[1]
        a = socket.create_connection(("127.0.0.1", port), timeout=2)
        clients.append(a)
        _recv_until(srv, lambda t, d: t.connected)
        assert srv.generation == 1
        b = socket.create_connection(("127.0.0.1", port), timeout=2)
        clients.append(b)
        a.sendall(b"hello")
        _recv_until(srv, lambda t, d: t.counters.refused_peers == 1 and d == b"hello")
        b.settimeout(2)
        assert b.recv(10) == b""  # the second peer was closed
        assert srv.send(b"to-a") and a.recv(10) == b"to-a"
        a.close()
        _recv_until(srv, lambda t, d: not t.connected)
        c = socket.create_connection(("127.0.0.1", port), timeout=2)
        clients.append(c)
        _recv_until(srv, lambda t, d: t.connected)
        assert srv.generation == 2 and srv.counters.disconnects == 1
        assert srv.send(b"to-c") and c.recv(10) == b"to-c"
    finally:
        for s in clients:
            s.close()
        srv.close()


def test_udp_in_answers_sender_and_drops_foreign_datagrams():
    srv = open_transport("udpin:127.0.0.1:0", peer_timeout_s=5.0)
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        addr = srv.local_address
        assert not srv.connected
        a.sendto(b"from-a", addr)
        assert _recv_until(srv, lambda t, d: d == b"from-a") == b"from-a"
        b.sendto(b"from-b", addr)
        time.sleep(0.05)
        assert srv.recv(0.05) == b"" and srv.counters.foreign_datagrams == 1
        assert srv.send(b"reply")
        a.settimeout(2)
        assert a.recv(10) == b"reply"
        srv.drop_peer()
        b.sendto(b"from-b", addr)
        assert _recv_until(srv, lambda t, d: d == b"from-b") == b"from-b"
        assert srv.generation == 2
    finally:
        a.close()
        b.close()
        srv.close()


def test_udp_out_counts_refused_sends_and_reads_replies():
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    port = peer.getsockname()[1]
    peer.close()  # nobody listens: sends are refused (ICMP), which is not an error
    t = open_transport(f"udpout:127.0.0.1:{port}")
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for _ in range(3):
            t.send(b"x")
            t.recv(0.01)
        peer.bind(("127.0.0.1", port))
        peer.settimeout(2)
        assert t.send(b"hello")
        data, src = peer.recvfrom(100)
        assert data == b"hello" and src[1] == t.local_address[1]
        peer.sendto(b"answer", src)
        assert _recv_until(t, lambda tr, d: d == b"answer") == b"answer"
    finally:
        peer.close()
        t.close()


def test_tcp_client_reconnects():
    srv = open_transport("tcpin:127.0.0.1:0")
    cli = open_transport(f"tcp:127.0.0.1:{srv.local_address[1]}")
    try:
        _recv_until(srv, lambda t, d: t.connected)
        assert cli.connected and cli.send(b"ping")
        assert _recv_until(srv, lambda t, d: d == b"ping") == b"ping"
        srv.drop_peer()
        _recv_until(cli, lambda t, d: t.counters.disconnects == 1 and t.connected)
        _recv_until(srv, lambda t, d: t.connected)
        assert cli.generation == 2 and srv.generation == 2
    finally:
        cli.close()
        srv.close()
