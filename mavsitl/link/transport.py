"""Byte transports for MAVLink links, chosen by a pymavlink-style URI.

Connection URI format (pymavlink's ``mavlink_connection`` strings, verbatim)::

    tcpin:HOST:PORT   listen on HOST:PORT and accept one peer at a time (PX4's default: PX4 connects
                      to the simulator on TCP 4560 + instance). A second peer while one is attached is
                      accepted and closed at once, with a log line.
    tcp:HOST:PORT     connect to HOST:PORT, retrying until the server accepts (an autopilot's side).
    udpin:HOST:PORT   bind HOST:PORT; the peer is whoever sent the last datagram, and replies go there.
                      Datagrams from a second sender while the first is active are dropped and counted.
    udpout:HOST:PORT  send to HOST:PORT (a port the peer binds, as PX4's ``simulator_mavlink -u``);
                      replies are read on our ephemeral local port.

Port 0 picks a free port (``Transport.local_address`` tells which), which is what tests use.

Behaviour:

- ``open()`` binds or listens and raises :class:`TransportError` with one sentence (busy port,
  unresolvable host) instead of an ``OSError`` traceback; ``parse_uri`` raises :class:`UriError`.
- ``recv(timeout_s)`` waits at most ``timeout_s`` and returns the bytes of one ``recv`` call (one
  datagram for UDP, a chunk of the stream for TCP) or ``b""``. Accepting, refusing and losing peers
  happens inside it; ``generation`` increments each time a new peer attaches, so a user resets its
  parser and protocol state when it changes.
- ``send(data)`` never raises for a missing or vanished peer: it returns False and counts. It never
  blocks either. One ``send`` is one message (whole MAVLink frames): on TCP, what the kernel does not
  take at once is kept in a bounded backlog and goes out, in order, before anything newer, from later
  ``send``/``recv``/``flush`` calls; a message is accepted whole (True) when the backlog is empty or
  has room for all of it, else it is dropped whole (False, ``counters.send_dropped``), so the byte
  stream the peer reads is exactly the accepted messages, none split, none repeated. A lost peer takes
  the backlog with it (``counters.backlog_discarded_bytes``): a new peer starts on a frame boundary.
- Nothing happens in ``__init__``; ``close()`` releases every socket and is idempotent. Transports
  are context managers.
"""

from __future__ import annotations

import dataclasses
import errno
import logging
import select
import socket
import time

log = logging.getLogger("mavsitl.link")

SCHEMES = ("tcpin", "tcp", "udpin", "udpout")
_RECV_BYTES = 65536
# ~1 s of HIL output at 250 Hz (HIL_SENSOR + HIL_STATE_QUATERNION + HIL_GPS ≈ 200 B per 4 ms block).
DEFAULT_MAX_BACKLOG_BYTES = 65536


class UriError(ValueError):
    """A link URI that cannot be parsed; the message names the URI and the expected form."""


class TransportError(OSError):
    """A transport could not be opened (busy port, unknown host); the message says which and why."""


@dataclasses.dataclass(frozen=True, slots=True)
class LinkUri:
    scheme: str
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.scheme}:{self.host}:{self.port}"

    def with_port_offset(self, offset: int) -> LinkUri:
        """The same URI with ``port + offset`` (PX4's instance convention); port 0 stays 0."""
        if self.port == 0 or offset == 0:
            return self
        return dataclasses.replace(self, port=self.port + offset)


def parse_uri(uri: str) -> LinkUri:
    """``"tcpin:127.0.0.1:4560"`` → LinkUri; raises UriError naming what is wrong."""
    expected = (
        f"expected SCHEME:HOST:PORT with SCHEME one of {', '.join(SCHEMES)} (e.g. tcpin:127.0.0.1:4560)"
    )
    if not isinstance(uri, str) or uri.count(":") != 2:
        raise UriError(f"link URI {uri!r}: {expected}")
    scheme, host, port_s = uri.split(":")
    if scheme not in SCHEMES:
        raise UriError(f"link URI {uri!r}: unknown scheme {scheme!r}; {expected}")
    if not host:
        raise UriError(f"link URI {uri!r}: empty host; {expected}")
    try:
        port = int(port_s)
    except ValueError:
        raise UriError(f"link URI {uri!r}: port {port_s!r} is not an integer; {expected}") from None
    if not 0 <= port <= 65535:
        raise UriError(f"link URI {uri!r}: port {port} is outside 0..65535")
    if scheme in ("tcp", "udpout") and port == 0:
        raise UriError(f"link URI {uri!r}: a {scheme} destination needs a real port, not 0")
    return LinkUri(scheme, host, port)


