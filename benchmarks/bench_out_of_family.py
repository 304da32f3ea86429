"""Zero-shot, out of family: the pretrained dynamics model beside the trivial predictors on real Gymnasium/ALE envs.

None of the pretraining templates (:mod:`fwm_gym.foundation.scenes`) reproduces these dynamics, declared before any
evaluation: MountainCar-v0 (a car on a curved track under gravity), Acrobot-v1 (a two-link chain actuated at the elbow)
and ALE Pong (``ALE/Pong-v5``, ``pip install ale-py``; Pendulum-v1 where ale-py is missing).

For each env and start: a reset seeded from ``(seed, env, start)``, a sticky uniform random policy (each step the
previous action is kept with probability 0.5, else a uniform one is drawn) for a random burn-in of 0-30 steps, then
``m + k`` frames with their actions. Latents are object centroids in pixels of the rendered frame, divided with the
frame size by the env's ``scale`` (frames <= 256 px a side): colour-segmented where objects have their own colour,
else exactly from the env's state through the renderer's own geometry (:data:`ENVS` says which). A start where an
object is missing in the ``m`` reset frames (or every object in a later one, or whose episode ends) is skipped, counted;
an object missing in a later frame is left out of that step's error, counted. Pong is made with
``repeat_action_probability=0``: the recorded action is the one applied (the policy's own stickiness stays). Each predictor rolls ``k`` steps open loop from the ``m`` real frames with the real actions,
all starts of an env in one ``predict`` call per step, every answer through :func:`fwm_gym.predict.guard.guarded`.
Score: mean over starts of the mean per-object L2 error (px) at k = 1, 5, 10, its ratio to the best trivial predictor
(lowest mean among frozen / constant-velocity / constant-acceleration at that k) and to linear-fit, with paired
bootstrap 95% CIs over starts.

    OMP_NUM_THREADS=1 python benchmarks/bench_out_of_family.py --weights runs/pt/dynamics.pt --out runs/oof
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym
import numpy as np
import torch

from fwm_gym.experiments.fidelity import cpu_info
from fwm_gym.experiments.stats import RESAMPLES, paired_ratio_ci
from fwm_gym.predict import KINDS, KinematicPredictor, PredictionRequest, make_predictor
from fwm_gym.predict.guard import guarded

__all__ = ["ENVS", "EnvCase", "record", "rollout", "main"]

TRIVIAL = ("frozen", "constant-velocity", "constant-acceleration")
POLICY = "policy: uniform random actions, sticky with p=0.5; burn-in uniform in 0..30 steps"
DEFAULT_PREDICTORS = "frozen,constant-velocity,constant-acceleration,linear-fit,pretrained"
PONG_RGB = {"ball": (236, 236, 236), "player": (92, 186, 92), "opponent": (213, 130, 74)}
PONG_FIELD = (34, 194)  # rows between the walls: the scores above are cropped


def _centroid(mask: np.ndarray, row0: int = 0) -> np.ndarray:
    """The mean pixel (x, y) of a mask, in continuous pixel coordinates (a pixel's centre at index + 0.5); NaN if empty."""
    ys, xs = np.nonzero(mask)
    return np.array([xs.mean() + 0.5, ys.mean() + 0.5 + row0]) if len(xs) else np.full(2, np.nan)


def mountain_car(env: gym.Env) -> np.ndarray:
    """The car: the centroid of its two grey wheels (128, 128, 128); the body is black like the track and flag pole."""
    grey = (env.render() == 128).all(-1)
    ys, xs = np.nonzero(grey)
    if len(xs) < 20:
        return np.full((1, 2), np.nan)
    near = (np.abs(xs - np.median(xs)) < 30) & (np.abs(ys - np.median(ys)) < 30)  # stray anti-aliased track pixels out
    return np.array([[xs[near].mean() + 0.5, ys[near].mean() + 0.5]])


def acrobot(env: gym.Env) -> np.ndarray:
    """The two links' midpoints from the state, by the renderer's transform (both links are drawn in one colour)."""
    u = env.unwrapped
    s, side = u.state, u.SCREEN_DIM
    scale, off = side / (2 * (u.LINK_LENGTH_1 + u.LINK_LENGTH_2 + 0.2)), side / 2
    elbow = np.array([u.LINK_LENGTH_1 * math.sin(s[0]), -u.LINK_LENGTH_1 * math.cos(s[0])]) * scale
    tip = elbow + np.array([math.sin(s[0] + s[1]), -math.cos(s[0] + s[1])]) * u.LINK_LENGTH_2 * scale
    mids = np.stack([elbow / 2, (elbow + tip) / 2]) + off
    mids[:, 1] = side - mids[:, 1]  # the renderer flips the surface vertically
    return mids


def pendulum(env: gym.Env) -> np.ndarray:
    """The rod's midpoint from the state, by the renderer's transform (the arrow of the last torque shares no geometry)."""
    u = env.unwrapped
    side, th = u.screen_dim, float(u.state[0])
    scale, off = side / 4.4, side // 2
    return np.array([[off - 0.5 * scale * math.sin(th), side - off - 0.5 * scale * math.cos(th)]])


def pong(env: gym.Env) -> np.ndarray:
    """Ball, right (agent) and left paddle: the pixels of their colours between the walls (scores cropped)."""
    field = env.render()[PONG_FIELD[0] : PONG_FIELD[1]]
    return np.stack([_centroid((field == rgb).all(-1), PONG_FIELD[0]) for rgb in PONG_RGB.values()])


@dataclass(frozen=True)
class EnvCase:
    """One env: how it is made, its objects, how its latent is computed, the frame scale and the action's map."""

    id: str
    names: tuple[str, ...]
    latent: Callable[[gym.Env], np.ndarray]
    method: str
    native: tuple[int, int]
    scale: float
    kwargs: tuple[tuple[str, Any], ...] = ()
    action: Callable[[Any], Any] = int  # what the predictor sees of an env action
    about: str = ""

    @property
    def frame_size(self) -> tuple[int, int]:
        return int(round(self.native[0] / self.scale)), int(round(self.native[1] / self.scale))


ENVS: dict[str, EnvCase] = {
    c.id: c
    for c in (
        EnvCase("MountainCar-v0", ("car",), mountain_car, "colour (grey wheels)", (400, 600), 2.5, about="A car on a curved track under gravity."),
        EnvCase(
            "Acrobot-v1", ("link1", "link2"), acrobot, "state via renderer geometry (link midpoints)", (500, 500), 2.0, about="A two-link chain."
        ),
        EnvCase(
            "ALE/Pong-v5",
            tuple(PONG_RGB),
            pong,
            "colour (ball, paddles; scores cropped)",
            (210, 160),
            1.0,
            (("repeat_action_probability", 0.0),),  # the recorded action is the one applied
            about="Pong: a ball and two paddles.",
        ),
        EnvCase(
            "Pendulum-v1",
            ("rod",),
            pendulum,
            "state via renderer geometry (rod midpoint)",
            (500, 500),
            2.0,
            action=lambda a: np.asarray(a, float) / 2.0,
            about="A pendulum.",
        ),
    )
}


def default_envs() -> list[str]:
    try:
        import ale_py

        gym.register_envs(ale_py)
        return ["MountainCar-v0", "Acrobot-v1", "ALE/Pong-v5"]
    except ImportError:
        print("ale-py is not installed (pip install ale-py): Pendulum-v1 replaces ALE/Pong-v5")
        return ["MountainCar-v0", "Acrobot-v1", "Pendulum-v1"]


def _draw(rng: np.random.Generator, space: gym.Space) -> Any:
    """A uniform random action."""
    if isinstance(space, gym.spaces.Discrete):
        return int(space.start + rng.integers(space.n))
    return rng.uniform(space.low, space.high).astype(space.dtype)


def record(case: EnvCase, starts: int, m: int, k: int, seed: int) -> tuple[np.ndarray, list[list[Any]], dict[str, int]]:
    """``(S, m + k, n, 2)`` latents (NaN: missing) and ``m + k`` predictor actions of each kept start, and counts."""
    if case.id.startswith("ALE/"):
        import ale_py

        gym.register_envs(ale_py)
    env = gym.make(case.id, render_mode="rgb_array", **dict(case.kwargs))
    space = env.action_space
    latents, actions, counts = [], [], {"skipped_missing": 0, "skipped_ended": 0}
    for s in range(starts):
        reset_seed, policy_seed = np.random.SeedSequence([seed, zlib.crc32(case.id.encode()), s]).generate_state(2)
        rng = np.random.default_rng(int(policy_seed))
        env.reset(seed=int(reset_seed))
        a, ended, frames, acts = _draw(rng, space), False, [], []
        burn = int(rng.integers(0, 31))
        for t in range(burn + m + k):
            if t >= burn:
                frames.append(case.latent(env) / case.scale)
                acts.append(case.action(a))
            if t < burn + m + k - 1:
                _, _, term, trunc, _ = env.step(a)
                if ended := term or trunc:
                    break
                a = a if rng.random() < 0.5 else _draw(rng, space)
        if ended:
            counts["skipped_ended"] += 1
        elif (
            not (seen := np.isfinite(z := np.stack(frames)).all(-1))[:m].all() or not seen[m:].any(-1).all()
        ):  # an object unseen at reset, or none seen later
            counts["skipped_missing"] += 1
        else:
            latents.append(z)
            actions.append(acts)
    env.close()
    n = len(case.names)
    return np.array(latents).reshape(-1, m + k, n, 2), actions, counts


def build(name: str, case: EnvCase, weights: str | None, threads: int) -> Any:
    if name in KINDS:
        return KinematicPredictor(name)
    if name == "pretrained":
        from fwm_gym.predict.pretrained import PretrainedPredictor

        return PretrainedPredictor(spec=None, weights=weights, threads=threads)
    from fwm_gym.world.spec import WorldSpec  # llm and the others take a world spec: a minimal one of the env

    h, w = case.frame_size
    objects = [{"name": o, "colors": [[0, 0, 0]]} for o in case.names]
    r1 = f"{case.about} Each line below is one video frame: the pixel centroids of the objects (x right, y down) and the action applied.\n"
    safety = {"kind": "coord_range", "params": {"object": case.names[0], "axis": "x", "low": 0.0, "high": 1.0}}
    spec = WorldSpec.from_dict(
        {"name": "oof", "frame_size": [h, w], "background": [255, 255, 255], "objects": objects, "safety": safety, "prompt": {"r1": r1}}
    )
    return make_predictor(name, spec)


def rollout(predictor: Any, case: EnvCase, latents: np.ndarray, actions: list[list[Any]], m: int, k: int, seed: int) -> tuple[np.ndarray, int]:
    """``(S, k, n, 2)`` open-loop predictions from the ``m`` real frames, and how many answers the guard replaced."""
    slots = [predictor.open_slot() for _ in range(len(latents))]
    for i, slot in enumerate(slots):
        predictor.reset(slot, seed + i)
    hist = latents[:, :m].copy()
    max_step = 0.25 * max(case.frame_size)
    fallbacks = 0
    for j in range(k):
        reqs = [
            PredictionRequest(case.names, hist[i], actions[i][: m + j], case.frame_size, max_step=max_step, slot=slot, observed=m)
            for i, slot in enumerate(slots)
        ]
        answers = [guarded(r, p) for r, p in zip(reqs, predictor.predict(reqs))]
        fallbacks += sum(p.fallback is not None for p in answers)
        hist = np.concatenate([hist, np.stack([p.xy for p in answers])[:, None]], 1)
    return hist[:, m:], fallbacks


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--envs", nargs="+", default=None, help=f"of {list(ENVS)} (default: MountainCar, Acrobot, Pong; Pendulum without ale-py)")
    p.add_argument("--starts", type=int, default=200, help="starts per env (before skipping)")
    p.add_argument("--m", type=int, default=4, help="real frames of each history")
    p.add_argument("--k", type=int, default=10, help="open-loop steps (k = 1 and 5 are reported too)")
    p.add_argument("--seed", type=int, default=40000, help="the one seed of resets, burn-ins, policies and bootstraps")
    p.add_argument("--weights", default=None, help="the pretrained predictor's .pt (default: the shipped weights)")
    p.add_argument("--predictors", default=DEFAULT_PREDICTORS, help="comma-separated; llm is allowed (slow)")
    p.add_argument("--out", type=Path, default=Path("runs/oof"), help="folder for out_of_family.csv and out_of_family.md")
    p.add_argument("--resamples", type=int, default=RESAMPLES, help="paired bootstrap resamples")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    args = p.parse_args(argv)
    args.predictors = [s.strip() for s in args.predictors.split(",") if s.strip()]
    args.envs = args.envs or default_envs()
    unknown = [e for e in args.envs if e not in ENVS]
    if unknown or args.starts < 1 or args.m < 1 or args.k < 1:
        p.error(f"unknown envs {unknown}" if unknown else "--starts, --m and --k must be >= 1")
    return args


def _ci(r: tuple[float, float, float]) -> str:
    return f"{r[0]:.2f} [{r[1]:.2f}, {r[2]:.2f}]" if math.isfinite(r[0]) else "-"


def summarise(
    case: EnvCase, errs: dict[str, np.ndarray], fallbacks: dict[str, int], ks: list[int], args: argparse.Namespace
) -> tuple[list[dict[str, Any]], list[str]]:
    """The CSV rows and the markdown table of one env: mean errors and paired ratios at each reported k."""
    n = len(next(iter(errs.values())))
    nan3 = (math.nan,) * 3

    def ratio(e: np.ndarray, other: str | None, k: int) -> tuple[float, float, float]:
        if other not in errs or not n:
            return nan3
        with np.errstate(invalid="ignore"):  # a resample whose denominator is 0
            return paired_ratio_ci(e, errs[other][:, k - 1], args.resamples, args.seed)

    best = {k: min((t for t in TRIVIAL if t in errs), key=lambda t, k=k: float(np.mean(errs[t][:, k - 1])), default=None) for k in ks}
    rows, table = [], ["| predictor | " + " | ".join(f"k={k} px | k={k} ÷ best trivial | k={k} ÷ linear-fit" for k in ks) + " | guard fallbacks |"]
    table.append("|---" * (2 + 3 * len(ks)) + "|")
    for name, err in errs.items():
        cells = []
        for k in ks:
            e = err[:, k - 1]
            mean, vs_best, vs_lin = float(np.mean(e)) if n else math.nan, ratio(e, best[k], k), ratio(e, "linear-fit", k)
            cells += [f"{mean:.3f}", _ci(vs_best), _ci(vs_lin)]
            rows.append(
                {"env": case.id, "latent": case.method, "predictor": name, "k": k, "starts": n, "mean_err_px": mean, "best_trivial": best[k] or ""}
                | dict(zip(("ratio_best_trivial", "ratio_best_trivial_lo", "ratio_best_trivial_hi"), vs_best))
                | dict(zip(("ratio_linear_fit", "ratio_linear_fit_lo", "ratio_linear_fit_hi"), vs_lin))
                | {"guard_fallbacks": fallbacks[name]}
            )
        table.append(f"| {name} | " + " | ".join(cells) + f" | {fallbacks[name]} |")
    table.append("\nbest trivial: " + ", ".join(f"k={k}: {best[k]}" for k in ks))
    return rows, table


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    torch.set_num_threads(args.threads)
    t_start, cpu = time.perf_counter(), cpu_info()[0]
    ks = sorted({k for k in (1, 5, args.k) if k <= args.k})
    rows: list[dict[str, Any]] = []
    md = [f"# Out-of-family open-loop error, zero-shot\n\nCPU: {cpu}; weights: {args.weights or 'shipped'}; seed {args.seed}; m={args.m}; {POLICY}\n"]
    for env_id in args.envs:
        case, t0 = ENVS[env_id], time.perf_counter()
        latents, actions, counts = record(case, args.starts, args.m, args.k, args.seed)
        truth = latents[:, args.m :]
        errs, fallbacks = {}, {}
        for name in args.predictors:
            pred, fallbacks[name] = rollout(build(name, case, args.weights, args.threads), case, latents, actions, args.m, args.k, args.seed)
            with np.errstate(invalid="ignore"):
                errs[name] = np.nanmean(np.linalg.norm(pred - truth, axis=-1), axis=-1)  # (S, k): mean over the objects seen
        env_rows, table = summarise(case, errs, fallbacks, ks, args)
        rows += env_rows
        h, w = case.frame_size
        block = (
            f"## {env_id}\n\nlatent: {case.method}; objects {', '.join(case.names)}; frame {h}x{w} (native / {case.scale:g}); "
            f"starts kept {len(latents)} of {args.starts} (skipped: {counts['skipped_missing']} with an object missing in the reset frames, "
            f"{counts['skipped_ended']} episode ended); object-steps missing in the targets (left out) {int((~np.isfinite(truth).all(-1)).sum())}; "
            f"{time.perf_counter() - t0:.1f} s\n\n" + "\n".join(table) + "\n"
        )
        print(block)
        md.append(block)
    wall = time.perf_counter() - t_start
    md.append(f"wall time {wall:.1f} s\n")
    print(f"CPU: {cpu}\nwall time {wall:.1f} s")
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "out_of_family.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["env"])
        writer.writeheader()
        writer.writerows(rows)
    (args.out / "out_of_family.md").write_text("\n".join(md))
    print(f"wrote {args.out / 'out_of_family.csv'} and {args.out / 'out_of_family.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
