"""Image format and dimensions read from the PNG or JPEG header, before anything is decoded.

The server checks a frame's pixel count against its limit with these, so that a small file
that decompresses into a huge bitmap (a "decompression bomb") is refused without being
decoded; a file whose size these cannot read is not decoded either. The JPEG reader walks the
markers as libjpeg does, including its tolerance of junk bytes between markers (libjpeg skips
them with a warning), so that the size it reads is the size libjpeg would decode.
"""

from __future__ import annotations

import struct

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: Start-of-scan marker: a progressive JPEG is decoded once more per scan, so a small file of
#: thousands of tiny scans costs seconds of CPU; real encoders write at most a few dozen.
SOS = 0xDA
#: JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic...): not DHT
#: (C4), JPG (C8) or DAC (CC), which share the range.
SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def image_format(data: bytes) -> str | None:
    """``"PNG"`` or ``"JPEG"`` from the file's signature, else None."""
    if data.startswith(PNG_SIGNATURE):
        return "PNG"
    if data.startswith(b"\xff\xd8\xff"):
        return "JPEG"
    return None


def image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR or a JPEG's start-of-frame segment, else None."""
    if data.startswith(PNG_SIGNATURE):
        if len(data) >= 24 and data[12:16] == b"IHDR":
            width, height = struct.unpack(">II", data[16:24])
            return int(width), int(height)
        return None
    if data.startswith(b"\xff\xd8"):
        return _jpeg_size(data)
    return None


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:  # junk before a marker: libjpeg skips to the next 0xFF
            i = data.find(b"\xff", i)
            if i < 0:
                return None
            continue
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0x00:  # not a marker: junk, as libjpeg treats it
            i += 2
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # no length
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if marker in SOF_MARKERS:
            if i + 9 > len(data):
                return None
            height, width = struct.unpack(">HH", data[i + 5 : i + 9])
            return int(width), int(height)
        if marker == 0xDA or length < 2:  # start of scan before any frame header
            return None
        i += 2 + length
    return None


def jpeg_scan_count(data: bytes) -> int:
    """How many start-of-scan markers a JPEG holds (0 for anything else).

    A start of scan is the two bytes ``0xFF 0xDA``; entropy-coded data cannot contain them
    (a data ``0xFF`` is followed by a stuffed zero), so counting the pair over the whole file
    counts the scans libjpeg would decode. ``bytes.count`` does it at memory speed.
    """
    if not data.startswith(b"\xff\xd8"):
        return 0
    return data.count(bytes((0xFF, SOS)))