@dataclasses.dataclass(slots=True)
class TransportCounters:
    connections: int = 0
    disconnects: int = 0
    refused_peers: int = 0
    foreign_datagrams: int = 0
    send_failures: int = 0
    bytes_in: int = 0
    bytes_out: int = 0  # bytes the kernel took
    send_dropped: int = 0  # TCP: whole messages refused because the backlog had no room for them
    send_backlogged: int = 0  # TCP: accepted messages the kernel did not take at once, all or part
    backlog_peak_bytes: int = 0  # TCP: the largest backlog so far
    backlog_discarded_bytes: int = 0  # TCP: backlog bytes dropped with a lost peer or at close


def _bind_error(uri: LinkUri, exc: OSError) -> TransportError:
    if exc.errno == errno.EADDRINUSE:
        why = "the port is already in use (another simulator or PX4 instance?)"
    elif exc.errno == errno.EADDRNOTAVAIL:
        why = "the address is not available on this machine"
    elif exc.errno == errno.EACCES:
        why = "permission denied (ports below 1024 need privileges)"
    else:
        why = exc.strerror or str(exc)
    return TransportError(f"cannot open {uri}: {why}")


def _resolve(uri: LinkUri) -> tuple[str, int]:
    try:
        infos = socket.getaddrinfo(uri.host, uri.port, socket.AF_INET)
    except socket.gaierror as exc:
        raise TransportError(
            f"cannot open {uri}: host {uri.host!r} does not resolve ({exc.strerror})"
        ) from None
    return infos[0][4][:2]


class Transport:
    """Common state; subclasses implement one URI scheme each."""

    def __init__(self, uri: LinkUri) -> None:
        self.uri = uri
        self.counters = TransportCounters()
        self.generation = 0
        self._closed = True

    # Interface --------------------------------------------------------------------------------------

    def open(self) -> Transport:
        raise NotImplementedError

    def recv(self, timeout_s: float) -> bytes:
        raise NotImplementedError

    def send(self, data: bytes) -> bool:
        raise NotImplementedError

    def flush(self) -> bool:
        """Hand the kernel what it will take of the TCP backlog, without waiting; True when nothing
        is left (datagram transports keep no backlog)."""
        return True

    @property
    def pending_bytes(self) -> int:
        """Accepted bytes the kernel has not taken yet (TCP's backlog)."""
        return 0

    def close(self) -> None:
        raise NotImplementedError

    @property
    def connected(self) -> bool:
        """True while a peer is attached (UDP: once a destination is known)."""
        raise NotImplementedError

    @property
    def is_datagram(self) -> bool:
        return self.uri.scheme.startswith("udp")

    @property
    def local_address(self) -> tuple[str, int]:
        raise NotImplementedError

    def drop_peer(self) -> None:
        """Forget the current peer (it went silent); the next one is accepted."""

    def describe(self) -> str:
        return str(self.uri)

    def __enter__(self) -> Transport:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()


class _StreamSender(Transport):
    """The TCP transports' non-blocking send with a bounded backlog (see the module docstring)."""

    def __init__(self, uri: LinkUri, max_backlog_bytes: int = DEFAULT_MAX_BACKLOG_BYTES) -> None:
        super().__init__(uri)
        self.max_backlog_bytes = max_backlog_bytes
        self._backlog = bytearray()

    def _stream_socket(self) -> socket.socket | None:
        raise NotImplementedError

    def _send_failed(self, exc: OSError) -> None:
        """The peer is gone: drop it (which discards the backlog)."""
        raise NotImplementedError

    @property
    def pending_bytes(self) -> int:
        return len(self._backlog)

    def _discard_backlog(self) -> None:
        if self._backlog:
            self.counters.backlog_discarded_bytes += len(self._backlog)
            self._backlog.clear()

    def send(self, data: bytes) -> bool:
        sock = self._stream_socket()
        c = self.counters
        if sock is None:
            c.send_failures += 1
            return False
        backlog = self._backlog
        if backlog:
            if not self._flush(sock):
                c.send_failures += 1
                return False
            if backlog:
                if len(backlog) + len(data) > self.max_backlog_bytes:
                    c.send_dropped += 1
                    return False
                backlog += data
                c.send_backlogged += 1
                if len(backlog) > c.backlog_peak_bytes:
                    c.backlog_peak_bytes = len(backlog)
                return True
        try:
            n = sock.send(data)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError as exc:
            self._send_failed(exc)
            c.send_failures += 1
            return False
        c.bytes_out += n
        if n < len(data):
            backlog += memoryview(data)[n:]
            c.send_backlogged += 1
            if len(backlog) > c.backlog_peak_bytes:
                c.backlog_peak_bytes = len(backlog)
        return True

    def _flush(self, sock: socket.socket) -> bool:
        """One non-blocking send of the backlog; False when that lost the peer."""
        backlog = self._backlog
        try:
            n = sock.send(backlog)
        except (BlockingIOError, InterruptedError):
            return True
        except OSError as exc:
            self._send_failed(exc)
            return False
        del backlog[:n]
        self.counters.bytes_out += n
        return True

    def flush(self) -> bool:
        sock = self._stream_socket()
        if sock is not None and self._backlog:
            self._flush(sock)
        return not self._backlog


