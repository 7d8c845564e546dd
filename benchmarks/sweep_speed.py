"""Per-trial cost of a sweep against a full `pipeline run` of the same stages, on the demo's recordings.

Usage: python benchmarks/sweep_speed.py [DEMO_DIR] [--repeat 2]     (DEMO_DIR: made by `pipeline demo`,
default recordings/demo)

A trial replays only the stages it tunes from the recorded channels, then evaluates: timed here through
the sweep's own trial adapter (what a Ray worker runs, without Ray's scheduling). Against it, the full
run a user would otherwise repeat per parameter set: vo,vt,hdcn,gcn,expmap from the ingested images,
evaluated the same way. Rows:

* trial, expmap.* swept: replays expmap (vo, vt and the cells read as recorded);
* trial, vt.* swept: replays vt,hdcn,gcn,expmap (vo read as recorded);
* full run: vo,vt,hdcn,gcn,expmap from the ingested images (the root of the demo run's chain), with the
  parameters the demo run recorded.

Each is the best of ``--repeat`` (the host is shared) and includes writing the trial's recording and
evaluating it. Ray's own cost per sweep (start-up, scheduling) is printed by `pipeline sweep` itself.
"""

from __future__ import annotations

from _bench import REPO, best_of, print_table  # first: one thread per numeric library before numpy loads

import argparse
import tempfile
from pathlib import Path

from pipeline.sweep.trial import eval_metrics, run_trial


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("demo", nargs="?", type=Path, default=REPO / "recordings" / "demo")
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    learned = args.demo / "learned.mcap"
    if not learned.is_file():
        raise SystemExit(f"{learned} is absent: run `pipeline demo -o {args.demo}` first")
    from pipeline import config, provenance, registry
    from pipeline.cli import _cv_one_thread
    from pipeline.recording import Recording
    from pipeline.runner import run_stages

    demo_run = Recording(learned)
    raw = demo_run.chain()[-1]  # the ingested images
    recorded = provenance.stage_records(demo_run.metadata)
    names = ["vo", "vt", "hdcn", "gcn", "expmap"]
    staged = [(registry.get(n), config.params_from_json(registry.get(n).Params, n, recorded[n]["params"], {}))
              for n in names]
    _cv_one_thread()
    frames = Recording(learned).channels["/expmap/pose"].message_count
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "trial.mcap"
        cases = {
            "trial, expmap.* swept (replays expmap)": lambda: run_trial(
                learned, ["expmap"], {"expmap": {"template_threshold": 20.0}}, out, command="bench"),
            "trial, vt.* swept (replays vt,hdcn,gcn,expmap)": lambda: run_trial(
                learned, ["vt", "hdcn", "gcn", "expmap"], {"vt": {"match_threshold": 3.3}}, out, command="bench"),
        }

        def full() -> None:
            run_stages(raw, out, staged, command="bench", force=True)
            eval_metrics(out)

        times = {name: best_of(fn, args.repeat) for name, fn in cases.items()}
        times["full run: vo,vt,hdcn,gcn,expmap from the images"] = best_of(full, args.repeat)
    full_s = times["full run: vo,vt,hdcn,gcn,expmap from the images"]
    rows = [(name, f"{t:.2f}", "s", f"{full_s / t:.1f}x cheaper than the full run" if t < full_s else "")
            for name, t in times.items()]
    print_table(f"sweep per-trial cost, the demo ({frames} frames), best of {args.repeat}", rows)


if __name__ == "__main__":
    main()
