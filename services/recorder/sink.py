"""A write-only file that is a readable MCAP after every completed write.

`mcap.writer.Writer` writes a file front to back and adds the summary and footer only in
`finish()`; a file cut short by a crash has no footer, and the plain reader
(`mcap.reader.make_reader`) refuses it. This file object keeps a *rolling tail* instead:
every write lands at the logical end of the file together with a 50-byte tail
(DataEnd, a Footer with no summary, the closing magic) right after it, in one positioned
write. The next write starts where the tail starts and replaces it. So whenever the
process dies between two writes — SIGKILL, a crash, a full disk — the file on disk is a
valid MCAP without a summary, which readers read linearly up to the last completed
write. `close(finished=True)` (after `Writer.finish()`) cuts the tail off.

The writer writes each chunk and its message indexes as whole records, so "up to the last
completed write" means up to the last completed chunk. Data reaches the kernel at each
write (no user-space buffer); `fsync` makes `flush()` also wait for the disk (power loss).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Final

from mcap.data_stream import RecordBuilder
from mcap.records import DataEnd, Footer
from mcap.writer import MCAP0_MAGIC

log = logging.getLogger("htd.recorder")


def _tail() -> bytes:
    rb = RecordBuilder()
    DataEnd(data_section_crc=0).write(rb)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(rb)
    return bytes(rb.end()) + MCAP0_MAGIC


#: What follows the data after every write: DataEnd, Footer (no summary), magic.
TAIL: Final = _tail()


class CrashSafeFile:
    """Duck-typed binary stream for `mcap.writer.Writer` (write, tell, flush).

    Raises the `OSError` of a failed write after putting the tail back at the end of the
    last completed write, so that the file stays readable (e.g. on a full disk).
    """

    def __init__(self, path: str | Path, fsync: bool = False) -> None:
        self.path = Path(path)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self._pos = 0  # logical end: where the next write (and the tail) goes
        self._fsync = fsync
        self.closed = False

    def write(self, data: bytes | bytearray | memoryview) -> int:
        n = len(data)
        if n == 0:
            return 0
        try:
            self._write_at([data, TAIL], self._pos)
        except OSError:
            self._repair()
            raise
        self._pos += n
        return n

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        if self._fsync and not self.closed:
            os.fsync(self._fd)

    def close(self, finished: bool) -> None:
        """Close; `finished`: the writer wrote its own footer, so drop the rolling tail."""
        if self.closed:
            return
        self.closed = True
        try:
            if finished:
                os.ftruncate(self._fd, self._pos)
            if self._fsync:
                os.fsync(self._fd)
        finally:
            os.close(self._fd)

    def _write_at(self, parts: list[bytes | bytearray | memoryview], pos: int) -> None:
        total = sum(len(p) for p in parts)
        done = os.pwritev(self._fd, parts, pos)
        if done == total:
            return
        rest = memoryview(b"".join(parts))[done:]  # a short write: finish it byte-exact
        while rest:
            k = os.pwrite(self._fd, rest, pos + done)
            done += k
            rest = rest[k:]

    def _repair(self) -> None:
        """After a failed write: cut what it left and put the tail back at the logical end."""
        try:
            os.ftruncate(self._fd, self._pos)
            self._write_at([TAIL], self._pos)
        except OSError as e:  # pragma: no cover - the disk refused even 50 bytes
            log.error("%s: could not restore the file's tail: %s", self.path, e)
