"""``dream``: train an agent for the real task mostly in imagination (Dyna / MBPO on centroids).

The loop alternates, until ``real_steps`` real transitions are spent:

1. **act in the real world**: the first ``first_steps`` with uniformly random actions, then
   ``round_steps`` per round with the current agent (its sampled actions, and a uniformly
   random one with probability ``explore``); every step's centroids and action go into the
   experience (:class:`~fwm_gym.training.real.Experience`);
2. **refit the world model**: an ensemble of centroid MLPs trained on all the experience
   (:class:`~fwm_gym.training.ensemble.Ensemble`): on one-step pairs, then (``rollout`` = H >
   0, the default 10) on its own H-step rollouts of the experience's windows, since the
   imagined episodes feed its predictions back; before the refit, its one-step error on the
   round's new real steps (states the policy visited, not trained on) is logged;
3. **train the agent in imagination**: ``imagined_steps`` steps of the SB3 algorithm ``algo``
   in the batched imagined world (:class:`~fwm_gym.training.surrogate.DreamVecEnv`), whose
   episodes start from real states of the experience (a share ``first_share`` of them from a
   real episode's reset state, the real task's start); the agent and its observation
   normalisation carry over from round to round. With ``freeze_norm``, the normalisation stops
   learning after round 0: otherwise its running mean and variance follow each round's
   imagined states, and the same weights then act differently on the same real observation
   however small the learning rate. With ``anneal``, the learning rate (and PPO's clip range)
   fall linearly over the whole run's imagined steps, as rl-zoo's ``lin_`` schedules do over
   one ``learn`` call (:class:`RunSchedule`; SB3 sees one call per round);
4. **score it on the real world**: ``eval_episodes`` deterministic episodes on seeds of their
   own. These real steps never enter the experience or the budget (they only draw the curve;
   ``eval_steps`` in the CSV counts them).

The saved agent is, with ``keep="best"`` (the default), the round's whose own real episodes
of the next round (the budget's, with their exploration) had the highest mean return
(``collected_return`` in the CSV; the latest round among equals; episodes cut short by the
budget count only where a round has no other). The last round's agent has no such episodes
and is kept only when no round was scored. Nothing outside the budget chooses. With
``keep="last"`` it is the last round's.

``out`` receives ``curve.csv`` (one row per round: real transitions, real return, model
error, disagreement, seconds), ``curve.png`` (real return against real transitions),
TensorBoard logs in ``tb/`` (SB3's training logs, and ``real/return`` against real transitions
in ``tb/real``), and the agent (``agent.zip`` and ``agent.json``,
:func:`~fwm_gym.training.agent.save_agent`) that :func:`evaluate` reloads. Episode seeds: real
training episodes ``1_000_000 (seed + 1) + i``, the curve's episodes ``1_000_000 (seed + 1) +
500_000 + i``; :func:`evaluate` runs episodes ``seed, seed + 1, ...`` of its own seed.
"""

from __future__ import annotations

import csv
import functools
import json
import logging
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

from fwm_gym.training.agent import AGENT_FILE, LANDER_PPO, META_FILE, RealAgent, discrete_algorithm, make_agent, save_agent
from fwm_gym.training.ensemble import Ensemble
from fwm_gym.training.real import OBSERVE, Episode, Experience, TrackData, real_env, run_episode
from fwm_gym.training.surrogate import DreamVecEnv
from fwm_gym.world.worlds import get_world

__all__ = ["DREAM_PPO", "RECIPES", "DreamConfig", "DreamResult", "RunSchedule", "anneal_agent", "dream", "evaluate", "recipe_settings"]

log = logging.getLogger(__name__)


DREAM_PPO: dict[str, Any] = {"gamma": 0.995, "learning_rate": 3e-4}
"""What the loop changes of rl-zoo's PPO settings (:data:`~fwm_gym.training.agent.PPO_SETTINGS`),
unless ``agent_kwargs`` say otherwise: a longer discount, so that an edge termination 150 steps
away counts, and a smaller constant learning rate, at which PPO does not collapse from round to
round (chosen on tuning seeds; ``docs/lab/dream.md``)."""


