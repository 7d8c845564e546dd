"""``pipeline view``: show finished recordings in the rerun viewer, or save them as an .rrd file."""

from __future__ import annotations

from pathlib import Path

import click

from pipeline.errors import PipelineError


@click.command("view")
@click.argument("recordings", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--save", "save", type=click.Path(path_type=Path), help="Write an .rrd file instead of opening a viewer.")
@click.option("--connect", "connect", is_flag=False, flag_value="rerun+http://127.0.0.1:9876/proxy", default=None,
              metavar="URL", help="Stream to a running viewer [URL default: rerun+http://127.0.0.1:9876/proxy].")
@click.option("--force", is_flag=True, help="Overwrite an existing --save file.")
def command(recordings: tuple[Path, ...], save: Path | None, connect: str | None, force: bool) -> None:
    """Paint recordings (several: side by side, one entity root per file) in the rerun viewer."""
    from pipeline import viz

    targets: list[viz.Target] = []
    if save is not None:
        if save.suffix != ".rrd":
            raise PipelineError(f"--save {save}: the file must end in .rrd")
        targets.append(viz.Target("save", str(save)))
    if connect is not None:
        viz.parse_viz(f"connect={connect}")  # validates the URL
        targets.append(viz.Target("connect", connect))
    if not targets:
        if not viz.has_display():
            raise PipelineError("no display to open a viewer on (headless, CI or not a terminal); "
                                "pass --save FILE.rrd or --connect URL")
        targets.append(viz.Target("spawn"))
    result = viz.view_recordings(list(recordings), viz.VizSpec(tuple(targets)),
                                 lambda text: click.echo(f"warning: {text}", err=True), force=force)
    where = ", ".join(str(save) if t.kind == "save" else (t.value or "a new viewer") for t in targets)
    click.echo(f"painted {result.recordings} recording(s) to {where}: {result.entities} entities from "
               f"{result.messages} messages in {result.wall_s:.2f} s")