class TcpServerTransport(_StreamSender):
    """``tcpin``: one accepted peer at a time, TCP_NODELAY, SO_REUSEADDR."""

    def __init__(self, uri: LinkUri, max_backlog_bytes: int = DEFAULT_MAX_BACKLOG_BYTES) -> None:
        super().__init__(uri, max_backlog_bytes)
        self._listener: socket.socket | None = None
        self._peer: socket.socket | None = None
        self._peer_addr: tuple[str, int] | None = None
        self._poll: select.poll | None = None
        self._peer_mask = 0

    def open(self) -> TcpServerTransport:
        addr = _resolve(self.uri)
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
            s.listen(4)
        except OSError as exc:
            s.close()
            raise _bind_error(self.uri, exc) from None
        s.setblocking(False)
        self._listener = s
        self._poll = select.poll()
        self._poll.register(s.fileno(), select.POLLIN)
        self._closed = False
        return self

    @property
    def connected(self) -> bool:
        return self._peer is not None

    @property
    def peer_address(self) -> tuple[str, int] | None:
        return self._peer_addr

    @property
    def local_address(self) -> tuple[str, int]:
        assert self._listener is not None, "open() first"
        return self._listener.getsockname()[:2]

    def _accept(self) -> None:
        assert self._listener is not None and self._poll is not None
        try:
            conn, addr = self._listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        if self._peer is not None:
            self.counters.refused_peers += 1
            log.warning(
                "refused a second autopilot from %s:%d on %s: %s:%d is attached",
                addr[0],
                addr[1],
                self.uri,
                *self._peer_addr,
            )
            conn.close()
            return
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.setblocking(False)
        self._peer, self._peer_addr = conn, addr[:2]
        self._poll.register(conn.fileno(), select.POLLIN)
        self._peer_mask = select.POLLIN
        self.generation += 1
        self.counters.connections += 1
        log.info("autopilot connected from %s:%d on %s", addr[0], addr[1], self.uri)

    def _lose_peer(self, why: str) -> None:
        if self._peer is None:
            return
        assert self._poll is not None
        self._discard_backlog()
        self._poll.unregister(self._peer.fileno())
        self._peer.close()
        log.info("autopilot %s:%d disconnected from %s (%s)", *self._peer_addr, self.uri, why)
        self._peer, self._peer_addr = None, None
        self.counters.disconnects += 1

    def drop_peer(self) -> None:
        self._lose_peer("dropped")

    def _stream_socket(self) -> socket.socket | None:
        return self._peer

    def _send_failed(self, exc: OSError) -> None:
        self._lose_peer(f"send failed: {exc.strerror or exc}")

    def recv(self, timeout_s: float) -> bytes:
        assert self._poll is not None and self._listener is not None, "open() first"
        if self._peer is not None:
            if self._backlog:
                self._flush(self._peer)
            # Fast path: data is usually already there in lockstep.
            if self._peer is not None:
                data = self._read_peer()
                if data is not None:
                    return data
        deadline = time.monotonic() + timeout_s
        lfd = self._listener.fileno()
        poll = self._poll
        while True:
            peer = self._peer
            if peer is not None:
                # Wait for room in the kernel buffer too while a backlog is waiting for it.
                mask = select.POLLIN | select.POLLOUT if self._backlog else select.POLLIN
                if mask != self._peer_mask:
                    poll.modify(peer.fileno(), mask)
                    self._peer_mask = mask
            events = poll.poll(max(0.0, (deadline - time.monotonic())) * 1000.0)
            for fd, _ in events:
                if fd == lfd:
                    had_peer = self._peer is not None
                    self._accept()
                    if not had_peer and self._peer is not None:
                        return b""  # a new peer: let the caller start streaming at once
            peer = self._peer
            if peer is not None:
                pfd = peer.fileno()
                ev = 0
                for fd, e in events:
                    if fd == pfd:
                        ev |= e
                if ev & select.POLLOUT and self._backlog:
                    self._flush(peer)
                if ev & ~select.POLLOUT and self._peer is peer:
                    data = self._read_peer()
                    if data is not None:
                        return data
            if time.monotonic() >= deadline:
                return b""

    def _read_peer(self) -> bytes | None:
        """One non-blocking read: the bytes, b"" when the peer is gone (it is dropped), None if none yet."""
        try:
            data = self._peer.recv(_RECV_BYTES)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError as exc:
            self._lose_peer(exc.strerror or str(exc))
            return b""
        if not data:
            self._lose_peer("closed by peer")
            return b""
        self.counters.bytes_in += len(data)
        return data

    def close(self) -> None:
        self._lose_peer("closing")
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        self._poll = None
        self._closed = True


