"""One MCAP recording file, written per the storage contract in `common/mcap_format.py`.

- One channel per key: topic = the full key, message encoding `htd-wire/1`, the bus bytes
  unchanged; schema name = the message type name, encoding `htd-wire-schema/1`, data =
  `schema_bytes(cls)`; log_time = receive wall time [ns], publish_time = sim stamp [ns],
  sequence = the message's sequence number (truncated to uint32).
- Standard-schema copies (`standard.py`) on channels of their own, encoding `protobuf`.
- Chunked (zstd, lz4 or none) on a `CrashSafeFile`: readable after a crash up to the last
  completed chunk; `flush()` closes the chunk in progress.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any, Literal, cast

from mcap.writer import CompressionType, Writer

from common.mcap_format import MESSAGE_ENCODING, SCHEMA_ENCODING, schema_bytes
from common.wire import Message

from .sink import CrashSafeFile
from .standard import PROTOBUF, StandardCopy, file_descriptor_set

Compression = Literal["zstd", "lz4", "none"]
_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}
LIBRARY = "htd-recorder/1"


class RecordingFile:
    """An MCAP file being written. Any method may raise `OSError` (e.g. a full disk):
    the caller then calls `abandon()`, which keeps what was written readable."""

    def __init__(
        self,
        path: str | Path,
        chunk_size: int = 2 << 20,
        compression: Compression = "zstd",
        fsync: bool = False,
    ) -> None:
        self.path = Path(path)
        self._file = CrashSafeFile(self.path, fsync=fsync)
        self._mcap = Writer(
            cast(Any, self._file), chunk_size=chunk_size, compression=_COMPRESSION[compression]
        )
        self._schemas: dict[str, int] = {}  # schema name (and hash) -> id
        self._channels: dict[str, int] = {}  # topic -> channel id
        self.messages = 0
        self.closed = False
        try:
            self._mcap.start(profile="", library=LIBRARY)
        except OSError:  # nothing useful on disk: do not leave an empty file behind
            self.abandon()
            with contextlib.suppress(OSError):
                self.path.unlink()
            raise

    @property
    def size(self) -> int:
        """Bytes on disk so far (completed chunks and records) [bytes]."""
        return self._file.tell()

    def write(
        self, topic: str, cls: type[Message], data: bytes, log_ns: int, sim_ns: int, seq: int
    ) -> None:
        """One bus message, as received, on channel `topic` (the full key)."""
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channel(topic, cls.__name__, SCHEMA_ENCODING, MESSAGE_ENCODING, cls)
        self._mcap.add_message(ch, log_ns, data, sim_ns, seq & 0xFFFFFFFF)
        self.messages += 1

    def write_copy(
        self, copy: StandardCopy, pb_type: Any, log_ns: int, sim_ns: int, seq: int
    ) -> None:
        """A standard-schema copy of a bus message (protobuf class `pb_type`)."""
        ch = self._channels.get(copy.topic)
        if ch is None:
            ch = self._channel(copy.topic, copy.schema_name, PROTOBUF, PROTOBUF, pb_type)
        self._mcap.add_message(ch, log_ns, copy.payload, sim_ns, seq & 0xFFFFFFFF)
        self.messages += 1

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._mcap.add_metadata(name, data)

    def flush(self) -> None:
        """Close the chunk in progress and hand it to the kernel (and disk, with fsync)."""
        self._mcap.flush()

    def close(self) -> None:
        """Write the summary and footer and close: a complete, indexed MCAP file."""
        if self.closed:
            return
        self.closed = True
        try:
            self._mcap.finish()
        except BaseException:
            self._file.close(finished=False)
            raise
        self._file.close(finished=True)

    def abandon(self) -> None:
        """Close without finishing, after a failed write: the file stays readable
        (without a summary) up to the last completed write. Never raises OSError."""
        if self.closed:
            return
        self.closed = True
        with contextlib.suppress(OSError):
            self._file.close(finished=False)

    def _channel(
        self, topic: str, schema_name: str, schema_enc: str, msg_enc: str, source: Any
    ) -> int:
        wire = schema_enc == SCHEMA_ENCODING
        key = f"{schema_name}:{source.SCHEMA_HASH:016x}" if wire else schema_name
        sid = self._schemas.get(key)
        if sid is None:
            data = schema_bytes(source) if wire else file_descriptor_set(source)
            sid = self._schemas[key] = self._mcap.register_schema(schema_name, schema_enc, data)
        ch = self._channels[topic] = self._mcap.register_channel(topic, msg_enc, sid)
        return ch
