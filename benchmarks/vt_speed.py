"""Speed of the visual templates on KITTI 07 (480x270), single thread, against the NeuroSLAM port.

Usage: python benchmarks/vt_speed.py [--data DIR] [--timing FILE] [--repeat N] [--recall DIR]

The PNG files are decoded into memory once, so neither file-system nor decode time is measured
(the port's components.vt excludes loading too). Each figure is the best of N repeats, the least
noisy estimate on a shared machine. Rows:

* the whole 160-frame sequence, templates growing from 0 to 129 (the port's own run, timing.json);
* one frame against a fixed bank of 129 and of 1,000 stored templates (the frame matches, so the
  bank does not grow while it is timed);
* the fixed cost (crop, resize, patch normalisation) and the matching cost per stored template, both as
  ``step`` matches (a float32 screen, then the exact float64 score of the few possible winners) and
  for the exact float64 pass over every template.

* one frame against 1,000 and 10,000 templates with the exact search and with the screened one
  (``search="screened"``, the default: a descriptor ranking, then the exact score of 32 + 8 templates);
* with ``--recall DIR`` (a folder of frames, e.g. ``pipeline synth --route carpark``'s): both searches run
  over the whole sequence and the frames where their decisions differ (template id, created or not) are
  counted: the screened search's recall loss.

The port's cost at 1,000 templates has no measurement; the spec's model (reference/neuroslam.md
section b, "Cost": about 25 ms plus 0.28 ms per template) is printed for it.
"""

from __future__ import annotations

from _bench import SHARED, best_of, png_blobs  # first: sets the thread limits before numpy loads

import argparse
import json
import sys
from functools import partial
from pathlib import Path

import cv2
import numpy as np

from stages import visual_templates as vtm

DEFAULT_DATA = SHARED / "data" / "kitti07_f160" / "image_0_480x270"
DEFAULT_TIMING = SHARED / "reference" / "openneuroslam_kitti07" / "timing.json"
PORT_FIXED_MS = 25.0
PORT_PER_TEMPLATE_MS = 0.28


