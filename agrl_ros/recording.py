"""rosbag2 recordings (MCAP storage, format version 9, Jazzy typestore) written and read with ``rosbags``.

No rclpy here: the recorder node hands over CDR bytes exactly as received from DDS (``raw=True``
subscriptions), which is what rosbag2 stores, so ``ros2 bag play`` on a ROS install replays them.

Crash safety. rosbags' MCAP writer buffers messages into 1 MiB chunks and writes ``metadata.yaml`` only on
close, so a killed recorder would lose everything. :class:`BagWriter` therefore closes a chunk after every
message and flushes the file: each message is on disk (in the page cache, which survives the process) as
soon as ``write`` returns. A bag cut short that way has no summary, footer or metadata.yaml;
:func:`read_bag` then scans the MCAP records it holds, stops at the first incomplete one, and warns.
"""

from __future__ import annotations

import logging
import struct
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

log = logging.getLogger(__name__)
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
MCAP_MAGIC = b"\x89MCAP0\r\n"


class RecordingError(Exception):
    """A recording that cannot be read at all (not a bag, no MCAP file, bad magic)."""


class BagWriter:
    """Write chosen topics to a new rosbag2 directory; every message is flushed before ``write`` returns."""

    def __init__(self, path: str | Path, topics: dict[str, str]) -> None:
        """``topics``: full topic name → ROS type (``"std_msgs/msg/Float64MultiArray"``)."""
        self.path = Path(path)
        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._connections = {
            topic: self._writer.add_connection(topic, msgtype, typestore=TYPESTORE) for topic, msgtype in topics.items()
        }
        self.count = 0
        self._flush()  # schemas and channels on disk first: a bag killed before any message still opens

    def _flush(self) -> None:
        storage: Any = self._writer.storage
        if storage.chunk.bio.tell():
            storage.close_chunk()  # rosbags internals (0.11): one chunk per message is valid MCAP
        storage.bio.flush()

    def write(self, topic: str, timestamp_ns: int, data: bytes | memoryview) -> None:
        self._writer.write(self._connections[topic], int(timestamp_ns), data)
        self.count += 1
        self._flush()

    def close(self) -> None:
        """Write the summary, footer and metadata.yaml: a complete, indexed bag."""
        if self._writer.storage is not None:
            self._writer.close()

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class BagMessage:
    topic: str
    msgtype: str
    timestamp_ns: int
    data: bytes  # CDR, as on the wire

    def decode(self) -> Any:
        """The message as a rosbags dataclass (duck-compatible with rclpy's for msg_spec's decoders);
        RecordingError if the bytes are not a CDR ``msgtype`` (or the type is unknown)."""
        try:
            return TYPESTORE.deserialize_cdr(self.data, self.msgtype)
        except Exception as err:  # noqa: BLE001 - rosbags raises SerdeError, struct, Key and Index errors alike
            raise RecordingError(
                f"{self.topic} at {self.timestamp_ns} ns: undecodable {self.msgtype or 'untyped'} "
                f"CDR bytes ({type(err).__name__}: {err})"
            ) from None


def is_complete(path: str | Path) -> bool:
    """True when the bag was closed properly (metadata.yaml written)."""
    return (Path(path) / "metadata.yaml").is_file()


def read_bag(path: str | Path, topics: Sequence[str] | None = None) -> Iterator[BagMessage]:
    """Messages of a bag in recorded order (only ``topics`` if given; an empty list gives none).

    A bag with metadata.yaml is read through rosbags' Reader. A bag cut short by a crash (no metadata.yaml),
    or whose MCAP file the Reader cannot use although metadata.yaml is there (a file copied or cut after
    closing), is scanned record by record up to its last complete message, with a warning naming how much
    it held. Anything that is not a bag at all raises RecordingError.
    """
    path = Path(path)
    wanted = None if topics is None else set(topics)
    done = 0
    if is_complete(path):
        try:
            with Reader(path) as reader:
                conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
                # rosbags reads every topic when given no connections: a bag without the wanted topic has none
                for conn, timestamp, data in reader.messages(connections=conns) if conns else ():
                    yield BagMessage(conn.topic, conn.msgtype, timestamp, bytes(data))
                    done += 1
            return
        except Exception as err:  # noqa: BLE001 - ReaderError, yaml, KeyError...: all mean "scan it instead"
            log.warning(
                "%s: rosbags cannot read it (%s: %s); scanning its MCAP records instead", path, type(err).__name__, err
            )
    files = sorted(path.glob("*.mcap")) if path.is_dir() else [path]
    if not files or not files[0].is_file():
        raise RecordingError(f"{path}: no metadata.yaml and no .mcap file: not a rosbag2 recording")
    count, clean = 0, True
    for file in files:
        scan = _McapScan(file)
        for message in scan.messages():
            if wanted is None or message.topic in wanted:
                count += 1
                if count > done:  # what the Reader yielded before it failed is not yielded twice
                    yield message
        clean = clean and scan.clean
    log.warning(
        "%s was cut short (%s%s): read the %d messages it holds",
        path,
        "MCAP unreadable by rosbags" if is_complete(path) else "no metadata.yaml",
        "" if clean else ", last record incomplete",
        count,
    )


