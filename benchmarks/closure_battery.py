"""The loop-closure battery: every synthetic route and seed through the README's commands, both cell
backends, with and without templates, scored against ground truth; prints the README's tables.

Usage:
    python benchmarks/closure_battery.py [-o DIR] [--routes R,R] [--seeds 1,2,3,5] [--jobs 2]
                                         [--cruise M] [--replay] [--set expmap.NAME=VALUE ...]
                                         [--vo-set vo.NAME=VALUE ...]

Per route and seed, in DIR (default /tmp/closure-battery): ``pipeline synth``, ``ingest``, ``run --stages
vo`` (the route's preset), then four maps from that VO, ``vt,hdcn,gcn,expmap`` and ``hdcn,gcn,expmap``
with ``ann`` and with ``neuroslam``, each evaluated with ``pipeline eval --json``. Recordings already in
DIR are kept (delete DIR to start over). ``--set`` maps go to ``*-set.mcap`` beside the defaults'
(which stay as they are); ``--replay`` reruns only ``expmap`` on the four default maps into
``*-replay.mcap`` (layered on them; the other stages do not depend on its parameters, so the result is
what a whole run gives): the fast path when tuning ``--set expmap.*`` over every route at once.
``--vo-set`` passes parameters to every VO run instead: a VO variant, in a DIR of its own (DIR remembers
them and refuses a second set). The ingested images are reused too, so deleting a route's ``*-vo.mcap``
reruns its VO (and then its maps, once those are deleted) without rendering it again.
``--cruise M`` renders every route at M metres per frame on its straights (``pipeline synth --cruise``;
tags gain ``-cM``) and runs the VO with the ramp frames that rendering's ``meta.json`` gives. A route
and seed takes 1-3 minutes of one core for the whole chain, about 10 s replayed.

Prints one table row per route and seed (VO and map RMSE, map / VO, the oracle's / VO (``pipeline eval
--oracle``: the VO with a ground-truth closure at every revisit frame), closures and false ones, precision,
revisit recall, the no-template maps against the VO in % of path for both backends), the spread per
route, whether both backends gave the same map with templates, and the totals the goals are stated in.
"""

from __future__ import annotations

from _bench import REPO  # first: one thread per numeric library before numpy loads

import argparse
import json
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROUTES = ("carpark-twin", "carpark-loops", "corridor-twice", "corridor-ring", "figure8", "carpark", "corridor")
KINDS = {"map": ("vt,hdcn,gcn,expmap", "ann"), "map-ns": ("vt,hdcn,gcn,expmap", "neuroslam"),
         "novt": ("hdcn,gcn,expmap", "ann"), "novt-ns": ("hdcn,gcn,expmap", "neuroslam")}


def _pipeline() -> list[str]:
    exe = Path(sys.executable).with_name("pipeline")
    return [str(exe)] if exe.exists() else [sys.executable, "-c", "from pipeline.cli import main; main()"]


def _call(args: list[str], log: Path) -> None:
    with log.open("a") as out:
        res = subprocess.run([*_pipeline(), *args], stdout=out, stderr=subprocess.STDOUT, cwd=REPO)
    if res.returncode != 0:
        raise RuntimeError(f"pipeline {' '.join(args)} failed (exit {res.returncode}); see {log}")


def _backends(name: str) -> list[str]:
    return ["--set", f"hdcn.backend={name}", "--set", f"gcn.backend={name}"]


def route_seed(out: Path, route: str, seed: int, replay: bool, extra: list[str], cruise: float | None = None,
               vo_extra: tuple[str, ...] = ()) -> str:
    """Run (or replay) one route and seed into ``out`` (at the route's own speed, or ``cruise`` metres per
    frame, the VO with ``vo_extra`` as further arguments); returns its tag."""
    tag = f"{route}-s{seed}" + ("" if cruise is None else f"-c{cruise:g}")
    log = out / f"{tag}.log"
    preset = ["--preset", f"synth-{route}"]
    vo = out / f"{tag}-vo.mcap"
    if not vo.exists():
        images = out / f"{tag}.mcap"
        ramps_file = out / f"{tag}.ramps.json"  # the rendering's ramp frames, kept for a rerun of the VO alone
        if not images.exists() or (cruise is not None and not ramps_file.exists()):
            frames = out / tag
            if frames.exists():
                shutil.rmtree(frames)
            speed = [] if cruise is None else ["--cruise", repr(cruise)]
            _call(["synth", "--route", route, "--seed", str(seed), *speed, "-o", str(frames)], log)
            ramps_file.write_text(json.dumps(json.loads((frames / "meta.json").read_text())["vo"]["key_points"]))
            gt = ["--gt", str(frames / "groundtruth_tum.txt"), "--gt-format", "tum"]
            _call(["ingest", str(frames), "--times", str(frames / "times.txt"), *gt, "-o", str(images), "--force"], log)
            shutil.rmtree(frames)
        ramps = []
        if cruise is not None:  # the preset's ramp frames are those of the route's own speed
            key_points = json.loads(ramps_file.read_text())
            ramps = ["--set", f"vo.key_points=[{','.join(str(k) for k in key_points)}]"]
        _call(["run", str(images), *preset, "--stages", "vo", *ramps, *vo_extra, "-o", str(vo)], log)
    for kind, (stages, backend) in KINDS.items():
        # The defaults' maps are kept as {tag}-{kind}.mcap; runs with --set go beside them, so a later run
        # without --set never reuses a map made with other parameters.
        base = out / f"{tag}-{kind}.mcap"
        if not base.exists():
            _call(["run", str(vo), *preset, "--stages", stages, *_backends(backend), "-o", str(base)], log)
        rec = base
        if replay:
            rec = out / f"{tag}-{kind}-replay.mcap"
            _call(["run", str(base), *preset, "--stages", "expmap", "-o", str(rec), "--force", *extra], log)
        elif extra:
            rec = out / f"{tag}-{kind}-set.mcap"
            _call(["run", str(vo), *preset, "--stages", stages, *_backends(backend), "-o", str(rec), "--force", *extra],
                  log)
        oracle = ["--oracle"] if kind == "map" else []  # the VO's alone: the same for every kind
        _call(["eval", str(rec), "--json", str(out / f"{tag}-{kind}.json"), "--force", *oracle], log)
    return tag


