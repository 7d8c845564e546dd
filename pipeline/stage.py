"""The stage contract: a stage declares its ports and parameters and keeps no hidden state.

The runner owns state, I/O and viewing. A stage is three pure methods:
``setup(params) -> ctx`` (build kernels, load weights), ``init(ctx) -> state`` and
``step(ctx, state, inputs) -> (state, {topic: message})``. Explicit state is what makes single-step
golden tests, checkpoints and byte-for-byte replay cheap.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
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
    """What a stage sees at one frame: its input messages (schema dataclasses) by topic."""

    frame: int
    timestamp: int
    messages: Mapping[str, Any]
    stage: str = ""

    def __getitem__(self, topic: str) -> Any:
        try:
            return self.messages[topic]
        except KeyError:
            raise StageError(f"stage {self.stage}: no message on {topic} at frame {self.frame}") from None

    def get(self, topic: str, default: Any = None) -> Any:
        return self.messages.get(topic, default)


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
