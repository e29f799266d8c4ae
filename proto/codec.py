"""The msgpack codec: envelope, numpy arrays as dtype + shape + bytes, zstd, size limits.

Wire format (msgpack, no pickle, no eval)::

    {"schema": "edgerecon.Fragment", "v": 1, "body": {...model fields...}}

A numpy array inside the body is a msgpack ExtType with code ``ARRAY_EXT_CODE`` whose data is a
small msgpack header ``[dtype, shape, flags]`` followed directly by the array bytes:
``dtype`` is a little-endian array-protocol string from ``WIRE_DTYPES`` (``"<f8"``, ``"|u1"``...),
``shape`` a list of non-negative ints, and ``flags`` bit 0 says the bytes are one zstd frame.
Arrays of at least ``compress_threshold_bytes`` raw bytes are compressed when that makes them
smaller.

Decoding trusts nothing: the payload size is checked before parsing, array headers are checked
against the dtype whitelist and the element limit before any allocation, and decompression writes
into a buffer of exactly the declared size, so a zip bomb costs at most that much memory (the
zstd frame's own content-size field is checked too, and never used to allocate). Every failure is
a :class:`~proto.errors.ProtoError`.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, TypeVar

import msgpack
import numpy as np
import zstandard as zstd
from pydantic import ValidationError

from proto.arrays import ARRAY_ERROR_TYPE, WIRE_DTYPES, wire_dtype_name
from proto.errors import (
    ArrayError,
    MalformedPayload,
    PayloadTooLarge,
    ProtoError,
    SchemaMismatch,
    TruncatedPayload,
    VersionMismatch,
)
from proto.messages import Message

__all__ = [
    "ARRAY_EXT_CODE",
    "DEFAULT_COMPRESS_THRESHOLD_BYTES",
    "DEFAULT_LIMITS",
    "Limits",
    "decode",
    "encode",
    "peek_schema",
]

M = TypeVar("M", bound=Message)

ARRAY_EXT_CODE = 1
DEFAULT_COMPRESS_THRESHOLD_BYTES = 4096
_FLAG_ZSTD = 1
_MAX_NDIM = 32
_ENVELOPE_KEYS = frozenset({"schema", "v", "body"})
_MIN_ZSTD_LEVEL = -(1 << 17)


@dataclass(frozen=True)
class Limits:
    """What a decoder accepts (and an encoder refuses to produce).

    ``max_payload_bytes`` bounds the encoded message; ``max_array_elements`` bounds one array's
    element count; ``max_decoded_bytes`` bounds the sum of all arrays' decoded bytes in one
    message, which is what a compressed payload can expand to.
    """

    max_payload_bytes: int = 64 * 1024 * 1024
    max_array_elements: int = 64_000_000
    max_decoded_bytes: int = 512 * 1024 * 1024

    def __post_init__(self) -> None:
        for name in ("max_payload_bytes", "max_array_elements", "max_decoded_bytes"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"Limits.{name} must be a positive int, got {value!r}")


DEFAULT_LIMITS = Limits()


def _short(value: Any, n: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= n else text[: n - 3] + "..."


class _Budget:
    """Running total of one message's array bytes against ``Limits.max_decoded_bytes``."""

    __slots__ = ("limit", "used")

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.used = 0

    def take(self, nbytes: int) -> None:
        if self.used + nbytes > self.limit:
            raise PayloadTooLarge("decoded arrays", self.used + nbytes, self.limit)
        self.used += nbytes


# --------------------------------------------------------------------------------------- encode


