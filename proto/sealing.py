"""Optional end-to-end sealing of payloads (fragments, frames) with ChaCha20-Poly1305.

TLS protects each Zenoh link, but the router (and anything that stores or relays samples) sees
plain payloads. Sealing encrypts and authenticates a payload from the edge that made it to the
cloud that opens it, with one key that every node of the site holds (a peer must open what it
fuses): it proves that a node of the site sealed it, not which one. Which node may put under
which key is the access control's job (TLS identities; ``services/security.py``). It is pure
byte-in, byte-out code (no Zenoh), applied around ``proto.encode``/``proto.decode``:
``seal(encode(msg), key, aad)`` on the way out, ``decode(open_sealed(payload, key, aad), T)`` on
the way in.

Envelope, version 1 (all integers big-endian; 39 bytes of overhead)::

    offset  size  field
    0       2     magic  b"ES" (edgerecon sealed)
    2       1     version (1)
    3       8     key id: the first 8 bytes of SHA-256(b"edgerecon-sealing-key-id" || key)
    11      12    nonce (random per message)
    23      n+16  ChaCha20-Poly1305 ciphertext of the n-byte payload, then its 16-byte tag

The AEAD's associated data is the 23-byte header followed by the caller's ``aad``, so the header
cannot be altered and the ciphertext is bound to ``aad``. The services pass the Zenoh key
expression as ``aad`` (``edgerecon/v1/<site>/edge/<edge>/fragment/<seq>``): a sealed fragment
replayed under another edge's key, or under another sequence number, fails to open. Nonces are
random (96 bits), which is safe for about 2**32 messages per key; rotate keys well before that.

Every failure to open raises a :class:`SealingError` (a :class:`~proto.errors.ProtoError`, so a
service that already catches ``ProtoError`` around ``decode`` refuses a bad sealed payload the
same way); key problems (wrong length, unreadable key file) raise :class:`SealingKeyError`.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import os
import secrets
import stat
from pathlib import Path

from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305

from proto.errors import ProtoError

__all__ = [
    "HEADER_BYTES",
    "KEY_BYTES",
    "MAGIC",
    "NONCE_BYTES",
    "OVERHEAD_BYTES",
    "TAG_BYTES",
    "VERSION",
    "AuthenticationFailed",
    "NotSealed",
    "SealedTruncated",
    "SealedVersionMismatch",
    "SealingError",
    "SealingKeyError",
    "WrongKey",
    "generate_key",
    "is_sealed",
    "key_id",
    "load_key",
    "open_sealed",
    "peek_key_id",
    "seal",
    "write_key_file",
]

MAGIC = b"ES"
VERSION = 1
KEY_BYTES = 32
KEY_ID_BYTES = 8
NONCE_BYTES = 12
TAG_BYTES = 16
HEADER_BYTES = len(MAGIC) + 1 + KEY_ID_BYTES + NONCE_BYTES  # 23
OVERHEAD_BYTES = HEADER_BYTES + TAG_BYTES  # 39
_KEY_ID_CONTEXT = b"edgerecon-sealing-key-id"
_MAX_KEY_FILE_BYTES = 4096


class SealingError(ProtoError):
    """A sealed payload could not be opened (base of every sealing failure)."""

    code = "sealing"


class NotSealed(SealingError):  # noqa: N818 (names follow proto.errors)
    """The payload does not start with the envelope's magic: not sealed (or sealed by something else)."""

    code = "not_sealed"


class SealedTruncated(SealingError):  # noqa: N818 (names follow proto.errors)
    """The payload is shorter than an envelope's header and tag."""

    code = "sealed_truncated"


class SealedVersionMismatch(SealingError):  # noqa: N818 (names follow proto.errors)
    """The envelope's version is not one this code can open."""

    code = "sealed_version"

    def __init__(self, got: int) -> None:
        self.got = got
        super().__init__(f"sealed envelope version {got}, this receiver opens version {VERSION} only")


