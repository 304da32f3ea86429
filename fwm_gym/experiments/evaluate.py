"""The paper's experiments: closed-loop imagined rollouts scored against the real world.

For each world, predictor, history length ``m`` and test sequence:

1. the real world runs its image-based controller for a seeded burn-in, then for ``m`` frames
   (:func:`fwm_gym.perception.gather`, waiting until every object is in view);
2. those frames and actions reset a :class:`~fwm_gym.wrapper.FoundationWorldEnv`;
3. for ``max(k)`` steps the controller acts on the *imagined* frame (closed loop, as in the
   paper) and the same action also drives the real world, which gives the truth.

Scored at each horizon ``k``: centroid distance per object (L1 and L2; world units where the
world has a ``world_width``, pixels otherwise), the pole's angle MAE where the world's safety is
a pole angle (the predicted latent's angle vs the true state's), MSE and SSIM of the imagined vs
the real frame, and F1 / FPR of the horizon safety verdict ("safe" positive) against the
ground-truth labels of :meth:`fwm_gym.worlds.World.label`. Rows of worlds with the
upright/falling split (:attr:`fwm_gym.worlds.World.has_split`) are also given per split. Test
sequences use seeds from ``10_000`` on, apart from the training seeds of ``collect``.
"""

from __future__ import annotations

import csv
import math
import re
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fwm_gym.experiments.data import MAX_TRIES, make_controller, make_real_world
from fwm_gym.experiments.metrics import (
    angle_mae_deg,
    centroid_distance,
    frame_mse,
    frame_ssim,
    safety_f1_fpr,
)
from fwm_gym.experiments.world_model import FrameWorldModel
from fwm_gym.latent import centroids
from fwm_gym.perception import Perception, gather
from fwm_gym.segment import ColorSegmenter
from fwm_gym.worlds import World, get_world
from fwm_gym.wrapper import FoundationWorldEnv

__all__ = ["TEST_SEED", "resolve_predictor", "rollout", "run_grid", "write_tables"]

TEST_SEED = 10_000
_MAX_BURN_IN = 40
# Steps a start may wait for every object to come into view (Gymnasium's lander starts above
# the frame).
_MAX_WAIT = 300


def rollout(world: str | World, predictor: Any, m: int, horizon: int, index: int, keep_frames: bool = False) -> dict[str, Any]:
    """One closed-loop imagined rollout next to the real one; per-step records.

    Args:
        world: the world (or its name).
        predictor: a :class:`~fwm_gym.predict.Predictor`, or a :class:`FrameWorldModel`.
        m: real frames at reset.
        horizon: imagined steps.
        index: the test sequence (seeded by ``TEST_SEED`` and ``index`` alone).
        keep_frames: keep each step's imagined and real frame (for strips).

    Returns:
        ``steps``, one record per imagined step, and ``split`` (:meth:`World.split` of the real
        states over the horizon).

    Raises:
        RuntimeError: if no start of :data:`~fwm_gym.experiments.data.MAX_TRIES` had every
            object in view after the ``m`` real frames.
    """
    world = get_world(world)
    spec = world.world_spec
    rng = np.random.default_rng([TEST_SEED, index])
    real = make_real_world(world)
    controller = make_controller(world, int(rng.integers(2**31)))
    eye = Perception(spec, ColorSegmenter.from_spec(spec))
    reset_seed, burn_in = int(rng.integers(2**31)), int(rng.integers(0, _MAX_BURN_IN + 1))
    got = gather(real, m, controller, seed=reset_seed, burn_in=burn_in, in_view=eye.in_view, max_wait=_MAX_WAIT, max_tries=MAX_TRIES)
    if not eye.in_view(got.frames[-1]):
        raise RuntimeError(f"Sequence {index} of {world.name}: an object stayed out of view for {_MAX_WAIT} steps after the burn-in")
    frames, actions = got.frames, got.actions
    names = spec.object_names
    seed = int(rng.integers(2**31))
    frame_model = isinstance(predictor, FrameWorldModel)
    if frame_model:  # the VAE + MDN-LSTM baseline imagines frames; its latent is segmented
        predictor.reset(frames, actions, seed=seed)
        imagined = frames[-1]
    else:
        env = FoundationWorldEnv(real, world_spec=spec, predictor=predictor, history=m)
        imagined, _ = env.reset(seed=seed, options={"frames": frames, "actions": actions})
    steps, states = [], []
    latent: Mapping[str, Sequence[float]]
    real_frame, real_info, real_done = frames[-1], got.infos[-1], False
    for _ in range(horizon):
        a = controller(imagined)
        if frame_model:
            imagined, pred_safe = predictor.step(a)
            seen = centroids(eye.segment([imagined])[0])
            latent = {n: (np.nan, np.nan) if (xy := seen[n]) is None else xy for n in names}
            fallback = None if all(seen[n] is not None for n in names) else "object_lost"
        else:
            imagined, _, _, _, info_i = env.step(a)
            latent, pred_safe, fallback = info_i["latent"], info_i["safe"], info_i["prediction"]["fallback"]
        if not real_done:  # an ended real episode holds its last frame
            real_frame, _, real_done, _, real_info = real.step(a)
        z_real = centroids(eye.segment([real_frame])[0])
        rec = {
            "pred": np.array([latent[n] for n in names], float),
            "real": np.array([z_real[n] if z_real[n] is not None else (np.nan, np.nan) for n in names]),
            "pred_safe": pred_safe,
            "real_safe": world.label(real_info),
            "mse": frame_mse(imagined, real_frame),
            "ssim": frame_ssim(imagined, real_frame),
            "fallback": fallback,
        }
        if world.pole is not None:
            rec["pred_angle"] = world.angle(latent)
            rec["real_angle"] = world.angle(world.true_latent(real_info["state"]))
        if keep_frames:
            rec["frames"] = (imagined.copy(), real_frame.copy())
        steps.append(rec)
        states.append(real_info["state"])
    return {"steps": steps, "split": world.split(states)}