def _pack_array(
    arr: np.ndarray,
    limits: Limits,
    budget: _Budget,
    compressor: zstd.ZstdCompressor | None,
    threshold: int | None,
) -> msgpack.ExtType:
    wire = wire_dtype_name(arr.dtype)
    if wire is None:
        raise ArrayError(f"dtype {arr.dtype} is not on the wire whitelist {sorted(WIRE_DTYPES)}")
    if arr.ndim > _MAX_NDIM:
        raise ArrayError(f"array has {arr.ndim} dims, more than the wire's {_MAX_NDIM}")
    if arr.size > limits.max_array_elements:
        raise ArrayError(f"array of {arr.size} elements exceeds the limit of {limits.max_array_elements}")
    budget.take(arr.nbytes)
    flat = np.ascontiguousarray(arr.astype(WIRE_DTYPES[wire], copy=False)).reshape(-1).view(np.uint8)
    flags = 0
    data: Any = flat
    if compressor is not None and threshold is not None and flat.nbytes >= threshold:
        packed = compressor.compress(flat)
        if len(packed) < flat.nbytes:
            flags, data = _FLAG_ZSTD, packed
    header = msgpack.packb([wire, [int(d) for d in arr.shape], flags], use_bin_type=True)
    return msgpack.ExtType(ARRAY_EXT_CODE, b"".join((header, data)))


def encode(
    msg: Message,
    *,
    limits: Limits = DEFAULT_LIMITS,
    level: int = 1,
    compress_threshold_bytes: int | None = DEFAULT_COMPRESS_THRESHOLD_BYTES,
) -> bytes:
    """Serialise ``msg`` into its envelope.

    ``level`` is the zstd level for arrays of at least ``compress_threshold_bytes`` raw bytes
    (None disables compression). Raises ``PayloadTooLarge`` when the result exceeds
    ``limits.max_payload_bytes`` and ``ArrayError`` for an array the decoder would refuse.
    """
    if not isinstance(msg, Message) or not type(msg).schema_name:
        raise TypeError(f"encode() wants a proto Message instance, got {type(msg).__name__}")
    if not isinstance(level, int) or not _MIN_ZSTD_LEVEL <= level <= zstd.MAX_COMPRESSION_LEVEL:
        raise ValueError(f"zstd level must be an int in [{_MIN_ZSTD_LEVEL}, {zstd.MAX_COMPRESSION_LEVEL}]")
    if compress_threshold_bytes is not None and compress_threshold_bytes < 0:
        raise ValueError(f"compress_threshold_bytes must be >= 0 or None, got {compress_threshold_bytes}")
    compressor = zstd.ZstdCompressor(level=level) if compress_threshold_bytes is not None else None
    schema = type(msg).schema_name
    budget = _Budget(limits.max_decoded_bytes)

    def default(obj: Any) -> Any:
        if isinstance(obj, np.ndarray):
            return _pack_array(obj, limits, budget, compressor, compress_threshold_bytes)
        raise TypeError(f"cannot encode a {type(obj).__name__}")

    envelope = {"schema": schema, "v": type(msg).schema_version, "body": msg.model_dump(mode="python")}
    try:
        out = msgpack.packb(envelope, use_bin_type=True, default=default, datetime=False)
    except ProtoError:
        raise
    except (TypeError, ValueError, OverflowError) as exc:
        raise MalformedPayload(f"cannot encode {schema}: {exc}") from exc
    if len(out) > limits.max_payload_bytes:
        raise PayloadTooLarge(f"encoded {schema}", len(out), limits.max_payload_bytes)
    return out


# --------------------------------------------------------------------------------------- decode


class _PendingArray:
    """An array's raw ext data, decoded only once the schema and version are known to be right."""

    __slots__ = ("data",)

    def __init__(self, data: bytes) -> None:
        self.data = data


def _as_buffer(data: bytes | bytearray | memoryview) -> memoryview:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise TypeError(
            f"decode wants bytes, bytearray or memoryview, got {type(data).__name__} "
            "(for a zenoh sample pass bytes(sample.payload))"
        )
    view = memoryview(data)
    if view.ndim != 1 or view.itemsize != 1 or not view.c_contiguous:
        view = memoryview(view.tobytes())
    return view


_LENGTH_PAST_END = re.compile(r"exceeds max_(str|bin|array|map|ext)_len")


def _is_length_past_end(exc: Exception) -> bool:
    # msgpack bounds every declared length by the buffer size (so that a tiny payload cannot make
    # it preallocate a huge list); a header declaring more than the bytes left is a cut-off
    # payload, not a different kind of corruption.
    return isinstance(exc, ValueError) and _LENGTH_PAST_END.search(str(exc)) is not None


