"""``pipeline synth``: render a procedural world along a route, with ground truth."""

from __future__ import annotations

from pathlib import Path

import click

from pipeline.errors import PipelineError

# pipeline.synth.ROUTE_NAMES, kept literal so --help stays instant
_ROUTES = ("carpark", "corridor", "figure8", "carpark-twin", "corridor-twice", "corridor-ring", "carpark-loops")


@click.command("synth")
@click.option("--route", type=click.Choice(_ROUTES), default="carpark", show_default=True,
              help="carpark: two decks, ramps, loops, halts; corridor: a narrow repetitive ring; "
                   "carpark-twin: two identical decks, multi-loop; corridor-twice: the ring twice; "
                   "corridor-ring: a building-sized ring twice; "
                   "carpark-loops: carpark-twin's loops on decks that differ; figure8: a figure-eight in one hall.")
@click.option("--frames", type=int, default=None,
              help="Frames to render [default: the whole route: carpark 1299, corridor 691, figure8 493, "
                   "carpark-twin 1434, corridor-twice 1322, corridor-ring 2523, carpark-loops 1434]. "
                   "Fewer are the route's first frames; more drive on round the closed route.")
@click.option("--seed", type=int, default=1, show_default=True, help="Textures and noise (not the route).")
@click.option("--cruise", type=float, default=None,
              help="Speed on the straights, metres per frame [default: the route's own: carpark routes 0.4, "
                   "corridor and corridor-twice 0.14, corridor-ring 0.18, figure8 0.35]. The route is the same; "
                   "its ramps fall on other frames, so pass the printed vo.key_points to `pipeline run`.")
@click.option("-o", "--output", type=click.Path(path_type=Path), required=True,
              help="Folder to write (frames, times.txt, groundtruth_tum.txt, groundtruth_kitti.txt, meta.json).")
@click.option("--force", is_flag=True, help="Replace a non-empty existing folder.")
def command(route: str, frames: int | None, seed: int, cruise: float | None, output: Path, force: bool) -> None:
    """Render a camera sequence of a procedural world with ground truth (deterministic for a seed)."""
    from pipeline.cli import _command_line, _cv_one_thread, _progress
    from pipeline.synth import make_sequence
    from pipeline.synth.writer import check_target, write_sequence

    _cv_one_thread()
    check_target(output, force)  # before building anything
    try:
        seq = make_sequence(route, frames, seed, cruise=cruise)
    except ValueError as exc:
        raise PipelineError(str(exc)) from None
    with _progress(seq.frames, f"synth {route}") as bar:
        res = write_sequence(seq, output, force=force, command=_command_line(), progress=bar)
    meta = res.meta
    ramps = ", ".join(f"{r['direction']} {r['frames'][0]}-{r['frames'][1]}" for r in meta["ramps"]) or "none"
    fps = res.frames / res.render_s if res.render_s > 0 else float("inf")
    plural = "s" if res.frames != 1 else ""
    click.echo(f"wrote {res.path}: {res.frames} frame{plural} {res.width}x{res.height} of route {route} (seed {seed}), "
               f"{meta['length_m']:.0f} m, ramps {ramps}, in {res.wall_s:.1f} s ({fps:.0f} frames/s rendering)")
    kp = meta["vo"]["key_points"]
    preset = f"synth-{route}"
    click.echo(f"next: pipeline ingest {output} --times {output}/times.txt --gt {output}/groundtruth_tum.txt "
               f"--gt-format tum; pipeline run REC --preset {preset}"
               + (f" (vo.key_points {kp} for these frames)" if kp else ""))
