"""The grid's report: ``results.csv``, ``results.md`` (per world a centroid-distance and a
horizon-safety table, every metric with its 95% CI) and, with matplotlib, metric-vs-k plots and
the frame strips of sequence 0 (real above, imagined below)."""

from __future__ import annotations

import csv
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fwm_gym.experiments.cell import slug
from fwm_gym.world.worlds import get_world

__all__ = ["markdown", "write_tables"]


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.3f}"
    return str(v)


def _ci(row: Mapping[str, Any], key: str, digits: int = 2) -> str:
    """``mean [lo, hi]`` of a metric with a CI, or ``–`` where the row has none."""
    v = row.get(key)
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    lo, hi = row.get(key + "_lo"), row.get(key + "_hi")
    if lo is None or hi is None or math.isnan(lo):
        return f"{v:.{digits}f}"
    return f"{v:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    """Per world: a centroid-distance table (per split) and a safety table (all sequences),
    every metric with its 95% bootstrap CI in brackets."""
    lines: list[str] = []
    for wname in dict.fromkeys(r["world"] for r in rows):
        world = get_world(wname)
        wrows = [r for r in rows if r["world"] == wname]
        objs = world.world_spec.object_names
        unit = "world units" if world.world_width is not None else "px"
        # The lander's CD per axis (the paper's horizontal and vertical); L2 per object elsewhere.
        cd = (
            [(f"cd_x_{o}", f"CD x {o}") for o in objs] + [(f"cd_y_{o}", f"CD y {o}") for o in objs]
            if world.world_width
            else [(f"cd_l2_{o}", f"CD {o}") for o in objs]
        )
        extra = [("angle_mae_deg", "angle MAE (deg)")] if world.pole is not None else []
        cols = cd + extra
        lines += [f"## {wname}", "", f"### Centroid distance ({unit}) and pole angle, mean [95% CI]", ""]
        lines += ["| predictor | m | split | k | n | " + " | ".join(c[1] for c in cols) + " | lost |", "|" + "---|" * (len(cols) + 6)]
        for r in wrows:
            lines.append(
                f"| {r['predictor']} | {r['m']} | {r['split']} | {r['k']} | {r['n']} | "
                + " | ".join(_ci(r, c[0]) for c in cols)
                + f" | {r['lost']} |"
            )
        lines += ["", "### Horizon safety (safe = positive), all sequences, mean [95% CI]", ""]
        lines += ["| predictor | m | k | n | unsafe (base rate) | F1 | FPR | AUROC | Brier | SSIM | fallbacks | s/seq |", "|" + "---|" * 12]
        for r in wrows:
            if r["split"] != "all":
                continue
            lines.append(
                f"| {r['predictor']} | {r['m']} | {r['k']} | {r['n']} | {r['unsafe']} ({r['base_rate']:.2f}) | {_ci(r, 'f1')} | {_ci(r, 'fpr')} | "
                f"{_ci(r, 'auroc')} | {_ci(r, 'brier')} | {_fmt(r['ssim'])} | {r['fallbacks']} | {r['seconds_per_sequence']:.3f} |"
            )
        lines.append("")
    return "\n".join(lines)


def write_tables(rows: list[dict[str, Any]], strips: Mapping[tuple[str, str], np.ndarray], out: str | Path) -> list[Path]:
    """``results.csv``, ``results.md`` (:func:`markdown`), metric-vs-k plots and frame strips."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with (out / "results.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    written.append(out / "results.csv")
    (out / "results.md").write_text(markdown(rows))
    written.append(out / "results.md")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return written
    for wname in dict.fromkeys(r["world"] for r in rows):
        wrows = [r for r in rows if r["world"] == wname and r["split"] == "all"]
        wkeys = list(dict.fromkeys(k for r in wrows for k in r))
        metrics = [c for c in wkeys if re.fullmatch(r"cd_(l2|x|y)_\w+", c) and not c.endswith(("_lo", "_hi"))]
        metrics += [c for c in ("angle_mae_deg", "ssim", "f1", "fpr") if c in wkeys]
        fig, axes = plt.subplots(1, len(metrics), figsize=(4 * len(metrics), 3.2), squeeze=False)
        for ax, metric in zip(axes[0], metrics):
            for pname in dict.fromkeys(r["predictor"] for r in wrows):
                for m in sorted({r["m"] for r in wrows}):
                    sel = sorted((r for r in wrows if r["predictor"] == pname and r["m"] == m and metric in r), key=lambda r: r["k"])
                    if sel:
                        ax.plot([r["k"] for r in sel], [r[metric] for r in sel], marker="o", label=f"{pname.split(':')[0]} m={m}")
                        if metric + "_lo" in sel[0]:
                            ax.fill_between([r["k"] for r in sel], [r[metric + "_lo"] for r in sel], [r[metric + "_hi"] for r in sel], alpha=0.15)
            ax.set_title(metric)
            ax.set_xlabel("k")
        axes[0][0].legend(fontsize=6)
        fig.tight_layout()
        path = out / f"{wname}_metrics.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        written.append(path)
    for (wname, pname), strip in strips.items():
        picture = np.concatenate([np.concatenate(list(strip[0]), axis=1), np.concatenate(list(strip[1]), axis=1)], axis=0)
        path = out / f"{wname}_{slug(pname.split(':')[0])}_strip.png"
        plt.imsave(path, picture)
        written.append(path)
    return written