class TcpClientTransport(_StreamSender):
    """``tcp``: connect, and reconnect after a loss, retrying every ``retry_s`` inside ``recv``."""

    def __init__(
        self, uri: LinkUri, retry_s: float = 0.05, max_backlog_bytes: int = DEFAULT_MAX_BACKLOG_BYTES
    ) -> None:
        super().__init__(uri, max_backlog_bytes)
        self._sock: socket.socket | None = None
        self._addr: tuple[str, int] | None = None
        self._retry_s = retry_s
        self._next_try = 0.0

    def open(self) -> TcpClientTransport:
        self._addr = _resolve(self.uri)
        self._closed = False
        self._try_connect()
        return self

    def _try_connect(self) -> bool:
        assert self._addr is not None
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        s.settimeout(1.0)
        try:
            s.connect(self._addr)
        except OSError:
            s.close()
            self._next_try = time.monotonic() + self._retry_s
            return False
        s.setblocking(False)
        self._sock = s
        self.generation += 1
        self.counters.connections += 1
        return True

    @property
    def connected(self) -> bool:
        return self._sock is not None

    @property
    def local_address(self) -> tuple[str, int]:
        assert self._sock is not None, "not connected"
        return self._sock.getsockname()[:2]

    def _lose(self) -> None:
        if self._sock is not None:
            self._discard_backlog()
            self._sock.close()
            self._sock = None
            self.counters.disconnects += 1

    def drop_peer(self) -> None:
        self._lose()

    def _stream_socket(self) -> socket.socket | None:
        return self._sock

    def _send_failed(self, exc: OSError) -> None:
        self._lose()

    def recv(self, timeout_s: float) -> bytes:
        deadline = time.monotonic() + timeout_s
        while True:
            if self._sock is None:
                if self._closed:
                    return b""
                if time.monotonic() >= self._next_try and self._try_connect():
                    continue
                wait = min(self._next_try, deadline) - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                if time.monotonic() >= deadline:
                    return b""
                continue
            if self._backlog:
                self._flush(self._sock)
                if self._sock is None:
                    continue
            try:
                data = self._sock.recv(_RECV_BYTES)
            except (BlockingIOError, InterruptedError):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return b""
                s = self._sock
                r, w, _ = select.select([s], [s] if self._backlog else [], [], remaining)
                if not r and not w:
                    return b""
                continue
            except OSError:
                self._lose()
                continue
            if not data:
                self._lose()
                continue
            self.counters.bytes_in += len(data)
            return data

    def close(self) -> None:
        self._closed = True
        self._lose()


class _UdpBase(Transport):
    def __init__(self, uri: LinkUri) -> None:
        super().__init__(uri)
        self._sock: socket.socket | None = None

    @property
    def local_address(self) -> tuple[str, int]:
        assert self._sock is not None, "open() first"
        return self._sock.getsockname()[:2]

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self._closed = True


