"""Binary codec for array-bearing messages (the data plane).

Wire layout, all integers little-endian::

    magic  b"OFAB"                      4 bytes
    header_len (uint32)                 4 bytes
    header (UTF-8 JSON)                 header_len bytes
    padding to a multiple of ALIGN
    array buffers, each starting at a multiple of ALIGN (offsets relative to the data start)

The header is ``{"schema", "version", "fields": {...}, "arrays": [{"name", "dtype", "shape",
"offset", "nbytes"}]}``. Scalars, strings, lists and dicts travel as JSON ``fields``; every
``np.ndarray`` field travels as a raw buffer. Decoding is zero-copy: arrays are read-only
``np.frombuffer`` views over the received bytes. Nothing is ever unpickled, only whitelisted
numeric dtypes are accepted, and every inconsistency raises :class:`CodecError`.

Message classes are dataclasses registered with :func:`message`::

    @message("camera_frame", version=1)
    class CameraFrame:
        stamp: float
        rgb: np.ndarray
"""

from __future__ import annotations

import dataclasses
import json
import struct
import typing

import numpy as np

from shared.errors import CodecError

MAGIC = b"OFAB"
_PREAMBLE = struct.Struct("<4sI")
ALIGN = 64
MAX_HEADER_BYTES = 1 << 20
MAX_MESSAGE_BYTES = 256 << 20
MAX_NDIM = 8

# Little-endian numeric dtypes only: no object, void, string or datetime dtypes on the wire.
_ALLOWED_DTYPES = {
    np.dtype(t).str: np.dtype(t)
    for t in ("?", "u1", "i1", "<u2", "<i2", "<u4", "<i4", "<u8", "<i8", "<f2", "<f4", "<f8")
}

_REGISTRY: dict[str, type] = {}


@dataclasses.dataclass(frozen=True)
class _Schema:
    name: str
    version: int
    array_fields: frozenset[str]
    json_fields: frozenset[str]


def message(schema: str, version: int = 1):
    """Class decorator: make a dataclass message with a schema name and version, and register it."""

    def wrap(cls):
        if schema in _REGISTRY:
            raise ValueError(f"message schema {schema!r} registered twice")
        cls = dataclasses.dataclass(cls)
        hints = typing.get_type_hints(cls)
        names = [f.name for f in dataclasses.fields(cls)]
        arrays = frozenset(n for n in names if hints[n] is np.ndarray)
        cls._ofa_schema = _Schema(schema, version, arrays, frozenset(names) - arrays)
        _REGISTRY[schema] = cls
        return cls

    return wrap


def schema_of(cls_or_msg) -> str:
    return _schema(cls_or_msg).name


def known_schemas() -> list[str]:
    return sorted(_REGISTRY)


def _schema(cls_or_msg) -> _Schema:
    try:
        return cls_or_msg._ofa_schema
    except AttributeError:
        raise TypeError(f"{cls_or_msg!r} is not a registered message (use @message)") from None


def _aligned(n: int) -> int:
    return (n + ALIGN - 1) // ALIGN * ALIGN


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")


def encode(msg, out: bytearray | None = None) -> bytearray:
    """Serialise a registered message into one contiguous buffer (one copy of each array).

    ``out``: a buffer from an earlier encode to write into when the sizes match (a stream of
    same-shaped frames then skips allocating and page-faulting a fresh buffer every time).
    """
    sch = _schema(msg)
    fields = {name: getattr(msg, name) for name in sch.json_fields}
    arrays, descriptors, offset = [], [], 0
    for name in sorted(sch.array_fields):
        value = getattr(msg, name)
        if not isinstance(value, np.ndarray):
            raise CodecError(f"{sch.name}.{name} must be a numpy array, got {type(value).__name__}")
        # astype, not ascontiguousarray: the latter turns 0-d arrays into 1-d ones.
        arr = value.astype(value.dtype.newbyteorder("<"), order="C", copy=False)
        if arr.dtype.str not in _ALLOWED_DTYPES:
            raise CodecError(f"{sch.name}.{name}: dtype {value.dtype} cannot travel on the bus")
        descriptors.append(
            {"name": name, "dtype": arr.dtype.str, "shape": list(arr.shape), "offset": offset, "nbytes": arr.nbytes}
        )
        arrays.append(arr)
        offset = _aligned(offset + arr.nbytes)
    try:
        header = json.dumps(
            {"schema": sch.name, "version": sch.version, "fields": fields, "arrays": descriptors},
            separators=(",", ":"),
            allow_nan=False,
            default=_json_default,
        ).encode()
    except (TypeError, ValueError) as exc:
        raise CodecError(f"{sch.name}: fields are not plain JSON ({exc})") from exc
    data_start = _aligned(_PREAMBLE.size + len(header))
    size = data_start + offset
    if out is not None and len(out) == size:
        buf = out
        buf[_PREAMBLE.size + len(header):data_start] = bytes(data_start - _PREAMBLE.size - len(header))
    else:
        buf = bytearray(size)
    _PREAMBLE.pack_into(buf, 0, MAGIC, len(header))
    buf[_PREAMBLE.size : _PREAMBLE.size + len(header)] = header
    out = np.frombuffer(buf, dtype=np.uint8)
    for arr, desc in zip(arrays, descriptors):
        start = data_start + desc["offset"]
        out[start : start + arr.nbytes] = arr.reshape(-1).view(np.uint8)
    return buf


