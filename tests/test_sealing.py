"""End-to-end sealing (proto.sealing): round trips, and every way a sealed payload must fail to open.

A sealed fragment travels through the router and the cloud's store; these tests pin that any
change to any byte, a wrong key, a wrong key expression (a replay under another edge's key), a cut
or padded envelope, another version, or plain garbage is refused with a ``SealingError`` (a
``ProtoError``), never returned as plaintext and never as a raw ``cryptography`` exception.
"""

from __future__ import annotations

import base64
import os
import stat
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from proto import Fragment, Keys, ProtoError, decode, encode
from proto.sealing import (
    HEADER_BYTES,
    KEY_BYTES,
    MAGIC,
    NONCE_BYTES,
    OVERHEAD_BYTES,
    TAG_BYTES,
    VERSION,
    AuthenticationFailed,
    NotSealed,
    SealedTruncated,
    SealedVersionMismatch,
    SealingError,
    SealingKeyError,
    WrongKey,
    generate_key,
    is_sealed,
    key_id,
    load_key,
    open_sealed,
    peek_key_id,
    seal,
    write_key_file,
)
from tests.test_proto import make_fragment

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
KEYS = Keys("local")
AAD = KEYS.fragment("edge0", 7).encode()


def test_round_trip_and_layout() -> None:
    for payload in (b"", b"x", os.urandom(1000), os.urandom(1 << 20)):
        env = seal(payload, KEY, AAD)
        assert len(env) == len(payload) + OVERHEAD_BYTES
        assert env[:2] == MAGIC and env[2] == VERSION
        assert env[3 : 3 + 8] == key_id(KEY) == peek_key_id(env)
        assert is_sealed(env)
        assert open_sealed(env, KEY, AAD) == payload
        if len(payload) >= 16:
            assert payload not in env  # encrypted, not just signed
    assert OVERHEAD_BYTES == HEADER_BYTES + TAG_BYTES == 2 + 1 + 8 + NONCE_BYTES + 16


def test_fresh_nonce_every_time() -> None:
    envs = {seal(b"same payload", KEY, AAD) for _ in range(50)}
    assert len(envs) == 50
    assert len({e[11:HEADER_BYTES] for e in envs}) == 50


def test_real_fragment_round_trip_through_codec() -> None:
    frag = make_fragment()
    env = seal(encode(frag), KEY, KEYS.fragment(frag.edge_id, frag.seq).encode())
    back = decode(open_sealed(env, KEY, KEYS.fragment(frag.edge_id, frag.seq).encode()), Fragment)
    assert back == frag


def test_every_byte_of_the_envelope_is_protected() -> None:
    """Flip each bit of each byte in turn: magic, version, key id, nonce, ciphertext and tag."""
    env = seal(b"fragment payload of forty bytes, or so!!", KEY, AAD)
    expected = (
        [NotSealed] * 2 + [SealedVersionMismatch] + [WrongKey] * 8 + [AuthenticationFailed] * (len(env) - 11)
    )
    for i, exc in enumerate(expected):
        for bit in range(8):
            bad = bytearray(env)
            bad[i] ^= 1 << bit
            with pytest.raises(exc):
                open_sealed(bytes(bad), KEY, AAD)


def test_forged_key_id_still_fails_authentication() -> None:
    """An attacker who copies our key id onto an envelope of another key gets past the id check only."""
    env = bytearray(seal(b"payload", OTHER_KEY, AAD))
    env[3:11] = key_id(KEY)
    with pytest.raises(AuthenticationFailed):
        open_sealed(bytes(env), KEY, AAD)


def test_wrong_key() -> None:
    env = seal(b"payload", KEY, AAD)
    with pytest.raises(WrongKey, match=key_id(KEY).hex()) as err:
        open_sealed(env, OTHER_KEY, AAD)
    assert err.value.got == key_id(KEY) and err.value.expected == key_id(OTHER_KEY)