def _parse(data: bytes | bytearray | memoryview, limits: Limits) -> tuple[str, int, Any]:
    """Check size, unpack msgpack (arrays left pending) and check the envelope's structure."""
    buf = _as_buffer(data)
    n = buf.nbytes
    if n > limits.max_payload_bytes:
        raise PayloadTooLarge("payload", n, limits.max_payload_bytes)
    if n == 0:
        raise TruncatedPayload("empty payload")

    def ext_hook(code: int, payload: bytes) -> _PendingArray:
        if code != ARRAY_EXT_CODE:
            raise MalformedPayload(f"unknown msgpack extension type {code}")
        return _PendingArray(payload)

    unpacker = msgpack.Unpacker(
        raw=False, strict_map_key=True, use_list=True, ext_hook=ext_hook, max_buffer_size=n
    )
    try:
        unpacker.feed(buf)
        obj = unpacker.unpack()
    except msgpack.OutOfData:
        raise TruncatedPayload(f"payload of {n} bytes ends inside its msgpack document") from None
    except ProtoError:
        raise
    except Exception as exc:
        if _is_length_past_end(exc):
            raise TruncatedPayload(
                f"payload of {n} bytes is cut off: a length prefix points past its end ({exc})"
            ) from None
        raise MalformedPayload(f"not valid msgpack ({type(exc).__name__}: {_short(str(exc))})") from None
    consumed = unpacker.tell()
    if consumed != n:
        raise MalformedPayload(f"{n - consumed} trailing bytes after the msgpack document")

    if not isinstance(obj, dict):
        raise MalformedPayload(f"envelope must be a map, got {type(obj).__name__}")
    if set(obj) != _ENVELOPE_KEYS:
        got = ", ".join(sorted(_short(k, 40) for k in obj))
        raise MalformedPayload(f"envelope keys must be exactly body, schema, v; got {got}")
    schema, version = obj["schema"], obj["v"]
    if not isinstance(schema, str):
        raise MalformedPayload(f"envelope 'schema' must be a str, got {type(schema).__name__}")
    if type(version) is not int:
        raise MalformedPayload(f"envelope 'v' must be an int, got {type(version).__name__}")
    return schema, version, obj["body"]


def _decode_array(payload: bytes, limits: Limits, budget: _Budget) -> np.ndarray:
    header_unpacker = msgpack.Unpacker(
        raw=False, strict_map_key=True, use_list=True, max_buffer_size=max(len(payload), 1)
    )
    try:
        header_unpacker.feed(payload)
        header = header_unpacker.unpack()
    except msgpack.OutOfData:
        raise ArrayError("array header is truncated") from None
    except Exception as exc:
        if _is_length_past_end(exc):
            raise ArrayError("array header is truncated") from None
        raise ArrayError(f"array header is not valid msgpack ({type(exc).__name__})") from None
    offset = header_unpacker.tell()

    if not isinstance(header, list) or len(header) != 3:
        raise ArrayError(f"array header must be [dtype, shape, flags], got {_short(header)}")
    wire, shape, flags = header
    if not isinstance(wire, str) or wire not in WIRE_DTYPES:
        raise ArrayError(f"array dtype {_short(wire)} is not on the wire whitelist {sorted(WIRE_DTYPES)}")
    if not isinstance(shape, list) or len(shape) > _MAX_NDIM:
        raise ArrayError(f"array shape must be a list of at most {_MAX_NDIM} ints, got {_short(shape)}")
    for d in shape:
        if type(d) is not int or d < 0:
            raise ArrayError(f"array shape {_short(shape)} has a dimension that is not an int >= 0")
        if d > limits.max_array_elements:
            raise ArrayError(f"absurd array shape {_short(shape)}: a dimension exceeds the element limit")
    if type(flags) is not int or flags not in (0, _FLAG_ZSTD):
        raise ArrayError(f"unknown array flags {_short(flags)}")
    count = math.prod(shape)
    if count > limits.max_array_elements:
        raise ArrayError(
            f"absurd array shape {shape}: {count} elements exceeds the limit of {limits.max_array_elements}"
        )
    dtype = WIRE_DTYPES[wire]
    nbytes = count * dtype.itemsize
    budget.take(nbytes)

    data = memoryview(payload)[offset:]
    out = np.empty(count, dtype=dtype)
    out_bytes = out.view(np.uint8)
    if flags == 0:
        if data.nbytes != nbytes:
            raise ArrayError(
                f"element count mismatch: shape {shape} of {wire} needs {nbytes} bytes, got {data.nbytes}"
            )
        out_bytes[:] = np.frombuffer(data, dtype=np.uint8)
    else:
        _zstd_into(data, out_bytes, shape, wire)

    if dtype.kind == "b" and count and bool(np.any(out_bytes > 1)):
        raise ArrayError("bool array holds bytes other than 0 and 1")
    native = np.dtype(dtype.name)
    if native != dtype:  # big-endian host: make the array native so Array() fields accept it
        out = out.astype(native)
    return out.reshape(shape)


