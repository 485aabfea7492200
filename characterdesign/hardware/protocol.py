"""Dynamixel protocol 2.0 packet codec in pure Python.

Used by the emulator (both directions) and by the dry-run bus (to show the exact bytes that
would go on the wire). The real bus uses dynamixel-sdk's own encoder; the tests check that the
two agree.

Packet layout::

    FF FF FD 00 | ID | LEN_L LEN_H | INST | params ... | CRC_L CRC_H

``LEN`` counts the instruction byte, the (stuffed) parameters and the two CRC bytes. A status
packet has instruction 0x55 and carries the error byte as its first parameter. The CRC-16
(polynomial 0x8005, initial value 0, no reflection) covers everything from the header to the
last parameter, *after* byte stuffing. Byte stuffing inserts an extra ``FD`` after every
``FF FF FD`` inside the instruction + parameter field.
"""

from __future__ import annotations

import dataclasses

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
MAX_ID = 0xFC

INST_PING = 0x01
INST_READ = 0x02
INST_WRITE = 0x03
INST_REG_WRITE = 0x04
INST_ACTION = 0x05
INST_FACTORY_RESET = 0x06
INST_REBOOT = 0x08
INST_CLEAR = 0x10
INST_STATUS = 0x55
INST_SYNC_READ = 0x82
INST_SYNC_WRITE = 0x83
INST_BULK_READ = 0x92
INST_BULK_WRITE = 0x93

INSTRUCTION_NAMES = {
    INST_PING: "ping",
    INST_READ: "read",
    INST_WRITE: "write",
    INST_REG_WRITE: "reg write",
    INST_ACTION: "action",
    INST_FACTORY_RESET: "factory reset",
    INST_REBOOT: "reboot",
    INST_CLEAR: "clear",
    INST_STATUS: "status",
    INST_SYNC_READ: "sync read",
    INST_SYNC_WRITE: "sync write",
    INST_BULK_READ: "bulk read",
    INST_BULK_WRITE: "bulk write",
}

# Status packet error byte: bit 7 is the hardware alert, bits 0-6 an error number.
ERRBIT_ALERT = 0x80
ERR_RESULT_FAIL = 1
ERR_INSTRUCTION = 2
ERR_CRC = 3
ERR_DATA_RANGE = 4
ERR_DATA_LENGTH = 5
ERR_DATA_LIMIT = 6
ERR_ACCESS = 7

STATUS_ERROR_NAMES = {
    ERR_RESULT_FAIL: "result fail",
    ERR_INSTRUCTION: "instruction error",
    ERR_CRC: "CRC error",
    ERR_DATA_RANGE: "data range error",
    ERR_DATA_LENGTH: "data length error",
    ERR_DATA_LIMIT: "data limit error",
    ERR_ACCESS: "access error",
}

# Hardware Error Status (X-series address 70): bit -> meaning.
HARDWARE_ERROR_BITS = {
    0: "input voltage error",
    2: "overheating error",
    3: "motor encoder error",
    4: "electrical shock error",
    5: "overload error",
}


def _crc_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16(data: bytes | bytearray) -> int:
    """CRC-16 of protocol 2.0 (polynomial 0x8005, initial value 0, MSB first).

    Parameters
    ----------
    data : bytes
        Header to last parameter of a packet (already stuffed).

    Returns
    -------
    int
        The 16-bit CRC; the packet carries it low byte first.
    """
    crc = 0
    for byte in data:
        crc = ((crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ byte) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes | bytearray) -> bytes:
    """Insert an ``FD`` after every ``FF FF FD`` in an instruction + parameter field."""
    out = bytearray()
    for i, byte in enumerate(body):
        out.append(byte)
        if byte == 0xFD and i >= 2 and body[i - 1] == 0xFF and body[i - 2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes | bytearray) -> bytes:
    """Remove the ``FD`` inserted by :func:`stuff` (``FF FF FD FD`` -> ``FF FF FD``)."""
    out = bytearray()
    i = 0
    n = len(body)
    while i < n:
        byte = body[i]
        out.append(byte)
        if (
            byte == 0xFD
            and i + 1 < n
            and body[i + 1] == 0xFD
            and len(out) >= 3
            and out[-2] == 0xFF
            and out[-3] == 0xFF
        ):
            i += 1  # skip the stuffing byte
        i += 1
    return bytes(out)


