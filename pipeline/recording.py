"""Recordings: MCAP files written through an explicit lifecycle and read back as chains, checked.

A recording's messages carry ``log_time = publish_time = sensor time`` (ns) and ``sequence = frame
index``. Writers never touch the final path until ``close()``: they write a temporary file of their own
(``pipeline.atomic``) and rename it when the file is complete; an interrupted command keeps what it
recorded as ``NAME.partial``, marked as interrupted.

**Layered recordings.** A run or replay writes only the channels it produces; its ``pipeline.parent``
record links the parent (path relative to the child, size, sha256 and the channels it inherits, i.e.
the parent's channels not replaced or dropped). :class:`Recording` opens a file and its whole chain and
reads it as the union, the child's channels winning, so every command reads layered and flat (old,
self-contained) recordings alike. A missing, moved or changed parent is a one-line error naming it.

**Integrity.** Every chunk read is checked against its CRC. A damaged chunk is reported with its byte
range and channels; what precedes it is still read (``strict``: refused). A file without a summary
(killed writer, truncated copy) is scanned sequentially, keeping every complete message.
"""

from __future__ import annotations

import hashlib
import heapq
import io
import json
import os
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, ChunkIndex, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from pipeline import codec
from pipeline.atomic import OutputExistsError, TempFile, check_output, os_error, partial_path, remove_stale_partial
from pipeline.errors import PipelineError

LIBRARY = "pipeline"
_READ_ERRORS = (McapError, struct.error, EOFError, ValueError, OSError, MemoryError, KeyError, zlib.error)
PARENT = "pipeline.parent"
INTERRUPTED = "pipeline.interrupted"
"""Metadata written into a recording kept after Ctrl-C, so it never reads as complete."""

__all__ = ["OutputExistsError", "check_output", "partial_path", "Recording", "RecordingWriter",
           "ChannelInfo", "RawMessage", "AttachmentInfo", "Damage"]


@dataclass(frozen=True)
class ChannelInfo:
    """One channel of a recording, with its schema record and statistics."""

    id: int
    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str
    metadata: dict[str, str]
    message_count: int = 0

    @property
    def schema(self) -> codec.SchemaDef:
        return codec.SchemaDef(self.schema_name, self.schema_encoding, self.schema_data)


@dataclass(frozen=True)
class RawMessage:
    topic: str
    frame: int
    log_time: int
    publish_time: int
    data: bytes


@dataclass(frozen=True)
class AttachmentInfo:
    name: str
    media_type: str
    data: bytes


@dataclass(frozen=True)
class Damage:
    """A chunk that failed its CRC or does not decompress: where it is and what it held."""

    path: Path
    start: int
    end: int
    topics: tuple[str, ...]
    reason: str
    from_time: int

    def text(self) -> str:
        return (f"{self.path}: damaged chunk at bytes {self.start}-{self.end} (channels "
                f"{', '.join(self.topics) or 'unknown'}): {self.reason}")


