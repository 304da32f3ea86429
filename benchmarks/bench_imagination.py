"""Train in imagination, test in reality: PPO trained only in a surrogate, scored on the real cart pole.

python benchmarks/bench_imagination.py --quick                       # latent, constant velocity + MLP, 1 seed
python benchmarks/bench_imagination.py --steps 20000 --seeds 3 \\
    --predictors "constant-velocity,linear-fit,mlp,llm@1024" --observations latent,frame --out results/imagination.md

For each surrogate predictor and observation (``latent``: the predicted centroids and velocities,
MlpPolicy; ``frame``: the imagined frame, CnnPolicy), PPO trains for a fixed budget of imagined
steps in ``FWM-CartPole-v0`` (the batched vector env, :func:`fwm_gym.gym.vector.make_vec_env`), and
is then scored on the real pymunk cart pole (``fwm/CartPolePixels-v0``: Gymnasium's termination
at 12 degrees or the frame edge, 500 steps at most) over ``--episodes`` episodes per seed. The
real world is observed the same way: its frames, or the latent of its segmented frames
(:class:`fwm_gym.pipeline.observation.LatentObservation`). Reference rows of the same run: a random
policy, and PPO trained on the real world for the same number of steps.

Predictors: any name of :func:`fwm_gym.predict.make_predictor` (``constant-velocity``, ``llm``,
``llm-smooth-velocity``, ``knn:DATA``, ...), or ``mlp`` / ``mlp:PATH`` (the centroid MLP of
``fwm-gym train --kind mlp --m 4``; without a path one is trained here in seconds on real
sequences whose centroids come from the true state: ``fwm-gym collect`` segments every frame,
minutes on a shared CPU). ``linear`` is :class:`LinearWorldModel`, a least-squares model trained
on the same real sequences.
``NAME@STEPS`` gives a predictor its own budget (the LLM is ~100x slower per step). The best
experience mode, once it exists, is one more name in ``--predictors``.

Each imagined episode starts from the spec's ``history`` real frames (4, the paper's reset);
``--m 16`` starts it from 16, which the pretrained models read the push from (the lab's
pretrained page, stop 48). ``--sample`` makes a pretrained surrogate draw each imagined step
from its predicted distribution instead of taking the mean (the lab's pretrained page, stop 51).

Rows report the mean ± std over seeds of each seed's mean real return, each seed's (seeds
``--first-seed`` on, in order: for an interval over seeds), and the wall time of training plus evaluation.
"""

from __future__ import annotations

import argparse
import platform
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize

import fwm_gym  # noqa: F401  (registers the ids)
from fwm_gym.gym.vector import make_vec_env
from fwm_gym.pipeline.observation import LatentObservation
from fwm_gym.predict import BasePredictor, Prediction, PredictionRequest
from fwm_gym.world.worlds import get_world

REAL_ID, SURROGATE_ID, SPEC = "fwm/CartPolePixels-v0", "FWM-CartPole-v0", "cartpole_pymunk"


@dataclass
class Row:
    policy: str
    trained_in: str
    observation: str
    steps: int
    returns: list[float]  # one mean real return per seed
    seconds: float
    note: str = ""

    def cells(self) -> list[str]:
        r = np.asarray(self.returns)
        score = f"{r.mean():.1f} ± {r.std():.1f}" if len(r) else "not run"
        each = ", ".join(f"{x:.1f}" for x in r)  # in the order of the seeds
        return [self.policy, self.trained_in, self.observation, f"{self.steps:,}", score, str(len(r)), each, f"{self.seconds:.0f}", self.note]


def ppo(observation: str, venv: VecEnv, seed: int) -> PPO:
    """PPO with rl-zoo's CartPole-v1 settings (MlpPolicy) or a small Atari-like CnnPolicy."""
    if observation == "latent":
        return PPO(
            "MlpPolicy",
            venv,
            n_steps=32,
            batch_size=256,
            gae_lambda=0.8,
            gamma=0.98,
            n_epochs=20,
            ent_coef=0.0,
            learning_rate=lambda f: 1e-3 * f,
            clip_range=lambda f: 0.2 * f,
            seed=seed,
            device="cpu",
        )
    return PPO("CnnPolicy", venv, n_steps=64, batch_size=128, n_epochs=4, learning_rate=2.5e-4, gamma=0.98, seed=seed, device="cpu")


