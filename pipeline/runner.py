"""The frame loop: recorded channels in, stages in dependency order, a new recording out.

A run writes a *layered* recording: only the channels of the stages it runs, its provenance, and a
link to its parent (``recording.parent_link``); every reader sees the union of the chain. ``flat``
copies the parent's channels as well (one self-contained file). Frames are the clock: a frame is
processed when any stage's recorded (not produced-in-run) required input has a message at that frame.
A reader thread reads, decodes and decompresses ahead of the stages (image decoding releases the GIL),
and the runner hands each frame's decoded pixels to every stage that reads the image.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from pipeline import codec, provenance, registry
from pipeline.config import params_dict
from pipeline.errors import PipelineError
from pipeline.expmap_deltas import GraphDeltaEncoder
from pipeline.images import decode_gray
from pipeline.recording import RawMessage, Recording, RecordingWriter, in_chain, parent_link
from pipeline.stage import FrameInputs, StageError
from pipeline.topics import timing as timing_topic
from schemas import ALL_SCHEMAS, CompressedImage, ExpmapGraph, StageTiming

ProgressFn = Callable[[int], None]
_SCHEMA_BY_NAME = {cls.PROTO_NAME: cls for cls in ALL_SCHEMAS}
_PREFETCH = 32
"""Frames the reader thread may run ahead (bounded: memory stays flat on long recordings)."""
_DECODERS = 1
"""Image-decoding threads beside the stages. One: on 2 cores a second decoder made `vo` on 1,600 frames
only 6 % faster (661 vs 622 frames/s end to end) while the stages' own timings grew by 70 % (hdcn + gcn
0.337 vs 0.194 ms/frame on kitti07_f160: the decoders take the core the stages run on)."""


class FrameSink(Protocol):
    """Something that watches a run frame by frame (a live viewer). It never changes what is recorded.

    ``open`` gets every channel of the output whose message type is known (copied and produced) and
    returns the copied ones it wants decoded; ``frame`` gets, per frame, those messages plus the stage
    outputs and timings (the ``finish`` outputs come as one more call at the last frame); ``close`` is
    called once at the end, also when the run fails.
    """

    def open(self, channels: dict[str, type]) -> set[str]: ...

    def frame(self, frame: int, t_ns: int, messages: dict[str, Any]) -> None: ...

    def close(self) -> None: ...


@dataclass
class RunResult:
    path: Path
    frames: int
    wall_s: float
    stage_ms: dict[str, float] = field(default_factory=dict)
    replaced: list[str] = field(default_factory=list)
    dropped: list[str] = field(default_factory=list)
    parent_incomplete: str | None = None


def _group_by_frame(messages: Iterator[RawMessage]) -> Iterator[list[RawMessage]]:
    group: list[RawMessage] = []
    for m in messages:
        if group and m.frame != group[0].frame:
            yield group
            group = []
        group.append(m)
    if group:
        yield group


def _external_inputs(parent: Recording, staged: list[tuple[type, Any]], produced: set[str]
                     ) -> dict[str, type]:
    """Recorded topics the stages read, checked for presence and schema; errors list what is missing."""
    needed: dict[str, type] = {}
    missing: list[str] = []
    for cls, _ in staged:
        for port in cls.inputs:
            if port.topic in produced:
                continue
            info = parent.channels.get(port.topic)
            if info is None:
                if not port.optional:
                    missing.append(f"{port.topic} (for {cls.name})")
                continue
            if info.schema_name != port.schema.PROTO_NAME:
                raise PipelineError(f"{parent.path}: channel {port.topic} has schema {info.schema_name!r}; "
                                    f"stage {cls.name} reads {port.schema.PROTO_NAME}")
            needed[port.topic] = port.schema
    if missing:
        raise PipelineError(f"{parent.path} lacks input channels: {', '.join(missing)} "
                            f"(channels: {', '.join(sorted(parent.channels)) or 'none'})")
    return needed


def run_stages(parent: Recording, out_path: Path, staged: list[tuple[type, Any]], *, command: str,
               force: bool = False, progress: ProgressFn | None = None,
               stage_extra: dict[str, dict[str, str]] | None = None, sink: FrameSink | None = None,
               flat: bool = False, drop: set[str] | None = None, drop_stages: set[str] | None = None
               ) -> RunResult:
    """Run ``staged`` (stage class, params) over ``parent`` and write ``out_path``; ``sink`` watches.

    ``drop`` names parent channels the output must not inherit and ``drop_stages`` the stage records it
    must not carry (replay ``--only``: downstream results that would be stale)."""
    if in_chain(out_path, parent):
        raise PipelineError(f"{out_path} is a file of the input chain of {parent.path}; refusing to "
                            f"overwrite it (choose another output)")
    try:
        return _run(parent, Path(out_path), staged, command=command, force=force, progress=progress,
                    stage_extra=stage_extra, sink=sink, flat=flat, drop=set(drop or ()),
                    drop_stages=set(drop_stages or ()))
    finally:
        if sink is not None:
            sink.close()


@dataclass
class _Frame:
    frame: int
    t_ns: int
    current: dict[str, Any]
    shown: dict[str, Any]
    pixels: dict[str, Any]
    raw: list[RawMessage]


class _Reader:
    """Reads, groups by frame and decodes the parent's messages in a thread, ahead of the stages."""

    def __init__(self, parent: Recording, topics: set[str], externals: dict[str, type], clock: set[str],
                 watched: dict[str, type], keep_raw: set[str]) -> None:
        self.parent, self.topics, self.externals, self.clock = parent, topics, externals, clock
        self.watched, self.keep_raw = watched, keep_raw
        self.decoders = {t: parent.decoder(t) for t in set(externals) | set(watched)}
        self.images = {t for t, cls in externals.items() if cls is CompressedImage}
        self.queue: queue.Queue[Any] = queue.Queue(maxsize=_PREFETCH)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._work, name="pipeline-reader", daemon=True)
        # Image decoding (OpenCV releases the GIL) on its own worker, ahead of the stages, in frame order.
        self.pool = ThreadPoolExecutor(max_workers=_DECODERS, thread_name_prefix="pipeline-decode") \
            if self.images else None

    def __iter__(self) -> Iterator[_Frame]:
        self.thread.start()
        try:
            while True:
                item = self.queue.get()
                if item is None:
                    return
                if isinstance(item, BaseException):
                    raise item
                pixels = {t: f.result() for t, f in item.pixels.items()}
                item.pixels = {t: g for t, g in pixels.items() if g is not None}
                yield item
        finally:
            self.stop.set()
            if self.pool is not None:
                self.pool.shutdown(wait=False, cancel_futures=True)
            while self.thread.is_alive():
                try:
                    self.queue.get_nowait()
                except queue.Empty:
                    self.thread.join(0.05)

    def _put(self, item: Any) -> bool:
        while not self.stop.is_set():
            try:
                self.queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _work(self) -> None:
        try:
            seen: set[int] = set()
            for group in _group_by_frame(self.parent.messages(self.topics)):
                frame = group[0].frame
                if frame in seen:
                    raise PipelineError(f"{self.parent.path}: frame {frame} appears at two separate times; "
                                        f"frames must be in time order")
                seen.add(frame)
                if not self._put(self._decode_group(group)):
                    return
            self._put(None)
        except BaseException as exc:  # handed to the main thread, which raises it
            self._put(exc)

    def _decode_group(self, group: list[RawMessage]) -> _Frame:
        current: dict[str, Any] = {}
        shown: dict[str, Any] = {}
        pixels: dict[str, Any] = {}
        t_ns = group[0].log_time
        for m in group:
            if m.topic in self.externals and m.topic not in current:
                current[m.topic] = _decode(self.parent, self.externals[m.topic], self.decoders[m.topic], m)
                if m.topic in self.clock:
                    t_ns = m.log_time
                if m.topic in self.images and self.pool is not None:
                    pixels[m.topic] = self.pool.submit(decode_gray, current[m.topic].data)
            if m.topic in self.watched and m.topic not in shown:
                decoded = current.get(m.topic)  # decoded once for the stages, shown as it is
                shown[m.topic] = decoded if decoded is not None else _decode(
                    self.parent, self.watched[m.topic], self.decoders[m.topic], m)
        raw = [m for m in group if m.topic in self.keep_raw]
        return _Frame(group[0].frame, t_ns, current, shown, pixels, raw)


