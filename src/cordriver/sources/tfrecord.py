"""TFRecord framing without TensorFlow: records, their lengths and masked CRC-32C checks.

A TFRecord file (no compression) is a sequence of records, each::

    uint64 little-endian payload length
    uint32 masked CRC-32C of those 8 bytes
    payload
    uint32 masked CRC-32C of the payload

where ``masked = ((crc >> 15 | crc << 17) + 0xa282ead8) mod 2**32`` (TensorFlow's
``tensorflow/core/lib/hash/crc32c.h``, ``Mask``). CRC-32C (Castagnoli) comes from the
``google-crc32c`` package (the ``waymo`` extra); :func:`crc32c_reference` is the bitwise
definition the tests check it against.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from pathlib import Path

from cordriver.errors import SourceReadError

HEADER_BYTES = 12  # uint64 length + uint32 masked CRC of the length
FOOTER_BYTES = 4  # uint32 masked CRC of the payload
_MASK_DELTA = 0xA282EAD8
_CRC32C_POLY_REVERSED = 0x82F63B78


def crc32c_reference(data: bytes) -> int:
    """CRC-32C of ``data`` bit by bit (reflected polynomial 0x82F63B78, init and xor-out all ones)."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (_CRC32C_POLY_REVERSED if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def _crc32c():
    try:
        import google_crc32c
    except ImportError:
        raise SourceReadError(
            "google_crc32c", "reading TFRecords needs the waymo extra: pip install 'cordriver[waymo]'"
        ) from None
    return google_crc32c.value


def masked_crc32c(data: bytes) -> int:
    """TensorFlow's masked CRC-32C of ``data``."""
    crc = _crc32c()(bytes(data))
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + _MASK_DELTA) & 0xFFFFFFFF


def is_tfrecord(path: str | os.PathLike) -> bool:
    """Whether the file starts with a TFRecord header whose length CRC checks out."""
    with open(path, "rb") as fh:
        header = fh.read(HEADER_BYTES)
    if len(header) < HEADER_BYTES:
        return False
    (crc,) = struct.unpack("<I", header[8:])
    try:
        return masked_crc32c(header[:8]) == crc
    except SourceReadError:  # without the extra, fall back to the name (the reader then says why)
        return False


def record_offsets(path: str | os.PathLike) -> list[tuple[int, int]]:
    """``(payload offset, payload length)`` of every record, from the headers alone (seeks past payloads).

    Raises:
        SourceReadError: missing file, a length whose CRC fails, or a record cut short.
    """
    path = Path(path)
    out: list[tuple[int, int]] = []
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            pos = 0
            while pos < size:
                fh.seek(pos)
                header = fh.read(HEADER_BYTES)
                if len(header) < HEADER_BYTES:
                    raise SourceReadError(path, f"TFRecord: truncated header at byte {pos}")
                (length,) = struct.unpack("<Q", header[:8])
                (crc,) = struct.unpack("<I", header[8:])
                if masked_crc32c(header[:8]) != crc:
                    raise SourceReadError(
                        path, f"not a TFRecord file, or corrupt: length CRC mismatch at byte {pos}"
                    )
                end = pos + HEADER_BYTES + length + FOOTER_BYTES
                if end > size:
                    raise SourceReadError(
                        path,
                        f"TFRecord: record {len(out)} cut short ({length} payload bytes, file ends first)",
                    )
                out.append((pos + HEADER_BYTES, length))
                pos = end
    except FileNotFoundError:
        raise SourceReadError(path, "file not found") from None
    except IsADirectoryError:
        raise SourceReadError(path, "is a directory, expected a TFRecord file") from None
    return out


def count_records(path: str | os.PathLike) -> int:
    """Number of records in a TFRecord file (headers only)."""
    return len(record_offsets(path))


def read_payload(path: str | os.PathLike, offset: int, length: int) -> bytes:
    """The payload at ``offset`` with its CRC checked.

    Raises:
        SourceReadError: the payload CRC does not match (a corrupt record).
    """
    with open(path, "rb") as fh:
        fh.seek(offset)
        payload = fh.read(length)
        footer = fh.read(FOOTER_BYTES)
    if len(payload) != length or len(footer) != FOOTER_BYTES:
        raise SourceReadError(path, f"TFRecord: record at byte {offset - HEADER_BYTES} cut short")
    (crc,) = struct.unpack("<I", footer)
    if masked_crc32c(payload) != crc:
        raise SourceReadError(
            path, f"TFRecord: payload CRC mismatch in the record at byte {offset - HEADER_BYTES}"
        )
    return payload


def read_record(path: str | os.PathLike, index: int) -> bytes:
    """Payload of record ``index`` (0-based), CRCs checked."""
    offsets = record_offsets(path)
    if not 0 <= index < len(offsets):
        raise SourceReadError(path, f"TFRecord: no record {index} (the file has {len(offsets)})")
    return read_payload(path, *offsets[index])


def iter_records(path: str | os.PathLike) -> Iterator[bytes]:
    """Every payload in order, CRCs checked."""
    for offset, length in record_offsets(path):
        yield read_payload(path, offset, length)


__all__ = [
    "count_records",
    "crc32c_reference",
    "is_tfrecord",
    "iter_records",
    "masked_crc32c",
    "read_payload",
    "read_record",
    "record_offsets",
]