REAL_LATENT = {"source": "calibrated"}
_OFFSET: dict[str, np.ndarray] = {}


def segmentation_offset(frames: int = 100, seed: int = 12_345) -> np.ndarray:
    """The mean (segmented - exact) centroid over real frames of random episodes, ``(n, 2)`` px:
    what segmentation adds to the exact centroid (the pole's y: about -0.45 px)."""
    if "offset" not in _OFFSET:
        world = get_world("cartpole")
        env = LatentObservation(gym.make(REAL_ID), SPEC)
        rng = np.random.default_rng(seed)
        diffs = []
        _, info = env.reset(seed=seed)
        for _ in range(frames):
            _, _, terminated, truncated, info = env.step(int(rng.integers(2)))
            exact = world.true_latent(info["state"])
            diffs.append([np.subtract(info["latent"][n], exact[n]) for n in world.world_spec.object_names])
            if terminated or truncated:
                _, info = env.reset()
        _OFFSET["offset"] = np.mean(diffs, axis=0)
    return _OFFSET["offset"]


def real_env(observation: str, source: str = "calibrated") -> gym.Env:
    """The real cart pole, observed by frames or by the latent of its frames:

    * ``"segmented"``: the colour segmentation's centroids, as the surrogate's reset frames
      give them (~30 ms a frame on this shared CPU: slow for long episodes);
    * ``"calibrated"`` (default): the exact centroids from the true state plus the mean
      segmentation offset (:func:`segmentation_offset`), i.e. segmentation without its noise
      (residual std 0.03-0.08 px);
    * ``"true"``: the exact centroids.
    """
    env = gym.make(REAL_ID)  # terminate=True: Gymnasium's CartPole termination
    if observation != "latent" or source == "segmented":
        return LatentObservation(env, SPEC) if observation == "latent" else env
    world = get_world("cartpole")
    names = world.world_spec.object_names
    offset = segmentation_offset() if source == "calibrated" else np.zeros((len(names), 2))

    def latent(info: dict[str, Any]) -> dict[str, Any]:
        exact = world.true_latent(info["state"])
        return {n: tuple(np.add(exact[n], offset[i])) for i, n in enumerate(names)}

    return LatentObservation(env, SPEC, true_latent=latent)


def evaluate(model: PPO | None, norm: VecNormalize | None, observation: str, episodes: int, seed: int, source: str = "calibrated") -> float:
    """Mean real return over ``episodes`` (``model=None``: uniform random actions, no observation needed)."""
    env = real_env("frame" if model is None else observation, source)
    rng = np.random.default_rng(seed)
    total = []
    for i in range(episodes):
        obs, _ = env.reset(seed=10_000 * (seed + 1) + i)
        done, ret = False, 0.0
        while not done:
            if model is None:
                action = int(rng.integers(2))
            else:
                o = norm.normalize_obs(obs[None]) if norm is not None else obs[None]
                action = int(model.predict(o, deterministic=True)[0][0])
            obs, reward, terminated, truncated, _ = env.step(action)
            ret += float(reward)
            done = terminated or truncated
        total.append(ret)
    env.close()
    return float(np.mean(total))


def train_and_score(
    predictor: Any, observation: str, steps: int, seed: int, n_envs: int, episodes: int, m: int | None = None, sample: bool = False
) -> float:
    """PPO trained for ``steps`` in ``predictor``'s surrogate (``"real"``: the real world), scored
    on the real world; ``sample``: the surrogate draws each step from the predicted distribution."""
    source = REAL_LATENT["source"]
    if predictor == "real":
        venv: VecEnv = DummyVecEnv([lambda: real_env(observation, source)] * n_envs)
        venv.seed(seed)
    else:
        kwargs = {"observation": observation, "history": m}  # history None: the spec's
        drawn = {"sample": True} if sample else None
        venv = make_vec_env(SURROGATE_ID, n_envs, seed=seed, predictor=predictor, predictor_kwargs=drawn, env_kwargs=kwargs)
    norm = None
    if observation == "latent":
        venv = norm = VecNormalize(venv, norm_obs=True, norm_reward=False)
    model = ppo(observation, venv, seed)
    model.learn(steps)
    if norm is not None:
        norm.training = False
    venv.close()
    return evaluate(model, norm, observation, episodes, seed, source)


