"""The binary codec: round trips, zero-copy decode, and one clear error for every bad payload."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from shared import codec
from shared.codec import CodecError, decode, encode, message
from shared.messages import CameraFrame, ServoTarget


@message("test_blob", version=3)
class Blob:
    label: str
    meta: dict
    a: np.ndarray
    b: np.ndarray


DTYPES = ["?", "u1", "i1", "<u2", "<i2", "<u4", "<i4", "<u8", "<i8", "<f2", "<f4", "<f8"]
arrays = st.sampled_from(DTYPES).flatmap(
    lambda dt: hnp.arrays(np.dtype(dt), hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=6))
)
json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**53), 2**53) | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=8),
    lambda kids: st.lists(kids, max_size=3) | st.dictionaries(st.text(max_size=5), kids, max_size=3),
    max_leaves=10,
)


def frame(h=4, w=6) -> CameraFrame:
    rng = np.random.default_rng(0)
    return CameraFrame("left", 7, 1.25, rng.integers(0, 255, (h, w, 3), dtype=np.uint8),
                       rng.random((h, w), dtype=np.float32), np.eye(3), np.eye(4))


@settings(max_examples=150, deadline=None)
@given(a=arrays, b=arrays, label=st.text(max_size=20), meta=st.dictionaries(st.text(max_size=5), json_values, max_size=4))
def test_round_trip_any_arrays_and_fields(a, b, label, meta):
    msg = Blob(label, meta, a, b)
    out = decode(bytes(encode(msg)))
    assert out.label == label and out.meta == meta
    for x, y in ((a, out.a), (b, out.b)):
        assert y.dtype == x.dtype.newbyteorder("<") and y.shape == x.shape
        np.testing.assert_array_equal(x, y)


def test_big_endian_and_non_contiguous_inputs_arrive_as_values():
    a = np.arange(12, dtype=">f8").reshape(3, 4)[:, ::2]
    out = decode(encode(Blob("x", {}, a, np.zeros(0, np.uint8))))
    np.testing.assert_array_equal(out.a, a)


def test_decode_is_zero_copy_and_read_only():
    buf = bytes(encode(frame()))
    out = decode(buf)
    base = np.frombuffer(buf, np.uint8)
    assert np.shares_memory(out.rgb, base) and np.shares_memory(out.depth, base)
    assert not out.rgb.flags.writeable and not out.depth.flags.writeable
    with pytest.raises(ValueError):
        out.depth[0, 0] = 1.0


def test_arrays_are_aligned():
    buf = encode(frame(5, 7))
    out = decode(buf)
    base = np.frombuffer(buf, np.uint8).ctypes.data
    for arr in (out.rgb, out.depth, out.K, out.T_world_camera):
        assert (arr.ctypes.data - base) % codec.ALIGN == 0


def test_expected_schema_is_enforced():
    with pytest.raises(CodecError, match="expected a test_blob message, got camera_frame"):
        decode(encode(frame()), expected=Blob)


def test_message_validation_rejects_bad_shapes_at_build_and_decode():
    with pytest.raises(ValueError, match="depth has shape"):
        CameraFrame("left", 0, 0.0, np.zeros((4, 6, 3), np.uint8), np.zeros((4, 5), np.float32), np.eye(3), np.eye(4))
    # A payload whose arrays are individually well-formed but break the message's own rules.
    good = encode(frame())
    header, data_start = codec._read_header(good, codec.MAX_MESSAGE_BYTES)
    for d in header["arrays"]:
        if d["name"] == "depth":
            d["shape"], d["nbytes"] = [4, 5], 4 * 5 * 4
    with pytest.raises(CodecError, match="invalid camera_frame message: depth has shape"):
        decode(_rebuild(good, header, data_start))



def test_servo_targets_carry_arm_seeds_or_none():
    poses, hands = np.zeros((3, 2, 7)), np.zeros((3, 2, 6))
    plain = decode(encode(ServoTarget(1, 0.0, 0.1, "palm", ["right"], poses, hands)), ServoTarget)
    assert plain.arm_seeds.shape == (0, 2, 6)
    seeds = np.arange(36, dtype=np.float64).reshape(3, 2, 6)
    seeded = decode(encode(ServoTarget(2, 0.0, 0.1, "palm", ["right"], poses, hands, seeds)), ServoTarget)
    np.testing.assert_array_equal(seeded.arm_seeds, seeds)
    with pytest.raises(ValueError, match="arm_seeds has shape"):
        ServoTarget(3, 0.0, 0.1, "palm", ["right"], poses, hands, seeds[:2])


# ------------------------------------------------------------------ malformed payloads


def _rebuild(original: bytes | bytearray, header: dict, data_start: int) -> bytes:
    """Re-wrap ``original``'s data section under an edited header (offsets stay relative)."""
    raw = json.dumps(header).encode()
    start = codec._aligned(8 + len(raw))
    return struct.pack("<4sI", codec.MAGIC, len(raw)) + raw + b"\0" * (start - 8 - len(raw)) + bytes(original[data_start:])


def _edited(**edits) -> bytes:
    good = encode(frame())
    header, data_start = codec._read_header(good, codec.MAX_MESSAGE_BYTES)
    for key, fn in edits.items():
        fn(header)
    return _rebuild(good, header, data_start)


def _edit_array(array, **fields):
    def apply(header):
        for d in header["arrays"]:
            if d["name"] == array:
                d.update(fields)

    return apply