class RecordingWriter:
    """Writes one recording. Use as a context manager or call ``close()``/``abort()`` yourself.

    ``chunk_size`` bounds what a killed process can lose: the writer also flushes a chunk every
    ``flush_every`` frames so that a crash loses at most that many frames. Any write error (a full disk,
    a file-size limit) becomes one line naming the output, and the temporary file is removed.
    """

    def __init__(self, path: Path, *, force: bool = False, chunk_size: int = 1 << 20,
                 flush_every: int = 200) -> None:
        self.path = Path(path)
        check_output(self.path, force)
        self._force = force
        self._tmp = TempFile(self.path, binary=True)
        try:
            self._writer = Writer(self._tmp.file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
            self._writer.start(profile="", library=LIBRARY)
        except OSError as exc:
            self._tmp.discard()
            raise os_error(self.path, exc) from None
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._channels: dict[str, int] = {}
        self._flush_every = flush_every
        self._last_flushed_frame: int | None = None
        self._done = False

    # -- channels --------------------------------------------------------------------------
    def _schema_id(self, schema: codec.SchemaDef) -> int:
        key = (schema.name, schema.encoding, schema.data)
        if key not in self._schemas:
            self._schemas[key] = self._writer.register_schema(schema.name, schema.encoding, schema.data)
        return self._schemas[key]

    def add_channel(self, topic: str, schema: type | codec.SchemaDef, *,
                    message_encoding: str = codec.MESSAGE_ENCODING,
                    metadata: dict[str, str] | None = None) -> None:
        """Declare a channel, for a schema dataclass or a schema record copied from another file."""
        if topic in self._channels:
            raise ValueError(f"channel {topic} declared twice")
        sdef = schema if isinstance(schema, codec.SchemaDef) else codec.schema_for(schema)
        sid = self._schema_id(sdef) if sdef.encoding or sdef.data else 0
        self._channels[topic] = self._writer.register_channel(
            topic=topic, message_encoding=message_encoding, schema_id=sid, metadata=metadata or {})

    def has_channel(self, topic: str) -> bool:
        return topic in self._channels

    # -- messages --------------------------------------------------------------------------
    def write(self, topic: str, msg: Any, frame: int, t_ns: int) -> None:
        self.write_raw(topic, codec.encode(msg), frame, t_ns, t_ns)

    def write_raw(self, topic: str, data: bytes, frame: int, log_time: int,
                  publish_time: int | None = None) -> None:
        try:
            self._writer.add_message(self._channels[topic], log_time=log_time, data=data,
                                     publish_time=log_time if publish_time is None else publish_time,
                                     sequence=frame)
            if self._last_flushed_frame is None:
                self._last_flushed_frame = frame
            elif frame - self._last_flushed_frame >= self._flush_every:
                self._writer.flush()
                self._last_flushed_frame = frame
        except OSError as exc:
            raise os_error(self.path, exc) from None

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})

    def add_attachment(self, name: str, media_type: str, data: bytes, t_ns: int = 0) -> None:
        self._writer.add_attachment(create_time=t_ns, log_time=t_ns, name=name, media_type=media_type,
                                    data=data)

    # -- lifecycle -------------------------------------------------------------------------
    def close(self) -> Path:
        """Finish the file, fsync it and move it to its final name."""
        if not self._done:
            try:
                self._writer.finish()
            except OSError as exc:
                self._done = True
                self._tmp.discard()
                raise os_error(self.path, exc) from None
            self._done = True
            self._tmp.commit()
            if self._force:
                remove_stale_partial(self.path)
        return self.path

    def abort(self, keep_partial: bool = False) -> Path | None:
        """Stop writing. With ``keep_partial`` the finished file is kept (as ``NAME.partial`` when that
        name is free), marked as interrupted, and returned."""
        if self._done:
            return None
        self._done = True
        if keep_partial:
            try:
                self._writer.add_metadata(INTERRUPTED, {"reason": "interrupted before the run finished"})
                self._writer.finish()
            except Exception:  # a broken writer still leaves readable complete chunks
                pass
            return self._tmp.keep_as_partial()
        self._tmp.discard()
        return None

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            kept = self.abort(keep_partial=issubclass(exc_type, KeyboardInterrupt))
            if kept is not None and isinstance(exc, KeyboardInterrupt):
                exc.args = (f"what was recorded so far is in {kept}",)


@dataclass
class _Scan:
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    error: str = ""


def _scan(path: Path) -> _Scan:
    """Read every complete record from the start of the file until the first damaged one (chunk CRCs
    checked)."""
    out = _Scan()
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, record_size_limit=1 << 31, validate_crcs=True).records:
                if isinstance(rec, Message):
                    out.messages.append(rec)
                elif isinstance(rec, Channel):
                    out.channels[rec.id] = rec
                elif isinstance(rec, Schema):
                    out.schemas[rec.id] = rec
                elif isinstance(rec, Metadata):
                    out.metadata.append(rec)
                elif isinstance(rec, Attachment):
                    out.attachments.append(rec)
        except _READ_ERRORS as exc:
            out.error = f"{type(exc).__name__} at byte {f.tell()}"
    return out


def _clean(text: str) -> str:
    """A reason fit for one line of a terminal: no control characters."""
    return "".join(ch if ch.isprintable() else "?" for ch in text)[:200]


