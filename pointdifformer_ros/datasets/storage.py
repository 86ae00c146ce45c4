"""rosbags' ROS 2 storage plugins, hardened for damaged files.

- :class:`ChecksummedWriter`: rosbags' writer, whose MCAP chunks carry the CRC-32 of their records
  (rosbags writes 0, "no checksum", so a chunk damaged later would read back without a word).
- :func:`salvage`: a reader whose MCAP and SQLite files are read as far as they are intact when
  their end is missing (a recording cut short, a copy truncated). rosbags refuses such a file whole
  ("File end magic is invalid", "database disk image is malformed"); here an MCAP file is scanned
  without its summary up to its last complete record, and an SQLite file is opened trusting its
  size over its header, its messages listed up to the first record on a missing page and each
  one's data read when it is reached. Each such file's ``damage`` says how much of it is left
  (:func:`damage_notes`).
"""
from __future__ import annotations

import os
import zlib
from contextlib import contextmanager
from typing import Any, Iterator

import apsw
from rosbags.rosbag2 import Writer
from rosbags.rosbag2.enums import StoragePlugin
from rosbags.rosbag2.reader import DirectoryReader
from rosbags.rosbag2.storage_mcap import McapReader, McapWriter
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Reader

_MCAP_FOOTER = 0x02
_RECORD_HEAD = 9  # op (1 byte) and record length (u64)
_CHUNK_CRC = _RECORD_HEAD + 24  # after the start time, end time and uncompressed size (u64 each)


class ChecksummedMcapWriter(McapWriter):
    """rosbags' MCAP writer with each chunk's ``uncompressed_crc`` filled in."""

    def close_chunk(self) -> None:
        crc = zlib.crc32(self.chunk.bio.getbuffer())
        start = self.bio.tell()
        super().close_chunk()
        end = self.bio.tell()
        self.bio.seek(start + _CHUNK_CRC)
        self.bio.write(crc.to_bytes(4, "little"))
        self.bio.seek(end)


class ChecksummedWriter(Writer):
    """rosbags' rosbag2 writer whose MCAP storage writes chunk checksums."""

    STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: ChecksummedMcapWriter}


class SalvagingMcapReader(McapReader):
    """An MCAP file that rosbags cannot open through its footer and summary is read without them,
    up to its last complete record (rosbags' own summary-less scan, checksums checked)."""

    damage: str | None = None

    def _open(self) -> None:
        try:
            super()._open()
        except Exception as exc:  # rosbags raises several unrelated types for a damaged end
            if not self.data_start:  # not even the header: nothing to salvage
                raise
            self._open_intact_part(" ".join(str(exc).split()) or type(exc).__name__)

    def _open_intact_part(self, why: str) -> None:
        """Index, count and describe the records before the damage (``why``: rosbags' complaint)."""
        assert self.bio is not None
        size = os.fstat(self.bio.fileno()).st_size
        self.data_end = self._intact_end(size)
        for table in (self.schemas, self.channels, self.chunks, self.connections):
            table.clear()
        self.statistics = None
        self.meta_scan()
        assert self.statistics is not None
        stats = self.statistics
        self.connections = [c._replace(msgcount=stats.channel_message_counts.get(c.id, 0)) for c in self.connections]
        count = stats.message_count
        self.metadata = self.metadata._replace(
            duration=stats.end_time - stats.start_time + 1 if count else 0,
            start_time=stats.start_time if count else 2**63 - 1,
            end_time=stats.end_time + 1 if count else 0, message_count=count)
        self.damage = (f"{self.path.name} is cut short or damaged at its end ({why}): read the {count} message(s) "
                       f"of its intact first {self.data_end:,} of {size:,} bytes; whatever followed is lost")

    def _intact_end(self, size: int) -> int:
        """Offset after the last complete top-level record (or of the footer)."""
        assert self.bio is not None
        offset = self.data_start
        while offset + _RECORD_HEAD <= size:
            self.bio.seek(offset)
            head = self.bio.read(_RECORD_HEAD)
            end = offset + _RECORD_HEAD + int.from_bytes(head[1:], "little")
            if head[0] == _MCAP_FOOTER or end > size:
                break
            offset = end
        return offset