class WrongKey(SealingError):  # noqa: N818 (names follow proto.errors)
    """The envelope was sealed with another key (its key id is not ours)."""

    code = "sealed_wrong_key"

    def __init__(self, got: bytes, expected: bytes) -> None:
        self.got = got
        self.expected = expected
        super().__init__(f"sealed with key id {got.hex()}, but the receiver's key id is {expected.hex()}")


class AuthenticationFailed(SealingError):  # noqa: N818 (names follow proto.errors)
    """The tag did not verify: the envelope was altered, or opened under another key expression."""

    code = "sealed_auth"


class SealingKeyError(ValueError):
    """A sealing key is unusable: wrong type or length, or a key file that cannot be read as one."""


def _check_key(key: bytes) -> bytes:
    if not isinstance(key, bytes | bytearray | memoryview):
        raise SealingKeyError(f"sealing key must be bytes, got {type(key).__name__}")
    key = bytes(key)
    if len(key) != KEY_BYTES:
        raise SealingKeyError(f"sealing key must be {KEY_BYTES} bytes, got {len(key)}")
    return key


def _check_bytes(value: object, what: str) -> bytes:
    if not isinstance(value, bytes | bytearray | memoryview):
        raise TypeError(f"{what} must be bytes, got {type(value).__name__}")
    return bytes(value)


def key_id(key: bytes) -> bytes:
    """The 8-byte id of ``key`` carried in every envelope: tells "wrong key" from "tampered".

    A one-way hash, so the id reveals nothing useful about the key.
    """
    return hashlib.sha256(_KEY_ID_CONTEXT + _check_key(key)).digest()[:KEY_ID_BYTES]


def generate_key() -> bytes:
    """A fresh random 32-byte key (from the OS's CSPRNG)."""
    return secrets.token_bytes(KEY_BYTES)


def seal(payload: bytes, key: bytes, aad: bytes) -> bytes:
    """Encrypt and authenticate ``payload`` under ``key``, bound to ``aad``; returns the envelope.

    ``aad`` is not sent: the receiver must pass the same bytes (the key expression) to open it.
    """
    k = _check_key(key)
    payload = _check_bytes(payload, "payload")
    aad = _check_bytes(aad, "aad")
    nonce = os.urandom(NONCE_BYTES)
    header = MAGIC + bytes([VERSION]) + key_id(k) + nonce
    return header + ChaCha20Poly1305(k).encrypt(nonce, payload, header + aad)


def is_sealed(data: bytes) -> bool:
    """Whether ``data`` starts like a sealed envelope (magic only; says nothing about validity)."""
    return bytes(data[: len(MAGIC)]) == MAGIC


def _parse_header(envelope: bytes) -> tuple[bytes, bytes, bytes, bytes]:
    """(header, key id, nonce, ciphertext) after the structural checks."""
    if len(envelope) < len(MAGIC) or not is_sealed(envelope):
        head = bytes(envelope[: len(MAGIC)])
        raise NotSealed(f"not a sealed envelope: starts with {head!r}, expected magic {MAGIC!r}")
    if len(envelope) < len(MAGIC) + 1:
        raise SealedTruncated(f"sealed envelope of {len(envelope)} bytes ends before its version byte")
    version = envelope[len(MAGIC)]
    if version != VERSION:
        raise SealedVersionMismatch(version)
    if len(envelope) < OVERHEAD_BYTES:
        raise SealedTruncated(
            f"sealed envelope is {len(envelope)} bytes, shorter than the {OVERHEAD_BYTES} bytes of "
            "header and tag"
        )
    kid = envelope[len(MAGIC) + 1 : len(MAGIC) + 1 + KEY_ID_BYTES]
    nonce = envelope[len(MAGIC) + 1 + KEY_ID_BYTES : HEADER_BYTES]
    return envelope[:HEADER_BYTES], kid, nonce, envelope[HEADER_BYTES:]


def peek_key_id(envelope: bytes) -> bytes:
    """The key id an envelope names, without opening it (to pick a key when several are in use)."""
    return _parse_header(_check_bytes(envelope, "envelope"))[1]