@dataclass
class TrueLatentData:
    """Real cart-pole sequences as ``train_baseline`` reads them: centroids and actions."""

    latents: np.ndarray  # (N, T, n, 2)
    actions: np.ndarray  # (N, T) int
    config: dict[str, Any]

    def __len__(self) -> int:
        return len(self.latents)


def true_latent_data(sequences: int, length: int, seed: int) -> TrueLatentData:
    """Real pymunk cart-pole sequences (no termination, so falls are seen), half the actions a
    noisy state-feedback balancer's, half uniform; centroids from the true state (the exact
    ones that segmentation measures, at no segmentation cost)."""
    world = get_world("cartpole")
    env = gym.make(REAL_ID, terminate=False)
    rng = np.random.default_rng(seed)
    xy, acts = [], []
    for i in range(sequences):
        _, info = env.reset(seed=seed + i)
        seq, seq_a = [], []
        noise = 1.0 if i % 2 else 0.3
        for _ in range(length):
            x, v, theta, omega = info["state"]
            action = int(rng.integers(2)) if rng.random() < noise else int(theta + 0.3 * omega + 0.05 * x + 0.1 * v > 0)
            latent = world.true_latent(info["state"])
            seq.append([latent[n] for n in world.world_spec.object_names])
            seq_a.append(action)
            _, _, _, _, info = env.step(action)
        xy.append(seq)
        acts.append(seq_a)
    return TrueLatentData(np.asarray(xy, float), np.asarray(acts, np.int64), {"world": "cartpole"})


class LinearWorldModel(BasePredictor):
    """A least-squares linear world model on the centroid latent: the next step's motion of
    every object from the objects' positions relative to the first one (the pole's lean over
    the cart), the last two motions and the one-hot actions of this step and the one before
    (the pymunk world integrates a step's force over 10 substeps, so the last frame-to-frame
    motion holds only half of the previous push: without that action the cart's one-step error
    is 0.053 px, with it 0.002). Trained on recorded real sequences (:func:`true_latent_data`),
    never on the env it is scored in."""

    batched = True

    def __init__(self, data: TrueLatentData, n_actions: int = 2, ridge: float = 1e-6):
        super().__init__()
        self.n_actions = n_actions
        xs, ys = [], []
        for seq, acts in zip(data.latents, data.actions):
            for t in range(2, len(seq) - 1):
                xs.append(self._features(seq[t - 2 : t + 1], int(acts[t - 1]), int(acts[t])))
                ys.append((seq[t + 1] - seq[t]).reshape(-1))
        x, y = np.asarray(xs), np.asarray(ys)
        self.weights = np.linalg.solve(x.T @ x + ridge * np.eye(x.shape[1]), x.T @ y)

    def _features(self, window: np.ndarray, previous: int, action: int) -> np.ndarray:
        now, v1, v2 = window[-1], window[-1] - window[-2], window[-2] - window[-3]
        onehots = np.eye(self.n_actions)[[previous, action]].reshape(-1)
        return np.concatenate([(now - now[:1]).reshape(-1), v1.reshape(-1), v2.reshape(-1), onehots, [1.0]])

    def predict(self, requests: Sequence[PredictionRequest]) -> list[Prediction]:
        out = []
        for r in requests:
            hist = r.history if len(r.history) >= 3 else np.concatenate([np.repeat(r.history[:1], 3 - len(r.history), 0), r.history])
            acts = [a for a in r.actions if a is not None] or [0]
            previous = int(acts[-2]) if len(acts) > 1 else int(acts[-1])
            motion = self._features(hist[-3:], previous, int(r.actions[-1])) @ self.weights
            out.append(Prediction(r.history[-1] + motion.reshape(-1, 2), None, {"tokens_generated": 0}))
        return out


