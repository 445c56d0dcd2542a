"""The wire format: a fixed header followed by raw array bytes at aligned offsets.

Layout of one message (all integers little-endian), see docs/wire-format.md:

    offset  size  field
    0       4     magic b"HTDM"
    4       2     format version (uint16, = 1)
    6       2     flags (uint16; 0 in version 1, bit 0 reserved for shared-memory pool refs;
                  a decoder refuses nonzero flags)
    8       8     schema hash (uint64: blake2b(schema, digest_size=8), read little-endian)
    16      8     sequence number (uint64, per publisher, starts at 0)
    24      8     sim stamp in [ns] (int64)
    32      8     wall stamp in [ns] (int64, time.time_ns() at send)
    40      4     total size in [bytes] (uint32, header included)
    44      4     number of dynamic dimensions D (uint32)
    48      4*D   dynamic dimension values (uint32 each), in the schema's symbol order
    then each field in declaration order, at offsets rounded up to ALIGN bytes

A message type is a subclass of `Message` with `Field` class attributes; both ends derive
the layout from that one definition. Decoding returns read-only numpy views on the buffer.
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Final, NamedTuple, Self, TypeVar, overload

import numpy as np

MAGIC: Final = b"HTDM"
VERSION: Final = 1
ALIGN: Final = 16
HEADER = struct.Struct("<4sHHQQqqII")
HEADER_SIZE: Final = HEADER.size  # 48


class WireError(ValueError):
    """A buffer that is not a valid message of the expected type."""

    reason: ClassVar[str] = "invalid"


class BadMagic(WireError):
    reason = "magic"


class BadVersion(WireError):
    reason = "version"


class BadSchema(WireError):
    reason = "schema"


class BadSize(WireError):
    reason = "size"


class BadFlags(WireError):
    """Reserved flag bits set (bit 0 is the future shared-memory-pool variant)."""

    reason = "flags"


def _align(n: int) -> int:
    return (n + ALIGN - 1) // ALIGN * ALIGN


Dim = int | str


class Field:
    """One array field: dtype (explicit little-endian numpy string) and shape.

    A shape entry may be a symbol (str) whose value travels in the header, e.g.
    ("H", "W", 3) for an image; symbols are shared between fields of one message.
    """

    def __init__(self, dtype: str, shape: tuple[Dim, ...] = (), doc: str = "") -> None:
        dt = np.dtype(dtype)
        if dt.byteorder == ">" or dt.hasobject:
            raise TypeError(f"field dtype must be little-endian plain data, got {dtype!r}")
        self.dtype = dt.newbyteorder("<") if dt.byteorder == "=" else dt
        self.shape = tuple(shape)
        self.doc = doc
        self.name = ""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    @overload
    def __get__(self, obj: None, owner: type) -> Field: ...
    @overload
    def __get__(self, obj: Message, owner: type) -> np.ndarray: ...
    def __get__(self, obj: Message | None, owner: type) -> Field | np.ndarray:
        if obj is None:
            return self
        v = obj._values
        if v is None:
            v = obj._views()
        return v[self.name]

    def spec(self) -> str:
        dims = ",".join(str(d) for d in self.shape)
        return f"{self.name}:{self.dtype.str}:[{dims}]"

    def concrete_shape(self, dims: Mapping[str, int]) -> tuple[int, ...]:
        return tuple(d if isinstance(d, int) else dims[d] for d in self.shape)


class FieldSlot(NamedTuple):
    name: str
    dtype: np.dtype[Any]
    shape: tuple[int, ...]
    offset: int
    n: int  # element count


@dataclass(frozen=True)
class Layout:
    """Byte offsets of every field for one set of dynamic dimension values."""

    dims: tuple[int, ...]
    slots: tuple[FieldSlot, ...]
    size: int


M = TypeVar("M", bound="Message")

#: Every message type by schema hash, so a buffer can be identified from its header alone.
REGISTRY: dict[int, type[Message]] = {}


class Message:
    """Base of every message type. Subclasses declare `Field` class attributes.

    Header values travel with the instance: `seq`, `sim_ns`, `wall_ns` (set by the
    publisher on send and by `decode` on receive).
    """

    FIELDS: ClassVar[tuple[Field, ...]] = ()
    SYMBOLS: ClassVar[tuple[str, ...]] = ()
    SCHEMA: ClassVar[str] = ""
    SCHEMA_HASH: ClassVar[int] = 0
    _layouts: ClassVar[dict[tuple[int, ...], Layout]]

    # `_values` is None on a decoded message until a field is read: decoding checks the
    # header and size only, and the read-only views on `_buf` are made on first access
    # (a relay or a latest-value reader that skips a message never pays for them).
    __slots__ = ("_values", "seq", "sim_ns", "wall_ns", "_wire", "_buf", "_lay")

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        fields = [v for v in vars(cls).values() if isinstance(v, Field)]
        clash = {f.name for f in fields} & {"seq", "sim_ns", "wall_ns", "arrays", "dims"}
        if clash:
            raise TypeError(f"{cls.__name__}: field names {sorted(clash)} are reserved")
        cls.FIELDS = tuple(fields)
        symbols: list[str] = []
        for f in fields:
            for d in f.shape:
                if isinstance(d, str) and d not in symbols:
                    symbols.append(d)
        cls.SYMBOLS = tuple(symbols)
        cls.SCHEMA = f"{cls.__name__};" + ";".join(f.spec() for f in fields)
        digest = hashlib.blake2b(cls.SCHEMA.encode(), digest_size=8).digest()
        cls.SCHEMA_HASH = int.from_bytes(digest, "little")
        cls._layouts = {}
        other = REGISTRY.get(cls.SCHEMA_HASH)
        if other is not None and other.SCHEMA != cls.SCHEMA:  # pragma: no cover
            raise TypeError(f"schema hash collision between {other.__name__} and {cls.__name__}")
        REGISTRY[cls.SCHEMA_HASH] = cls

    def __init__(self, **values: Any) -> None:
        names = {f.name for f in self.FIELDS}
        unknown = set(values) - names
        if unknown:
            raise TypeError(
                f"{type(self).__name__}: unknown field(s) {sorted(unknown)}; "
                f"fields are {sorted(names)}"
            )
        self._values: dict[str, np.ndarray] | None = {}
        self._buf: bytes | bytearray | memoryview | None = None
        self._lay: Layout | None = None
        for f in self.FIELDS:
            if f.name in values:
                arr = np.asarray(values[f.name], dtype=f.dtype)
            elif self.SYMBOLS and any(isinstance(d, str) for d in f.shape):
                raise TypeError(f"{type(self).__name__}.{f.name} has dynamic shape: pass it")
            else:
                arr = np.zeros(f.concrete_shape({}), dtype=f.dtype)
            self._values[f.name] = arr  # type: ignore[index]
        self.seq = 0
        self.sim_ns = 0
        self.wall_ns = 0
        self._wire: bytes | None = None

    def __repr__(self) -> str:
        parts = ", ".join(f"{k}={v.dtype}{list(v.shape)}" for k, v in self._fields().items())
        return f"{type(self).__name__}(seq={self.seq}, sim_ns={self.sim_ns}, {parts})"

    def arrays(self) -> dict[str, np.ndarray]:
        """The field arrays by name (views, not copies)."""
        return dict(self._fields())

    def _fields(self) -> dict[str, np.ndarray]:
        v = self._values
        return self._views() if v is None else v

    def _views(self) -> dict[str, np.ndarray]:
        """Make the read-only field views of a decoded message (once)."""
        data, lay = self._buf, self._lay
        assert data is not None and lay is not None
        values: dict[str, np.ndarray] = {}
        for name, dtype, shape, off, count in lay.slots:
            arr = np.frombuffer(data, dtype, count, off)
            if len(shape) != 1:
                arr = arr.reshape(shape)
            if arr.flags.writeable:  # a bytearray or writable memoryview was decoded
                arr.flags.writeable = False
            values[name] = arr
        self._values = values
        return values

    # -- layout -------------------------------------------------------------------------

    @classmethod
    def layout(cls, dims: tuple[int, ...] = ()) -> Layout:
        """The byte layout for the given dynamic dimension values (cached)."""
        lay = cls._layouts.get(dims)
        if lay is not None:
            return lay
        if len(dims) != len(cls.SYMBOLS):
            raise BadSize(f"{cls.__name__} needs {len(cls.SYMBOLS)} dims, got {len(dims)}")
        named = dict(zip(cls.SYMBOLS, dims, strict=True))
        pos = _align(HEADER_SIZE + 4 * len(dims))
        slots = []
        for f in cls.FIELDS:
            shape = f.concrete_shape(named)
            count = 1
            for n in shape:
                count *= n
            slots.append(FieldSlot(f.name, f.dtype, shape, pos, count))
            pos = _align(pos + count * f.dtype.itemsize)
        lay = Layout(dims, tuple(slots), pos)
        if len(cls._layouts) < 64:
            cls._layouts[dims] = lay
        return lay

    def dims(self) -> tuple[int, ...]:
        """Values of the dynamic dimensions, read off the field arrays."""
        if not self.SYMBOLS:
            return ()
        if self._values is None:
            assert self._lay is not None
            return self._lay.dims
        found: dict[str, int] = {}
        for f in self.FIELDS:
            arr = self._values[f.name]
            if arr.ndim != len(f.shape):
                raise ValueError(
                    f"{type(self).__name__}.{f.name}: rank {arr.ndim}, schema shape {f.shape}"
                )
            for d, n in zip(f.shape, arr.shape, strict=True):
                if isinstance(d, str) and found.setdefault(d, n) != n:
                    raise ValueError(f"{type(self).__name__}: dim {d} is both {found[d]} and {n}")
        return tuple(found[s] for s in self.SYMBOLS)

    def nbytes(self) -> int:
        """Encoded size in [bytes]."""
        return self.layout(self.dims()).size

    # -- encode / decode ----------------------------------------------------------------

    def encode_into(self, buf: bytearray | memoryview, seq: int, sim_ns: int, wall_ns: int) -> int:
        """Write this message into `buf` (at least `nbytes()` long); return the size."""
        return Encoder(buf).encode(self, seq, sim_ns, wall_ns)

    def encode(self, seq: int = 0, sim_ns: int = 0, wall_ns: int = 0) -> bytes:
        """Encode into a new bytes object (convenience; publishers reuse one buffer)."""
        buf = bytearray(self.nbytes())
        self.encode_into(buf, seq, sim_ns, wall_ns)
        return bytes(buf)

    @classmethod
    def decode(cls, data: bytes | bytearray | memoryview) -> Self:
        """Decode `data`: check the header and size; fields are read-only views on `data`.

        From `bytes` (what both buses deliver) the views are made when a field is first
        read; from a bytearray or memoryview at once, since it might change size before.
        """
        magic, version, _flags, schema_hash, seq, sim_ns, wall_ns, size, ndims = read_header(data)
        if schema_hash != cls.SCHEMA_HASH:
            raise BadSchema(
                f"schema hash {schema_hash:016x} is not {cls.__name__} ({cls.SCHEMA_HASH:016x})"
            )
        if ndims != len(cls.SYMBOLS) or len(data) < HEADER_SIZE + 4 * ndims:
            raise BadSize(f"{cls.__name__}: {ndims} dims in header, schema has {len(cls.SYMBOLS)}")
        dims = struct.unpack_from(f"<{ndims}I", data, HEADER_SIZE) if ndims else ()
        lay = cls._layouts.get(dims) or cls.layout(dims)
        if size != lay.size or len(data) != lay.size:
            raise BadSize(
                f"{cls.__name__}: {len(data)} bytes (header says {size}), layout needs {lay.size}"
            )
        msg = cls.__new__(cls)
        msg._values = None  # views are made on first field access (`_views`)
        msg._buf, msg._lay = data, lay
        msg.seq, msg.sim_ns, msg.wall_ns = seq, sim_ns, wall_ns
        if type(data) is bytes:
            msg._wire = data
        else:  # a mutable buffer could be resized or released before a field is read
            msg._wire = None
            msg._views()
        return msg

    def wire(self) -> bytes | None:
        """The received buffer this message was decoded from (bytes only), else None."""
        return self._wire


class Encoder:
    """Encodes messages into one reused buffer through field views made once per layout.

    One copy per field, straight into the buffer; publishers keep one Encoder each. A
    message from `loan` has the buffer's own views as its fields: filling it in place is
    the only copy, and `encode` then writes the header alone.
    """

    def __init__(self, buf: bytearray | memoryview | None = None) -> None:
        self.buf: bytearray | memoryview = bytearray(0) if buf is None else buf
        self._key: tuple[type[Message], tuple[int, ...]] | None = None
        self._views: list[np.ndarray] = []
        self._names: list[str] = []
        self._layout: Layout | None = None
        self._owned = buf is None
        self._loaned: Message | None = None  # the newest loan of the current layout

    def _prepare(self, cls: type[Message], dims: tuple[int, ...]) -> Layout:
        lay = cls.layout(dims)
        if self._owned and len(self.buf) != lay.size:
            self.buf = bytearray(lay.size)
        elif len(self.buf) < lay.size:
            raise BadSize(f"{cls.__name__}: buffer of {len(self.buf)} bytes, needs {lay.size}")
        self._views = [
            np.frombuffer(self.buf, s.dtype, s.n, s.offset).reshape(s.shape) for s in lay.slots
        ]
        self._names = [s.name for s in lay.slots]
        self._key, self._layout = (cls, dims), lay
        self._loaned = None  # older loans no longer alias these views
        if dims:
            struct.pack_into(f"<{len(dims)}I", self.buf, HEADER_SIZE, *dims)
        return lay

    def loan(self, cls: type[M], dims: tuple[int, ...] = ()) -> M:
        """A message of `cls` whose field arrays are writable views into this buffer.

        Write the fields in place (e.g. render straight into `loan(Image, (h, w)).rgb`),
        then `encode` it: no field is copied. The views stay valid until the encoder is
        prepared for another type or dims; a stale loan is encoded by copy, never wrongly.
        """
        lay = self._layout
        if self._key != (cls, dims) or lay is None:
            lay = self._prepare(cls, dims)
        msg = cls.__new__(cls)
        msg._values = dict(zip(self._names, self._views, strict=True))
        msg.seq, msg.sim_ns, msg.wall_ns, msg._wire = 0, 0, 0, None
        msg._buf = msg._lay = None
        self._loaned = msg
        return msg

    def encode(self, msg: Message, seq: int, sim_ns: int, wall_ns: int) -> int:
        lay = self._layout
        if msg is self._loaned and lay is not None:  # its fields are the buffer: header only
            HEADER.pack_into(self.buf, 0, MAGIC, VERSION, 0, msg.SCHEMA_HASH, seq, sim_ns,
                             wall_ns, lay.size, len(lay.dims))  # fmt: skip
            return lay.size
        cls = type(msg)
        dims = msg.dims() if cls.SYMBOLS else ()
        if self._key != (cls, dims) or lay is None:
            lay = self._prepare(cls, dims)
        HEADER.pack_into(
            self.buf,
            0,
            MAGIC,
            VERSION,
            0,
            cls.SCHEMA_HASH,
            seq,
            sim_ns,
            wall_ns,
            lay.size,
            len(dims),
        )
        values = msg._fields()
        for name, view in zip(self._names, self._views, strict=True):
            arr = values[name]
            if arr is view:  # a loaned field, already in place
                continue
            if arr.shape != view.shape:
                raise ValueError(f"{cls.__name__}.{name}: shape {arr.shape}, schema {view.shape}")
            view[...] = arr
        return lay.size


def read_header(data: bytes | bytearray | memoryview) -> tuple[Any, ...]:
    """Parse and check the fixed header; raise a `WireError` naming what is wrong."""
    if len(data) < HEADER_SIZE:
        raise BadSize(f"{len(data)} bytes is shorter than the {HEADER_SIZE}-byte header")
    fields = HEADER.unpack_from(data, 0)
    if fields[0] != MAGIC:
        raise BadMagic(f"magic {fields[0]!r}, expected {MAGIC!r}")
    if fields[1] != VERSION:
        raise BadVersion(f"format version {fields[1]}, this build reads {VERSION}")
    if fields[2] != 0:
        raise BadFlags(f"flags {fields[2]:#06x}: reserved bits set, version {VERSION} uses none")
    return fields


def decode_any(data: bytes | bytearray | memoryview) -> Message:
    """Decode a buffer of any registered message type, chosen by its schema hash."""
    schema_hash = read_header(data)[3]
    cls = REGISTRY.get(schema_hash)
    if cls is None:
        raise BadSchema(f"unknown schema hash {schema_hash:016x}")
    return cls.decode(data)


def text(arr: np.ndarray) -> str:
    """A fixed-size bytes field (dtype 'S<n>') as a str."""
    return bytes(arr.item()).decode("utf-8", "replace")
