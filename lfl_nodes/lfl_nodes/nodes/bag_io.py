"""rosbag2 bags of lfl topics, written and read with the ``rosbags`` library (no rosbag2 wheel).

The lfl_msgs types are registered in a rosbags typestore from the package's own installed .msg
files (one source of truth); their definitions are embedded in every bag. A message rosbags'
decoder refuses is read with rclpy's own (the bytes are Fast CDR's, which pads an empty float64
sequence to 8 bytes where rosbags does not) before it counts as bad. Any problem with a bag
raises ``BagError`` naming the bag and the problem.
"""

from __future__ import annotations

import functools
import importlib
import io
import os
import shutil
import sqlite3
import struct
import tempfile
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from mcap.records import Chunk
from rclpy.serialization import deserialize_message
from rosbags.rosbag2 import Reader, ReaderError, StoragePlugin, Writer, WriterError
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from lfl_nodes.nodes.common import (
    LEARNER_PROGRESS_TOPIC,
    OBSERVER_PROGRESS_TOPIC,
    REWARD_MODEL_TOPIC,
    TRAJECTORY_TOPIC,
)

LFL_TOPICS = {
    TRAJECTORY_TOPIC: "lfl_msgs/msg/TrajectoryChunk",
    LEARNER_PROGRESS_TOPIC: "lfl_msgs/msg/LearnerProgress",
    REWARD_MODEL_TOPIC: "lfl_msgs/msg/RewardModel",
    OBSERVER_PROGRESS_TOPIC: "lfl_msgs/msg/ObserverProgress",
}
STORAGE = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
# sqlite3 bags: the CRC32 of each message's data, by its id in rosbag2's messages table (an extra
# table, which rosbag2 and rosbags ignore). A bag another recorder wrote has none and is not checked.
CRC_TABLE = "lfl_message_crc"


