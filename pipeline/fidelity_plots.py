"""``pipeline fidelity --plot DIR``: the paper's Figs. 6-9 drawn from our own test sequences.

* Fig. 6 (``fig6_decoded.png``): decoded position over the first long test sequence, input, teacher and
  network (per axis for the GCN);
* Fig. 7 (``fig7_errors.png``): the distribution of |network - teacher| over all sequences;
* Figs. 8-9 (``fig8_network_activity.png``, ``fig9_teacher_activity.png``): the network's activity and the
  teacher's over time (first 600 steps; the GCN's x marginal), in the teacher's units.

matplotlib (the dev extra) draws them, headless (Agg).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pipeline.atomic import save_figure
from pipeline.errors import PipelineError

WINDOW = 600
"""Steps shown in the activity figures."""


def _plt() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise PipelineError(f"--plot needs matplotlib (pip install -e '.[dev]'): {exc}") from None
    return plt


def draw(network: str, keep: list, fid: dict[str, Any], folder: Path) -> list[Path]:
    """Write the four figures into ``folder``; ``keep`` holds (positions, net angles, teacher angles,
    net activity or None, teacher activity) per sequence (stages.fidelity). Returns the files."""
    if not keep:
        raise PipelineError("--plot: no sequences were scored (use --sequences 1 or more)")
    plt = _plt()
    folder.mkdir(parents=True, exist_ok=True)
    out: list[Path] = []
    pos, net_ang, ref_ang, act, t_act = keep[0]
    axes = 1 if network == "hdcn" else 3
    pos, net_ang, ref_ang = (np.asarray(a).reshape(len(a), axes) for a in (pos, net_ang, ref_ang))
    title = f"{network}, teacher {fid.get('teacher', '?')}, {fid.get('cells', '?')} cells"

    fig, ax = plt.subplots(axes, 1, figsize=(10, 2.6 * axes), squeeze=False)
    steps = np.arange(len(pos))
    for i in range(axes):
        a = ax[i, 0]
        a.plot(steps, np.degrees(pos[:, i]), lw=0.6, color="0.7", label="input")
        a.plot(steps, np.degrees(ref_ang[:, i]), lw=1.2, label="teacher (CANN)")
        a.plot(steps, np.degrees(net_ang[:, i]), lw=0.8, ls="--", label="network")
        a.set_ylabel(("yaw" if axes == 1 else "xyz"[i]) + " (deg)")
    ax[0, 0].set_title(f"Fig. 6: decoded position over a test sequence ({title})")
    ax[-1, 0].set_xlabel("step")
    ax[0, 0].legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    out.append(folder / "fig6_decoded.png")
    save_figure(fig, out[-1], dpi=110)
    plt.close(fig)

    errs = np.concatenate([np.degrees(np.abs(np.remainder(np.asarray(n) - np.asarray(r) + np.pi, 2 * np.pi) - np.pi)
                                      ).ravel() for _p, n, r, _a, _t in keep])
    fig, a = plt.subplots(figsize=(6, 3.5))
    a.hist(errs, bins=np.linspace(0, max(1e-3, float(np.percentile(errs, 99.9))), 60))
    a.set_yscale("log")
    a.set_xlabel("|network - teacher| (deg)")
    a.set_ylabel("steps")
    stat = fid if network == "hdcn" else fid.get("x", {})
    a.set_title(f"Fig. 7: error distribution, mean {stat.get('mean_abs_deg', float('nan')):.3f} deg ({title})",
                fontsize=9)
    fig.tight_layout()
    out.append(folder / "fig7_errors.png")
    save_figure(fig, out[-1], dpi=110)
    plt.close(fig)

    for name, activity, label in (("fig8_network_activity.png", act, "network (LSTM output)"),
                                  ("fig9_teacher_activity.png", t_act, "teacher CANN")):
        fig, a = plt.subplots(figsize=(10, 3))
        if activity is None:
            a.text(0.5, 0.5, "this network outputs no activity (end-to-end weights)", ha="center", va="center")
            a.set_axis_off()
        else:
            img = np.asarray(activity)[:WINDOW]
            img = img[:, 0] if img.ndim == 3 else img  # GCN: the x marginal
            im = a.imshow(img.T, aspect="auto", origin="lower", cmap="viridis")
            fig.colorbar(im, ax=a)
            a.set_xlabel("step")
            a.set_ylabel("neuron" if axes == 1 else "neuron (x marginal)")
        a.set_title(f"Fig. {name[3]}: bump activity of the {label} ({title})", fontsize=9)
        fig.tight_layout()
        out.append(folder / name)
        save_figure(fig, out[-1], dpi=110)
        plt.close(fig)
    return out