def bag_topics(path: str | Path) -> dict[str, str]:
    """Topic → type of every message in a bag (a full read: for error messages, not the hot path)."""
    return {m.topic: m.msgtype for m in read_bag(path)}


class _McapScan:
    """Sequential MCAP record scanner for unindexed, possibly truncated files (uncompressed chunks only,
    which is what :class:`BagWriter` writes; zstd/lz4 chunks from other writers are skipped with a warning)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.schemas: dict[int, str] = {}
        self.channels: dict[int, tuple[str, str]] = {}
        self.clean = True

    def messages(self) -> Iterator[BagMessage]:
        try:
            data = self.path.read_bytes()
        except OSError as err:
            raise RecordingError(f"{self.path}: cannot read: {err}") from None
        if not data.startswith(MCAP_MAGIC):
            raise RecordingError(f"{self.path}: not an MCAP file (bad magic)")
        try:
            yield from self._records(memoryview(data), len(MCAP_MAGIC), top=True)
        except (struct.error, UnicodeDecodeError, ValueError):
            self.clean = False  # a record whose fields do not fit its length: the file is torn or corrupt here

    def _records(self, buf: memoryview, pos: int, top: bool) -> Iterator[BagMessage]:
        end = len(buf)
        while pos < end:
            if end - pos < 9:
                self.clean = not top or bytes(buf[pos:]) == MCAP_MAGIC[: end - pos]
                return
            op, length = buf[pos], struct.unpack_from("<Q", buf, pos + 1)[0]
            body = pos + 9
            if body + length > end:
                self.clean = False  # the crash happened inside this record
                return
            rec = buf[body : body + length]
            if op == 0x03:  # schema: id u16, name, encoding, data
                sid = struct.unpack_from("<H", rec)[0]
                self.schemas[sid] = _string(rec, 2)[0]
            elif op == 0x04:  # channel: id u16, schema id u16, topic, message encoding, metadata
                cid, sid = struct.unpack_from("<HH", rec)
                topic, _ = _string(rec, 4)
                self.channels[cid] = (topic, self.schemas.get(sid, ""))
            elif op == 0x05:  # message: channel u16, sequence u32, log time u64, publish time u64, data
                cid, _, log_time = struct.unpack_from("<HIQ", rec)
                if cid in self.channels:
                    topic, msgtype = self.channels[cid]
                    yield BagMessage(topic, msgtype, log_time, bytes(rec[22:]))
            elif op == 0x06 and top:  # chunk: start u64, end u64, size u64, crc u32, compression, records
                _, _, size, crc = struct.unpack_from("<QQQI", rec)
                compression, at = _string(rec, 28)
                (nbytes,) = struct.unpack_from("<Q", rec, at)
                inner = rec[at + 8 : at + 8 + nbytes]
                if compression:
                    log.warning(
                        "%s: skipping a %s-compressed chunk (unsupported in a truncated bag)", self.path, compression
                    )
                elif crc and zlib.crc32(inner) != crc:
                    self.clean = False
                    return
                else:
                    yield from self._records(inner, 0, top=False)
            elif op == 0x0F or op == 0x02:  # data end / footer: the file was in fact complete
                return
            pos = body + length


def _string(buf: memoryview, at: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, at)
    return bytes(buf[at + 4 : at + 4 + n]).decode(), at + 4 + n