def _run(parent: Recording, out_path: Path, staged: list[tuple[type, Any]], *, command: str, force: bool,
         progress: ProgressFn | None, stage_extra: dict[str, dict[str, str]] | None, sink: FrameSink | None,
         flat: bool, drop: set[str], drop_stages: set[str]) -> RunResult:
    ordered = registry.order([cls for cls, _ in staged])
    params_of = _resolve_upstream(parent, {cls.name: p for cls, p in staged})
    produced = {p.topic for cls in ordered for p in cls.outputs} | {timing_topic(c.name) for c in ordered}
    externals = _external_inputs(parent, staged, produced)
    required = {cls.name: [p.topic for p in cls.inputs if p.topic in externals and not p.optional]
                for cls in ordered}
    clock_topics = {t for topics in required.values() for t in topics}
    if not clock_topics:
        raise PipelineError(f"stages {', '.join(c.name for c in ordered)} read no recorded channel "
                            f"of {parent.path}: nothing drives the frames")
    instances = {cls.name: cls() for cls in ordered}
    try:
        ctxs = {cls.name: instances[cls.name].setup(params_of[cls.name]) for cls in ordered}
    except (ValueError, OSError) as exc:
        raise PipelineError(f"stage setup failed: {exc}") from None
    states = {cls.name: instances[cls.name].init(ctxs[cls.name]) for cls in ordered}
    extra = {name: dict((stage_extra or {}).get(name, {})) for name in ctxs}
    for cls in ordered:
        # Optional hook: what a stage's setup resolved (backend, model sha256) goes into its record.
        hook = getattr(instances[cls.name], "provenance", None)
        if hook is not None:
            extra[cls.name].update(hook(ctxs[cls.name]))

    started = time.perf_counter()
    inherited = [info for info in parent.channels.values() if info.topic not in produced | drop]
    with RecordingWriter(out_path, force=force) as out:
        copied = inherited if flat else []
        for info in copied:
            out.add_channel(info.topic, info.schema, message_encoding=info.message_encoding,
                            metadata=info.metadata)
        for cls in ordered:
            for port in cls.outputs:
                out.add_channel(port.topic, port.schema, metadata={"stage": cls.name})
            out.add_channel(timing_topic(cls.name), StageTiming, metadata={"stage": cls.name, "timing": "1"})
        _write_metadata(out, parent, ordered, params_of, command, extra, flat=flat,
                        inherits=[i.topic for i in inherited], drop_stages=drop_stages)

        copied_topics = {info.topic for info in copied}
        # Map snapshots are recorded as what changed (linear growth); readers rebuild full graphs.
        encoders = {p.topic: GraphDeltaEncoder() for cls in ordered for p in cls.outputs if p.schema is ExpmapGraph}
        write = _encoded_writer(out, encoders)
        watched = _open_sink(sink, inherited, ordered)
        reader = _Reader(parent, set(externals) | set(watched) | copied_topics, externals, clock_topics,
                         watched, copied_topics)
        previous: dict[str, Any] = {}
        totals = {cls.name: 0.0 for cls in ordered}
        frames = 0
        last_frame, last_t = 0, 0
        for item in reader:
            frame, t_ns, current, shown = item.frame, item.t_ns, item.current, item.shown
            for m in item.raw:
                out.write_raw(m.topic, m.data, m.frame, m.log_time, m.publish_time)
            if not clock_topics & current.keys():
                if sink is not None and shown:
                    sink.frame(frame, t_ns, shown)
                continue
            outputs_now: dict[str, Any] = {}
            for cls in ordered:
                name = cls.name
                for topic in required[name]:
                    if topic not in current:
                        raise StageError(f"stage {name}: no message on {topic} at frame {frame}")
                view: dict[str, Any] = {}
                for port in cls.inputs:
                    source = previous if port.lag else {**current, **outputs_now}
                    if port.topic in source:
                        view[port.topic] = source[port.topic]
                t0 = time.perf_counter()
                states[name], result = instances[name].step(
                    ctxs[name], states[name], FrameInputs(frame, t_ns, view, name, item.pixels))
                dt_ms = (time.perf_counter() - t0) * 1e3
                totals[name] += dt_ms
                for port in cls.outputs:
                    if port.topic in result:
                        write(port.topic, result[port.topic], frame, t_ns)
                outputs_now.update(result)
                timing = StageTiming(frame, t_ns, name, dt_ms)
                out.write(timing_topic(name), timing, frame, t_ns)
                if sink is not None:
                    shown[timing_topic(name)] = timing
            if sink is not None:
                sink.frame(frame, t_ns, {**shown, **{t: outputs_now[t] for t in produced if t in outputs_now}})
            previous = {**current, **outputs_now}
            last_frame, last_t = frame, t_ns
            frames += 1
            if progress is not None:
                progress(1)
        if frames:
            final = _finish(ordered, instances, ctxs, states, write, last_frame, last_t, totals)
            if sink is not None and final:
                sink.frame(last_frame, last_t, final)
        wall = time.perf_counter() - started
        stage_ms = {n: (t / frames if frames else 0.0) for n, t in totals.items()}
        incomplete = parent.recovery
        summary = {"frames": str(frames), "wall_s": f"{wall:.3f}",
                   "stage_ms_per_frame": json.dumps({k: round(v, 4) for k, v in stage_ms.items()},
                                                    sort_keys=True)}
        if incomplete:
            # The parent was cut short or damaged: say so in the child, not only on the terminal.
            summary["parent_incomplete"] = incomplete
        out.add_metadata(provenance.RUN_SUMMARY, summary)
    dropped = sorted(drop & set(parent.channels))
    return RunResult(Path(out_path), frames, wall, stage_ms, sorted(produced & set(parent.channels)),
                     dropped, incomplete)