RECIPES: dict[str, dict[str, Any]] = {
    "default": {},
    "lander": {"n_envs": 16, "imagined_steps": 16384, "horizon": 500, "anneal": True, "keep": "last", "agent_kwargs": LANDER_PPO},
}
"""Named settings of the loop (:class:`DreamConfig`'s fields), which explicit settings override.
``default``: :class:`DreamConfig`'s own, chosen on the cart poles. ``lander``: rl-zoo's
LunarLander PPO (:data:`~fwm_gym.training.agent.LANDER_PPO`: 16 envs, one 16,384-step update a
round), imagined episodes of 500 steps, the learning rate and clip range annealed over the run,
and the last round's agent kept (annealed, it is the one PPO settled on; the best-collected
round's was worse in 5 of 6 tuning runs). Chosen on the pymunk lander's tuning seeds
(``docs/lab/dream.md``). Both train the world model on its own 10-step rollouts
(:class:`DreamConfig`'s ``rollout``): neutral on the cart poles' tuning seeds, better on the
lander's; the default's 24,576 imagined steps a round are what balanced the cart poles."""


def recipe_settings(recipe: str, **settings: Any) -> dict[str, Any]:
    """The settings of ``recipe`` (:data:`RECIPES`) with ``settings`` over them; the
    ``agent_kwargs`` of both are merged, the explicit ones winning (``ValueError`` for an
    unknown recipe)."""
    if recipe not in RECIPES:
        raise ValueError(f"Expected a recipe in {sorted(RECIPES)}, got {recipe!r}")
    base = RECIPES[recipe]
    agent = {**base.get("agent_kwargs", {}), **settings.get("agent_kwargs", {})}
    return {**base, **settings, **({"agent_kwargs": agent} if agent else {})}


