"""MAVLink FTP (FILE_TRANSFER_PROTOCOL), vehicle side: a server with no files, answering as PX4 does.

Ground stations try FTP at connect: MAVProxy downloads ``@PARAM/param.pck`` before it falls back to
PARAM_REQUEST_LIST, QGroundControl fetches component metadata and files by ``mftp://`` URIs. Unanswered,
each waits out its timeouts (MAVProxy about 10 s); answered with the NAK PX4 gives for a file that is
not there, each moves on at once. The vehicle has no file system to offer, so every request is refused,
byte for byte as PX4's ``MavlinkFTP::_process_request`` (src/modules/mavlink/mavlink_ftp.cpp) refuses it:

Payload (``FILE_TRANSFER_PROTOCOL.payload``, 251 bytes, little-endian)::

    0  uint16 seq_number     the reply carries the request's + 1
    2  uint8  session        echoed
    3  uint8  opcode         RspAck (128) / RspNak (129) in a reply
    4  uint8  size           of data; a NAK: 1 (the error), 2 with kErrFailErrno (the error, errno)
    5  uint8  req_opcode     the request's opcode
    6  uint8  burst_complete 0
    7  uint8  padding
    8  uint32 offset         echoed
    12 data[239]

================================  ===============================================================
request                           reply (there are no files and no sessions)
================================  ===============================================================
None (0)                          ACK, size 0
TerminateSession (1)              NAK kErrInvalidSession (no session is open)
ResetSessions (2)                 ACK, size 0
ListDirectory (3)                 the root ("" or "/"): ACK with no entries at offset 0, NAK kErrEOF
                                  past it; any other directory: NAK kErrFileNotFound (PX4's
                                  ``_workList`` when opendir fails)
OpenFileRO (4)                    NAK kErrFailErrno, errno ENOENT (PX4's ``_workOpen``: stat failed)
ReadFile (5), BurstReadFile (15)  NAK kErrInvalidSession
WriteFile (7)                     NAK kErrInvalidSession
CreateFile (6), OpenFileWO (11),  NAK kErrFailFileProtected: nothing here is writable (PX4's
RemoveFile (8), CreateDirectory   ``_validatePathIsWritable`` refusal)
(9), RemoveDirectory (10),
TruncateFile (12), Rename (13)
CalcFileCRC32 (14)                NAK kErrFailErrno, errno ENOENT
anything else                     NAK kErrUnknownCommand
a size beyond 239                 NAK kErrInvalidDataSize
================================  ===============================================================

A request repeated with the same seq_number (its reply got lost) gets the same reply again, as PX4
resends its last reply. Requests for another system are not answered (PX4 checks target_system); a
reply goes to the sender's system and component (MAVProxy drops replies addressed to any other).
"""

from __future__ import annotations

import errno
import struct
from collections.abc import Callable
from typing import Any

PAYLOAD_LEN = 251
HEADER_LEN = 12
MAX_DATA_LEN = PAYLOAD_LEN - HEADER_LEN  # 239, PX4's kMaxDataLength

# Opcodes (PX4's MavlinkFTP::Opcode).
CMD_NONE = 0
CMD_TERMINATE_SESSION = 1
CMD_RESET_SESSIONS = 2
CMD_LIST_DIRECTORY = 3
CMD_OPEN_FILE_RO = 4
CMD_READ_FILE = 5
CMD_CREATE_FILE = 6
CMD_WRITE_FILE = 7
CMD_REMOVE_FILE = 8
CMD_CREATE_DIRECTORY = 9
CMD_REMOVE_DIRECTORY = 10
CMD_OPEN_FILE_WO = 11
CMD_TRUNCATE_FILE = 12
CMD_RENAME = 13
CMD_CALC_FILE_CRC32 = 14
CMD_BURST_READ_FILE = 15
RSP_ACK = 128
RSP_NAK = 129

# Errors (PX4's MavlinkFTP::ErrorCode).
ERR_NONE = 0
ERR_FAIL = 1
ERR_FAIL_ERRNO = 2
ERR_INVALID_DATA_SIZE = 3
ERR_INVALID_SESSION = 4
ERR_NO_SESSIONS_AVAILABLE = 5
ERR_EOF = 6
ERR_UNKNOWN_COMMAND = 7
ERR_FAIL_FILE_EXISTS = 8
ERR_FAIL_FILE_PROTECTED = 9
ERR_FILE_NOT_FOUND = 10

