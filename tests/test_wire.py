"""Wire format: round trips, golden bytes, fuzzing, and the documented layout."""

from __future__ import annotations

import contextlib
import hashlib
import json
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common import messages as m
from common.wire import (
    ALIGN,
    HEADER_SIZE,
    MAGIC,
    REGISTRY,
    BadFlags,
    BadMagic,
    BadSchema,
    BadSize,
    BadVersion,
    Encoder,
    Message,
    WireError,
    decode_any,
    text,
)

GOLDEN = Path(__file__).parent / "golden" / "wire.json"
TYPES = sorted({t.type for t in m.TOPICS} | {m.Ack, m.ServiceStatus}, key=lambda c: c.__name__)


def sample(cls: type[Message], seed: int = 0) -> Message:
    """A deterministic instance of `cls` with every field filled."""
    rng = np.random.default_rng(seed)
    dims = {"H": 6, "W": 8, "D": 5, "N": 7}
    values = {}
    for f in cls.FIELDS:
        shape = f.concrete_shape(dims)
        if f.dtype.kind == "S":
            values[f.name] = np.array(f"{cls.__name__}.{f.name}".encode()[: f.dtype.itemsize])
        elif f.dtype.kind == "f":
            values[f.name] = rng.standard_normal(shape).astype(f.dtype)
        else:
            info = np.iinfo(f.dtype)
            values[f.name] = rng.integers(0, min(info.max, 4095), shape, endpoint=True)
    return cls(**values)


@pytest.mark.parametrize("cls", TYPES, ids=lambda c: c.__name__)
def test_round_trip_every_message(cls: type[Message]) -> None:
    msg = sample(cls)
    data = msg.encode(seq=7, sim_ns=123_456_789, wall_ns=987_654_321)
    out = cls.decode(data)
    assert (out.seq, out.sim_ns, out.wall_ns) == (7, 123_456_789, 987_654_321)
    for name, arr in msg.arrays().items():
        got = getattr(out, name)
        assert got.dtype == arr.dtype and got.shape == arr.shape
        np.testing.assert_array_equal(got, arr)
        assert not got.flags.writeable, "decoded fields are read-only views"
    assert type(decode_any(data)) is cls


@pytest.mark.parametrize("cls", TYPES, ids=lambda c: c.__name__)
def test_golden_bytes(cls: type[Message]) -> None:
    """The encoding of one fixed message of each type never changes silently."""
    golden = json.loads(GOLDEN.read_text())
    data = sample(cls).encode(seq=1, sim_ns=2, wall_ns=3)
    entry = golden[cls.__name__]
    assert entry["schema"] == cls.SCHEMA
    assert entry["size"] == len(data)
    assert entry["sha256"] == hashlib.sha256(data).hexdigest()


def test_layout_matches_the_documented_format_by_hand() -> None:
    """BodyCommand built byte by byte from docs/wire-format.md decodes to the same values."""
    vel, rpy, h = (0.1, -0.2, 0.3), (0.01, 0.02, 0.03), 0.72
    hdr = struct.pack("<4sHHQQqqII", MAGIC, 1, 0, m.BodyCommand.SCHEMA_HASH, 5, 10, 20, 0, 0)
    # fields at 16-byte aligned offsets after the 48-byte header: vel @48, rpy @80, height @112
    body = bytearray(128)
    body[:48] = hdr
    struct.pack_into("<3d", body, 48, *vel)
    struct.pack_into("<3d", body, 80, *rpy)
    struct.pack_into("<d", body, 112, h)
    struct.pack_into("<I", body, 40, 128)
    assert bytes(body) == m.BodyCommand(vel=vel, rpy=rpy, height=h).encode(5, 10, 20)
    out = m.BodyCommand.decode(bytes(body))
    assert out.vel.tolist() == list(vel) and float(out.height) == h
    import hashlib as hl

    want = int.from_bytes(
        hl.blake2b(m.BodyCommand.SCHEMA.encode(), digest_size=8).digest(), "little"
    )
    assert want == m.BodyCommand.SCHEMA_HASH
    assert m.BodyCommand.SCHEMA == "BodyCommand;vel:<f8:[3];rpy:<f8:[3];height:<f8:[]"