@dataclass
class DreamConfig:
    """The loop's settings (see the module docstring; ``agent_kwargs`` override the SB3
    algorithm's settings; ``members``: ensemble size, 1 for a single MLP; ``penalty``, ``cost``,
    ``unsafe_ends`` and ``max_disagreement``: :class:`~fwm_gym.training.surrogate.DreamVecEnv`'s)."""

    algo: str = "PPO"
    observe: str = "true"
    first_steps: int = 500
    round_steps: int = 500
    imagined_steps: int = 24576
    n_envs: int = 8
    horizon: int = 200
    members: int = 1
    penalty: float = 0.0
    cost: float = 0.0
    unsafe_ends: bool = False
    max_disagreement: float = float("inf")
    explore: float = 0.1
    eval_episodes: int = 5
    gradient_steps: int = 600
    refit_steps: int = 200
    rollout: int = 10
    rollout_steps: int = 200
    anneal: bool = False
    first_share: float = 0.0
    freeze_norm: bool = False
    keep: str = "best"
    agent_kwargs: dict[str, Any] = field(default_factory=dict)

    def rounds(self, real_steps: int) -> int:
        """The rounds a budget of ``real_steps`` real transitions gives (one after the random steps)."""
        rest = max(int(real_steps) - self.first_steps, 0)
        return 1 + -(-rest // self.round_steps)

    def check(self) -> None:
        """``ValueError`` naming the first setting out of range."""
        discrete_algorithm(self.algo)
        if self.observe not in OBSERVE:
            raise ValueError(f"Expected observe one of {list(OBSERVE)}, got {self.observe!r}")
        for name in ("first_steps", "round_steps", "imagined_steps", "n_envs", "horizon", "members", "gradient_steps"):
            if not int(getattr(self, name)) >= 1:
                raise ValueError(f"Expected {name} >= 1, got {getattr(self, name)!r}")
        if self.rollout < 0 or self.rollout_steps < 0:
            raise ValueError(f"Expected rollout >= 0 and rollout_steps >= 0, got {self.rollout!r}, {self.rollout_steps!r}")
        if (
            self.refit_steps < 0
            or self.eval_episodes < 0
            or not 0.0 <= self.explore <= 1.0
            or self.penalty < 0
            or self.cost < 0
            or not self.max_disagreement > 0
        ):
            raise ValueError("Expected refit_steps >= 0, eval_episodes >= 0, explore in [0, 1], penalty >= 0, cost >= 0 and max_disagreement > 0")
        if not 0.0 <= self.first_share <= 1.0:
            raise ValueError(f"Expected first_share in [0, 1], got {self.first_share!r}")
        if self.keep not in ("last", "best"):
            raise ValueError(f"Expected keep 'last' or 'best', got {self.keep!r}")


@dataclass
class RunSchedule:
    """A value falling linearly from ``start`` to ``end`` over ``total`` imagined steps of the
    whole run, as an SB3 schedule (a function of the progress remaining).

    SB3 counts the progress of one ``learn`` call: with ``reset_num_timesteps=False`` it is
    ``1 - n / (before + call)`` after ``n`` steps in all, where ``before`` is the steps of the
    earlier calls and ``call`` this call's; :func:`dream` sets both before each round, and the
    schedule turns the progress back into ``n``.
    """

    start: float
    total: int
    end: float = 0.0
    before: int = 0
    call: int = 1

    def __call__(self, progress_remaining: float) -> float:
        done = (1.0 - float(progress_remaining)) * (self.before + self.call)
        return self.start + (self.end - self.start) * min(max(done / self.total, 0.0), 1.0)


def anneal_agent(model: Any, total: int) -> list[RunSchedule]:
    """Replace ``model``'s learning rate (and PPO's clip range) by :class:`RunSchedule` s over
    ``total`` steps, from their values now; before each ``learn`` call, set each schedule's
    ``before`` and ``call``."""
    scheds = []
    for attr, value in (("lr_schedule", model.learning_rate), ("clip_range", getattr(model, "clip_range", None))):
        if value is None:
            continue
        start = value if isinstance(value, float | int) else value(1.0)
        sched = RunSchedule(float(start), total)
        setattr(model, attr, sched)
        scheds.append(sched)
    return scheds


@dataclass
class DreamResult:
    """What :func:`dream` made: one row per round (as in ``curve.csv``) and the output folder."""

    rows: list[dict[str, Any]]
    out: Path


def _collect(
    env: Any, exp: Experience, policy: Any, steps: int, explore: float, rng: np.random.Generator, next_seed: int
) -> tuple[list[Episode], int]:
    """Real episodes of ``policy`` until ``steps`` transitions are taken (the last one cut there)."""
    new: list[Episode] = []
    taken = 0
    while taken < steps:
        ep = run_episode(env, policy, next_seed, explore, rng, max_steps=steps - taken)
        next_seed += 1
        taken += len(ep)
        new.append(ep)
    exp.episodes.extend(new)
    return new, next_seed


def _curve(rows: list[dict[str, Any]], out: Path, title: str) -> None:
    """``curve.csv`` and ``curve.png``: real return against real transitions."""
    with open(out / "curve.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.array([r["real_transitions"] for r in rows], float)
    y, s = np.array([r["real_return_mean"] for r in rows], float), np.array([r["real_return_std"] for r in rows], float)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(x, y, marker="o", label="agent trained in imagination")
    ax.fill_between(x, y - s, y + s, alpha=0.2)
    ax.set_xlabel("real transitions (training experience)")
    ax.set_ylabel("real return (deterministic)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "curve.png", dpi=100)
    plt.close(fig)


def _collected_return(episodes: list[Episode]) -> float:
    """Mean real return of a round's collected episodes (the whole ones, if any)."""
    whole = [e.ret for e in episodes if not e.cut]
    return float(np.mean(whole or [e.ret for e in episodes]))


def _keep(out: Path, rows: list[dict[str, Any]], keep: str) -> int:
    """Put the kept round's agent (see the module docstring) in ``out``; its round."""
    if keep == "last":
        return int(rows[-1]["round"])  # already in ``out``
    scored = [r for r in rows if not np.isnan(r["collected_return"])]
    best = int(max(scored, key=lambda r: (r["collected_return"], r["round"]))["round"]) if scored else int(rows[-1]["round"])
    for name in (AGENT_FILE, META_FILE):
        shutil.copyfile(out / "rounds" / str(best) / name, out / name)
    return best


def _log_real(real_log: Any, mean: float, error: float, transitions: int) -> None:
    """The round's real return and model error in TensorBoard, against real transitions."""
    real_log.record("real/return", mean)
    real_log.record("real/model_error_px", error)
    real_log.dump(step=transitions)


def _actor(model: Any, norm: VecNormalize) -> Any:
    """``act(obs, deterministic=True) -> action`` of ``model`` on real observations, normalised by ``norm``."""

    def act(o: np.ndarray, deterministic: bool = True) -> int:
        return int(model.predict(norm.normalize_obs(o[None]), deterministic=deterministic)[0][0])

    return act


def _score(env: Any, act: Any, seeds: range) -> tuple[float, float, int]:
    """Mean and std of the real return of deterministic episodes on ``seeds``, and their steps."""
    eps = [run_episode(env, act, s) for s in seeds]
    rets = [e.ret for e in eps]
    return (float(np.mean(rets)), float(np.std(rets)), sum(len(e) for e in eps)) if eps else (float("nan"), float("nan"), 0)


def _config(algo: str, real_steps: int, settings: dict[str, Any]) -> DreamConfig:
    """The checked :class:`DreamConfig` of ``settings`` (``ValueError`` for an unknown one, a
    value out of range or a budget below 1)."""
    unknown = sorted(set(settings) - set(DreamConfig.__dataclass_fields__) - {"algo"})
    if unknown:
        raise ValueError(f"Unknown dream settings {unknown}; known: {sorted(DreamConfig.__dataclass_fields__)}")
    cfg = DreamConfig(algo=algo, **settings)
    cfg.check()
    if not int(real_steps) >= 1:
        raise ValueError(f"Expected real_steps >= 1, got {real_steps!r}")
    return cfg


def _long_windows(exp: Experience, m: int, rollout: int) -> TrackData | None:
    """The experience's windows of ``m + rollout`` steps for the ensemble's rollout phase
    (``None`` when it is off, or no episode is that long yet)."""
    if not rollout:
        return None
    try:
        return exp.windows(m, ahead=rollout)
    except ValueError:  # no episode has that many steps yet
        return None


def dream(world: str, real_steps: int, seed: int, out: str | Path, algo: str = "PPO", recipe: str = "default", **settings: Any) -> DreamResult:
    """Run the loop of the module docstring on ``world`` with a budget of ``real_steps`` real
    transitions; ``settings`` are :class:`DreamConfig`'s fields, over those of ``recipe``
    (:func:`recipe_settings`; ``ValueError`` for an unknown one or a value out of range)."""
    cfg, w = _config(algo, real_steps, recipe_settings(recipe, **settings)), get_world(world)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    env = real_env(w.name, cfg.observe)
    spec, m = w.world_spec, w.world_spec.history
    exp, rng = Experience(w.name), np.random.default_rng([seed, 3])
    n_actions = int(env.action_space.n)  # type: ignore[attr-defined]
    ensemble = Ensemble(spec, m, n_actions, cfg.members, cfg.gradient_steps, cfg.refit_steps, cfg.rollout, cfg.rollout_steps)
    next_seed, eval_seed = 1_000_000 * (seed + 1), 1_000_000 * (seed + 1) + 500_000
    new, next_seed = _collect(env, exp, lambda o: int(rng.integers(n_actions)), min(cfg.first_steps, real_steps), 1.0, rng, next_seed)
    real_log = configure(str(out / "tb" / "real"), ["tensorboard"])
    venv: DreamVecEnv | None = None
    norm: VecNormalize | None = None
    model: Any = None
    scheds: list[RunSchedule] = []
    rows: list[dict[str, Any]] = []
    tic = time.perf_counter()
    for rnd in range(10**6):
        error = ensemble.one_step_error(exp.windows(m, new)) if ensemble.members else float("nan")
        ensemble.fit(exp.windows(m), seed * 1000 + rnd, long=_long_windows(exp, m, cfg.rollout))
        starts, firsts = exp.starts(m), exp.starts(m, first=True)
        if venv is None:
            venv = DreamVecEnv(spec, ensemble, starts, env.action_space, cfg.n_envs, cfg.horizon, cfg.penalty, cfg.max_disagreement, seed, firsts, cfg.first_share, cfg.cost, cfg.unsafe_ends)  # type: ignore[arg-type]  # fmt: skip
            norm = VecNormalize(VecMonitor(venv), norm_obs=True, norm_reward=False)
            model = make_agent(cfg.algo, norm, seed, **{**(DREAM_PPO if cfg.algo == "PPO" else {}), **cfg.agent_kwargs})
            model.set_logger(configure(str(out / "tb"), ["csv", "tensorboard"]))
            if cfg.anneal:
                scheds = anneal_agent(model, cfg.rounds(real_steps) * cfg.imagined_steps)
        else:
            venv.set_world(ensemble, starts, firsts)
        for sched in scheds:
            sched.before, sched.call = model.num_timesteps, cfg.imagined_steps
        model.learn(cfg.imagined_steps, reset_num_timesteps=False)
        assert norm is not None
        norm.training = False
        act = _actor(model, norm)
        mean, std, eval_steps = _score(env, act, range(eval_seed + rnd * cfg.eval_episodes, eval_seed + (rnd + 1) * cfg.eval_episodes))
        row = {
            "round": rnd,
            "real_transitions": exp.transitions,
            "real_episodes": len(exp.episodes),
            "real_return_mean": mean,
            "real_return_std": std,
            "eval_episodes": cfg.eval_episodes,
            "eval_steps": eval_steps,
            "model_error_px": error,
            "collected_return": float("nan"),
            "imagined_steps": model.num_timesteps,
            "seconds": round(time.perf_counter() - tic, 1),
        }
        rows.append(row)
        log.info("dream round %d: %d real transitions, real return %.1f ± %.1f", rnd, exp.transitions, mean, std)
        _log_real(real_log, mean, error, exp.transitions)
        save_agent(model, norm, out / "rounds" / str(rnd) if cfg.keep == "best" else out, cfg.algo, w.name, cfg.observe)
        _curve(rows, out, f"{w.name}, {cfg.algo} in imagination, seed {seed}")
        if exp.transitions >= real_steps:
            break
        norm.training = not cfg.freeze_norm  # frozen: the policy's input scaling stays as round 0 left it
        new, next_seed = _collect(
            env, exp, functools.partial(act, deterministic=False), min(cfg.round_steps, real_steps - exp.transitions), cfg.explore, rng, next_seed
        )
        row["collected_return"] = _collected_return(new)
    kept = _keep(out, rows, cfg.keep)
    log.info("dream: kept round %d's agent (collected return %.1f)", kept, rows[kept]["collected_return"])
    (out / "config.json").write_text(
        json.dumps({"world": w.name, "real_steps": real_steps, "seed": seed, "recipe": recipe, **asdict(cfg)}, indent=2) + "\n"
    )
    env.close()
    real_log.close()
    return DreamResult(rows, out)


def evaluate(path: str | Path, episodes: int, seed: int) -> tuple[float, float, list[float]]:
    """The saved agent in ``path`` on ``episodes`` real episodes (seeds ``seed``, ``seed + 1``,
    ...): mean and std of the real return, and every return."""
    if not int(episodes) >= 1:
        raise ValueError(f"Expected episodes >= 1, got {episodes!r}")
    agent = RealAgent(path)
    env = agent.env()
    rets = [run_episode(env, agent.act, seed + i).ret for i in range(int(episodes))]
    env.close()
    return float(np.mean(rets)), float(np.std(rets)), rets
