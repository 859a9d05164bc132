"""CANopen SDO, expedited transfers, client side, without blocking: the frames of a request and
what a server's answer says. A host in a control loop cannot wait for an answer (python canopen's
SdoClient blocks until it comes), so bring-up sends a request with one cycle's frames and reads
the answer among a later cycle's (bringup.py). Every object of a drive's bring-up fits in 4 bytes.

Frames (8 bytes): byte 0 the command specifier, bytes 1-2 the index (little-endian), byte 3 the
sub-index, bytes 4-7 the data or the abort code.
"""

from __future__ import annotations

from dataclasses import dataclass

REQUEST_BASE, RESPONSE_BASE = 0x600, 0x580

_UPLOAD_REQUEST = 0x40
_DOWNLOAD_EXPEDITED = 0x23  # expedited, size indicated; bits 2-3: 4 - size
_DOWNLOAD_RESPONSE = 0x60
_ABORT = 0x80

ABORT_CODES = {
    0x05040000: "SDO protocol timed out",
    0x05040001: "command specifier not valid or unknown",
    0x06010000: "unsupported access to an object",
    0x06010001: "attempt to read a write-only object",
    0x06010002: "attempt to write a read-only object",
    0x06020000: "object does not exist in the object dictionary",
    0x06040041: "object cannot be mapped to the PDO",
    0x06040042: "the number and length of the objects to be mapped would exceed the PDO length",
    0x06070010: "data type does not match, length of service parameter does not match",
    0x06090011: "sub-index does not exist",
    0x06090030: "invalid value for parameter",
    0x08000000: "general error",
    0x08000020: "data cannot be transferred or stored to the application",
    0x08000021: "data cannot be transferred or stored because of local control",
    0x08000022: "data cannot be transferred or stored because of the present device state",
    0x060A0023: "resource not available: SDO connection",
}


def abort_text(code: int) -> str:
    return f"SDO abort 0x{code:08X} ({ABORT_CODES.get(code, 'unknown abort code')})"


def upload_request(index: int, sub: int) -> bytes:
    return bytes((_UPLOAD_REQUEST, index & 0xFF, index >> 8, sub, 0, 0, 0, 0))


def download_request(index: int, sub: int, data: bytes) -> bytes:
    if not 1 <= len(data) <= 4:
        raise ValueError(f"an expedited SDO download carries 1..4 bytes, got {len(data)}")
    command = _DOWNLOAD_EXPEDITED | (4 - len(data)) << 2
    return bytes((command, index & 0xFF, index >> 8, sub)) + bytes(data) + bytes(4 - len(data))


@dataclass(frozen=True, slots=True)
class Response:
    """A server's answer: kind "upload" (data: the object's bytes), "download" or "abort" (code)."""

    kind: str
    index: int
    sub: int
    data: bytes = b""
    code: int = 0


def parse_response(data: bytes) -> Response | None:
    """What an SDO server's frame says; None for one this client does not read (a segmented
    transfer's: no object of a bring-up needs one)."""
    if len(data) != 8:
        return None
    command, index, sub = data[0], data[1] | data[2] << 8, data[3]
    if command == _ABORT:
        return Response("abort", index, sub, code=int.from_bytes(data[4:8], "little"))
    if command == _DOWNLOAD_RESPONSE:
        return Response("download", index, sub)
    if command & 0xE0 == 0x40 and command & 0x02:  # upload response, expedited
        size = 4 - (command >> 2 & 0x3) if command & 0x01 else 4
        return Response("upload", index, sub, bytes(data[4:4 + size]))
    return None