def _encoded_writer(out: RecordingWriter, encoders: dict[str, GraphDeltaEncoder]
                    ) -> Callable[[str, Any, int, int], None]:
    def write(topic: str, msg: Any, frame: int, t_ns: int) -> None:
        enc = encoders.get(topic)
        out.write(topic, enc.encode(msg) if enc is not None else msg, frame, t_ns)
    return write


def _finish(ordered: list[type], instances: dict[str, Any], ctxs: dict[str, Any], states: dict[str, Any],
            write: Callable[[str, Any, int, int], None], frame: int, t_ns: int, totals: dict[str, float]
            ) -> dict[str, Any]:
    """Optional stage hook ``finish(ctx, state) -> {topic: message}``, called once after the last frame.

    What it returns is written at the last frame's index and time (the experience map's final graph and
    corrected trajectory); its cost counts toward the stage's total but has no timing message.
    """
    written: dict[str, Any] = {}
    for cls in ordered:
        hook = getattr(instances[cls.name], "finish", None)
        if hook is None:
            continue
        t0 = time.perf_counter()
        result = hook(ctxs[cls.name], states[cls.name])
        totals[cls.name] += (time.perf_counter() - t0) * 1e3
        for port in cls.outputs:
            if port.topic in result:
                write(port.topic, result[port.topic], frame, t_ns)
                written[port.topic] = result[port.topic]
    return written


