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
- ``send(data)`` never raises for a missing or vanished peer: it returns False and counts.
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
    bytes_out: int = 0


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


class TcpServerTransport(Transport):
    """``tcpin``: one accepted peer at a time, TCP_NODELAY, SO_REUSEADDR."""

    def __init__(self, uri: LinkUri) -> None:
        super().__init__(uri)
        self._listener: socket.socket | None = None
        self._peer: socket.socket | None = None
        self._peer_addr: tuple[str, int] | None = None
        self._poll: select.poll | None = None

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
        self.generation += 1
        self.counters.connections += 1
        log.info("autopilot connected from %s:%d on %s", addr[0], addr[1], self.uri)

    def _lose_peer(self, why: str) -> None:
        if self._peer is None:
            return
        assert self._poll is not None
        self._poll.unregister(self._peer.fileno())
        self._peer.close()
        log.info("autopilot %s:%d disconnected from %s (%s)", *self._peer_addr, self.uri, why)
        self._peer, self._peer_addr = None, None
        self.counters.disconnects += 1

    def drop_peer(self) -> None:
        self._lose_peer("dropped")

    def recv(self, timeout_s: float) -> bytes:
        assert self._poll is not None and self._listener is not None, "open() first"
        if self._peer is not None:
            # Fast path: data is usually already there in lockstep.
            data = self._read_peer()
            if data is not None:
                return data
        deadline = time.monotonic() + timeout_s
        lfd = self._listener.fileno()
        while True:
            events = self._poll.poll(max(0.0, (deadline - time.monotonic())) * 1000.0)
            for fd, _ in events:
                if fd == lfd:
                    had_peer = self._peer is not None
                    self._accept()
                    if not had_peer and self._peer is not None:
                        return b""  # a new peer: let the caller start streaming at once
            peer = self._peer
            if peer is not None and any(fd == peer.fileno() for fd, _ in events):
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

    def send(self, data: bytes) -> bool:
        peer = self._peer
        if peer is None:
            self.counters.send_failures += 1
            return False
        try:
            peer.sendall(data)
        except BlockingIOError:
            # The peer stopped reading and the kernel buffer is full; block briefly rather than
            # corrupt the stream with a partial frame.
            try:
                peer.setblocking(True)
                peer.settimeout(1.0)
                peer.sendall(data)
            except OSError as exc:
                self._lose_peer(f"send failed: {exc}")
                self.counters.send_failures += 1
                return False
            finally:
                if self._peer is peer:
                    peer.setblocking(False)
        except OSError as exc:
            self._lose_peer(exc.strerror or str(exc))
            self.counters.send_failures += 1
            return False
        self.counters.bytes_out += len(data)
        return True

    def close(self) -> None:
        self._lose_peer("closing")
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        self._poll = None
        self._closed = True


class TcpClientTransport(Transport):
    """``tcp``: connect, and reconnect after a loss, retrying every ``retry_s`` inside ``recv``."""

    def __init__(self, uri: LinkUri, retry_s: float = 0.05) -> None:
        super().__init__(uri)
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
            self._sock.close()
            self._sock = None
            self.counters.disconnects += 1

    def drop_peer(self) -> None:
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
            try:
                data = self._sock.recv(_RECV_BYTES)
            except (BlockingIOError, InterruptedError):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return b""
                r, _, _ = select.select([self._sock], [], [], remaining)
                if not r:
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

    def send(self, data: bytes) -> bool:
        if self._sock is None:
            self.counters.send_failures += 1
            return False
        try:
            self._sock.setblocking(True)
            self._sock.settimeout(1.0)
            self._sock.sendall(data)
        except OSError:
            self._lose()
            self.counters.send_failures += 1
            return False
        finally:
            if self._sock is not None:
                self._sock.setblocking(False)
        self.counters.bytes_out += len(data)
        return True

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


def open_transport(uri: str | LinkUri, *, peer_timeout_s: float = 5.0) -> Transport:
    """Build and open the transport for ``uri``; raises UriError or TransportError."""
    u = parse_uri(uri) if isinstance(uri, str) else uri
    t: Transport
    if u.scheme == "tcpin":
        t = TcpServerTransport(u)
    elif u.scheme == "tcp":
        t = TcpClientTransport(u)
    elif u.scheme == "udpin":
        t = UdpInTransport(u, peer_timeout_s=peer_timeout_s)
    else:
        t = UdpOutTransport(u)
    return t.open()