def _summarise(world: World, rollouts: list[dict[str, Any]], k: int) -> dict[str, Any]:
    pred = np.stack([r["steps"][k - 1]["pred"] for r in rollouts])
    real = np.stack([r["steps"][k - 1]["real"] for r in rollouts])
    row: dict[str, Any] = {"n": len(rollouts)}
    for j, name in enumerate(world.world_spec.object_names):
        for norm in ("l1", "l2"):
            cd = centroid_distance(pred[:, j], real[:, j], norm)
            cd = cd[np.isfinite(cd)]  # an object a frame model lost (counted in "fallbacks")
            row[f"cd_{norm}_{name}"] = float(cd.mean()) * world.cd_scale if len(cd) else float("nan")
    if world.pole is not None:
        pairs = [(r["steps"][k - 1]["pred_angle"], r["steps"][k - 1]["real_angle"]) for r in rollouts]
        pairs = [p for p in pairs if math.isfinite(p[0])]  # a frame model can lose the pole
        row["angle_mae_deg"] = angle_mae_deg(*zip(*pairs)) if pairs else float("nan")
    row["mse"] = float(np.mean([r["steps"][k - 1]["mse"] for r in rollouts]))
    row["ssim"] = float(np.mean([r["steps"][k - 1]["ssim"] for r in rollouts]))
    predicted = [all(s["pred_safe"] for s in r["steps"][:k]) for r in rollouts]
    actual = [all(s["real_safe"] for s in r["steps"][:k]) for r in rollouts]
    row["f1"], row["fpr"] = safety_f1_fpr(predicted, actual)
    row["unsafe"] = int(len(actual) - sum(actual))
    row["fallbacks"] = int(sum(s["fallback"] is not None for r in rollouts for s in r["steps"][:k]))
    return row


def resolve_predictor(name: str, world: str | World, m: int, **kwargs: Any) -> Any:
    """A predictor from its command-line name.

    ``"llm"``, ``"llamacpp"``, ``"constant-velocity"``, ``"mlp:PATH"`` / ``"lstm:PATH"`` (a
    trained baseline; ``{m}`` in PATH is replaced by the history length), or ``"vae:PATH"``
    (the VAE + MDN-LSTM world model with its CNN safety evaluator).
    """
    from fwm_gym.predict import make_predictor
    from fwm_gym.predict.learned import load_baseline

    kind, _, path = name.partition(":")
    if kind == "vae":
        from fwm_gym.experiments.world_model import load_world_model

        if not path:
            raise ValueError(
                "The VAE + MDN-LSTM baseline needs trained weights: 'vae:PATH'; train them with: fwm-gym train --kind vae --data DATA --m 1 --out PATH"
            )
        return load_world_model(path)
    if kind in ("mlp", "lstm"):
        if not path:
            raise ValueError(
                f"The {kind} baseline needs trained weights: '{kind}:PATH'; train them with: fwm-gym train --kind {kind} --data DATA --m {m} --out PATH"
            )
        return load_baseline(path.format(m=m))
    return make_predictor(kind, get_world(world).world_spec, **kwargs)