@contextmanager
def _rows_as_found(rows: list[tuple[int, int, int]]) -> Iterator[None]:
    """SQLite connections opened meanwhile take the damaged file's pages as they are and see, as
    ``messages``, a temporary table (which SQLite resolves before the file's own) of the rows found
    there: (row id, topic id, timestamp), with the row id in place of the data. rosbags then counts
    and orders those rows without touching a missing page."""
    def hook(connection: apsw.Connection) -> None:
        connection.execute("PRAGMA writable_schema=ON")
        connection.execute("CREATE TEMP TABLE messages (id INTEGER PRIMARY KEY, topic_id INTEGER, timestamp INTEGER, "
                           "data INTEGER)")
        connection.executemany("INSERT INTO temp.messages VALUES (?, ?, ?, ?)", [(*r, r[0]) for r in rows])

    apsw.connection_hooks.append(hook)
    try:
        yield
    finally:
        apsw.connection_hooks.remove(hook)


class SalvagingSqlite3Reader(Sqlite3Reader):
    """An SQLite file shorter than its header says is read row by row as far as its pages go: the
    messages whose records are there are listed, each one's data is read when it is reached, and
    data on a missing page raises then (``database disk image is malformed``)."""

    damage: str | None = None

    def open(self) -> None:
        try:
            super().open()
        except Exception:  # rosbags' ReaderError; retried below only for a file cut short
            size, expected = self.path.stat().st_size, _sqlite_size(self.path)
            if expected is None or size >= expected:
                raise
            with _rows_as_found(self._rows_there()):
                super().open()
            self.damage = (f"{self.path.name} is cut short: {size:,} of the {expected:,} bytes its header gives are "
                           f"there, with the records of its first {self.metadata.message_count} message(s); "
                           f"the rest are lost")

    def _rows_there(self) -> list[tuple[int, int, int]]:
        """(row id, topic id, timestamp) of the messages up to the first record on a missing page."""
        connection = apsw.Connection(f"file:{self.path}?immutable=1",
                                     flags=apsw.SQLITE_OPEN_READONLY | apsw.SQLITE_OPEN_URI)
        rows: list[tuple[int, int, int]] = []
        try:
            connection.execute("PRAGMA writable_schema=ON")
            rows.extend(connection.execute("SELECT rowid, topic_id, timestamp FROM messages ORDER BY rowid"))
        except apsw.Error:
            pass  # the first record on a missing page: the rows before it are what is left
        finally:
            connection.close()
        return rows

    def messages(self, connections: Any, start: int | None = None, stop: int | None = None) -> Iterator[Any]:
        """rosbags' messages; of a damaged file, each one's data read from the file by its row id."""
        if self.damage is None:
            yield from super().messages(connections, start, stop)
            return
        assert self.dbconn is not None
        for connection, timestamp, rowid in super().messages(connections, start, stop):
            (data,) = self.dbconn.execute("SELECT data FROM main.messages WHERE rowid = ?", (rowid,)).fetchone()
            yield connection, timestamp, data


def _sqlite_size(path: Any) -> int | None:
    """The size an SQLite file's header gives it (page size x page count); None if it has no header."""
    with path.open("rb") as fh:
        header = fh.read(32)
    if len(header) < 32 or not header.startswith(b"SQLite format 3\x00"):
        return None
    page = int.from_bytes(header[16:18], "big")
    return (65536 if page == 1 else page) * int.from_bytes(header[28:32], "big")


_SALVAGING = {"mcap": SalvagingMcapReader, "sqlite3": SalvagingSqlite3Reader}
_BY_SUFFIX = {McapReader: SalvagingMcapReader, Sqlite3Reader: SalvagingSqlite3Reader}


def salvage(reader: Any) -> None:
    """Make an unopened rosbags AnyReader read its ROS 2 storage files with the salvaging readers."""
    for bag in reader.readers if reader.is2 else ():
        if isinstance(bag.storage, DirectoryReader):
            bag.storage.STORAGE_PLUGINS = _SALVAGING  # this reader's own plugins; rosbags' class is untouched
        elif type(bag.storage) in _BY_SUFFIX:
            bag.storage = _BY_SUFFIX[type(bag.storage)](bag.storage.path)


def damage_notes(reader: Any) -> list[str]:
    """What the salvaging readers of an opened AnyReader lost, one line per damaged file."""
    stores = [s for bag in (reader.readers if reader.is2 else ())
              for s in getattr(bag.storage, "storages", None) or [bag.storage]]
    return [s.damage for s in stores if getattr(s, "damage", None)]