def _open_sink(sink: FrameSink | None, copied: list[Any], ordered: list[type]) -> dict[str, type]:
    """Tell the sink what the run writes; return the copied channels it wants decoded, with their types."""
    if sink is None:
        return {}
    known = {info.topic: _SCHEMA_BY_NAME[info.schema_name] for info in copied
             if info.schema_name in _SCHEMA_BY_NAME and info.message_encoding == codec.MESSAGE_ENCODING}
    produced = {p.topic: p.schema for cls in ordered for p in cls.outputs}
    produced.update({timing_topic(cls.name): StageTiming for cls in ordered})
    wanted = sink.open({**known, **produced})
    return {t: known[t] for t in sorted(wanted) if t in known}


def _decode(parent: Recording, schema: type, decoder: Callable[[bytes], Any], m: RawMessage) -> Any:
    try:
        return codec.from_proto(schema, decoder(m.data))
    except codec.CodecError as exc:
        raise PipelineError(f"{parent.path}: {m.topic} at frame {m.frame}: {exc}") from None


def _resolve_upstream(parent: Recording, params_of: dict[str, Any]) -> dict[str, Any]:
    """``params_of`` with every parameter that defaults to another stage's filled in (a ``Params`` with a
    ``resolved(upstream)`` method: ``vt.fov_deg`` is the VO's): from this run's parameters of that stage,
    else those the parent chain was made with. The recorded parameters are the resolved ones, so a replay
    uses the same numbers."""
    upstream: dict[str, Any] = {}
    for name, record in provenance.stage_records(parent.metadata).items():
        try:
            upstream[name] = json.loads(record.get("params", "{}"))
        except json.JSONDecodeError:
            continue  # a damaged record: that stage's defaults apply, as without it
    upstream.update({name: params_dict(p) for name, p in params_of.items()})
    out = dict(params_of)
    for name, params in params_of.items():
        resolve = getattr(params, "resolved", None)
        if resolve is not None:
            try:
                out[name] = resolve(upstream)
            except ValueError as exc:
                raise PipelineError(f"stage {name}: {exc}") from None
    return out


