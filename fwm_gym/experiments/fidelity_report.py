"""The fidelity benchmark's outputs: ``fidelity.csv``, ``fidelity.md``, ``fidelity_error_vs_k.png``.

The markdown has one table per world and policy; errors are in pixels of the world spec's
frame, each with its 95% bootstrap interval over starts, and the ratio to the best trivial
predictor (paired bootstrap) says how much of that predictor's error is left: below 1 is better.
"""

from __future__ import annotations

import csv
import logging
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from fwm_gym.experiments.fidelity import Fidelity, cpu_info

__all__ = ["cpu_line", "markdown", "write_report"]

log = logging.getLogger(__name__)


def cpu_line() -> str:
    """``CPU: <model name> (amx_bf16: yes/no)``."""
    name, amx = cpu_info()
    return f"CPU: {name} (amx_bf16: {'yes' if amx else 'no'})"


def _num(v: Any, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def _ci(row: Mapping[str, Any], key: str, digits: int = 2) -> str:
    if key not in row:
        return "–"
    return f"{_num(row[key], digits)} [{_num(row[key + '_lo'], digits)}, {_num(row[key + '_hi'], digits)}]"


_HEADER = (
    "| predictor | k | n | L2 px [95% CI] | ratio to best trivial [95% CI] | MAE x | MAE y | L2 vs true latent | "
    "unsafe | AUROC | Brier | F1 | FPR | fallbacks | s/step p50 / p95 |"
)


def markdown(fid: Fidelity) -> str:
    """The report as markdown: the CPU, the settings, then one table per world and policy."""
    s = fid.settings
    lines = [
        "# fwm-gym fidelity: open-loop centroid error",
        "",
        cpu_line(),
        "",
        f"Settings: worlds {', '.join(s['worlds'])}; policies {', '.join(s['policies'])}; {s['starts']} starts per world/policy; "
        f"m={s['m']}, k={s['k']}; batch {s['batch']}; samples {s['samples']}; seed {s['seed']}; safe threshold P(safe) >= {s['threshold']}. "
        f"Wall time {fid.wall_s:.1f} s.",
        "",
        "Errors: mean over starts of the per-object centroid error (pixels of the spec's frame) against the real frame's segmented "
        "centroids; *L2 vs true latent*: against the exact centroids of the real state. *ratio*: mean L2 over that of the best "
        "trivial predictor (in brackets) at that k, paired bootstrap over starts; below 1 beats it. Safety: truth = every real "
        "step 1..k safe, score = fraction of the rollouts staying safe; *unsafe*: starts truly unsafe within k.",
    ]
    for (world, policy), starts in fid.starts.items():
        rows = [r for r in fid.rows if r["world"] == world and r["policy"] == policy]
        lines += ["", f"## {world} / {policy} ({len(starts.starts)} starts, {starts.skipped} skipped)", "", _HEADER, "|" + "---|" * 15]
        for r in sorted(rows, key=lambda r: (r["k"], s["predictors"].index(r["predictor"]) if r["predictor"] in s["predictors"] else 0)):
            true = f"{_num(r['l2_true'])} [{_num(r['l2_true_lo'])}, {_num(r['l2_true_hi'])}]" if "l2_true" in r else "–"
            cells = [
                r["predictor"] + (f" (N={r['samples']})" if r["samples"] > 1 else ""),
                str(r["k"]),
                str(r["starts"]),
                _ci(r, "l2"),
                f"{_ci(r, 'ratio', 3)} ({r['best_trivial']})",
                _num(r["mae_x"]),
                _num(r["mae_y"]),
                true,
                str(r["unsafe"]),
                _num(r["auroc"], 3),
                _num(r["brier"], 3),
                _num(r["f1"], 3),
                _num(r["fpr"], 3),
                f"{100 * r['fallback_rate']:.1f}%",
                f"{r['s_per_step_p50']:.2e} / {r['s_per_step_p95']:.2e}",
            ]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _plot(fid: Fidelity, path: Path) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log.warning("matplotlib is not installed: no %s", path.name)
        return False
    keys = list(fid.curves)
    if not keys:
        return False
    cols = min(4, len(keys))
    rows = -(-len(keys) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.5 * cols, 3.5 * rows), squeeze=False)
    for ax in axes.flat[len(keys) :]:
        ax.set_visible(False)
    for ax, key in zip(axes.flat, keys):
        tops = []
        for name, curve in fid.curves[key].items():
            ax.plot(range(1, len(curve) + 1), curve, marker=".", label=name)
            tops.append(np.nanmax(curve) if np.isfinite(curve).any() else np.nan)
        # One runaway curve (constant acceleration) would flatten the others: the axis stops at
        # 1.5 x the median curve's top, and the title says so when a curve goes beyond it.
        top = 1.5 * float(np.nanmedian(tops)) if np.isfinite(tops).any() else math.nan
        cut = math.isfinite(top) and top > 0 and np.nanmax(tops) > top
        if cut:
            ax.set_ylim(0, top)
        ax.set_title(f"{key[0]} / {key[1]}" + (" (curves cut at the top)" if cut else ""), fontsize=9)
        ax.set_xlabel("k (open-loop steps)")
        ax.set_ylabel("mean L2 error (px)")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def write_report(fid: Fidelity, out: str | Path) -> list[Path]:
    """Write ``fidelity.csv`` (the report rows), ``fidelity_curves.csv`` (each predictor's mean
    L2 at every step), ``fidelity.md`` and (with matplotlib) ``fidelity_error_vs_k.png`` into
    ``out``; the paths written."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    keys: list[str] = []
    for r in fid.rows:
        keys += [key for key in r if key not in keys]
    path = out / "fidelity.csv"
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys, restval="")
        writer.writeheader()
        writer.writerows(fid.rows)
    written.append(path)
    path = out / "fidelity_curves.csv"  # the plot's data: mean L2 at every step 1..k
    with path.open("w", newline="") as f:
        table = csv.writer(f)
        table.writerow(["world", "policy", "predictor", "k", "l2"])
        for (world, policy), curves in fid.curves.items():
            for name, curve in curves.items():
                table.writerows([world, policy, name, step, value] for step, value in enumerate(curve, 1))
    written.append(path)
    path = out / "fidelity.md"
    path.write_text(markdown(fid))
    written.append(path)
    path = out / "fidelity_error_vs_k.png"
    if _plot(fid, path):
        written.append(path)
    return written