def _rows(path: Path) -> tuple[dict, dict]:
    rows = json.loads(path.read_text())
    return ([r for r in rows if r["trajectory"] == "vo"][0], [r for r in rows if r["trajectory"] == "expmap"][0])


def report(out: Path, tags: list[str]) -> None:
    print("| route, seed | frames / path | VO RMSE m (%) | map RMSE m (%) | x VO | oracle x VO | closures (false) "
          "| precision | revisit recall | no `vt`: map % - VO %, ann / neuroslam |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    spread: dict[str, list[float]] = {}
    closures = false = runs = 0
    worst_novt, differ = -1e9, []
    for tag in tags:
        vo, m = _rows(out / f"{tag}-map.json")
        _, mn = _rows(out / f"{tag}-map-ns.json")
        novt = [_rows(out / f"{tag}-{k}.json")[1]["rmse_pct"] - vo["rmse_pct"] for k in ("novt", "novt-ns")]
        x = m["rmse_m"] / vo["rmse_m"]
        bound = m.get("oracle")
        ox = "--" if not bound else f"{bound['rmse_m'] / bound['vo_rmse_m']:.2f}"
        spread.setdefault(tag.rsplit("-s", 1)[0], []).append(x)
        for run in (m, mn):
            runs += 1
            closures += run["closures"] or 0
            false += run["false_closures"] or 0
        worst_novt = max(worst_novt, *novt)
        if abs(m["rmse_m"] - mn["rmse_m"]) > 5e-4 or m["closures"] != mn["closures"]:
            differ.append(tag)
        prec = "--" if not m["closures"] else f"{m['closure_precision']:.3f}"
        rec = "--" if m["revisit_recall"] is None else f"{m['revisit_recall']:.2f}"
        print(f"| {tag} | {vo['frames']} / {vo['path_length_m']:.0f} m | {vo['rmse_m']:.2f} ({vo['rmse_pct']:.2f}) "
              f"| {m['rmse_m']:.2f} ({m['rmse_pct']:.2f}) | {x:.2f} | {ox} | {m['closures']} ({m['false_closures']}) "
              f"| {prec} "
              f"| {rec} | {novt[0]:+.2f} / {novt[1]:+.2f} |")
    print()
    for route, xs in spread.items():
        print(f"{route}: map / VO {min(xs):.2f}-{max(xs):.2f} over {len(xs)} seeds")
    print(f"with vt: {runs} maps, {closures} closures, {false} false; ann and neuroslam maps "
          + ("identical on every route and seed" if not differ else f"differ on {', '.join(differ)}"))
    print(f"without vt: worst map {worst_novt:+.2f} % of the path against the VO")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-o", "--output", type=Path, default=Path("/tmp/closure-battery"))
    ap.add_argument("--routes", default=",".join(ROUTES))
    ap.add_argument("--seeds", default="1,2,3,5")
    ap.add_argument("--jobs", type=int, default=2, help="route/seed pairs at once (each runs one process at a time)")
    ap.add_argument("--cruise", type=float, default=None,
                    help="render every route at this speed on its straights, metres per frame")
    ap.add_argument("--replay", action="store_true", help="rerun only expmap on the recorded maps")
    ap.add_argument("--set", action="append", default=[], metavar="STAGE.NAME=VALUE", help="passed to every map run")
    ap.add_argument("--vo-set", action="append", default=[], metavar="vo.NAME=VALUE",
                    help="passed to every VO run (DIR remembers them: a DIR's VO recordings are reused)")
    a = ap.parse_args()
    out = a.output.resolve()
    out.mkdir(parents=True, exist_ok=True)
    extra = [x for s in a.set for x in ("--set", s)]
    vo_extra = tuple(x for s in a.vo_set for x in ("--set", s))
    # The VO recordings in DIR are reused, so DIR must not mix VOs made with different parameters.
    marker = out / "vo-set.json"
    made = json.loads(marker.read_text()) if marker.exists() else ([] if any(out.glob("*-vo.mcap")) else None)
    if made is not None and made != a.vo_set:
        sys.exit(f"{out} holds VO recordings made with --vo-set {made or 'none'}; use another -o")
    marker.write_text(json.dumps(a.vo_set))
    pairs = [(r, int(s)) for r in a.routes.split(",") for s in a.seeds.split(",")]
    with ThreadPoolExecutor(max_workers=max(1, a.jobs)) as pool:
        futures = [pool.submit(route_seed, out, r, s, a.replay, extra, a.cruise, vo_extra) for r, s in pairs]
        tags = []
        for (r, s), f in zip(pairs, futures):
            tags.append(f.result())
            print(f"done {r} seed {s}", file=sys.stderr)
    report(out, tags)


if __name__ == "__main__":
    main()