def _write_metadata(out: RecordingWriter, parent: Recording, ordered: list[type], params_of: dict[str, Any],
                    command: str, stage_extra: dict[str, dict[str, str]], *, flat: bool, inherits: list[str],
                    drop_stages: set[str]) -> None:
    out.add_metadata(provenance.RUN, provenance.run_record(command))
    parent_run = parent.metadata.get(provenance.RUN, {})
    if flat:
        out.add_metadata(provenance.PARENT, {"path": str(parent.path), "sha256": parent.sha256(),
                                             "command": parent_run.get("command", ""), "layered": "0",
                                             "complete": "1" if parent.complete else "0"})
    else:
        out.add_metadata(provenance.PARENT, parent_link(parent, out.path, inherits, parent_run.get("command", "")))
    rerun = {provenance.STAGE_PREFIX + cls.name for cls in ordered}
    gone = {provenance.STAGE_PREFIX + name for name in drop_stages}
    skip = {provenance.RUN, provenance.RUN_SUMMARY, provenance.PARENT} | rerun | gone
    for name, data in parent.metadata.items():
        if name not in skip and not name.startswith("pipeline.interrupted"):
            out.add_metadata(name, data)
    for cls in ordered:
        out.add_metadata(provenance.STAGE_PREFIX + cls.name,
                         provenance.stage_record(cls, params_of[cls.name], stage_extra.get(cls.name)))
    resolved: dict[str, Any] = {}
    attached: set[str] = set()
    # A layered child reads its parent's attachments through the chain; a flat one carries copies.
    for att in parent.attachments():
        if att.name == provenance.CONFIG_ATTACHMENT:
            try:
                resolved.update(json.loads(att.data))
            except (json.JSONDecodeError, UnicodeDecodeError):
                pass
        else:
            if flat:
                out.add_attachment(att.name, att.media_type, att.data)
            attached.add(att.name)
    for name in drop_stages:
        resolved.pop(name, None)
    # The weights themselves, so the recording replays where only the recording is (architecture:
    # provenance); a stage's record names them by sha256.
    for name, extra in stage_extra.items():
        sha, path = extra.get("model_sha256"), extra.get("weights")
        if sha and path and provenance.model_attachment_name(sha) not in attached:
            try:
                data = Path(path).read_bytes()
            except OSError as exc:
                raise PipelineError(f"stage {name}: cannot read its weights {path} to attach them: {exc}") from None
            out.add_attachment(provenance.model_attachment_name(sha), "application/x-npz", data)
            attached.add(provenance.model_attachment_name(sha))
    resolved.update({cls.name: params_dict(params_of[cls.name]) for cls in ordered})
    out.add_attachment(provenance.CONFIG_ATTACHMENT, "application/json",
                       json.dumps(resolved, sort_keys=True, indent=2).encode())