def open_sealed(envelope: bytes, key: bytes, aad: bytes) -> bytes:
    """Check and decrypt an envelope made by :func:`seal` with ``key`` and the same ``aad``.

    Raises :class:`NotSealed`, :class:`SealedTruncated`, :class:`SealedVersionMismatch`,
    :class:`WrongKey` or :class:`AuthenticationFailed` (all :class:`SealingError`); never returns
    bytes that were not sealed by a holder of ``key`` for ``aad``.
    """
    k = _check_key(key)
    envelope = _check_bytes(envelope, "envelope")
    aad = _check_bytes(aad, "aad")
    header, kid, nonce, ciphertext = _parse_header(envelope)
    expected = key_id(k)
    if kid != expected:
        raise WrongKey(kid, expected)
    try:
        return ChaCha20Poly1305(k).decrypt(nonce, ciphertext, header + aad)
    except InvalidTag:
        raise AuthenticationFailed(
            f"sealed envelope of {len(envelope)} bytes failed authentication: altered in transit, "
            "truncated, or opened under another key expression than it was sealed for"
        ) from None


def _parse_key_text(path: Path, raw: bytes) -> bytes:
    try:
        text = raw.decode("ascii").strip()
    except UnicodeDecodeError:
        raise SealingKeyError(
            f"{path}: {len(raw)} bytes that are not text; a key file is {KEY_BYTES} raw bytes, "
            f"{2 * KEY_BYTES} hex digits or base64 of {KEY_BYTES} bytes"
        ) from None
    if not text:
        raise SealingKeyError(f"{path}: key file is empty")
    if len(text) == 2 * KEY_BYTES:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass  # 64 characters that are not hex: maybe base64 of something else
    compact = "".join(text.split()).encode("ascii")  # base64 may come wrapped over lines
    for altchars in (None, b"-_"):  # standard, then URL-safe alphabet
        try:
            key = base64.b64decode(compact, altchars=altchars, validate=True)
        except binascii.Error:
            continue
        if len(key) == KEY_BYTES:
            return key
        raise SealingKeyError(f"{path}: base64 text decodes to {len(key)} bytes, a key is {KEY_BYTES}")
    raise SealingKeyError(
        f"{path}: {len(text)} characters that are neither {2 * KEY_BYTES} hex digits nor base64 of "
        f"{KEY_BYTES} bytes"
    )


def load_key(path: str | os.PathLike[str]) -> bytes:
    """Read a 32-byte key from a file: raw bytes, 64 hex digits, or base64 (padding, whitespace ok).

    Exactly 32 bytes are taken as raw; anything else is parsed as text.
    """
    p = Path(path)
    try:
        if p.is_dir():
            raise SealingKeyError(f"{p}: is a folder, not a key file")
        size = p.stat().st_size
        if size > _MAX_KEY_FILE_BYTES:
            raise SealingKeyError(f"{p}: {size} bytes is far too big for a key file")
        raw = p.read_bytes()
    except FileNotFoundError:
        raise SealingKeyError(f"{p}: key file not found") from None
    except PermissionError:
        raise SealingKeyError(f"{p}: key file not readable (permission denied)") from None
    if len(raw) == KEY_BYTES:
        return raw
    return _parse_key_text(p, raw)


def write_key_file(
    path: str | os.PathLike[str], key: bytes | None = None, *, overwrite: bool = False
) -> bytes:
    """Write ``key`` (a fresh one by default) as hex to ``path``, readable by its owner only.

    Refuses to replace an existing file unless ``overwrite``: losing a key makes every payload
    sealed with it unreadable. Returns the key.
    """
    k = _check_key(key) if key is not None else generate_key()
    p = Path(path)
    if p.exists() and not overwrite:
        raise SealingKeyError(
            f"{p}: exists; refusing to overwrite a key file (overwrite=True; on the command line --force)"
        )
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, stat.S_IRUSR | stat.S_IWUSR)
    try:
        os.write(fd, (k.hex() + "\n").encode("ascii"))
    finally:
        os.close(fd)
    os.chmod(tmp, stat.S_IRUSR | stat.S_IWUSR)
    os.replace(tmp, p)
    return k