def _read_header(buf, max_bytes: int) -> tuple[dict, int]:
    n = len(buf)
    if n > max_bytes:
        raise CodecError(f"payload of {n} bytes exceeds the limit of {max_bytes} bytes")
    if n < _PREAMBLE.size:
        raise CodecError(f"truncated payload: {n} bytes, a message has at least {_PREAMBLE.size}")
    magic, header_len = _PREAMBLE.unpack_from(buf, 0)
    if magic != MAGIC:
        raise CodecError(f"not an OFA message (magic {bytes(magic)!r}, expected {MAGIC!r})")
    if header_len > MAX_HEADER_BYTES:
        raise CodecError(f"header of {header_len} bytes exceeds the limit of {MAX_HEADER_BYTES}")
    end = _PREAMBLE.size + header_len
    if end > n:
        raise CodecError(f"truncated payload: header needs {end} bytes, got {n}")
    try:
        header = json.loads(bytes(buf[_PREAMBLE.size : end]))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CodecError(f"corrupt message header: {exc}") from exc
    if not isinstance(header, dict):
        raise CodecError("corrupt message header: not a JSON object")
    return header, _aligned(end)


def peek_schema(buf, max_bytes: int = MAX_MESSAGE_BYTES) -> str:
    """The schema name of an encoded message, without decoding its arrays."""
    header, _ = _read_header(buf, max_bytes)
    return str(header.get("schema"))


def decode(buf, expected: type | None = None, max_bytes: int = MAX_MESSAGE_BYTES):
    """Decode a buffer produced by :func:`encode`; arrays are read-only views over ``buf``.

    ``expected`` (a message class) rejects any other schema. Raises :class:`CodecError` for any
    malformed, truncated, oversized, unknown or inconsistent payload.
    """
    if not isinstance(buf, (bytes, bytearray, memoryview)):
        raise CodecError(f"payload must be bytes, got {type(buf).__name__}")
    header, data_start = _read_header(buf, max_bytes)
    name, version = header.get("schema"), header.get("version")
    fields, descriptors = header.get("fields"), header.get("arrays")
    if not isinstance(name, str) or not isinstance(version, int):
        raise CodecError("corrupt message header: schema name or version missing")
    if not isinstance(fields, dict) or not isinstance(descriptors, list):
        raise CodecError(f"corrupt {name} header: 'fields' must be an object and 'arrays' a list")
    cls = _REGISTRY.get(name)
    if cls is None:
        raise CodecError(f"unknown message schema {name!r} (known: {', '.join(known_schemas())})")
    if expected is not None and cls is not expected:
        raise CodecError(f"expected a {schema_of(expected)} message, got {name}")
    sch = cls._ofa_schema
    if version != sch.version:
        raise CodecError(f"{name} version {version} cannot be read (this build reads version {sch.version})")
    arrays = _read_arrays(buf, name, descriptors, sch, data_start)
    _check_field_names(name, sch, set(fields), set(arrays))
    try:
        return cls(**fields, **arrays)
    except (TypeError, ValueError) as exc:
        raise CodecError(f"invalid {name} message: {exc}") from exc


def _read_arrays(buf, name: str, descriptors: list, sch: _Schema, data_start: int) -> dict:
    arrays, extents = {}, []
    for desc in descriptors:
        if not isinstance(desc, dict):
            raise CodecError(f"corrupt {name} header: array descriptor is not an object")
        field = desc.get("name")
        if field not in sch.array_fields or field in arrays:
            raise CodecError(f"{name}: unexpected or repeated array field {field!r}")
        dtype = _ALLOWED_DTYPES.get(desc.get("dtype"))
        if dtype is None:
            raise CodecError(f"{name}.{field}: dtype {desc.get('dtype')!r} is not allowed")
        shape, offset, nbytes = desc.get("shape"), desc.get("offset"), desc.get("nbytes")
        if (
            not isinstance(shape, list)
            or len(shape) > MAX_NDIM
            or not all(isinstance(d, int) and d >= 0 for d in shape)
        ):
            raise CodecError(f"{name}.{field}: bad shape {shape!r}")
        if not isinstance(offset, int) or offset < 0 or offset % ALIGN:
            raise CodecError(f"{name}.{field}: bad offset {offset!r}")
        count = int(np.prod(shape, dtype=np.int64)) if shape else 1
        if nbytes != count * dtype.itemsize:
            raise CodecError(f"{name}.{field}: {nbytes} bytes do not hold shape {shape} of {dtype}")
        start = data_start + offset
        if start + nbytes > len(buf):
            raise CodecError(f"truncated payload: {name}.{field} ends at {start + nbytes}, got {len(buf)} bytes")
        extents.append((start, start + nbytes, field))
        view = np.frombuffer(buf, dtype=dtype, count=count, offset=start).reshape(shape)
        view.flags.writeable = False
        arrays[field] = view
    extents.sort()
    for (_, end_a, a), (start_b, _, b) in zip(extents, extents[1:]):
        if start_b < end_a:
            raise CodecError(f"{name}: arrays {a!r} and {b!r} overlap")
    return arrays


def _check_field_names(name: str, sch: _Schema, json_names: set, array_names: set) -> None:
    unexpected = (json_names - sch.json_fields) | (array_names - sch.array_fields)
    missing = (sch.json_fields - json_names) | (sch.array_fields - array_names)
    if unexpected or missing:
        raise CodecError(f"{name}: missing fields {sorted(missing)}, unexpected fields {sorted(unexpected)}")