def test_wrong_aad_and_replay_under_another_key_expression() -> None:
    env = seal(b"edge0's fragment 7", KEY, AAD)
    for other in (
        KEYS.fragment("edge1", 7),  # replayed as another edge's fragment
        KEYS.fragment("edge0", 8),  # replayed as another of our fragments
        KEYS.frames("edge0"),  # replayed on another key of ours
        Keys("othersite").fragment("edge0", 7),
        "",
    ):
        with pytest.raises(AuthenticationFailed, match="another key expression"):
            open_sealed(env, KEY, other.encode())
    assert open_sealed(env, KEY, AAD) == b"edge0's fragment 7"


def test_truncation_at_every_length_and_trailing_bytes() -> None:
    env = seal(b"a short payload", KEY, AAD)
    for n in range(len(env)):
        with pytest.raises(SealingError) as err:
            open_sealed(env[:n], KEY, AAD)
        if n < 2:
            assert isinstance(err.value, NotSealed)
        elif n < OVERHEAD_BYTES:
            assert isinstance(err.value, SealedTruncated), n
        else:
            assert isinstance(err.value, AuthenticationFailed), n
    with pytest.raises(AuthenticationFailed):
        open_sealed(env + b"\x00", KEY, AAD)


def test_other_versions_and_unsealed_payloads() -> None:
    env = bytearray(seal(b"payload", KEY, AAD))
    for v in (0, 2, 255):
        env[2] = v
        with pytest.raises(SealedVersionMismatch, match=f"version {v}") as err:
            open_sealed(bytes(env), KEY, AAD)
        assert err.value.got == v
    plain = encode(make_fragment())
    assert not is_sealed(plain)
    with pytest.raises(NotSealed, match="not a sealed envelope"):
        open_sealed(plain, KEY, AAD)  # a sender that forgot to seal
    with pytest.raises(NotSealed):
        peek_key_id(plain)


def test_errors_are_proto_errors_with_distinct_codes() -> None:
    classes = [NotSealed, SealedTruncated, SealedVersionMismatch, WrongKey, AuthenticationFailed]
    assert all(issubclass(c, SealingError) and issubclass(c, ProtoError) for c in classes)
    assert issubclass(SealingError, ValueError)
    assert len({c.code for c in [SealingError, *classes]}) == len(classes) + 1


def test_bad_keys_and_arguments() -> None:
    for bad in (b"", b"short", bytes(31), bytes(33)):
        with pytest.raises(SealingKeyError, match=f"must be 32 bytes, got {len(bad)}"):
            seal(b"x", bad, AAD)
        with pytest.raises(SealingKeyError):
            open_sealed(seal(b"x", KEY, AAD), bad, AAD)
    with pytest.raises(SealingKeyError, match="must be bytes, got str"):
        seal(b"x", "k" * 32, AAD)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="payload must be bytes"):
        seal("text", KEY, AAD)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="aad must be bytes"):
        open_sealed(seal(b"x", KEY, AAD), KEY, "key")  # type: ignore[arg-type]
    assert seal(bytearray(b"x"), bytearray(KEY), memoryview(AAD))  # bytes-like is fine


def test_generate_key() -> None:
    keys = {generate_key() for _ in range(20)}
    assert len(keys) == 20 and all(len(k) == KEY_BYTES for k in keys)


def test_load_key_formats(tmp_path: Path) -> None:
    k = generate_key()
    forms = {
        "raw.key": k,
        "hex.key": k.hex().encode(),
        "hex_upper_newline.key": k.hex().upper().encode() + b"\n",
        "b64.key": base64.b64encode(k) + b"\n",
        "b64url.key": base64.urlsafe_b64encode(k),
        "b64wrapped.key": base64.b64encode(k)[:20] + b"\n" + base64.b64encode(k)[20:] + b"\r\n",
    }
    for name, data in forms.items():
        (tmp_path / name).write_bytes(data)
        assert load_key(tmp_path / name) == k, name