_HEADER = struct.Struct("<HBBBBBBI")
_WRITES = frozenset({CMD_CREATE_FILE, CMD_OPEN_FILE_WO, CMD_REMOVE_FILE, CMD_CREATE_DIRECTORY,
                     CMD_REMOVE_DIRECTORY, CMD_TRUNCATE_FILE, CMD_RENAME})
_NEED_SESSION = frozenset({CMD_TERMINATE_SESSION, CMD_READ_FILE, CMD_BURST_READ_FILE, CMD_WRITE_FILE})
_ROOTS = ("", "/")


def pack_payload(seq: int, session: int, opcode: int, req_opcode: int = 0, offset: int = 0,
                 data: bytes = b"", burst_complete: int = 0) -> list[int]:
    """An FTP payload as the 251 values of FILE_TRANSFER_PROTOCOL.payload."""
    head = _HEADER.pack(seq & 0xFFFF, session & 0xFF, opcode & 0xFF, len(data), req_opcode & 0xFF,
                        burst_complete & 0xFF, 0, offset & 0xFFFFFFFF)
    return list((head + bytes(data)).ljust(PAYLOAD_LEN, b"\0"))


def unpack_payload(payload) -> dict[str, Any]:
    raw = bytes(payload).ljust(PAYLOAD_LEN, b"\0")
    seq, session, opcode, size, req_opcode, burst_complete, _pad, offset = _HEADER.unpack_from(raw)
    return {"seq": seq, "session": session, "opcode": opcode, "size": size, "req_opcode": req_opcode,
            "burst_complete": burst_complete, "offset": offset, "data": raw[HEADER_LEN:]}


class FtpServer:
    """The FTP server of one vehicle component: no files, PX4's refusals (see the module doc)."""

    def __init__(self, *, mav: Any, sysid: int = 1, compid: int = 1) -> None:
        self._mav = mav
        self.sysid, self.compid = sysid, compid
        self._last: dict[Any, tuple[tuple[int, int], Any]] = {}  # partner → ((seq, opcode), reply)
        self.requests = 0

    def handle(self, msg, reply: Callable, partner: Any) -> bool:
        """Answer a FILE_TRANSFER_PROTOCOL; True if ``msg`` was one."""
        if msg.get_type() != "FILE_TRANSFER_PROTOCOL":
            return False
        if msg.target_system != self.sysid or msg.target_component not in (0, self.compid):
            return True
        self.requests += 1
        req = unpack_payload(msg.payload)
        last = self._last.get(partner)
        key = (req["seq"], req["opcode"])
        if last is not None and last[0] == key:
            reply(last[1])  # the reply got lost and the client asked again
            return True
        error, err_no, data = self._work(req)
        if error != ERR_NONE:
            data = bytes([error, err_no]) if error == ERR_FAIL_ERRNO else bytes([error])
        opcode = RSP_ACK if error == ERR_NONE else RSP_NAK
        payload = pack_payload(req["seq"] + 1, req["session"], opcode, req["opcode"], req["offset"], data)
        out = self._mav.file_transfer_protocol_encode(0, msg.get_srcSystem(), msg.get_srcComponent(), payload)
        if len(self._last) > 64:
            self._last.clear()
        self._last[partner] = (key, out)
        reply(out)
        return True

    @staticmethod
    def _work(req: dict[str, Any]) -> tuple[int, int, bytes]:
        """(error, errno, ACK data) for a request."""
        op, size = req["opcode"], req["size"]
        if size > MAX_DATA_LEN:
            return ERR_INVALID_DATA_SIZE, 0, b""
        path = req["data"][:size].split(b"\0", 1)[0].decode("utf-8", "replace")
        if op in (CMD_NONE, CMD_RESET_SESSIONS):
            return ERR_NONE, 0, b""
        if op in _NEED_SESSION:
            return ERR_INVALID_SESSION, 0, b""
        if op == CMD_LIST_DIRECTORY:
            if path in _ROOTS:
                return (ERR_NONE, 0, b"") if req["offset"] == 0 else (ERR_EOF, 0, b"")
            return ERR_FILE_NOT_FOUND, 0, b""
        if op in (CMD_OPEN_FILE_RO, CMD_CALC_FILE_CRC32):
            return ERR_FAIL_ERRNO, errno.ENOENT, b""
        if op in _WRITES:
            return ERR_FAIL_FILE_PROTECTED, 0, b""
        return ERR_UNKNOWN_COMMAND, 0, b""
