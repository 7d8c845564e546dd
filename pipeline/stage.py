"""The stage contract: a stage declares its ports and parameters and keeps no hidden state.

The runner owns state, I/O and viewing. A stage is three pure methods:
``setup(params) -> ctx`` (build kernels, load weights), ``init(ctx) -> state`` and
``step(ctx, state, inputs) -> (state, {topic: message})``. Explicit state is what makes single-step
golden tests, checkpoints and byte-for-byte replay cheap.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

from pipeline.errors import PipelineError


class StageError(PipelineError):
    """A stage cannot go on: missing or malformed input, named by topic and frame."""


@dataclass(frozen=True)
class Port:
    """A channel a stage reads or writes.

    ``lag=1`` reads the previous frame's message (feedback, e.g. templates reading last frame's cell
    states); only lagged edges may close a cycle. ``optional`` inputs may be absent.
    """

    topic: str
    schema: type
    lag: int = 0
    optional: bool = False


@dataclass(frozen=True)
class FrameInputs:
    """What a stage sees at one frame: its input messages (schema dataclasses) by topic, and the
    decoded pixels of its image inputs (decoded once per frame by the runner)."""

    frame: int
    timestamp: int
    messages: Mapping[str, Any]
    stage: str = ""
    pixels: Mapping[str, Any] = field(default_factory=dict)

    def __getitem__(self, topic: str) -> Any:
        try:
            return self.messages[topic]
        except KeyError:
            raise StageError(f"stage {self.stage}: no message on {topic} at frame {self.frame}") from None

    def get(self, topic: str, default: Any = None) -> Any:
        return self.messages.get(topic, default)

    def gray(self, topic: str) -> Any:
        """The image on ``topic`` as read-only 8-bit grayscale (the runner's decode, or one made here
        when a stage is stepped directly); a clear error naming the stage and frame if it does not
        decode."""
        gray = self.pixels.get(topic)
        if gray is None:
            from pipeline.images import decode_gray

            image = self[topic]
            gray = decode_gray(image.data)
            if gray is None:
                raise StageError(f"stage {self.stage}: the {image.format or 'unknown'} image at frame "
                                 f"{self.frame} cannot be decoded")
        return gray


class Stage(Protocol):
    name: ClassVar[str]
    VERSION: ClassVar[int]
    Params: ClassVar[type]
    inputs: ClassVar[tuple[Port, ...]]
    outputs: ClassVar[tuple[Port, ...]]

    def setup(self, params: Any) -> Any: ...

    def init(self, ctx: Any) -> Any: ...

    def step(self, ctx: Any, state: Any, inputs: FrameInputs) -> tuple[Any, dict[str, Any]]: ...

    # Optional hooks, looked up with getattr by the runner:
    #   provenance(ctx) -> dict[str, str]   extra fields of the stage's record (backend, model sha256)
    #   finish(ctx, state) -> {topic: msg}   messages written once after the last frame, at its index