def _bank(kernels: vtm.VtKernels, norm: list[np.ndarray], n: int) -> vtm.TemplateBank:
    """A bank of n templates cycled from the sequence's normalised frames (plus a small offset per
    cycle, so no two are equal)."""
    state = vtm.init_state(kernels, capacity=n)
    store = state.store
    for i in range(n):
        store.append(i, norm[i % len(norm)] + 1e-4 * (i // len(norm)), np.zeros(5))
    decay = np.zeros(n)
    first = np.ones(n, dtype=bool)
    return vtm.TemplateBank(store, n, decay, first, 0, n)


def _recall(folder: Path) -> list[tuple[str, str, str]]:
    """Both searches over a whole sequence: frames whose decision differs, and each run's cost."""
    import time

    images = [cv2.imdecode(b, cv2.IMREAD_GRAYSCALE) for b in png_blobs(folder)]
    out: dict[str, list[tuple[int, bool]]] = {}
    rows = []
    for search in ("exact", "screened"):
        k = vtm.build_kernels(vtm.VisualTemplateParams(search=search), images[0].shape)
        state = vtm.init_state(k)
        t0 = time.perf_counter()
        decisions = []
        for img in images:
            state, r = vtm.step(k, state, img)
            decisions.append((r.template_id, r.created))
        ms = 1e3 * (time.perf_counter() - t0) / len(images)
        out[search] = decisions
        rows.append((f"{folder.name}: whole sequence, search={search}, templates 0 -> {state.count}", f"{ms:.2f}",
                     "ms/frame"))
    first = next((i for i, (a, b) in enumerate(zip(out["exact"], out["screened"], strict=True)) if a != b), None)
    same = sum(a == b for a, b in zip(out["exact"], out["screened"], strict=True))
    rows.append((f"{folder.name}: frames decided as the exact search does (first difference: "
                 f"{'none' if first is None else first})", f"{same}/{len(images)}", "frames"))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="folder of 480x270 PNG frames")
    parser.add_argument("--timing", type=Path, default=DEFAULT_TIMING,
                        help="the port's timing.json (components.vt.mean_ms)")
    parser.add_argument("--repeat", type=int, default=5, help="repeats; the best is reported")
    parser.add_argument("--recall", type=Path, help="folder of frames to compare the two searches on")
    args = parser.parse_args(argv)
    if args.repeat < 1:
        parser.error("--repeat must be >= 1")

    cv2.setNumThreads(1)
    blobs = png_blobs(args.data)
    if not blobs:
        print(f"no PNG files in {args.data}", file=sys.stderr)
        return 2
    images = [cv2.imdecode(b, cv2.IMREAD_GRAYSCALE) for b in blobs]
    n = len(images)

    rows: list[tuple[str, str, str]] = []
    port_ms: float | None = None
    port_templates: int | None = None
    if args.timing.is_file():
        timing = json.loads(args.timing.read_text())
        port_ms = float(timing["components"]["vt"]["mean_ms"])
        port_templates = int(timing.get("num_vt", 0)) or None

    for label, values in (("MATLAB defaults", {}), ("port settings", {"patch_std": "population",
                                                                      "precision": "float32"})):
        params = vtm.VisualTemplateParams(**values)
        kernels = vtm.build_kernels(params, images[0].shape)
        counts: list[int] = []

        def sequence(kernels: vtm.VtKernels = kernels, counts: list[int] = counts) -> None:
            state = vtm.init_state(kernels)
            for img in images:
                state, _ = vtm.step(kernels, state, img)
            counts.append(state.count)

        seq_ms = 1e3 * best_of(sequence, args.repeat) / n
        rows.append((f"{label}: whole sequence, templates 0 -> {counts[-1]}", f"{seq_ms:.2f}", "ms/frame"))

    params = vtm.VisualTemplateParams()
    kernels = vtm.build_kernels(params, images[0].shape)
    norm = [vtm.patch_normalise(params, vtm.preprocess(kernels, img)) for img in images]
    probe = images[n // 2]
    fixed_ms = 1e3 * best_of(lambda: vtm.patch_normalise(params, vtm.preprocess(kernels, probe)), args.repeat, 50)
    rows.append(("fixed: crop, resize 27x48, patch normalisation", f"{fixed_ms:.3f}", "ms/frame"))
    for size in (1000, 10000):
        for search in ("exact", "screened"):
            sp = vtm.VisualTemplateParams(search=search)
            sk = vtm.build_kernels(sp, images[0].shape)
            bank = _bank(sk, norm, size)
            ms = 1e3 * best_of(partial(vtm.step, sk, bank, probe), max(1, args.repeat // (2 if size > 5000 else 1)))
            rows.append((f"one frame, {size} stored templates, search={search}", f"{ms:.2f}", "ms/frame"))
    if args.recall is not None:
        rows += _recall(args.recall)
    for size in (129, 1000):
        bank = _bank(kernels, norm, size)
        inner = max(1, 2000 // size)
        cur = norm[n // 2]
        step_ms = 1e3 * best_of(partial(vtm.step, kernels, bank, probe), args.repeat, inner)
        exact_ms = 1e3 * best_of(partial(vtm.match_templates, kernels, cur, bank.templates), args.repeat, inner)
        screened_ms = 1e3 * best_of(partial(vtm.best_match, kernels, cur, bank.templates,
                                            bank.store.templates32[:size], bank.store.l1[:size]), args.repeat, inner)
        rows.append((f"one frame, {size} stored templates (step)", f"{step_ms:.2f}", "ms/frame"))
        rows.append(("  matching as step does it (float32 screen, exact re-score)",
                     f"{screened_ms / size * 1e3:.1f}", "us/template"))
        rows.append(("  matching, exact float64 pass over all templates", f"{exact_ms / size * 1e3:.1f}",
                     "us/template"))
        model = PORT_FIXED_MS + PORT_PER_TEMPLATE_MS * size
        rows.append((f"  port at {size} templates (spec model 25 ms + 0.28 ms/template)", f"{model:.0f}",
                     "ms/frame"))

    if port_ms is not None:
        rows.append((f"NeuroSLAM port VT on this sequence (timing.json, {port_templates} templates at the end)",
                     f"{port_ms:.1f}", "ms/frame"))
    else:
        rows.append((f"NeuroSLAM port VT: {args.timing} not found", "-", ""))

    print(f"visual templates speed: {n} frames {images[0].shape[1]}x{images[0].shape[0]}, 1 thread, "
          f"best of {args.repeat}")
    header = ("measurement", "value", "unit")
    widths = [max(len(r[i]) for r in [*rows, header]) for i in range(3)]
    line = "  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True))
    print(line)
    print("-" * len(line))
    for r in rows:
        print("  ".join([r[0].ljust(widths[0]), r[1].rjust(widths[1]), r[2]]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