class McapFile:
    """One MCAP file, read alone (no chain): channels, metadata, attachments and CRC-checked messages."""

    def __init__(self, path: Path, *, strict: bool = False) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise PipelineError(f"{self.path}: no such recording")
        self.strict = strict
        self.incomplete: str | None = None
        self.damage: Damage | None = None
        self.total_messages = 0
        self.read_messages = 0
        self._scan: _Scan | None = None
        self._chunks: list[ChunkIndex] = []
        self._summary_channels: dict[int, Channel] = {}
        self.channels: dict[str, ChannelInfo] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self._sha256: str | None = None
        if not self._open_indexed():
            self._open_scanned()

    def _open_indexed(self) -> bool:
        try:
            with open(self.path, "rb") as f:
                reader = make_reader(f, validate_crcs=True)
                summary = reader.get_summary()
                if summary is None or summary.statistics is None:
                    return False
                stats = summary.statistics
                self.total_messages = stats.message_count
                self._summary_channels = dict(summary.channels)
                self._chunks = sorted(summary.chunk_indexes,
                                      key=lambda c: (c.message_start_time, c.chunk_start_offset))
                for cid, ch in summary.channels.items():
                    sch = summary.schemas.get(ch.schema_id)
                    self.channels[ch.topic] = ChannelInfo(
                        cid, ch.topic, sch.name if sch else "", sch.encoding if sch else "",
                        sch.data if sch else b"", ch.message_encoding, dict(ch.metadata),
                        stats.channel_message_counts.get(cid, 0))
                for md in reader.iter_metadata():
                    self.metadata[md.name] = dict(md.metadata)
        except _READ_ERRORS:
            self.channels.clear()
            self.metadata.clear()
            self._chunks = []
            return False
        return True

    def _open_scanned(self) -> None:
        scan = _scan(self.path)
        self._scan = scan
        scan.messages.sort(key=lambda m: m.log_time)
        counts: dict[int, int] = {}
        for m in scan.messages:
            counts[m.channel_id] = counts.get(m.channel_id, 0) + 1
        for cid, ch in scan.channels.items():
            sch = scan.schemas.get(ch.schema_id)
            self.channels[ch.topic] = ChannelInfo(
                cid, ch.topic, sch.name if sch else "", sch.encoding if sch else "", sch.data if sch else b"",
                ch.message_encoding, dict(ch.metadata), counts.get(cid, 0))
        for md in scan.metadata:
            self.metadata[md.name] = dict(md.metadata)
        if not scan.channels and not scan.metadata:
            raise PipelineError(f"{self.path}: not a readable MCAP recording ({scan.error or 'empty'})")
        frames = [m.sequence for m in scan.messages]
        upto = f", up to frame {max(frames)}" if frames else ""
        self.total_messages = self.read_messages = len(scan.messages)
        self.incomplete = (f"{self.path} is incomplete (cut short or damaged"
                           f"{': ' + scan.error if scan.error else ''}): recovered {len(scan.messages)} "
                           f"complete messages on {len(scan.channels)} channels{upto}; later data is lost")

    @property
    def interrupted(self) -> bool:
        return INTERRUPTED in self.metadata or self.path.name.endswith(".partial")

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[RawMessage]:
        """Messages in log-time order (ties keep file order), optionally only some topics. A damaged
        chunk ends the stream (``damage`` says where) or, when strict, raises."""
        wanted = None if topics is None else set(topics)
        if wanted is not None and not wanted:
            return
        if self._scan is not None:
            by_id = {cid: ch.topic for cid, ch in self._scan.channels.items()}
            for m in self._scan.messages:
                topic = by_id.get(m.channel_id)
                if topic is not None and (wanted is None or topic in wanted):
                    yield RawMessage(topic, m.sequence, m.log_time, m.publish_time, m.data)
            return
        by_id = {cid: ch.topic for cid, ch in self._summary_channels.items()}
        ids = None if wanted is None else {cid for cid, t in by_id.items() if t in wanted}
        chunks = [c for c in self._chunks if ids is None or ids & c.message_index_offsets.keys()]
        pending: list[tuple[int, int, int, RawMessage]] = []
        with open(self.path, "rb") as f:
            for chunk_index in chunks:
                while pending and pending[0][0] < chunk_index.message_start_time:
                    yield heapq.heappop(pending)[3]
                try:
                    records = self._read_chunk(f, chunk_index)
                except _READ_ERRORS as exc:
                    self._damaged(chunk_index, by_id, exc)
                    break
                for index, rec in enumerate(records):
                    if isinstance(rec, Message) and (ids is None or rec.channel_id in ids):
                        topic = by_id.get(rec.channel_id)
                        if topic is not None:
                            heapq.heappush(pending, (rec.log_time, chunk_index.chunk_start_offset, index,
                                                     RawMessage(topic, rec.sequence, rec.log_time,
                                                                rec.publish_time, rec.data)))
            while pending:
                yield heapq.heappop(pending)[3]

    @staticmethod
    def _read_chunk(f: Any, index: ChunkIndex) -> list[Any]:
        f.seek(index.chunk_start_offset + 1 + 8, io.SEEK_SET)
        chunk = Chunk.read(ReadDataStream(f))
        return breakup_chunk(chunk, validate_crc=True)

    def _damaged(self, index: ChunkIndex, by_id: dict[int, str], exc: BaseException) -> None:
        topics = tuple(sorted({by_id.get(cid, f"#{cid}") for cid in index.message_index_offsets}))
        reason = _clean(str(exc) or type(exc).__name__)
        if "crc" in reason.lower():
            reason = "its CRC does not match (the data changed after it was written)"
        damage = Damage(self.path, index.chunk_start_offset, index.chunk_start_offset + index.chunk_length,
                        topics, reason, index.message_start_time)
        if self.strict:
            raise PipelineError(damage.text() + " (--strict: refusing to read past it)")
        if self.damage is None or damage.start < self.damage.start:
            self.damage = damage

    def verify(self) -> list[Damage]:
        """Check every chunk of the file (CRC and decompression); the damaged ones."""
        found: list[Damage] = []
        if self._scan is not None:
            return found
        by_id = {cid: ch.topic for cid, ch in self._summary_channels.items()}
        with open(self.path, "rb") as f:
            for index in self._chunks:
                try:
                    self._read_chunk(f, index)
                except _READ_ERRORS as exc:
                    topics = tuple(sorted({by_id.get(c, f"#{c}") for c in index.message_index_offsets}))
                    found.append(Damage(self.path, index.chunk_start_offset,
                                        index.chunk_start_offset + index.chunk_length, topics,
                                        _clean(str(exc) or type(exc).__name__), index.message_start_time))
        return found

    def attachments(self) -> list[AttachmentInfo]:
        if self._scan is not None:
            return [AttachmentInfo(a.name, a.media_type, a.data) for a in self._scan.attachments]
        try:
            with open(self.path, "rb") as f:
                return [AttachmentInfo(a.name, a.media_type, a.data)
                        for a in make_reader(f, validate_crcs=True).iter_attachments()]
        except _READ_ERRORS as exc:
            raise PipelineError(f"{self.path}: an attachment is damaged ({_clean(str(exc))})") from None

    def sha256(self) -> str:
        if self._sha256 is None:
            self._sha256 = _file_sha256(self.path)
        return self._sha256


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def parent_link(parent: Recording, child_path: Path, inherits: Iterable[str], command: str) -> dict[str, str]:
    """The ``pipeline.parent`` record of a layered child: how to find its parent and check it."""
    rel = os.path.relpath(Path(parent.path).resolve(), Path(child_path).resolve().parent)
    return {"path": str(parent.path), "relpath": rel, "abspath": str(Path(parent.path).resolve()),
            "size": str(parent.path.stat().st_size),
            "sha256": parent.sha256(), "command": command, "layered": "1",
            "inherits": json.dumps(sorted(inherits)), "complete": "1" if parent.complete else "0"}


