"""MAVLink FTP as the plant answers it: a NAK for every file, as PX4 answers for a file that does not exist.

The plant has no file system; a ground station that asks for a component information or parameter file falls back
to PARAM_REQUEST_LIST at once instead of after its timeout. Pure: one request payload in, one reply payload out.
"""
from __future__ import annotations

import struct

# MAVLink FTP (mavlink.io/en/services/ftp.html, PX4 mavlink_ftp.h): the payload's 12-byte header, its opcodes
# and error codes. The plant has no file system: it answers as PX4 does for files that do not exist.
FTP_HEADER = struct.Struct("<HBBBBBxI")      # seq, session, opcode, size, req_opcode, burst_complete, offset
FTP_ACK, FTP_NAK = 128, 129
FTP_SESSION_RESETS = (1, 2)                  # TerminateSession, ResetSessions: ACKed (there is nothing to end)
FTP_READ_BY_NAME = (3, 4, 14)                # ListDirectory, OpenFileRO, CalcFileCRC32: FileNotFound
FTP_BY_SESSION = (5, 7, 15)                  # ReadFile, WriteFile, BurstReadFile: InvalidSession (none is open)
FTP_ERR_INVALID_SESSION, FTP_ERR_UNKNOWN_COMMAND, FTP_ERR_FILE_NOT_FOUND = 4, 7, 10


def ftp_reply(payload: bytes) -> bytes | None:
    """The reply payload (251 bytes) to one FTP request, or None for a payload too short to hold a header or
    one that is itself a reply. Writes (CreateFile, RemoveFile, ...) get UnknownCommand: nothing can be stored."""
    if len(payload) < FTP_HEADER.size:
        return None
    seq, session, opcode, _, _, _, _ = FTP_HEADER.unpack_from(payload)
    if opcode in (FTP_ACK, FTP_NAK):
        return None
    if opcode in FTP_SESSION_RESETS:
        return FTP_HEADER.pack((seq + 1) & 0xFFFF, session, FTP_ACK, 0, opcode, 0, 0).ljust(251, b"\0")
    error = (FTP_ERR_FILE_NOT_FOUND if opcode in FTP_READ_BY_NAME
             else FTP_ERR_INVALID_SESSION if opcode in FTP_BY_SESSION else FTP_ERR_UNKNOWN_COMMAND)
    head = FTP_HEADER.pack((seq + 1) & 0xFFFF, session, FTP_NAK, 1, opcode, 0, 0)
    return (head + bytes([error])).ljust(251, b"\0")
