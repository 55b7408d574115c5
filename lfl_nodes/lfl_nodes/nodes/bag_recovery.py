"""bag_recover's core: a complete bag rebuilt from whatever a killed recording left (its storage
file read record by record, without metadata.yaml or the MCAP summary)."""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from pathlib import Path

from mcap.records import Channel, Message, Schema
from mcap.stream_reader import CRCValidationError, StreamReader

from lfl_nodes.nodes.bag_io import LFL_TOPICS, BagError, BagWriter, built_atomically, check_message_crcs, lfl_typestore


def _storage_messages(path: Path) -> Iterator[tuple[str, str, int, bytes]]:
    """(topic, msgtype, timestamp, raw) of every complete message in the bag's storage file, read
    without metadata.yaml or the MCAP summary (neither exists after a kill)."""
    if (db := path / f"{path.name}.db3").exists():
        # Each message's CRC is in its own transaction: a killed recording leaves none without one,
        # so a CRC that fails is a changed file, refused rather than rewritten with fresh CRCs.
        check_message_crcs(db)
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
        try:
            topics = {i: (n, t) for i, n, t in con.execute("SELECT id, name, type FROM topics")}
            for tid, ts, data in con.execute("SELECT topic_id, timestamp, data FROM messages ORDER BY id"):
                if tid not in topics:
                    raise BagError(db, f"a message on topic id {tid}, which the topics table does not hold")
                yield (*topics[tid], int(ts), bytes(data))
        except sqlite3.DatabaseError as e:
            raise BagError(db, f"unreadable sqlite3 database ({e})") from e
        finally:
            con.close()
        return
    if not (f := path / f"{path.name}.mcap").exists():
        raise BagError(path, f"no storage file ({path.name}.mcap or {path.name}.db3)")
    schemas, channels = {}, {}
    with f.open("rb") as fh:
        try:
            for rec in StreamReader(fh, validate_crcs=True).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec.name
                elif isinstance(rec, Channel):
                    channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ""))
                elif isinstance(rec, Message) and rec.channel_id in channels:
                    yield (*channels[rec.channel_id], int(rec.log_time), bytes(rec.data))
        except CRCValidationError as e:  # a complete chunk that was changed: not a torn tail
            raise BagError(f, f"a chunk fails its CRC, changed after it was written ({e})") from e
        except Exception:  # the torn tail of a killed recording: a partial record or chunk
            return


def recover_bag(src: Path | str, dst: Path | str, storage: str = "mcap") -> int:
    """Rebuild a complete bag at ``dst`` from whatever a killed recording left in ``src`` (like
    ``ros2 bag reindex`` and ``mcap recover``): every complete message, in order, with
    metadata.yaml. ``src`` is left untouched; nothing is left at ``dst`` on error. Returns the
    number of messages recovered."""
    src, dst = Path(src), Path(dst)
    if not src.is_dir():
        raise BagError(src, "no such bag directory")
    if dst.exists():
        raise BagError(dst, "output exists")
    store = lfl_typestore()
    msgs = list(_storage_messages(src))
    topics = {}
    for topic, msgtype, _, _ in msgs:
        if msgtype not in store.fielddefs:
            raise BagError(src, f"unknown message type {msgtype!r} on {topic}")
        topics[topic] = msgtype
    with built_atomically(dst, ".recover.") as tmp:
        with BagWriter(tmp, storage, topics or LFL_TOPICS) as w:
            for topic, _, ts, raw in msgs:
                w.write(topic, ts, raw)
    return len(msgs)