def _parent_mismatch(where: Path, link: dict[str, str]) -> tuple[str, str]:
    """Why ``where`` is not the parent ``link`` records ("" when it is: same size, then same sha256),
    and its sha256 when it was computed."""
    if not where.is_file():
        return "missing", ""
    size = where.stat().st_size
    if str(size) != link.get("size"):
        return f"{size} bytes, recorded {link.get('size')}", ""
    sha = _file_sha256(where)
    if sha != link.get("sha256"):
        return f"sha256 {sha[:12]}, recorded {link.get('sha256', '')[:12]}", sha
    return "", sha


def _recorded_absolute(link: dict[str, str]) -> Path | None:
    """The parent's absolute path when the child was made (``abspath``; older children: ``path`` if
    it was given absolute)."""
    for key in ("abspath", "path"):
        value = link.get(key, "")
        if value and Path(value).is_absolute():
            return Path(value)
    return None


class Recording:
    """A recording opened for reading with its whole chain of parents: one read API for every command.

    ``channels`` and ``messages`` are the union of the chain (the child's channels win); ``metadata``
    is the child's own (a run copies its parent's provenance records); ``attachments`` are the chain's,
    the child's winning by name. ``parent`` points a layered child at a moved parent. ``recovery`` is a
    warning when any file of the chain was incomplete or damaged; ``notes`` say how the chain was found
    when that was not as recorded (a parent read from its recorded absolute path). Commands say both.
    """

    def __init__(self, path: Path, *, parent: Path | None = None, strict: bool = False) -> None:
        self.path = Path(path)
        self.file = McapFile(self.path, strict=strict)
        self.strict = strict
        self.metadata: dict[str, dict[str, str]] = self.file.metadata
        self.parent: Recording | None = None
        self.inherited: set[str] = set()
        self._notes: list[str] = []
        link = self.metadata.get(PARENT, {})
        if link.get("layered") == "1":
            self.parent = self._open_parent(link, parent)
            try:
                inherits = set(json.loads(link.get("inherits", "[]")))
            except (json.JSONDecodeError, TypeError):
                raise PipelineError(f"{self.path}: its parent link lists unreadable channels") from None
            self.inherited = {t for t in inherits if t in self.parent.channels and t not in self.file.channels}
        elif parent is not None:
            raise PipelineError(f"--parent {parent}: {self.path} is self-contained (not layered on a parent)")
        self.channels: dict[str, ChannelInfo] = {}
        if self.parent is not None:
            self.channels.update({t: self.parent.channels[t] for t in sorted(self.inherited)})
        self.channels.update(self.file.channels)
        if strict:
            for rec in self.chain():
                found = rec.file.verify()
                if found:
                    raise PipelineError(found[0].text() + " (--strict: refusing a damaged recording)")

    def _open_parent(self, link: dict[str, str], override: Path | None) -> Recording:
        where = Path(override) if override is not None else self.path.parent / link.get("relpath", "")
        shown = f"{where}" if override is not None else f"{where} (recorded as {link.get('path', '?')})"
        hint = "; pass --parent PATH if it moved"
        problem, sha = _parent_mismatch(where, link)
        if problem and override is None:
            # The child moved without its parent: the parent may still be where it was recorded.
            recorded = _recorded_absolute(link)
            if recorded is not None and recorded != where.absolute():
                again, recorded_sha = _parent_mismatch(recorded, link)
                if not again:
                    self._notes.append(f"{self.path}: its parent is not at {where}; reading {recorded}, its "
                                       f"recorded absolute path (same size and sha256)")
                    problem, where, sha = "", recorded, recorded_sha
        if problem == "missing":
            raise PipelineError(f"{self.path}: its parent recording {shown} is missing{hint}")
        if problem:
            raise PipelineError(f"{self.path}: its parent {where} has changed ({problem}){hint}")
        rec = Recording(where, strict=self.strict)
        rec.file._sha256 = sha
        return rec

    # -- the chain -------------------------------------------------------------------------
    def chain(self) -> list[Recording]:
        """This recording and its parents, child first."""
        out: list[Recording] = [self]
        while out[-1].parent is not None:
            out.append(out[-1].parent)  # type: ignore[arg-type]
        return out

    def chain_paths(self) -> list[Path]:
        return [r.path for r in self.chain()]

    @property
    def notes(self) -> list[str]:
        """How the chain was found where that differs from the record, child first (one line each)."""
        return [n for r in self.chain() for n in r._notes]

    @property
    def layered(self) -> bool:
        return self.parent is not None

    @property
    def damage(self) -> Damage | None:
        found = [r.file.damage for r in self.chain() if r.file.damage is not None]
        return found[0] if found else None

    @property
    def recovery(self) -> str | None:
        notes = []
        for r in self.chain():
            if r.file.incomplete:
                notes.append(r.file.incomplete)
            elif r.file.interrupted:
                notes.append(f"{r.path} is partial (an interrupted run); it holds what was recorded before")
            if r.file.damage is not None:
                notes.append(r.file.damage.text() + "; read what precedes it")
        return "; ".join(notes) or None

    @property
    def complete(self) -> bool:
        return self.recovery is None

    def status(self) -> str:
        """``complete``, ``recovered N of M messages`` or ``partial (interrupted run)`` (after a full read
        such as ``time_ranges``, damage is known)."""
        for r in self.chain():
            if r.file.interrupted or r.file.incomplete:
                return "partial (interrupted run)" if r.file.interrupted or r.file._scan is not None else "partial"
        damaged = [r for r in self.chain() if r.file.damage is not None]
        if damaged:
            total = sum(r.file.total_messages for r in self.chain())
            got = sum(r.file.read_messages if r.file.damage is not None else r.file.total_messages
                      for r in self.chain())
            return f"recovered {got} of {total} messages"
        return "complete"

    # -- reading ---------------------------------------------------------------------------
    def messages(self, topics: Iterable[str] | None = None) -> Iterator[RawMessage]:
        """Messages of the chain in log-time order (a parent's first at equal times), optionally only
        some topics; reading stops at the first damaged chunk of any file of the chain."""
        wanted = None if topics is None else set(topics)
        own = sorted(t for t in self.file.channels if wanted is None or t in wanted)
        streams: list[Iterator[RawMessage]] = []
        if self.parent is not None:
            inherited = sorted(t for t in self.inherited if wanted is None or t in wanted)
            if inherited:
                streams.append(self.parent.messages(inherited))
        if own:
            streams.append(self._counted(self.file.messages(own)))
        merged = streams[0] if len(streams) == 1 else heapq.merge(*streams, key=lambda m: m.log_time)
        for m in merged:
            damage = self.damage
            if damage is not None and m.log_time >= damage.from_time:
                return
            yield m

    def _counted(self, it: Iterator[RawMessage]) -> Iterator[RawMessage]:
        if self.file._scan is not None:
            yield from it
            return
        for n, m in enumerate(it, start=1):
            self.file.read_messages = max(self.file.read_messages, n)
            yield m

    def time_ranges(self) -> dict[str, tuple[int, int]]:
        """First and last log time (ns) of each channel that has messages (reads every message)."""
        out: dict[str, tuple[int, int]] = {}
        for m in self.messages():
            start, end = out.get(m.topic, (m.log_time, m.log_time))
            out[m.topic] = (min(start, m.log_time), max(end, m.log_time))
        return out

    def decoder(self, topic: str) -> Callable[[bytes], Any]:
        """Protobuf decoder of one channel, built from the file's own schema record."""
        info = self.channel(topic)
        if info.message_encoding != codec.MESSAGE_ENCODING:
            raise PipelineError(f"{self.path}: channel {topic} is {info.message_encoding}-encoded; "
                                f"only protobuf channels can be decoded")
        try:
            return codec.decoder_for(info.schema_name, info.schema_encoding, info.schema_data)
        except Exception as exc:  # a garbage schema record: any parser error is the file's fault
            raise PipelineError(f"{self.path}: channel {topic} has an unusable schema record "
                                f"({_clean(type(exc).__name__ + ': ' + str(exc))})") from None

    def channel(self, topic: str) -> ChannelInfo:
        try:
            return self.channels[topic]
        except KeyError:
            known = ", ".join(sorted(self.channels)) or "none"
            raise PipelineError(f"{self.path}: no channel {topic} (channels: {known})") from None

    def own_attachments(self) -> list[AttachmentInfo]:
        return self.file.attachments()

    def attachments(self) -> list[AttachmentInfo]:
        own = self.file.attachments()
        if self.parent is None:
            return own
        names = {a.name for a in own}
        return own + [a for a in self.parent.attachments() if a.name not in names]

    def sha256(self) -> str:
        return self.file.sha256()