class UdpInTransport(_UdpBase):
    """``udpin``: bind; answer the sender. A new sender takes over once the current one has been
    silent for ``peer_timeout_s`` (or after ``drop_peer``)."""

    def __init__(self, uri: LinkUri, peer_timeout_s: float = 5.0) -> None:
        super().__init__(uri)
        self._peer: tuple[str, int] | None = None
        self._last_rx = 0.0
        self.peer_timeout_s = peer_timeout_s

    def open(self) -> UdpInTransport:
        addr = _resolve(self.uri)
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(addr)
        except OSError as exc:
            s.close()
            raise _bind_error(self.uri, exc) from None
        self._sock = s
        self._closed = False
        return self

    @property
    def connected(self) -> bool:
        return self._peer is not None

    @property
    def peer_address(self) -> tuple[str, int] | None:
        return self._peer

    def drop_peer(self) -> None:
        if self._peer is not None:
            log.info("autopilot %s:%d on %s dropped", *self._peer, self.uri)
            self._peer = None
            self.counters.disconnects += 1

    def recv(self, timeout_s: float) -> bytes:
        s = self._sock
        assert s is not None, "open() first"
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            s.settimeout(max(remaining, 0.0))
            try:
                data, addr = s.recvfrom(_RECV_BYTES)
            except (TimeoutError, BlockingIOError, InterruptedError):
                return b""
            except OSError:
                # ICMP errors from an earlier sendto to a vanished peer.
                if time.monotonic() >= deadline:
                    return b""
                continue
            now = time.monotonic()
            if addr != self._peer:
                if self._peer is not None and now - self._last_rx < self.peer_timeout_s:
                    self.counters.foreign_datagrams += 1
                    if self.counters.foreign_datagrams == 1 or self.counters.foreign_datagrams % 1000 == 0:
                        log.warning(
                            "refused datagrams from a second autopilot %s:%d on %s: %s:%d is attached "
                            "(%d so far)",
                            addr[0],
                            addr[1],
                            self.uri,
                            *self._peer,
                            self.counters.foreign_datagrams,
                        )
                    if now >= deadline:
                        return b""
                    continue
                if self._peer is not None:
                    self.counters.disconnects += 1
                self._peer = addr
                self.generation += 1
                self.counters.connections += 1
                log.info("autopilot at %s:%d on %s", addr[0], addr[1], self.uri)
            self._last_rx = now
            self.counters.bytes_in += len(data)
            return data

    def send(self, data: bytes) -> bool:
        if self._peer is None or self._sock is None:
            self.counters.send_failures += 1
            return False
        try:
            self._sock.sendto(data, self._peer)
        except OSError:
            self.counters.send_failures += 1
            return False
        self.counters.bytes_out += len(data)
        return True


class UdpOutTransport(_UdpBase):
    """``udpout``: a connected UDP socket to the peer's port. A refused send (nobody bound there, an
    ICMP port-unreachable) is counted and is not an error: PX4 binds its port when it starts."""

    def open(self) -> UdpOutTransport:
        addr = _resolve(self.uri)
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind((addr[0] if addr[0].startswith("127.") else "0.0.0.0", 0))
            s.connect(addr)
        except OSError as exc:
            s.close()
            raise _bind_error(self.uri, exc) from None
        s.setblocking(False)
        self._sock = s
        self._closed = False
        self.generation = 1
        self.counters.connections = 1
        return self

    @property
    def connected(self) -> bool:
        return self._sock is not None

    def drop_peer(self) -> None:
        # The destination is fixed; a new autopilot on the same port just starts answering.
        self.generation += 1

    def recv(self, timeout_s: float) -> bytes:
        s = self._sock
        assert s is not None, "open() first"
        try:
            data = s.recv(_RECV_BYTES)
        except (BlockingIOError, InterruptedError):
            data = None
        except OSError:
            data = None
        if data is None and timeout_s > 0:
            deadline = time.monotonic() + timeout_s
            while data is None:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return b""
                r, _, _ = select.select([s], [], [], remaining)
                if not r:
                    return b""
                try:
                    data = s.recv(_RECV_BYTES)
                except (BlockingIOError, InterruptedError):
                    data = None
                except OSError:
                    data = None  # ECONNREFUSED from an earlier send: nobody listens yet
        if data is None:
            return b""
        self.counters.bytes_in += len(data)
        return data

    def send(self, data: bytes) -> bool:
        s = self._sock
        if s is None:
            self.counters.send_failures += 1
            return False
        try:
            s.send(data)
        except OSError:
            self.counters.send_failures += 1
            return False
        self.counters.bytes_out += len(data)
        return True


def open_transport(
    uri: str | LinkUri,
    *,
    peer_timeout_s: float = 5.0,
    max_backlog_bytes: int = DEFAULT_MAX_BACKLOG_BYTES,
) -> Transport:
    """Build and open the transport for ``uri``; raises UriError or TransportError.
    ``max_backlog_bytes`` bounds a TCP transport's backlog of accepted, unsent bytes."""
    u = parse_uri(uri) if isinstance(uri, str) else uri
    t: Transport
    if u.scheme == "tcpin":
        t = TcpServerTransport(u, max_backlog_bytes=max_backlog_bytes)
    elif u.scheme == "tcp":
        t = TcpClientTransport(u, max_backlog_bytes=max_backlog_bytes)
    elif u.scheme == "udpin":
        t = UdpInTransport(u, peer_timeout_s=peer_timeout_s)
    else:
        t = UdpOutTransport(u)
    return t.open()