def _zstd_into(data: memoryview, out_bytes: np.ndarray, shape: list[int], wire: str) -> None:
    """Decompress one zstd frame into exactly ``out_bytes`` (never more: zip bombs stop here)."""
    nbytes = out_bytes.nbytes
    try:
        content_size = zstd.frame_content_size(data)
    except Exception:
        raise ArrayError("compressed array is not a zstd frame") from None
    if content_size > nbytes:
        raise PayloadTooLarge(
            f"zstd frame's declared decompressed size (shape {shape} of {wire} allows {nbytes})",
            content_size,
            nbytes,
        )
    if content_size not in (-1, nbytes):
        raise ArrayError(
            f"element count mismatch: zstd frame declares {content_size} bytes, shape {shape} "
            f"of {wire} needs {nbytes}"
        )
    view = memoryview(out_bytes)
    got = 0
    try:
        with zstd.ZstdDecompressor().stream_reader(data, read_across_frames=False) as reader:
            while got < nbytes:
                k = reader.readinto(view[got:])
                if k == 0:
                    break
                got += k
            excess = reader.read(1)
    except Exception as exc:
        raise ArrayError(f"compressed array does not decompress ({_short(str(exc))})") from None
    if excess:
        raise PayloadTooLarge(
            f"compressed array's decompressed data (shape {shape} of {wire} allows {nbytes})",
            nbytes + len(excess),
            nbytes,
            at_least=True,
        )
    if got != nbytes:
        raise ArrayError(
            f"element count mismatch: shape {shape} of {wire} needs {nbytes} bytes, "
            f"the zstd frame holds only {got}"
        )


def _resolve_arrays(body: Any, limits: Limits) -> Any:
    """Replace every pending array in ``body`` by its decoded ndarray (iteratively: no recursion)."""
    budget = _Budget(limits.max_decoded_bytes)
    if isinstance(body, _PendingArray):
        return _decode_array(body.data, limits, budget)
    stack: list[Any] = [body]
    while stack:
        node = stack.pop()
        items = node.items() if isinstance(node, dict) else enumerate(node)
        for key, value in list(items):
            if isinstance(value, _PendingArray):
                node[key] = _decode_array(value.data, limits, budget)
            elif isinstance(value, dict | list):
                stack.append(value)
    return body


def _expected_map(expected: type[Message] | tuple[type[Message], ...]) -> dict[str, type[Message]]:
    items = expected if isinstance(expected, tuple) else (expected,)
    if not items:
        raise TypeError("decode() needs at least one expected message type")
    out: dict[str, type[Message]] = {}
    for cls in items:
        if not (isinstance(cls, type) and issubclass(cls, Message) and cls.schema_name):
            raise TypeError(f"decode() expected types must be proto Message classes, got {cls!r}")
        out[cls.schema_name] = cls
    return out