class BagError(RuntimeError):
    def __init__(self, path: Path | str, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path, self.problem = str(path), problem


_TYPESTORE = None


def lfl_typestore():
    """The Jazzy typestore plus lfl_msgs, from the installed .msg files."""
    global _TYPESTORE  # built once per process: parsing the .msg files is the slow part
    if _TYPESTORE is None:
        store = get_typestore(Stores.ROS2_JAZZY)
        share = Path(get_package_share_directory("lfl_msgs")) / "msg"
        types = {}
        for f in sorted(share.glob("*.msg")):
            types.update(get_types_from_msg(f.read_text(), f"lfl_msgs/msg/{f.stem}"))
        store.register(types)
        _TYPESTORE = store
    return _TYPESTORE


class BagWriter:
    """Writes raw CDR messages of the lfl topics; close() (or the context manager) finalises it."""

    def __init__(self, path: Path | str, storage: str = "mcap", topics: dict[str, str] | None = None):
        if storage not in STORAGE:
            raise BagError(path, f"unknown storage {storage!r} (mcap or sqlite3)")
        self.path = Path(path)
        store = lfl_typestore()
        try:
            self.writer = Writer(self.path, version=9, storage_plugin=STORAGE[storage])
            self.writer.open()
        except WriterError as e:
            raise BagError(path, f"cannot create bag ({e})") from e
        self.connections = {
            topic: self.writer.add_connection(topic, msgtype, typestore=store)
            for topic, msgtype in (topics or LFL_TOPICS).items()
        }
        storage = self.writer.storage
        if hasattr(storage, "close_chunk"):
            storage.close_chunk = _with_chunk_crc(storage, storage.close_chunk)
        self.crcs = getattr(storage, "cursor", None)  # sqlite3: rosbag2's schema has no checksum; we add one
        if self.crcs is not None:
            self.crcs.execute(f"CREATE TABLE {CRC_TABLE} (message_id INTEGER PRIMARY KEY, crc32 INTEGER NOT NULL)")
        self.count = 0
        self.flushed = 0

    def write(self, topic: str, timestamp_ns: int, data: bytes) -> None:
        self.writer.write(self.connections[topic], timestamp_ns, data)
        if self.crcs is not None:  # in the message's transaction: a flushed message has its CRC
            self.crcs.execute(f"INSERT INTO {CRC_TABLE} VALUES(?, ?)", (self.crcs.lastrowid, zlib.crc32(data)))
        self.count += 1

    def flush(self) -> None:
        """Hand everything written so far to the OS, so that a recorder killed afterwards (even by
        SIGKILL, which skips close()) leaves it recoverable with ``bag_recovery.recover_bag``. rosbags has no
        public flush: its MCAP writer holds up to 1 MiB in a pending chunk and its sqlite3 writer
        one open transaction until close(), so this reaches into both."""
        if self.writer is None or self.flushed == self.count:
            return
        storage = self.writer.storage
        if hasattr(storage, "close_chunk"):
            if storage.chunk.bio.tell():
                storage.close_chunk()
            storage.bio.flush()
        else:
            storage.conn.commit()
        self.flushed = self.count

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _with_chunk_crc(storage, close_chunk):
    """rosbags' MCAP writer leaves each chunk's uncompressed_crc at 0 ("not computed"), so a value
    changed inside a bag is found by no reader. This fills it in once the chunk is written: the
    CRC32 of the chunk's uncompressed records, at byte 33 of the chunk record (opcode 1, length 8,
    start, end and size 8 each), as the MCAP spec defines it; rosbags' and mcap's readers check it."""

    def close() -> None:
        records = storage.chunk.bio.getvalue()
        start = storage.bio.tell()
        close_chunk()
        end = storage.bio.tell()
        storage.bio.seek(start + 33)
        storage.bio.write(struct.pack("<I", zlib.crc32(records)))
        storage.bio.seek(end)

    return close


def storage_file(path: Path) -> Path:
    """The bag's storage file when it has exactly one (what an error should name), else the bag."""
    files = sorted(path.glob("*.mcap")) + sorted(path.glob("*.db3"))
    return files[0] if len(files) == 1 else path


@dataclass
class BagMessage:
    topic: str
    msgtype: str
    timestamp: int
    raw: bytes
    source: Path | None = None  # the storage file it came from
    msgdef: str = ""  # the definition of msgtype the bag was recorded with ("": not known)
    index: int = -1  # its offset in the bag: the message's position among all of the bag's, in time order, from 0

    def decode(self, path):
        """Deserialise with the lfl typestore, or rclpy's Fast CDR reader where that refuses; BagError
        (naming the storage file and the message's offset) on bytes that neither decodes."""
        try:
            return lfl_typestore().deserialize_cdr(self.raw, self.msgtype)
        except Exception as e:  # rosbags raises assorted errors on bad CDR
            if (fast_cdr := _rclpy_decode(self.raw, self.msgtype)) is not None:
                return fast_cdr  # Fast CDR's padding of an empty float64 sequence, not a bad message
            # Never decoded with the bag's own definition: its bytes would then be replayed in a
            # layout no current subscriber reads.
            older = self.msgdef and self.msgdef != installed_msgdef(self.msgtype)
            why = f" (recorded with another definition of {self.msgtype}, e.g. an older lfl_msgs)" if older else ""
            problem = " ".join(str(e).split())  # one line, whatever the decoder said
            what = f"message {self.index} (a {self.msgtype} on {self.topic} at t={self.timestamp})"
            raise BagError(self.source or path, f"{what} does not decode{why} ({type(e).__name__}: {problem})") from e


def _rclpy_decode(raw: bytes, msgtype: str):
    """The message as rclpy (Fast CDR, which wrote it) reads it; None where it does not. Fast CDR
    checks every length against the buffer (nothing is allocated from a bad one) and prints why
    it refused to fd 2, which is silenced meanwhile: the caller's one error line says it."""
    cls = rclpy_type(msgtype)
    if cls is None:
        return None
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            return deserialize_message(raw, cls)
    except Exception:  # noqa: BLE001 - any refusal is the caller's BagError
        return None
    finally:
        os.dup2(saved, 2)
        os.close(saved)


@functools.cache
def rclpy_type(msgtype: str):
    """The generated rclpy class of e.g. ``lfl_msgs/msg/TrajectoryChunk``; None where it does not import."""
    pkg, _, name = msgtype.rpartition("/")
    try:
        return getattr(importlib.import_module(pkg.replace("/", ".")), name)
    except (ImportError, AttributeError, ValueError):
        return None


@functools.cache
def installed_msgdef(msgtype: str) -> str:
    """The definition of ``msgtype`` as this installation writes it into a bag."""
    return lfl_typestore().generate_msgdef(msgtype, ros_version=2)[0]


def read_bag(path: Path | str, topics: list[str] | None = None) -> Iterator[BagMessage]:
    """Messages in time order, undecoded. Refuses a bag without metadata.yaml, an unreadable or
    truncated storage file (a chunk whose CRC does not check), and message types that are not lfl's
    or Jazzy's. Every reader of a bag's contents goes through ``decoded_messages``."""
    path = Path(path)
    if not path.exists():
        raise BagError(path, "no such bag")
    if not (path / "metadata.yaml").exists():
        raise BagError(
            path, "missing metadata.yaml (not a rosbag2 bag, or the recording never closed: bag_recover rebuilds it)"
        )
    store = lfl_typestore()
    source = storage_file(path)
    try:
        with Reader(path) as reader:
            unknown = sorted({c.msgtype for c in reader.connections if c.msgtype not in store.fielddefs})
            if unknown:
                raise BagError(source, f"unknown message type(s) {unknown}")
            if source.suffix == ".db3":
                check_message_crcs(source)
            for index, (conn, timestamp, raw) in enumerate(reader.messages()):  # indexed over every topic
                if topics is None or conn.topic in topics:
                    yield BagMessage(conn.topic, conn.msgtype, timestamp, bytes(raw), source, conn.msgdef.data, index)
    except ReaderError as e:
        where = _crc_failure(source) if source.suffix == ".mcap" else ""
        raise BagError(source, f"unreadable: {where}" if where else f"unreadable ({e})") from e
    except BagError:
        raise
    except Exception as e:  # a truncated MCAP surfaces as assorted decoder errors
        raise BagError(source, f"unreadable, truncated or corrupt ({type(e).__name__}: {e})") from e


def _crc_failure(mcap_file: Path) -> str:
    """Where the first chunk of ``mcap_file`` whose CRC does not check is (its offset in the file)
    and both CRCs, as words for an error; "" where none is found. MCAP records are an opcode
    (1 byte) and a length (8), after the 8-byte magic; a chunk's opcode is 0x06."""
    from mcap.data_stream import ReadDataStream
    from mcap.stream_reader import CRCValidationError, get_chunk_data_stream

    try:
        with mcap_file.open("rb") as f:
            f.seek(8)
            while header := f.read(9):
                if len(header) < 9:
                    return ""
                opcode, length = struct.unpack("<BQ", header)
                at = f.tell() - 9
                if opcode == 0x02:  # the footer: no chunk after it
                    return ""
                if opcode != 0x06:
                    f.seek(length, 1)
                    continue
                content = f.read(length)
                chunk = Chunk.read(ReadDataStream(io.BytesIO(content)))
                try:
                    get_chunk_data_stream(chunk, validate_crc=True)
                except CRCValidationError as e:
                    return (f"the chunk at byte {at} ({length + 9} bytes) fails its CRC (stored {e.expected:#010x}, "
                            f"its records give {e.actual:#010x}): changed after it was written")  # fmt: skip
    except Exception:  # a torn file: the reader's own message stands alone
        return ""
    return ""


def check_message_crcs(db: Path) -> None:
    """Raise BagError naming the first message of the sqlite3 bag ``db`` whose data does not give
    its stored CRC32 (by its id, its row in the messages table), or that has none."""
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        if not con.execute("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = ?", (CRC_TABLE,)).fetchone():
            return
        rows = con.execute(f"SELECT m.id, m.data, c.crc32 FROM messages m LEFT JOIN {CRC_TABLE} c "
                           "ON c.message_id = m.id ORDER BY m.id")  # fmt: skip
        for message_id, data, crc in rows:
            if crc is None or zlib.crc32(data) != crc:
                why = "has no CRC" if crc is None else f"fails its CRC (stored {crc:#010x}, its data gives " \
                      f"{zlib.crc32(data):#010x}): changed after it was written"  # fmt: skip
                raise BagError(db, f"unreadable: the message with id {message_id} (its row in the messages table) "
                               f"{why}")  # fmt: skip
    finally:
        con.close()


def decoded_messages(path: Path | str, topics: list[str] | None = None) -> Iterator[tuple[BagMessage, object]]:
    """(message, decoded) of ``topics`` (None: all), in time order. Every message of the bag is
    decoded, on every topic, whichever are asked for: the first that does not raises BagError
    naming the storage file and the message's offset, so a reader that acts only after the last
    one (bag_info, bag_replay, bag_observer, bag_export do) refuses a bad bag whole, having done
    nothing with it."""
    for m in read_bag(path):
        msg = m.decode(path)
        if topics is None or m.topic in topics:
            yield m, msg


@contextmanager
def built_atomically(dst: Path | str, prefix: str) -> Iterator[Path]:
    """A directory path to build ``dst`` under, moved to ``dst`` only if the block succeeds:
    a failure leaves nothing at ``dst``. The path ends in dst's name (rosbags names the storage
    file after its directory)."""
    dst = Path(dst)
    tmp = Path(tempfile.mkdtemp(prefix=prefix, dir=dst.parent if dst.parent.exists() else None))
    try:
        yield tmp / dst.name
        shutil.move(str(tmp / dst.name), str(dst))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
