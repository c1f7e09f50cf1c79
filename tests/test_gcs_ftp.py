"""MAVLink FTP: the requests QGroundControl and MAVProxy send at connect get PX4's NAK, byte for byte.

The expected bytes are written out by hand from PX4's mavlink_ftp.cpp (the payload header layout, seq
+ 1, req_opcode, size 1 or 2, the error, errno), not from the server's own encoder.
"""

from __future__ import annotations

import struct
import time

import pytest
from test_gcs_helpers import SimThread, exchange, free_udp_port, of_type

from mavsitl.engine.simulator import Simulator
from mavsitl.link import gcs

ENOENT = 2


def request(gs, seq: int, opcode: int, path: bytes = b"", *, session: int = 0, offset: int = 0,
            size: int | None = None, target=(1, 1)):
    n = len(path) if size is None else size
    head = struct.pack("<HBBBBBBI", seq, session, opcode, n, 0, 0, 0, offset)
    payload = list((head + path).ljust(251, b"\0"))
    return gs.mav.file_transfer_protocol_encode(0, target[0], target[1], payload)


def reply_to(rig, msg) -> bytes:
    veh, link, gs = rig
    got = of_type(exchange(link, gs, msg), "FILE_TRANSFER_PROTOCOL")
    assert len(got) == 1, got
    r = got[0]
    assert (r.target_network, r.target_system, r.target_component) == (0, 255, 190)  # the sender
    return bytes(r.payload)


def nak(seq: int, session: int, req_opcode: int, offset: int, *data: int) -> bytes:
    # seq+1 (LE), session, RspNak 129, size, req_opcode, burst_complete 0, padding 0, offset (LE), data
    return (struct.pack("<H", seq + 1) + bytes([session, 129, len(data), req_opcode, 0, 0])
            + struct.pack("<I", offset) + bytes(data))


def ack(seq: int, session: int, req_opcode: int, offset: int = 0) -> bytes:
    return struct.pack("<H", seq + 1) + bytes([session, 128, 0, req_opcode, 0, 0]) + struct.pack("<I", offset)


@pytest.mark.parametrize(
    "path",
    [b"/etc/extras/component_general.json.xz",  # QGC's component metadata (PX4's general URI)
     b"@PARAM/param.pck?withdefaults=1",  # MAVProxy's parameter download
     b"@MAV_COMP_METADATA/general.json"],
)
def test_open_file_ro_of_a_missing_file_is_nak_fail_errno_enoent(rig, path):
    r = reply_to(rig, request(rig[2], 7, 4, path))
    assert r[:14] == nak(7, 0, 4, 0, 2, ENOENT)  # kErrFailErrno, ENOENT: PX4's _workOpen on a failed stat
    assert not any(r[14:])


def test_list_directory_missing_is_file_not_found_and_the_empty_root_ends_at_once(rig):
    gs = rig[2]
    missing = reply_to(rig, request(gs, 20, 3, b"/fs/microsd/log"))
    assert missing[:13] == nak(20, 0, 3, 0, 10)  # kErrFileNotFound
    assert reply_to(rig, request(gs, 21, 3, b"/"))[:12] == ack(21, 0, 3)  # no entries, size 0
    assert reply_to(rig, request(gs, 22, 3, b"/", offset=1))[:13] == nak(22, 0, 3, 1, 6)  # kErrEOF past it


def test_session_requests_without_a_session_and_writes_are_refused(rig):
    gs = rig[2]
    for seq, opcode in ((30, 1), (31, 5), (32, 15), (33, 7)):  # Terminate, Read, BurstRead, Write
        r = reply_to(rig, request(gs, seq, opcode, session=3, offset=512))
        assert r[:13] == nak(seq, 3, opcode, 512, 4)  # kErrInvalidSession, session and offset echoed
    for seq, opcode in ((40, 6), (41, 11), (42, 8), (43, 9), (44, 10), (45, 12), (46, 13)):
        assert reply_to(rig, request(gs, seq, opcode, b"/fs/microsd/x"))[:13] == nak(seq, 0, opcode, 0, 9)
    assert reply_to(rig, request(gs, 50, 14, b"/x"))[:14] == nak(50, 0, 14, 0, 2, ENOENT)  # CRC32
    assert reply_to(rig, request(gs, 51, 2))[:12] == ack(51, 0, 2)  # ResetSessions: QGC's last step
    assert reply_to(rig, request(gs, 52, 0))[:12] == ack(52, 0, 0)  # None
    assert reply_to(rig, request(gs, 53, 99))[:13] == nak(53, 0, 99, 0, 7)  # kErrUnknownCommand
    assert reply_to(rig, request(gs, 54, 4, size=240))[:13] == nak(54, 0, 4, 0, 3)  # kErrInvalidDataSize


def test_a_repeated_request_gets_the_same_reply_and_other_systems_none(rig):
    veh, link, gs = rig
    first = reply_to(rig, request(gs, 65535, 4, b"/a"))
    assert first[:2] == b"\0\0"  # seq 65535 + 1 wraps
    assert reply_to(rig, request(gs, 65535, 4, b"/a")) == first
    other = exchange(link, gs, request(gs, 1, 4, b"/a", target=(42, 1)))
    assert of_type(other, "FILE_TRANSFER_PROTOCOL") == []
    assert link.ftp.requests == 2


def test_mavproxy_falls_back_to_the_parameter_list_at_once(tmp_path, monkeypatch):
    """With its ftp module on, MAVProxy asks for @PARAM/param.pck first. Unanswered, it sends OpenFileRO
    three times and waits them out (4.2 s from detection to the parameter list here, 10 s in the
    reference's run); the NAK is taken at the first, and it goes to PARAM_REQUEST_LIST at once."""
    import test_mavproxy as tm

    exe = tm.mavproxy_executable()
    monkeypatch.setattr(tm, "MODULES", tm.MODULES + ",ftp")
    port = free_udp_port()
    sim = Simulator.from_options(airframe="pelican", seed=3, log_rate_hz=0)
    link = gcs.attach(sim, gcs.GcsOptions(endpoints=(gcs.Endpoint("gcs", "127.0.0.1", port),)))
    opcodes: list[int] = []
    serve = link.ftp.handle

    def observed(msg, reply, partner):
        opcodes.append(msg.payload[3])
        return serve(msg, reply, partner)

    link.ftp.handle = observed
    loop = SimThread(sim, 1.0).start()
    mp = None
    try:
        mp = tm.MavProxy(exe, port, tmp_path)
        mp.expect(r"Detected vehicle 1:1 on link 0", 15.0, loop)
        t0 = time.monotonic()
        n = int(mp.expect(r"Received (\d+) parameters", 20.0, loop).group(1))
        waited = time.monotonic() - t0
        assert n == link.params.count
        assert opcodes.count(4) == 1, opcodes  # one OpenFileRO: no retry after the NAK
        assert waited < 10.0, f"{waited:.1f} s from detection to the parameter list"
    finally:
        try:
            if mp is not None:
                mp.close()
        finally:
            try:
                loop.close()
            finally:
                link.close()
                sim.close()