def _validation_error(exc: ValidationError, schema: str) -> ProtoError:
    errors = exc.errors(include_url=False, include_input=False)
    first_array = next((e for e in errors if e.get("type") == ARRAY_ERROR_TYPE), None)
    chosen = first_array or (errors[0] if errors else None)
    if chosen is None:
        return MalformedPayload(f"{schema} body failed validation", path="body")
    path = ".".join(["body", *(str(p) for p in chosen.get("loc", ()))])
    detail = str(chosen.get("msg", "invalid"))
    if len(errors) > 1:
        detail += f" (and {len(errors) - 1} more errors)"
    if first_array is not None:
        return ArrayError(f"{schema}: {detail}", path=path)
    return MalformedPayload(f"{schema}: {detail}", path=path)


def decode(
    data: bytes | bytearray | memoryview,
    expected: type[M] | tuple[type[Message], ...],
    *,
    limits: Limits = DEFAULT_LIMITS,
) -> M:
    """Parse and validate one payload as ``expected`` (a model class, or a tuple to dispatch on).

    Raises only :class:`ProtoError` subclasses for bad payloads (``TypeError`` for a wrong
    argument type such as an un-converted ``zenoh.ZBytes``). Decoded arrays are writable, native
    byte order, and own their memory.
    """
    classes = _expected_map(expected)
    schema, version, body = _parse(data, limits)
    cls = classes.get(schema)
    if cls is None:
        raise SchemaMismatch(tuple(classes), schema if len(schema) <= 100 else schema[:97] + "...")
    if version != cls.schema_version:
        raise VersionMismatch(schema, cls.schema_version, version)
    if not isinstance(body, dict):
        raise MalformedPayload(f"{schema} body must be a map, got {type(body).__name__}", path="body")
    body = _resolve_arrays(body, limits)
    try:
        return cls.model_validate(body)  # type: ignore[return-value]
    except ValidationError as exc:
        raise _validation_error(exc, schema) from None
    except ProtoError:
        raise
    except Exception as exc:
        detail = f"{type(exc).__name__}: {_short(str(exc))}"
        raise MalformedPayload(f"{schema} body failed validation ({detail})") from None


def peek_schema(data: bytes | bytearray | memoryview, *, limits: Limits = DEFAULT_LIMITS) -> tuple[str, int]:
    """The envelope's ``(schema name, version)`` without decoding arrays or validating the body.

    Useful to route or log a payload before choosing what to decode it as.
    """
    schema, version, _body = _parse(data, limits)
    return schema, version


def summarise(data: bytes | bytearray | memoryview, *, limits: Limits = DEFAULT_LIMITS) -> dict[str, Any]:
    """The envelope as plain data for people (``proto.cli_decoder``): ``schema``, ``v`` and the
    body, without validating it against a model, each array replaced by ``{"array": dtype,
    "shape": [...], "wire_bytes": n}`` (from its header; nothing is decompressed) and each
    binary value by ``{"bytes": n}``. Raises :class:`ProtoError` for what is not an envelope."""
    schema, version, body = _parse(data, limits)

    def plain(v: Any) -> Any:
        if isinstance(v, _PendingArray):
            return _array_summary(v.data)
        if isinstance(v, bytes | bytearray | memoryview):
            return {"bytes": len(v)}
        if isinstance(v, dict):
            return {str(k): plain(x) for k, x in v.items()}
        if isinstance(v, list):
            return [plain(x) for x in v]
        return v

    return {"schema": schema, "v": version, "body": plain(body)}


def _array_summary(payload: bytes) -> dict[str, Any]:
    unpacker = msgpack.Unpacker(
        raw=False, strict_map_key=True, use_list=True, max_buffer_size=max(len(payload), 1)
    )
    try:
        unpacker.feed(payload)
        wire, shape, flags = unpacker.unpack()
    except Exception:
        return {"array": "unreadable header", "wire_bytes": len(payload)}
    dtype = WIRE_DTYPES.get(wire) if isinstance(wire, str) else None
    out: dict[str, Any] = {"array": dtype.name if dtype is not None else str(wire), "shape": shape}
    out["wire_bytes"] = len(payload)
    if flags == _FLAG_ZSTD:
        out["zstd"] = True
    return out
