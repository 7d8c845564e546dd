"""Recordings: MCAP files written through an explicit lifecycle and read back, even when cut short.

A recording's messages carry ``log_time = publish_time = sensor time`` (ns) and ``sequence = frame
index``. Writers never touch the final path until ``close()``: they write ``NAME.partial`` beside it and
rename it when the file is complete, so an interrupted command never leaves half a file under the name.
Readers use the MCAP index when the file is whole and fall back to a sequential scan that keeps every
complete message when it is not (a killed writer, a truncated copy), saying how much was recovered.
"""

from __future__ import annotations

import hashlib
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from collections.abc import Callable

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from pipeline import codec
from pipeline.errors import PipelineError

LIBRARY = "pipeline"
_READ_ERRORS = (McapError, struct.error, EOFError, ValueError, OSError, MemoryError, KeyError)


class OutputExistsError(PipelineError):
    pass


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


def check_output(path: Path, force: bool) -> None:
    """Refuse to clobber: an existing output, or the partial file an interrupted run left behind
    (it holds everything that run recorded), needs ``--force``."""
    path = Path(path)
    if path.is_dir():
        raise OutputExistsError(f"{path} is a folder, not a recording file")
    if path.exists() and not force:
        raise OutputExistsError(f"{path} already exists; pass --force to overwrite it")
    partial = partial_path(path)
    if partial.exists() and not force:
        raise OutputExistsError(f"{partial} exists, left by an interrupted run (`pipeline inspect` reads it); "
                                f"move it away or pass --force to overwrite it")


def partial_path(path: Path) -> Path:
    return path.with_name(path.name + ".partial")


class RecordingWriter:
    """Writes one recording. Use as a context manager or call ``close()``/``abort()`` yourself.

    ``chunk_size`` bounds what a killed process can lose: the writer also flushes a chunk every
    ``flush_every`` frames so that a crash loses at most that many frames.
    """

    def __init__(self, path: Path, *, force: bool = False, chunk_size: int = 1 << 20,
                 flush_every: int = 200) -> None:
        self.path = Path(path)
        check_output(self.path, force)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = partial_path(self.path)
        self._file = open(self._tmp, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=LIBRARY)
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
        self._writer.add_message(self._channels[topic], log_time=log_time, data=data,
                                 publish_time=log_time if publish_time is None else publish_time,
                                 sequence=frame)
        if self._last_flushed_frame is None:
            self._last_flushed_frame = frame
        elif frame - self._last_flushed_frame >= self._flush_every:
            self._writer.flush()
            self._last_flushed_frame = frame

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})

    def add_attachment(self, name: str, media_type: str, data: bytes, t_ns: int = 0) -> None:
        self._writer.add_attachment(create_time=t_ns, log_time=t_ns, name=name, media_type=media_type,
                                    data=data)

    # -- lifecycle -------------------------------------------------------------------------
    def close(self) -> Path:
        """Finish the file and move it to its final name."""
        if not self._done:
            self._writer.finish()
            self._file.close()
            os.replace(self._tmp, self.path)
            self._done = True
        return self.path

    def abort(self, keep_partial: bool = False) -> Path | None:
        """Stop writing. With ``keep_partial`` the finished ``.partial`` file stays (and is returned)."""
        if self._done:
            return None
        self._done = True
        try:
            self._writer.finish()
        except Exception:  # a broken writer still leaves readable complete chunks
            pass
        self._file.close()
        if keep_partial:
            return self._tmp
        self._tmp.unlink(missing_ok=True)
        return None

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            kept = self.abort(keep_partial=issubclass(exc_type, KeyboardInterrupt))
            if kept is not None and isinstance(exc, KeyboardInterrupt):
                exc.args = (f"interrupted; what was recorded so far is in {kept}",)


@dataclass
class _Scan:
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    error: str = ""


def _scan(path: Path) -> _Scan:
    """Read every complete record from the start of the file until the first damaged one."""
    out = _Scan()
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, record_size_limit=1 << 31).records:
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
            out.error = type(exc).__name__
    return out


class Recording:
    """A recording opened for reading. ``recovery`` is a warning when the file was incomplete."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise PipelineError(f"{self.path}: no such recording")
        self.recovery: str | None = None
        self._scan: _Scan | None = None
        self.channels: dict[str, ChannelInfo] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self._sha256: str | None = None
        if not self._open_indexed():
            self._open_scanned()

    # -- opening ---------------------------------------------------------------------------
    def _open_indexed(self) -> bool:
        try:
            with open(self.path, "rb") as f:
                reader = make_reader(f)
                summary = reader.get_summary()
                if summary is None or summary.statistics is None:
                    return False
                stats = summary.statistics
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
        self.recovery = (f"{self.path} is incomplete (cut short or damaged): recovered {len(scan.messages)} "
                         f"complete messages on {len(scan.channels)} channels{upto}; later data is lost")

    # -- reading ---------------------------------------------------------------------------
    @property
    def complete(self) -> bool:
        return self.recovery is None

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[RawMessage]:
        """Messages in log-time order (ties keep file order), optionally only some topics."""
        wanted = None if topics is None else set(topics)
        if self._scan is not None:
            by_id = {cid: ch.topic for cid, ch in self._scan.channels.items()}
            for m in self._scan.messages:
                topic = by_id.get(m.channel_id)
                if topic is not None and (wanted is None or topic in wanted):
                    yield RawMessage(topic, m.sequence, m.log_time, m.publish_time, m.data)
            return
        if wanted is not None and not wanted:
            return
        with open(self.path, "rb") as f:
            reader = make_reader(f)
            it = reader.iter_messages(topics=None if wanted is None else sorted(wanted),
                                      log_time_order=True)
            for _schema, channel, m in it:
                yield RawMessage(channel.topic, m.sequence, m.log_time, m.publish_time, m.data)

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
        except (codec.CodecError, KeyError, TypeError) as exc:
            raise PipelineError(f"{self.path}: channel {topic} has an unusable schema: {exc}") from None

    def channel(self, topic: str) -> ChannelInfo:
        try:
            return self.channels[topic]
        except KeyError:
            known = ", ".join(sorted(self.channels)) or "none"
            raise PipelineError(f"{self.path}: no channel {topic} (channels: {known})") from None

    def attachments(self) -> list[AttachmentInfo]:
        if self._scan is not None:
            return [AttachmentInfo(a.name, a.media_type, a.data) for a in self._scan.attachments]
        with open(self.path, "rb") as f:
            return [AttachmentInfo(a.name, a.media_type, a.data) for a in make_reader(f).iter_attachments()]

    def sha256(self) -> str:
        if self._sha256 is None:
            h = hashlib.sha256()
            with open(self.path, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
            self._sha256 = h.hexdigest()
        return self._sha256
