"""Consistent Overhead Byte Stuffing: removes every 0x00 so that 0x00 can delimit frames.

Hand-written rather than the `cobs` PyPI package: it is twenty lines, it is the reference the firmware's C
version is tested against, and a pure-Python module stays under mypy strict with no compiled dependency.
"""

from __future__ import annotations

_MAX_BLOCK = 254  # a code byte of 0xFF means 254 data bytes and no implied zero


class CobsDecodeError(ValueError):
    """The bytes are not a valid COBS encoding."""


def cobs_encode(data: bytes) -> bytes:
    """COBS-encode `data`; the result contains no 0x00 and is len(data) + 1 bytes for frames under 254."""
    out = bytearray()
    blocks = data.split(b"\x00")
    last = len(blocks) - 1
    for i, block in enumerate(blocks):
        full = False
        while len(block) >= _MAX_BLOCK:
            out.append(0xFF)
            out += block[:_MAX_BLOCK]
            block = block[_MAX_BLOCK:]
            full = True
        # Canonical form: a final block that ended exactly on a full 0xFF chunk needs no trailing code byte.
        if block or i < last or not full:
            out.append(len(block) + 1)
            out += block
    return bytes(out)


def cobs_decode(encoded: bytes) -> bytes:
    """Decode one COBS block sequence (without its 0x00 delimiter); raises CobsDecodeError when invalid."""
    out = bytearray()
    i = 0
    n = len(encoded)
    while i < n:
        code = encoded[i]
        if code == 0:
            raise CobsDecodeError(f"zero code byte at offset {i}")
        end = i + code
        if end > n:
            raise CobsDecodeError(f"code byte {code} at offset {i} runs past the end ({n} bytes)")
        block = encoded[i + 1 : end]
        if 0 in block:
            raise CobsDecodeError("zero byte inside a block")
        out += block
        i = end
        # Every block but a full one (0xFF) ends in a zero, except the last: that zero is the delimiter.
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)
