"""The live sink: watches a run frame by frame (``pipeline.runner.FrameSink``) and paints it.

Frames are buffered and painted a few at a time with the same columnar painters ``pipeline view`` uses:
one ``send_columns`` per entity per batch costs far less than one ``log`` per value, so a run slows by
little. A batch goes out every ``batch_s`` seconds (the viewer lags the run by at most that), or after
``batch_frames`` frames to bound memory; that only changes how rows are chunked, never which rows are
sent. The per-batch cost is ~0.5 ms per entity, so a fast run (200 frames/s) pays it once per ~100
frames and a slow one (10 frames/s) barely notices it. Any rerun failure during the run is
one warning, after which the run goes on unwatched.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from pipeline.viz import blueprint
from pipeline.viz.painters import Canvas, Painter, Style, make_painters, time_kind
from pipeline.viz.spec import VizSpec
from pipeline.viz.stream import Stream, Warn, open_stream, recording_id


class LiveSink:
    def __init__(self, spec: VizSpec, name: str, warn: Warn, *, batch_frames: int = 250,
                 batch_s: float = 0.5) -> None:
        self.spec = spec
        self.name = name
        self.warn = warn
        self.batch_frames = batch_frames
        self.batch_s = batch_s
        self.stream: Stream | None = None
        self.canvas: Canvas | None = None
        self.painters: dict[str, Painter] = {}
        self._buffer: dict[str, tuple[list[int], list[int], list[Any]]] = {}
        self._frames = 0
        self._last_send = 0.0
        self._closed = False

    # -- FrameSink --------------------------------------------------------------------------
    def open(self, channels: dict[str, type]) -> set[str]:
        try:
            self.stream = open_stream(self.spec, recording_id("run", self.name), self.warn)
        except Exception as exc:  # noqa: BLE001 - a viewer problem must never stop the run
            self.warn(f"viewer: {type(exc).__name__}: {exc}; going on without it")
            self.stream = None
        if self.stream is None:
            return set()
        self.painters = make_painters(channels, Style())
        self._last_send = time.perf_counter()
        return set(self.painters)

    def frame(self, frame: int, t_ns: int, messages: dict[str, Any]) -> None:
        if self.stream is None:
            return
        for topic, msg in messages.items():
            if topic in self.painters:
                frames, times, msgs = self._buffer.setdefault(topic, ([], [], []))
                frames.append(frame)
                times.append(t_ns)
                msgs.append(msg)
        self._frames += 1
        if self._frames >= self.batch_frames or time.perf_counter() - self._last_send >= self.batch_s:
            self._send()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.stream is None:
            return
        self._send()
        if self.stream is not None:
            self.stream.close(self.warn)

    def linger(self) -> None:
        """After the run: a hosted server stays up until Ctrl-C (see ``Stream.linger``)."""
        if self.stream is not None:
            self.stream.linger(self.warn)

    def shutdown(self) -> None:
        """After the run, without waiting: stop a hosted server."""
        if self.stream is not None:
            self.stream.shutdown()

    # -- painting ---------------------------------------------------------------------------
    def _send(self) -> None:
        assert self.stream is not None
        self._frames = 0
        self._last_send = time.perf_counter()
        if not self._buffer:
            return
        try:
            if self.canvas is None:
                first = min(times[0] for _f, times, _m in self._buffer.values())
                self.canvas = Canvas(self.stream.rec, time_kind(first))
            grew = False
            for topic in (t for t in self.painters if t in self._buffer):  # ground truth before the map
                frames, times, msgs = self._buffer[topic]
                paints = self.painters[topic].paint(np.array(frames), np.array(times), msgs)
                grew |= self.canvas.draw("", np.array(frames), np.array(times), paints)
            self._buffer.clear()
            if grew:
                self.stream.rec.send_blueprint(blueprint.build(self.canvas.views, {}), make_active=True,
                                               make_default=True)
        except Exception as exc:  # noqa: BLE001 - a viewer problem must never stop the run
            self.warn(f"viewer: painting failed ({type(exc).__name__}: {exc}); the run goes on without it")
            self._buffer.clear()
            try:
                self.stream.close(self.warn, timeout_s=2.0)
            finally:
                self.stream = None
