"""MAVLink FTP (FILE_TRANSFER_PROTOCOL) server without a file system: every request gets a prompt answer.

Ground stations try MAVFTP first (MAVProxy and QGroundControl fetch ``@PARAM/param.pck``) and fall back to
the parameter protocol only when the request fails; unanswered, each attempt costs a retry timeout. The vehicle
has no files, so each request is answered at once, per the MAVLink FTP spec (header: uint16 seq, uint8 session,
opcode, size, req_opcode, burst_complete, padding, uint32 offset; then ``size`` data bytes; 251 bytes in all):
the reply has ``seq`` = request seq + 1, the request's session and offset, ``req_opcode`` = the request's
opcode, and ``opcode`` Ack or Nak with the error code as its one data byte:

    ResetSessions                                           Ack (there is nothing to reset)
    OpenFileRO, ListDirectory(WithTime), CalcFileCRC32,
    RemoveFile, RemoveDirectory, TruncateFile, Rename       Nak FileNotFound (no file exists)
    ReadFile, BurstReadFile, WriteFile, TerminateSession    Nak InvalidSession (no session is ever opened)
    anything else (CreateFile, OpenFileWO, CreateDirectory,
    unknown opcodes)                                        Nak UnknownCommand (not supported)

Replies (Ack/Nak, opcodes ≥ 128) are never answered.
"""

from __future__ import annotations

import struct

PAYLOAD_LEN = 251
_HDR = struct.Struct("<HBBBBBBI")

OP_TERMINATE_SESSION, OP_RESET_SESSIONS, OP_LIST_DIRECTORY, OP_OPEN_FILE_RO, OP_READ_FILE = 1, 2, 3, 4, 5
OP_WRITE_FILE, OP_REMOVE_FILE, OP_REMOVE_DIRECTORY = 7, 8, 10
OP_TRUNCATE_FILE, OP_RENAME, OP_CALC_FILE_CRC32, OP_BURST_READ_FILE, OP_LIST_DIRECTORY_WITH_TIME = 12, 13, 14, 15, 16
OP_ACK, OP_NAK = 128, 129
ERR_INVALID_SESSION, ERR_UNKNOWN_COMMAND, ERR_FILE_NOT_FOUND = 4, 7, 10

_NOT_FOUND = {OP_OPEN_FILE_RO, OP_LIST_DIRECTORY, OP_LIST_DIRECTORY_WITH_TIME, OP_CALC_FILE_CRC32, OP_REMOVE_FILE,
              OP_REMOVE_DIRECTORY, OP_TRUNCATE_FILE, OP_RENAME}
_NO_SESSION = {OP_READ_FILE, OP_BURST_READ_FILE, OP_WRITE_FILE, OP_TERMINATE_SESSION}


def answer(request: bytes) -> tuple[list[int], int] | None:
    """(reply payload as 251 ints, error code or 0 for Ack) for one request payload; None: not a request."""
    if len(request) < _HDR.size:
        return None
    seq, session, opcode, _size, _req, _burst, _pad, offset = _HDR.unpack_from(request)
    if opcode >= OP_ACK or opcode == 0:
        return None
    if opcode == OP_RESET_SESSIONS:
        reply, err, data = OP_ACK, 0, b""
    else:
        err = (ERR_FILE_NOT_FOUND if opcode in _NOT_FOUND else
               ERR_INVALID_SESSION if opcode in _NO_SESSION else ERR_UNKNOWN_COMMAND)
        reply, data = OP_NAK, bytes([err])
    out = _HDR.pack((seq + 1) & 0xFFFF, session, reply, len(data), opcode, 0, 0, offset) + data
    return list(out.ljust(PAYLOAD_LEN, b"\x00")), err