def test_load_key_errors(tmp_path: Path) -> None:
    cases = {
        "empty.key": (b"", "key file is empty"),
        "blank.key": (b"  \n", "key file is empty"),
        "short_hex.key": (b"ab" * 31, "neither 64 hex digits nor base64"),
        "b64_16.key": (base64.b64encode(bytes(16)), "decodes to 16 bytes"),
        "binary.key": (bytes([0xFF, 0xFE]) * 20, "not text"),
        "words.key": (b"this is not a key at all!", "neither 64 hex digits nor base64"),
        "big.key": (b"0" * 10_000, "far too big"),
    }
    for name, (data, msg) in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(SealingKeyError, match=msg) as err:
            load_key(tmp_path / name)
        assert name in str(err.value)  # the message names the file
    with pytest.raises(SealingKeyError, match="key file not found"):
        load_key(tmp_path / "missing.key")
    with pytest.raises(SealingKeyError, match="is a folder"):
        load_key(tmp_path)


def test_write_key_file(tmp_path: Path) -> None:
    path = tmp_path / "keys" / "site.key"
    k = write_key_file(path)
    assert load_key(path) == k
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    with pytest.raises(SealingKeyError, match="refusing to overwrite"):
        write_key_file(path)
    assert load_key(path) == k  # untouched
    assert write_key_file(path, KEY, overwrite=True) == KEY
    assert load_key(path) == KEY
    with pytest.raises(SealingKeyError):
        write_key_file(tmp_path / "bad.key", b"short")
    assert not (tmp_path / "bad.key").exists()


# ----------------------------------------------------------------------------------- properties
HYP = settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@HYP
@given(st.binary(max_size=300))
def test_random_garbage_never_opens(data: bytes) -> None:
    with pytest.raises(SealingError):
        open_sealed(data, KEY, AAD)


@HYP
@given(st.binary(min_size=0, max_size=200))
def test_garbage_behind_a_valid_header_fails_authentication(body: bytes) -> None:
    """Past the structural checks (right magic, version and key id) only the tag decides."""
    data = MAGIC + bytes([VERSION]) + key_id(KEY) + body
    exc = SealedTruncated if len(data) < OVERHEAD_BYTES else AuthenticationFailed
    with pytest.raises(exc):
        open_sealed(data, KEY, AAD)


@HYP
@given(
    payload=st.binary(max_size=500),
    aad=st.binary(max_size=100),
    pos=st.integers(min_value=0),
    xor=st.integers(min_value=1, max_value=255),
)
def test_round_trip_and_any_single_byte_change_fails(payload: bytes, aad: bytes, pos: int, xor: int) -> None:
    env = seal(payload, KEY, aad)
    assert open_sealed(env, KEY, aad) == payload
    bad = bytearray(env)
    bad[pos % len(bad)] ^= xor
    with pytest.raises(SealingError):
        open_sealed(bytes(bad), KEY, aad)


# -------------------------------------------------------------------------------------- bench
def test_measure_sealing_and_energy_formula() -> None:
    from bench.security import _device_costs, measure_sealing, security_energy_j
    from scheduler.profiles import load_profile

    t = measure_sealing(os.urandom(200_000), AAD, repeats=3)
    assert t.payload_bytes == 200_000 and 0 < t.seal_s < 1 and 0 < t.open_s < 1
    assert t.seal_s_per_mb == pytest.approx(t.seal_s * 5)
    costs = _device_costs(t, ["bench-host", "raspberry-pi-5"])
    for name, d in costs.items():
        p = load_profile(name)
        assert d["T_encrypt_s"] == pytest.approx(t.seal_s / p.relative_speed)
        assert d["E_security_j"] == pytest.approx(p.p_active_w * d["T_encrypt_s"])
    figures = {"payloads": {"fragment": {"devices": costs}}}
    assert security_energy_j(2_000_000, figures, "raspberry-pi-5") == pytest.approx(
        2 * costs["raspberry-pi-5"]["E_security_j_per_mb"]
    )
    with pytest.raises(ValueError, match="not in the bench figures"):
        security_energy_j(1, figures, "laptop-cpu")
    with pytest.raises(ValueError, match="repeats"):
        measure_sealing(b"x", AAD, repeats=0)
    with pytest.raises(ValueError, match="empty"):
        measure_sealing(b"", AAD)