def flatten(rec: Recording, out_path: Path, *, force: bool = False, command: str = "") -> Path:
    """One self-contained file with every channel, message, metadata record and attachment of the
    chain (for sharing, Foxglove and ``rerun FILE.mcap``)."""
    out_path = Path(out_path)
    if any(_same_file(out_path, p) for p in rec.chain_paths()):
        raise PipelineError(f"{out_path} is part of the input chain of {rec.path}; refusing to overwrite it")
    with RecordingWriter(out_path, force=force) as out:
        for info in rec.channels.values():
            out.add_channel(info.topic, info.schema, message_encoding=info.message_encoding,
                            metadata=info.metadata)
        for name, data in rec.metadata.items():
            if name == PARENT:
                data = {**{k: v for k, v in data.items() if k not in ("layered", "inherits")},
                        "flattened": "1", "flattened_by": command}
            out.add_metadata(name, data)
        for att in rec.attachments():
            out.add_attachment(att.name, att.media_type, att.data)
        for m in rec.messages():
            out.write_raw(m.topic, m.data, m.frame, m.log_time, m.publish_time)
    return out_path


def _same_file(a: Path, b: Path) -> bool:
    try:
        return Path(a).resolve() == Path(b).resolve() or (Path(a).exists() and os.path.samefile(a, b))
    except OSError:
        return False


def in_chain(out_path: Path, rec: Recording) -> bool:
    """Whether writing ``out_path`` would overwrite a file ``rec`` reads (itself or a parent)."""
    return any(_same_file(out_path, p) for p in rec.chain_paths())
