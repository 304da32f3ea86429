"""Does a predictor read the action? Imagined against real displacement under held actions.

From each reset of a real world (its exact centroids from the state, ``--history`` frames under
random actions), every discrete action is held for ``--horizon`` steps twice: in the real world
(replayed from the same seed) and in the predictor's open-loop rollout from the same history.
For each action it prints the first object's mean displacement (px, x and y) in both, and the
*action gap*: the imagined spread between actions over the real spread (1: the predictor moves
the object as far apart as the real actions do; 0: action-blind, as constant velocity is). The
*lean gap* asks the same of the second object's x less the first's (a cart pole's lean: a push
one way tips the pole the other; negative: the imagined pole leans the wrong way). The
positional error at the horizon is printed beside them.

``--universe N`` adds the same question asked of the pretrained weights inside the universe: on
``N`` fresh scenes (``--universe-seed``, 2 by default; pretraining uses 0 and 1) whose actions are discrete, the
one-step squared error of the imagined (exact-history) rows with the scenes' own actions and
with the actions of other scenes (shuffled across scenes). A model that reads actions is worse
with shuffled ones. A second table asks it of the scenes' counterfactual branches (each branch
step stepped under every action, ``generate(..., branches=4)``): per template, the error of the
predicted action effects (the branches' differences, from one history of ``--branch-history``
noisy rows) over an action-blind model's, summed over the histories (1: blind, 0: every effect
exact; above 1: effects predicted that are not there), with a reference row that needs no
model (discrete actions: the mean motion that followed the same action in the history).

    python benchmarks/bench_action_probe.py --worlds cartpole,gym_cartpole --resets 20 --seed 50000 \
        --predictors constant-velocity,pretrained --universe 1000
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

from fwm_gym.gym.registration import headless_pygame
from fwm_gym.predict import make_predictor
from fwm_gym.predict.base import PredictionRequest
from fwm_gym.training.real import StateInInfo
from fwm_gym.world.worlds import get_world


def _real(world: str, seed: int, actions: list[int]) -> np.ndarray:
    """``(len(actions) + 1, n, 2)`` exact centroids of the real world from ``seed`` under ``actions``."""
    w = get_world(world)
    env: gym.Env = gym.make(w.real_id)
    if not w.own_env:
        env = StateInInfo(env)
    names = w.world_spec.object_names
    _, info = env.reset(seed=seed)
    out = []
    for t in range(len(actions) + 1):
        lat = w.true_latent(info["state"])
        out.append([lat[n] for n in names])
        if t < len(actions):
            _, _, term, trunc, info = env.step(actions[t])
    env.close()
    return np.asarray(out, float)


def _lean(xy: np.ndarray) -> float:
    """The second object's x less the first's (a cart pole's lean: the pole's centroid against
    the cart's); 0 for a world of one object."""
    return float(xy[1, 0] - xy[0, 0]) if len(xy) > 1 else 0.0


def _imagine(predictor: object, world: str, history: np.ndarray, actions: list[int], held: int, horizon: int) -> np.ndarray:
    spec = get_world(world).world_spec
    hist = [row for row in history]
    acts = list(actions)
    predictor.reset(0, 0)  # type: ignore[attr-defined]
    for _ in range(horizon):
        acts.append(held)
        req = PredictionRequest.for_world(spec, np.asarray(hist), acts, observed=len(history))
        hist.append(predictor.predict([req])[0].xy)  # type: ignore[attr-defined]
    return np.asarray(hist[len(history) :])


def _universe_table(names: list[str], n: int, seed: int, history: int) -> None:
    import torch

    from fwm_gym.foundation.batches import training_batch
    from fwm_gym.foundation.checkpoint import load_model
    from fwm_gym.foundation.universe import TEMPLATES, generate

    universe = generate(n, steps=40, seed=seed, branches=4)
    print(f"\n## universe: {n} fresh scenes (seed {seed}), discrete actions; one-step MSE px^2 of imagined rows, own / shuffled actions")
    print("| weights | " + " | ".join(TEMPLATES) + " |")
    print("|---" * (len(TEMPLATES) + 1) + "|")
    for name in names:
        model, _ = load_model(name.partition(":")[2] or None)
        cells = []
        for template in range(len(TEMPLATES)):
            idx = np.nonzero((universe.template == template) & universe.is_discrete)[0]
            b = training_batch(universe, idx, np.random.default_rng(0), model.config, 1.0)
            shuffled = b["actions"][torch.from_numpy(np.random.default_rng(1).permutation(len(idx)))]
            imagined = (b["features"][:, :-1, :, 1] == 0) & b["mask"] & (b["features"][:, :-1, :, 2] == 1)
            errs = []
            with torch.inference_mode():
                for actions in (b["actions"], shuffled):
                    mean, _ = model(b["features"], actions, b["slots"], b["times"])
                    errs.append(float(((mean[:, :-1] - b["target"]) ** 2).sum(-1)[imagined].mean()))
            cells.append(f"{errs[0]:.4f} / {errs[1]:.4f}")
        print(f"| {name} | " + " | ".join(cells) + " |")
    _branch_table(names, universe, history)


_LOOKUP = "lookup: the mean motion after each action in the history"


def _lookup(b: dict) -> object:
    """A reference without a model: each alternative's next motion is the mean of the motions
    that followed the same action in the history (all motions where it was never taken)."""
    import torch

    from fwm_gym.foundation.model import MOTION_SCALE

    motion = b["features"][:, 1:, :, 5:7] * MOTION_SCALE  # (R, L - 1, K, 2): the motion row s's action caused
    taken = b["actions"][:, :-1, :8].argmax(-1)  # (R, L - 1)
    now = b["actions"][:, -1, :8].argmax(-1)  # (R,)
    same = (taken == now[:, None]).float()[..., None, None]
    mean_all = motion.mean(1)
    n = same.sum(1)
    return torch.where(n > 0, (motion * same).sum(1) / n.clamp(min=1), mean_all)


def _branch_table(names: list[str], universe: object, history: int) -> None:
    import torch

    from fwm_gym.foundation.batches import branch_batch, branch_effects
    from fwm_gym.foundation.checkpoint import load_model
    from fwm_gym.foundation.universe import TEMPLATES

    kinds = [(t, d) for t in range(len(TEMPLATES)) for d in (True, False)]
    print(f"\n## universe branches: effect error / an action-blind model's, histories of {history} noisy rows (d: discrete, c: continuous)")
    print("| weights | " + " | ".join(f"{TEMPLATES[t]} {'d' if d else 'c'}" for t, d in kinds) + " |")
    print("|---" * (len(kinds) + 1) + "|")
    for name in [*names, _LOOKUP]:
        model, _ = load_model(None if name == _LOOKUP else name.partition(":")[2] or None)
        cells = []
        for template, discrete in kinds:
            idx = np.nonzero((universe.template == template) & (universe.is_discrete == discrete))[0]  # type: ignore[attr-defined]
            b = branch_batch(universe, idx, np.random.default_rng(0), model.config, 0.0, history)
            if b is None or (name == _LOOKUP and not discrete):
                cells.append("-")
                continue
            with torch.inference_mode():
                mean = _lookup(b) if name == _LOOKUP else model(b["features"], b["actions"], b["slots"], b["times"])[0][:, -1]
            dp, dt = branch_effects(mean, b)
            blind = float((dt**2).sum())
            cells.append(f"{float(((dp - dt) ** 2).sum()) / blind:.3f}" if blind > 0 else "-")
        print(f"| {name} | " + " | ".join(cells) + " |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worlds", default="cartpole,gym_cartpole")
    ap.add_argument("--predictors", default="constant-velocity,pretrained")
    ap.add_argument("--resets", type=int, default=20)
    ap.add_argument("--history", type=int, default=4)
    ap.add_argument("--horizon", type=int, default=10)
    ap.add_argument("--seed", type=int, default=50000)
    ap.add_argument("--universe", type=int, default=0, help="fresh universe scenes for the in-universe table (0: none)")
    ap.add_argument("--universe-seed", type=int, default=2, help="their universe seed (pretraining uses 0 and 1)")
    ap.add_argument("--branch-history", type=int, default=8, help="noisy rows before each branch in the branch table")
    args = ap.parse_args()
    headless_pygame()
    if args.universe:
        _universe_table([p for p in args.predictors.split(",") if p.startswith("pretrained")], args.universe, args.universe_seed, args.branch_history)
    for world in args.worlds.split(","):
        w = get_world(world)
        n_actions = int(gym.make(w.real_id).action_space.n)
        rng = np.random.default_rng(args.seed)
        starts = []
        for r in range(args.resets):
            seed = args.seed + r
            acts = [int(a) for a in rng.integers(0, n_actions, args.history - 1)]
            real = {a: _real(world, seed, acts + [a] * args.horizon) for a in range(n_actions)}
            starts.append((acts, real))
        real_dx = np.array([[s[1][a][-1, 0] - s[1][a][args.history - 1, 0] for a in range(n_actions)] for s in starts])  # (R, A, 2)
        real_lean = np.array([[_lean(s[1][a][-1]) - _lean(s[1][a][args.history - 1]) for a in range(n_actions)] for s in starts])  # (R, A)
        print(f"\n## {world}: {args.resets} resets, history {args.history}, horizon {args.horizon}, seed {args.seed}")
        print(
            "| predictor | " + " | ".join(f"dx, dy under {a} (real)" for a in range(n_actions)) + " | action gap | lean gap | error at horizon, px |"
        )
        print("|---" * (n_actions + 4) + "|")
        for name in args.predictors.split(","):
            t0 = time.perf_counter()
            p = make_predictor(name, spec=w.world_spec)
            im_dx, im_lean, err = [], [], []
            for acts, real in starts:
                history = real[0][: args.history]
                row, lean = [], []
                for a in range(n_actions):
                    im = _imagine(p, world, history, acts, a, args.horizon)
                    row.append(im[-1, 0] - history[-1, 0])
                    lean.append(_lean(im[-1]) - _lean(history[-1]))
                    err.append(np.linalg.norm(im[-1] - real[a][-1], axis=-1).mean())
                im_dx.append(row)
                im_lean.append(lean)
            im = np.asarray(im_dx)
            gap_real = np.abs(real_dx[:, -1, 0] - real_dx[:, 0, 0]).mean()
            gap_im = ((im[:, -1, 0] - im[:, 0, 0]) * np.sign(real_dx[:, -1, 0] - real_dx[:, 0, 0])).mean()
            lean_im, lean_real = np.asarray(im_lean), real_lean[:, -1] - real_lean[:, 0]
            lean_gap = ((lean_im[:, -1] - lean_im[:, 0]) * np.sign(lean_real)).mean() / max(np.abs(lean_real).mean(), 1e-9)
            cells = [
                f"{im[:, a].mean(0)[0]:+.2f}, {im[:, a].mean(0)[1]:+.2f} ({real_dx[:, a].mean(0)[0]:+.2f}, {real_dx[:, a].mean(0)[1]:+.2f})"
                for a in range(n_actions)
            ]
            print(
                f"| {name} | "
                + " | ".join(cells)
                + f" | {gap_im / max(gap_real, 1e-9):.2f} | {lean_gap:.2f} | {np.mean(err):.2f} | ({time.perf_counter() - t0:.0f} s)"
            )


if __name__ == "__main__":
    main()