def test_dynamic_dims_travel_in_the_header() -> None:
    img = m.Image(rgb=np.arange(4 * 6 * 3, dtype=np.uint8).reshape(4, 6, 3))
    data = img.encode()
    assert struct.unpack_from("<I2I", data, 44) == (2, 4, 6)
    offset = (HEADER_SIZE + 8 + ALIGN - 1) // ALIGN * ALIGN
    assert data[offset : offset + 72] == img.rgb.tobytes()
    np.testing.assert_array_equal(m.Image.decode(data).rgb, img.rgb)


def test_wrong_header_fields_are_named() -> None:
    data = bytearray(m.HandForce(force=np.ones(6)).encode())
    bad = bytearray(data)
    bad[:4] = b"XXXX"
    with pytest.raises(BadMagic):
        m.HandForce.decode(bytes(bad))
    bad = bytearray(data)
    bad[4] = 9
    with pytest.raises(BadVersion):
        m.HandForce.decode(bytes(bad))
    with pytest.raises(BadSchema):
        m.Tactile.decode(bytes(data))
    with pytest.raises(BadSize):
        m.HandForce.decode(bytes(data[:-1]))
    with pytest.raises(BadSize):
        m.HandForce.decode(bytes(data) + b"\0")


@pytest.mark.parametrize("flags", [1, 2, 0x8000])
def test_reserved_flags_are_refused_and_counted_as_flags(flags: int) -> None:
    from common.membus import MemBus

    good = m.HandForce(force=np.ones(6)).encode(seq=0)
    bad = bytearray(m.HandForce(force=np.ones(6)).encode(seq=1))
    struct.pack_into("<H", bad, 6, flags)
    with pytest.raises(BadFlags, match="reserved"):
        m.HandForce.decode(bytes(bad))
    with pytest.raises(BadFlags):
        decode_any(bytes(bad))
    with MemBus() as bus:
        sub = bus.subscriber(m.HAND_FORCE_LEFT, mode="fifo")
        bus.inject(m.HAND_FORCE_LEFT, bytes(bad))
        bus.inject(m.HAND_FORCE_LEFT, good)
        got = sub.try_recv()  # the flagged buffer is dropped, the next one decodes
        assert got is not None and got.seq == 0
        assert sub.try_recv() is None
        assert dict(sub.counters.bad) == {"flags": 1} and sub.counters.received == 1


def test_encoder_reuses_its_buffer_and_follows_dims() -> None:
    enc = Encoder()
    enc.encode(m.Image(rgb=np.zeros((2, 2, 3), np.uint8)), 0, 0, 0)
    first = enc.buf
    enc.encode(m.Image(rgb=np.ones((2, 2, 3), np.uint8)), 1, 0, 0)
    assert enc.buf is first
    enc.encode(m.Image(rgb=np.ones((3, 5, 3), np.uint8)), 2, 0, 0)
    assert m.Image.decode(bytes(enc.buf)).rgb.shape == (3, 5, 3)


def test_wrong_shapes_and_names_are_refused() -> None:
    with pytest.raises(TypeError, match="unknown field"):
        m.HandForce(forces=np.ones(6))
    with pytest.raises(ValueError, match="shape"):
        m.HandForce(force=np.ones(5)).encode()


def test_text_fields() -> None:
    ev = m.EpisodeEvent(task="insert_t", seed=3, reason="done")
    out = m.EpisodeEvent.decode(ev.encode())
    assert text(out.task) == "insert_t" and text(out.reason) == "done"


def test_every_schema_hash_is_registered_once() -> None:
    for cls in TYPES:
        assert REGISTRY[cls.SCHEMA_HASH] is cls


VALID = [sample(c).encode(1, 2, 3) for c in TYPES]


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_fuzz_random_buffers_raise_only_wire_errors(data: bytes) -> None:
    for cls in (m.BodyCommand, m.Image, m.Tactile):
        with contextlib.suppress(WireError):
            cls.decode(data)
    with contextlib.suppress(WireError):
        decode_any(data)


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(range(len(VALID))), st.data())
def test_fuzz_truncated_and_mutated_buffers(index: int, data: st.DataObject) -> None:
    buf = bytearray(VALID[index])
    cut = data.draw(st.integers(0, len(buf)))
    flips = data.draw(st.lists(st.tuples(st.integers(0, 63), st.integers(0, 255)), max_size=4))
    for pos, val in flips:
        if pos < len(buf):
            buf[pos] = val
    for b in (bytes(buf[:cut]), bytes(buf)):
        with contextlib.suppress(WireError):
            decode_any(b)


