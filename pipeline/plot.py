"""Top-down trajectory plot (the paper's Fig. 4-5 (D)): ground truth and aligned estimates, one frame.

matplotlib is an optional extra, imported only when a plot is asked for.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.atomic import save_figure
from pipeline.errors import PipelineError

AXIS_NAMES = "xyz"
FORMATS = (".png", ".pdf", ".svg")


@dataclass(frozen=True)
class Curve:
    """One line: ``xyz`` (N x 3, metres, in the ground truth's frame) and how to draw it."""

    label: str
    xyz: np.ndarray
    kind: str  # "gt", "vo" or "expmap"
    group: int = 0
    """Runs get one colour each: their VO dashed, their experience map solid."""


def ground_plane(xyz: np.ndarray) -> tuple[int, int]:
    """The two axes a top-down view keeps: the ground truth's two widest, in axis order (KITTI's
    camera frame has y down, so it keeps x and z; an odometry frame with z up keeps x and y)."""
    spread = np.ptp(np.asarray(xyz), axis=0)
    drop = int(np.argmin(spread))
    keep = [i for i in range(3) if i != drop]
    return keep[0], keep[1]


def check_plot_path(path: Path) -> None:
    """Refuse, before any work is done, a plot that cannot be written: unknown suffix, no matplotlib."""
    if Path(path).suffix.lower() not in FORMATS:
        raise PipelineError(f"--plot {path}: the file name must end in {', '.join(FORMATS)}")
    _matplotlib()


def _matplotlib() -> tuple[type, type]:
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise PipelineError("--plot needs matplotlib: pip install -e '.[plot]'") from None
    return FigureCanvasAgg, Figure


TRUE_CLOSURE_COLOUR = "tab:green"
FALSE_CLOSURE_COLOUR = "tab:red"


def plot_topdown(path: Path, curves: list[Curve], title: str,
                 segments: list[tuple[np.ndarray, bool]] | None = None) -> tuple[str, str]:
    """Draw ``curves`` top-down into ``path`` (PNG, PDF or SVG by suffix); returns the axes drawn.

    ``segments`` are loop closures, each a (2, 3) pair of ends in the curves' frame and whether ground
    truth confirms it: true ones green, false ones red (thicker, drawn last so they are not hidden)."""
    path = Path(path)
    check_plot_path(path)
    canvas_cls, figure_cls = _matplotlib()
    gts = [c for c in curves if c.kind == "gt"]
    if not gts:
        raise PipelineError("nothing to plot: no ground truth")
    a, b = ground_plane(np.concatenate([c.xyz for c in gts]))
    fig = figure_cls(figsize=(7.0, 6.0), dpi=120)
    canvas_cls(fig)
    ax = fig.add_subplot(1, 1, 1)
    colours = ["tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange", "tab:brown", "tab:pink",
               "tab:olive", "tab:cyan", "tab:gray"]
    for c in curves:
        if c.kind == "gt":
            style = {"color": "black", "linewidth": 2.0, "linestyle": "-"}
        else:
            style = {"color": colours[c.group % len(colours)], "linewidth": 1.2 if c.kind == "vo" else 1.6,
                     "linestyle": "--" if c.kind == "vo" else "-"}
        ax.plot(c.xyz[:, a], c.xyz[:, b], label=c.label, **style)
    for ok in (True, False):
        ends = [seg for seg, t in (segments or []) if t == ok]
        for i, seg in enumerate(ends):
            ax.plot(seg[:, a], seg[:, b], color=TRUE_CLOSURE_COLOUR if ok else FALSE_CLOSURE_COLOUR,
                    linewidth=0.8 if ok else 1.4, alpha=0.8,
                    label=(f"{'true' if ok else 'false'} closures ({len(ends)})" if i == 0 else None))
    start = gts[0].xyz[0]
    ax.plot([start[a]], [start[b]], marker="o", color="black", linestyle="none", label="start")
    ax.set_xlabel(f"{AXIS_NAMES[a]} (m)")
    ax.set_ylabel(f"{AXIS_NAMES[b]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, linewidth=0.4, alpha=0.5)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    try:
        save_figure(fig, path)
    except (OSError, ValueError) as exc:
        raise PipelineError(f"--plot {path}: cannot write the figure ({exc})") from None
    return AXIS_NAMES[a], AXIS_NAMES[b]