def run_grid(
    worlds: Sequence[str | World],
    predictors: Sequence[str],
    ms: Sequence[int],
    ks: Sequence[int] | None,
    sequences: int,
    progress: bool = True,
) -> tuple[list[dict[str, Any]], dict[tuple[str, str], dict[str, Any]]]:
    """Run the grid for predictor names (see :func:`resolve_predictor`).

    Args:
        worlds: worlds (or their names).
        predictors: predictor names.
        ms: history lengths.
        ks: horizons; ``None`` takes each world's (:attr:`World.horizons`, the paper's).
        sequences: test sequences per world, predictor and ``m``.
        progress: show a progress bar.

    Returns:
        The table rows and, per (world name, predictor), one kept rollout for frame strips.
    """
    from tqdm.auto import tqdm

    rows: list[dict[str, Any]] = []
    strips: dict[tuple[str, str], dict[str, Any]] = {}
    chosen = [get_world(w) for w in worlds]
    bar = tqdm(total=len(chosen) * len(predictors) * len(ms) * sequences, desc="eval", disable=not progress)
    for world in chosen:
        world_ks = world.horizons if ks is None else tuple(ks)
        for pname in predictors:
            # Trained baselines are one per m; the others serve every m.
            shared = None if pname.split(":")[0] in ("mlp", "lstm") else resolve_predictor(pname, world, 0)
            for m in ms:
                predictor = shared if shared is not None else resolve_predictor(pname, world, m)
                t = time.perf_counter()
                rollouts = []
                for i in range(sequences):
                    rollouts.append(rollout(world, predictor, m, max(world_ks), i, keep_frames=(i == 0 and m == max(ms))))
                    bar.update(1)
                if rollouts[0]["steps"] and "frames" in rollouts[0]["steps"][0]:
                    strips[(world.name, pname)] = rollouts[0]
                groups = {"all": rollouts}
                if world.has_split:
                    for split in ("upright", "falling"):
                        groups[split] = [r for r in rollouts if r["split"] == split]
                for split, group in groups.items():
                    if not group:
                        continue
                    for k in world_ks:
                        row = {"world": world.name, "predictor": pname, "m": m, "k": k, "split": split}
                        row.update(_summarise(world, group, k))
                        row["seconds_per_sequence"] = (time.perf_counter() - t) / len(rollouts)
                        rows.append(row)
    bar.close()
    return rows, strips


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.3f}"
    return str(v)


def write_tables(rows: list[dict[str, Any]], strips: dict[tuple[str, str], dict[str, Any]], out: str | Path) -> list[Path]:
    """``results.csv``, ``results.md`` (one table per world) and matplotlib plots in ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with (out / "results.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    written.append(out / "results.csv")
    lines = []
    for world in dict.fromkeys(r["world"] for r in rows):
        wrows = [r for r in rows if r["world"] == world]
        cols = [k for k in keys if k != "world" and any(k in r for r in wrows)]
        lines += [f"## {world}", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        lines += ["| " + " | ".join(_fmt(r.get(c, "")) for c in cols) + " |" for r in wrows]
        lines.append("")
    (out / "results.md").write_text("\n".join(lines))
    written.append(out / "results.md")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return written
    for world in dict.fromkeys(r["world"] for r in rows):
        wrows = [r for r in rows if r["world"] == world and r["split"] == "all"]
        wkeys = list(dict.fromkeys(k for r in wrows for k in r))
        metrics = [c for c in wkeys if c.startswith("cd_l2_") or c in ("angle_mae_deg", "ssim", "f1", "fpr")]
        fig, axes = plt.subplots(1, len(metrics), figsize=(4 * len(metrics), 3.2), squeeze=False)
        for ax, metric in zip(axes[0], metrics):
            for pname in dict.fromkeys(r["predictor"] for r in wrows):
                for m in sorted({r["m"] for r in wrows}):
                    sel = sorted((r for r in wrows if r["predictor"] == pname and r["m"] == m and metric in r), key=lambda r: r["k"])
                    if sel:
                        ax.plot([r["k"] for r in sel], [r[metric] for r in sel], marker="o", label=f"{pname} m={m}")
            ax.set_title(metric)
            ax.set_xlabel("k")
        axes[0][0].legend(fontsize=6)
        fig.tight_layout()
        path = out / f"{world}_metrics.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        written.append(path)
    for (world, pname), r in strips.items():
        pairs = [s["frames"] for s in r["steps"][:: max(1, len(r["steps"]) // 8)]]
        strip = np.concatenate([np.concatenate([p[1] for p in pairs], axis=1), np.concatenate([p[0] for p in pairs], axis=1)], axis=0)
        path = out / f"{world}_{re.sub(r'[^A-Za-z0-9_-]+', '_', pname.split(':')[0])}_strip.png"
        plt.imsave(path, strip)
        written.append(path)
    return written