def build_packet(dxl_id: int, instruction: int, params: bytes | bytearray = b"") -> bytes:
    """Encode one packet (instruction or status) with stuffing and CRC.

    Parameters
    ----------
    dxl_id : int
        Servo ID 0-252, or 254 for broadcast.
    instruction : int
        Instruction byte (0x55 for a status packet).
    params : bytes
        Unstuffed parameters; for a status packet the error byte comes first.
    """
    if not 0 <= dxl_id <= 0xFF:
        raise ValueError(f"packet id = {dxl_id}: must be in 0..255")
    body = stuff(bytes([instruction]) + bytes(params))
    length = len(body) + 2
    head = HEADER + bytes([dxl_id, length & 0xFF, (length >> 8) & 0xFF])
    crc = crc16(head + body)
    return head + body + bytes([crc & 0xFF, crc >> 8])


def build_status(dxl_id: int, error: int, params: bytes | bytearray = b"") -> bytes:
    """Encode a status packet (instruction 0x55) with the given error byte."""
    return build_packet(dxl_id, INST_STATUS, bytes([error & 0xFF]) + bytes(params))


def build_sync_write(address: int, size: int, data: dict[int, bytes]) -> bytes:
    """Encode a Sync Write (0x83) of ``size`` bytes at ``address`` to several servos."""
    params = bytearray([address & 0xFF, address >> 8, size & 0xFF, size >> 8])
    for dxl_id, payload in data.items():
        if len(payload) != size:
            raise ValueError(f"sync write payload for id {dxl_id} has {len(payload)} bytes, expected {size}")
        params.append(dxl_id)
        params.extend(payload)
    return build_packet(BROADCAST_ID, INST_SYNC_WRITE, params)


def to_bytes(value: int, size: int) -> bytes:
    """Little-endian two's-complement encoding of ``value`` in ``size`` bytes."""
    return (int(value) & ((1 << (8 * size)) - 1)).to_bytes(size, "little")


def from_bytes(data: bytes | bytearray, signed: bool) -> int:
    """Decode a little-endian register value."""
    return int.from_bytes(bytes(data), "little", signed=signed)


def describe_status_error(error: int) -> str:
    """Human-readable text for a status packet's error byte."""
    parts = []
    code = error & 0x7F
    if code:
        parts.append(STATUS_ERROR_NAMES.get(code, f"unknown error {code}"))
    if error & ERRBIT_ALERT:
        parts.append("hardware alert")
    return ", ".join(parts) if parts else "no error"


def describe_hardware_error(status: int) -> str:
    """Names of the bits set in a Hardware Error Status value (address 70)."""
    names = [name for bit, name in HARDWARE_ERROR_BITS.items() if status & (1 << bit)]
    unknown = status & ~sum(1 << bit for bit in HARDWARE_ERROR_BITS)
    if unknown:
        names.append(f"unknown bits 0x{unknown:02X}")
    return ", ".join(names) if names else "no hardware error"


@dataclasses.dataclass(frozen=True)
class Packet:
    """One decoded packet."""

    id: int
    """Servo ID, or 254 for broadcast."""
    instruction: int
    """Instruction byte (0x55 for status packets)."""
    params: bytes
    """Parameters after unstuffing; for a status packet the error byte is ``params[0]``."""


@dataclasses.dataclass(frozen=True)
class CorruptPacket:
    """A complete frame whose CRC did not match."""

    id: int
    """The ID byte as received (it may itself be corrupt)."""
    raw: bytes
    """The frame as received."""


class PacketParser:
    """Incremental frame decoder: feed bytes, get packets.

    Leading garbage is skipped until a header ``FF FF FD 00`` is found; a frame whose length
    field is impossible is treated as garbage (the parser moves one byte on and looks again).
    """

    max_length = 1024

    def __init__(self) -> None:
        self._buffer = bytearray()

    def feed(self, data: bytes) -> list[Packet | CorruptPacket]:
        """Add received bytes and return every complete frame found so far."""
        self._buffer.extend(data)
        out: list[Packet | CorruptPacket] = []
        buf = self._buffer
        while True:
            start = buf.find(HEADER)
            if start < 0:
                # keep a possible partial header at the end
                keep = 0
                for k in (3, 2, 1):
                    if len(buf) >= k and bytes(buf[-k:]) == HEADER[:k]:
                        keep = k
                        break
                del buf[: len(buf) - keep]
                break
            if start:
                del buf[:start]
            if len(buf) < 7:
                break
            length = buf[5] | (buf[6] << 8)
            if length < 3 or length > self.max_length:
                del buf[:1]
                continue
            total = 7 + length
            if len(buf) < total:
                break
            frame = bytes(buf[:total])
            del buf[:total]
            crc = frame[-2] | (frame[-1] << 8)
            if crc16(frame[:-2]) != crc:
                out.append(CorruptPacket(id=frame[4], raw=frame))
                continue
            body = unstuff(frame[7:-2])
            out.append(Packet(id=frame[4], instruction=body[0], params=bytes(body[1:])))
        return out