@pytest.mark.parametrize(
    "payload, match",
    [
        (b"", "truncated payload: 0 bytes"),
        (b"OFA", "truncated payload"),
        (b"XXXX" + bytes(60), "not an OFA message"),
        (struct.pack("<4sI", codec.MAGIC, 10_000) + b"{}", "truncated payload: header needs"),
        (struct.pack("<4sI", codec.MAGIC, 2 << 20), "header of .* exceeds the limit"),
        (struct.pack("<4sI", codec.MAGIC, 5) + b"{nope", "corrupt message header"),
        (struct.pack("<4sI", codec.MAGIC, 2) + b"[]", "not a JSON object"),
        (struct.pack("<4sI", codec.MAGIC, 2) + b"\xff\xfe", "corrupt message header"),
    ],
)
def test_malformed_preamble_and_header(payload, match):
    with pytest.raises(CodecError, match=match):
        decode(payload)


@pytest.mark.parametrize(
    "edit, match",
    [
        ({"s": lambda h: h.update(schema="nope")}, "unknown message schema 'nope' \\(known: .*camera_frame"),
        ({"s": lambda h: h.update(version=2)}, "camera_frame version 2 cannot be read"),
        ({"s": lambda h: h.pop("fields")}, "'fields' must be an object"),
        ({"s": lambda h: h["fields"].pop("seq")}, "missing fields \\['seq'\\]"),
        ({"s": lambda h: h["fields"].update(extra=1)}, "unexpected fields \\['extra'\\]"),
        ({"s": lambda h: h["fields"].update(rgb=1)}, "unexpected fields \\['rgb'\\]|missing"),
        ({"s": _edit_array("rgb", dtype="|O")}, "dtype '\\|O' is not allowed"),
        ({"s": _edit_array("rgb", dtype=">f4")}, "dtype '>f4' is not allowed"),
        ({"s": _edit_array("rgb", dtype="|V8")}, "not allowed"),
        ({"s": _edit_array("rgb", shape=[-1, 3])}, "bad shape"),
        ({"s": _edit_array("rgb", shape="4,6,3")}, "bad shape"),
        ({"s": _edit_array("rgb", shape=[1] * 9)}, "bad shape"),
        ({"s": _edit_array("rgb", nbytes=5)}, "do not hold shape"),
        ({"s": _edit_array("rgb", offset=3)}, "bad offset"),
        ({"s": _edit_array("rgb", offset=1 << 30)}, "truncated payload: camera_frame.rgb ends at"),
        ({"s": _edit_array("depth", offset=0)}, "overlap"),
        ({"s": _edit_array("depth", name="rgb")}, "unexpected or repeated array field 'rgb'"),
        ({"s": _edit_array("depth", name="stamp")}, "unexpected or repeated array field 'stamp'"),
        ({"s": lambda h: h["arrays"].pop()}, "missing fields"),
        ({"s": lambda h: h["arrays"].append(7)}, "array descriptor is not an object"),
    ],
)
def test_inconsistent_headers(edit, match):
    with pytest.raises(CodecError, match=match):
        decode(_edited(**edit))


def test_every_truncation_is_a_codec_error():
    good = bytes(encode(frame()))
    for n in list(range(0, 200)) + list(range(200, len(good), 97)):
        with pytest.raises(CodecError):
            decode(good[:n])


def test_oversized_payload_is_rejected_before_parsing():
    with pytest.raises(CodecError, match="exceeds the limit of 100 bytes"):
        decode(bytes(encode(frame())), max_bytes=100)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400))
def test_random_bytes_only_ever_raise_codec_error(data):
    with pytest.raises(CodecError):
        decode(codec.MAGIC + data if data[:1] == b"\0" else data)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 10_000), st.integers(0, 255))
def test_single_byte_corruption_never_escapes_as_another_exception(pos, value):
    buf = bytearray(encode(frame()))
    buf[pos % len(buf)] = value
    try:
        decode(bytes(buf))
    except CodecError:
        pass  # detected; corruption inside array data is undetectable and decodes to other values


def test_non_bytes_input_and_unencodable_values():
    with pytest.raises(CodecError, match="payload must be bytes"):
        decode("text")
    with pytest.raises(CodecError, match="must be a numpy array"):
        encode(Blob("x", {}, [1, 2], np.zeros(1)))
    with pytest.raises(CodecError, match="cannot travel"):
        encode(Blob("x", {}, np.array(["a"]), np.zeros(1)))
    with pytest.raises(CodecError, match="not plain JSON"):
        encode(Blob("x", {"t": object()}, np.zeros(1), np.zeros(1)))
    with pytest.raises(CodecError, match="not plain JSON"):
        encode(Blob("x", {"v": float("nan")}, np.zeros(1), np.zeros(1)))


def test_peek_schema_and_registry():
    assert codec.peek_schema(encode(frame())) == "camera_frame"
    assert "camera_frame" in codec.known_schemas()
    with pytest.raises(ValueError, match="registered twice"):
        message("camera_frame")(type("Dup", (), {"__annotations__": {"x": int}}))


def test_encoding_into_a_reused_buffer_gives_the_same_bytes():
    first = encode(frame())
    second = frame()
    object.__setattr__(second, "seq", 99)
    fresh = bytes(encode(second))
    reused = encode(second, out=first)
    assert reused is first and bytes(reused) == fresh
    small = encode(Blob("x", {}, np.zeros(1), np.zeros(1)), out=first)  # other size: a new buffer
    assert small is not first and decode(bytes(small)).label == "x"