def mlp_predictor(path: str | None, seed: int) -> Any:
    """The centroid MLP (m=4) of ``path`` (``fwm-gym train --kind mlp``), or one trained here on
    400 real sequences of 50 steps (:func:`true_latent_data`; 150 epochs, ~20 s)."""
    from fwm_gym.predict.learned import load_baseline, train_baseline

    if path:
        return load_baseline(path)
    data = true_latent_data(400, 50, seed)
    return train_baseline("mlp", data, get_world("cartpole").world_spec, 4, epochs=150, seed=seed, progress=False)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--predictors", default="constant-velocity,mlp,llm@1024", help="comma list; NAME@STEPS for its own budget")
    p.add_argument("--observations", default="latent", help="comma list of latent, frame")
    p.add_argument("--steps", type=int, default=20_000, help="imagined (and real) training steps per run")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--first-seed", type=int, default=0, help="the seeds are FIRST .. FIRST + SEEDS - 1 (training and evaluation)")
    p.add_argument("--episodes", type=int, default=20, help="real evaluation episodes per seed")
    p.add_argument("--n-envs", type=int, default=8)
    p.add_argument("--mlp", default=None, help="a trained centroid MLP (fwm-gym train --kind mlp --m 4); default: trained here")
    p.add_argument("--no-real", action="store_true", help="skip the PPO-on-the-real-world reference row")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--m", type=int, default=None, help="real frames each surrogate episode starts from (the env's history=; default: the spec's)")
    p.add_argument("--sample", action="store_true", help="the pretrained surrogates draw each step from their predicted distribution")
    p.add_argument(
        "--real-latent",
        choices=("calibrated", "segmented", "true"),
        default="calibrated",
        help="how the real world's latent is observed (in training on it and in every evaluation)",
    )
    p.add_argument("--quick", action="store_true", help="latent only, constant velocity and MLP, 1 seed, 10,000 steps")
    p.add_argument("--out", type=Path, default=Path("runs/bench_imagination/results.md"))
    return p


def main() -> None:
    a = _parser().parse_args()
    if a.quick:
        a.predictors, a.observations, a.seeds, a.steps = "constant-velocity,mlp", "latent", 1, 10_000
    torch.set_num_threads(a.threads)
    REAL_LATENT["source"] = a.real_latent
    seeds = list(range(a.first_seed, a.first_seed + a.seeds))
    rows: list[Row] = []

    def report(row: Row) -> None:
        rows.append(row)
        print(" | ".join(row.cells()), flush=True)

    t = time.perf_counter()
    for obs in a.observations.split(","):
        report(Row("random", "-", obs, 0, [evaluate(None, None, obs, a.episodes, s) for s in seeds], time.perf_counter() - t))
        if not a.no_real:
            t = time.perf_counter()
            report(
                Row(
                    "PPO",
                    "real world",
                    obs,
                    a.steps,
                    [train_and_score("real", obs, a.steps, s, a.n_envs, a.episodes) for s in seeds],
                    time.perf_counter() - t,
                )
            )
        for entry in a.predictors.split(","):
            name, _, budget = entry.partition("@")
            steps = int(budget) if budget else a.steps
            t = time.perf_counter()
            predictor: Any = name
            if name.split(":")[0] == "mlp":
                predictor = mlp_predictor(name.partition(":")[2] or a.mlp, 0)
            elif name == "linear":
                predictor = LinearWorldModel(true_latent_data(200, 50, 0))
            scores = [train_and_score(predictor, obs, steps, s, a.n_envs, a.episodes, a.m, a.sample) for s in seeds]
            note = ", ".join(([] if a.m is None else [f"m = {a.m}"]) + (["sampled"] if a.sample else []))
            report(Row("PPO", f"surrogate: {name}", obs, steps, scores, time.perf_counter() - t, note))
        t = time.perf_counter()

    header = [
        "policy",
        "trained in",
        "observation",
        "training steps",
        "real return (mean ± std over seeds)",
        "seeds",
        "each seed's",
        "wall s",
        "note",
    ]
    lines = [
        f"# bench_imagination ({platform.processor() or platform.machine()}, torch {torch.__version__}, {a.threads} thread(s); "
        f"{a.episodes} real episodes per seed, {a.n_envs} envs; real latent: {a.real_latent})",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
        *("| " + " | ".join(r.cells()) + " |" for r in rows),
    ]
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text("\n".join(lines) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
