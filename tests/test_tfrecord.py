"""TFRecord framing without TensorFlow: CRC-32C against published vectors, records, corruption."""

from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cordriver.errors import SourceReadError
from cordriver.sources import tfrecord

# RFC 3720 (iSCSI), Appendix B.4 "CRC Examples", and the check value of the CRC catalogue
# (CRC-32/ISCSI: check 0xE3069283 for b"123456789").
PUBLISHED = [
    (bytes(32), 0x8A9136AA),
    (b"\xff" * 32, 0x62A8AB43),
    (bytes(range(32)), 0x46DD794E),
    (bytes(range(31, -1, -1)), 0x113FDB5C),
    (b"123456789", 0xE3069283),
]


@pytest.mark.parametrize(("data", "crc"), PUBLISHED)
def test_crc32c_matches_published_vectors(data, crc):
    assert tfrecord.crc32c_reference(data) == crc
    google_crc32c = pytest.importorskip("google_crc32c")
    assert google_crc32c.value(data) == crc


@settings(max_examples=50, deadline=None)
@given(st.binary(max_size=300))
def test_fast_crc_equals_the_bitwise_reference(data):
    google_crc32c = pytest.importorskip("google_crc32c")
    assert google_crc32c.value(data) == tfrecord.crc32c_reference(data)


def _mask(crc: int) -> int:
    """TensorFlow's crc32c::Mask, written out again from its definition."""
    rotated = ((crc >> 15) | (crc << 17)) & 0xFFFFFFFF
    return (rotated + 0xA282EAD8) & 0xFFFFFFFF


def write_records(path, payloads):
    """A TFRecord file framed with the bitwise reference CRC (independent of the reader's)."""
    with open(path, "wb") as fh:
        for p in payloads:
            length = struct.pack("<Q", len(p))
            fh.write(length + struct.pack("<I", _mask(tfrecord.crc32c_reference(length))))
            fh.write(p + struct.pack("<I", _mask(tfrecord.crc32c_reference(p))))
    return path


def test_records_round_trip_and_offsets(tmp_path):
    payloads = [b"", b"a", b"hello world" * 50, bytes(range(256))]
    path = write_records(tmp_path / "x.tfrecord", payloads)
    assert tfrecord.is_tfrecord(path)
    assert tfrecord.count_records(path) == 4
    assert list(tfrecord.iter_records(path)) == payloads
    assert tfrecord.read_record(path, 2) == payloads[2]
    with pytest.raises(SourceReadError, match="no record 4"):
        tfrecord.read_record(path, 4)


def test_corrupt_payload_length_and_truncation_are_named(tmp_path):
    path = write_records(tmp_path / "x.tfrecord", [b"payload one", b"payload two"])
    data = bytearray(path.read_bytes())
    bad_payload = tmp_path / "payload.tfrecord"
    bad_payload.write_bytes(bytes(data[:14]) + b"X" + bytes(data[15:]))
    with pytest.raises(SourceReadError, match="payload CRC mismatch"):
        list(tfrecord.iter_records(bad_payload))
    bad_length = tmp_path / "length.tfrecord"
    bad_length.write_bytes(bytes([data[0] ^ 1]) + bytes(data[1:]))
    assert not tfrecord.is_tfrecord(bad_length)
    with pytest.raises(SourceReadError, match="length CRC mismatch at byte 0"):
        tfrecord.count_records(bad_length)
    cut = tmp_path / "cut.tfrecord"
    cut.write_bytes(bytes(data[:-3]))
    with pytest.raises(SourceReadError, match="record 1 cut short"):
        tfrecord.count_records(cut)
    with pytest.raises(SourceReadError, match="file not found"):
        tfrecord.count_records(tmp_path / "none.tfrecord")


def test_missing_extra_is_one_line_naming_it(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "google_crc32c", None)
    with pytest.raises(SourceReadError, match=r"needs the waymo extra: pip install 'cordriver\[waymo\]'"):
        tfrecord.masked_crc32c(b"x")