def test_a_loaned_message_is_encoded_in_place_without_copying_its_fields() -> None:
    enc = Encoder()
    loan = enc.loan(m.Image, (4, 5))
    loan.rgb[...] = 7
    loan.rgb[1, 2] = (1, 2, 3)
    assert np.shares_memory(loan.rgb, np.frombuffer(enc.buf, np.uint8))
    enc.encode(loan, 3, 10, 20)
    got = m.Image.decode(bytes(enc.buf))
    assert got.seq == 3 and got.sim_ns == 10 and got.rgb.shape == (4, 5, 3)
    assert got.rgb[1, 2].tolist() == [1, 2, 3] and int(got.rgb[0, 0, 0]) == 7
    # a plain message through the same encoder is copied, and the loan sees it
    enc.encode(m.Image(rgb=np.full((4, 5, 3), 9, np.uint8)), 4, 0, 0)
    assert int(loan.rgb[0, 0, 0]) == 9
    # a loan gone stale (encoder prepared for other dims since) is encoded by copy
    enc.encode(m.Image(rgb=np.zeros((2, 2, 3), np.uint8)), 5, 0, 0)
    enc.encode(loan, 6, 0, 0)
    assert not np.shares_memory(loan.rgb, np.frombuffer(enc.buf, np.uint8))
    assert m.Image.decode(bytes(enc.buf)).rgb.tolist() == loan.rgb.tolist()
    fresh = enc.loan(m.Image, (2, 2))
    fresh.rgb[...] = 5
    enc.encode(fresh, 7, 0, 0)
    assert m.Image.decode(bytes(enc.buf)).rgb.tolist() == np.full((2, 2, 3), 5).tolist()
    # the encoder's own current loan takes the header-only path: the same bytes as a copy
    assert bytes(enc.buf) == fresh.encode(7, 0, 0)
    enc.encode(fresh, 8, 11, 12)
    got = m.Image.decode(bytes(enc.buf))
    assert (got.seq, got.sim_ns, got.wall_ns) == (8, 11, 12)


def test_decoded_messages_keep_their_received_buffer() -> None:
    data = sample(m.HandForce).encode(9, 1, 2)
    got = m.HandForce.decode(data)
    assert got.wire() is data
    assert m.HandForce.decode(bytearray(data)).wire() is None  # only immutable buffers
    assert sample(m.HandForce).wire() is None


def test_decode_checks_at_once_and_makes_the_views_on_first_read() -> None:
    img = sample(m.Image)
    data = img.encode(3, 4, 5)
    got = m.Image.decode(data)
    assert got._values is None  # no views yet: a relay never pays for them
    assert got.dims() == img.dims() and got.seq == 3  # the header alone answers these
    assert got.rgb.tolist() == img.rgb.tolist()
    assert np.shares_memory(got.rgb, np.frombuffer(data, np.uint8))
    assert not got.rgb.flags.writeable
    assert got.arrays()["rgb"] is got.rgb  # made once
    # a bytearray is decoded into read-only views too, made at once (it could be resized)
    mutable = m.Image.decode(bytearray(data))
    assert mutable._values is not None and not mutable.rgb.flags.writeable
    # a broken buffer is refused by decode itself, not when a field is read later
    with pytest.raises(BadSize):
        m.Image.decode(data[:-1])
    # a decoded message re-encodes (through its views) to the same bytes
    assert got.encode(3, 4, 5) == data


def test_heap_settings_are_taken_by_glibc() -> None:
    import platform

    from common import rtmem

    if platform.libc_ver()[0] != "glibc":  # pragma: no cover
        pytest.skip("not glibc")
    assert rtmem.configure() is True
    assert rtmem.configure() is True  # once per process, idempotent
