"""The dream loop against PPO on the real world, with the same real budget, in one run.

python benchmarks/bench_dream.py --worlds cartpole --seeds 500,501,502 --real-steps 5000 \\
    --ppo-max 50000 --ppo-every 5000 --out docs/lab/dream/cartpole

For each world and seed:

* **dream**: :func:`fwm_gym.training.dream.dream` with ``--real-steps`` real transitions (its curve:
  ``--curve-episodes`` real episodes per round), then the saved agent is scored on
  ``--episodes`` fresh real episodes (:func:`fwm_gym.training.dream.evaluate`, seeds
  ``10_000_000 + 1000 * seed + i``, never seen in training);
* **PPO on the real world**: the same SB3 PPO settings (:data:`fwm_gym.training.agent.PPO_SETTINGS`
  with the recipe's and the loop's :data:`~fwm_gym.training.dream.DREAM_PPO` over them,
  ``VecNormalize`` observations, as many real envs as the dream's imagined ones, observed the same way), scored on the
  same fresh episodes after exactly ``--real-steps`` real transitions; it then trains on to
  ``--ppo-max`` real transitions, scored every ``--ppo-every`` on ``--curve-episodes`` episodes,
  to find the real transitions it needs to reach ``--reach`` (the same protocol as the dream
  curve's).

The ratio column is PPO's real transitions to first reach ``--reach`` over the dream's (``>``
when PPO did not reach it by ``--ppo-max``). Rows go to ``dream.md`` and ``dream.json`` in
``--out`` as they come (a stopped run keeps what it measured); each run's folder (curve.csv,
curve.png, the agent) under ``runs/``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

import fwm_gym  # noqa: F401  (registers the worlds)
from fwm_gym.training.agent import make_agent
from fwm_gym.training.dream import DREAM_PPO, DreamConfig, anneal_agent, dream, evaluate, recipe_settings
from fwm_gym.training.real import real_env, run_episode

EVAL_SEED = 10_000_000


def first_reach(points: list[tuple[int, float]], reach: float) -> int | None:
    """The first real-transition count whose score is at least ``reach`` (``None``: never)."""
    return next((n for n, r in points if r >= reach), None)


def ppo_real(
    world: str,
    observe: str,
    budget: int,
    ppo_max: int,
    every: int,
    seed: int,
    n_envs: int,
    episodes: int,
    curve_episodes: int,
    agent: dict[str, Any],
    anneal: bool = False,
) -> dict[str, Any]:
    """PPO on the real world, made with the settings ``agent`` over rl-zoo's: its fresh-episode
    score at ``budget`` and its curve to ``ppo_max`` (with ``anneal``, its learning rate and
    clip range fall linearly over ``ppo_max`` steps)."""
    venv = DummyVecEnv([lambda: real_env(world, observe) for _ in range(n_envs)])
    venv.seed(seed)
    norm = VecNormalize(venv, norm_obs=True, norm_reward=False)
    model = make_agent("PPO", norm, seed, **agent)
    scheds = anneal_agent(model, ppo_max) if anneal else []
    env = real_env(world, observe)

    def act(o: np.ndarray) -> int:
        return int(model.predict(norm.normalize_obs(o[None]), deterministic=True)[0][0])

    out: dict[str, Any] = {"curve": []}
    done = 0
    marks = sorted({*range(every, ppo_max + 1, every), budget})
    tic = time.perf_counter()
    for mark in marks:
        for sched in scheds:
            sched.before, sched.call = model.num_timesteps, mark - done
        model.learn(mark - done, reset_num_timesteps=False)
        done = mark
        norm.training = False
        seeds = range(EVAL_SEED + 1000 * seed + 500, EVAL_SEED + 1000 * seed + 500 + curve_episodes)
        out["curve"].append((mark, float(np.mean([run_episode(env, act, s).ret for s in seeds]))))
        if mark == budget:
            rets = [run_episode(env, act, EVAL_SEED + 1000 * seed + i).ret for i in range(episodes)]
            out.update(at_budget=float(np.mean(rets)), at_budget_std=float(np.std(rets)), seconds=time.perf_counter() - tic)
        norm.training = True
        if mark >= budget and out["curve"][-1][1] >= 500.0 - 1e-9:
            break  # solved: the first reach is known
    venv.close()
    return out


def ratio(dream_at: int | None, ppo_at: int | None, ppo_max: int) -> str:
    """PPO's real transitions over the dream's to reach one return (``>`` where PPO never did)."""
    if dream_at is None:
        return "-"
    return f"{ppo_at / dream_at:.1f}" if ppo_at is not None else f"> {ppo_max / dream_at:.1f}"


def table(rows: list[dict[str, Any]], reach: float) -> str:
    """The markdown table. The *same return* R of the ratio column is ``reach`` where the dream's
    curve reaches it, else the dream curve's best point (the saved agent need not be the last
    round's): the real transitions PPO's curve needs to first reach R, over the dream's."""
    head = (
        f"| world | seed | real budget | dream: real return (fresh episodes) | PPO on real: real return at the same budget | "
        f"dream reaches {reach:g} at | PPO on real reaches {reach:g} at | same return R (reach, or the dream curve's best) | dream reaches R at | "
        "PPO on real reaches R at | ratio (PPO / dream) at R | dream s | PPO s |\n" + "|---" * 13 + "|\n"
    )
    lines = []
    for r in rows:
        d, p = first_reach(r["dream_curve"], reach), first_reach(r["ppo_curve"], reach)  # at this table's reach, not the run's
        same = reach if d is not None else max(ret for _, ret in r["dream_curve"])
        d_same, p_same = first_reach(r["dream_curve"], same), first_reach(r["ppo_curve"], same) if r["ppo_curve"] else None
        lines.append(
            f"| {r['world']} | {r['seed']} | {r['real_steps']:,} | {r['dream_mean']:.1f} ± {r['dream_std']:.1f} | "
            f"{r['ppo_mean']:.1f} ± {r['ppo_std']:.1f} | {'not reached' if d is None else f'{d:,}'} | "
            f"{'not by ' + format(r['ppo_max'], ',') if p is None else f'{p:,}'} | {same:.1f} | {d_same:,} | "
            f"{'not by ' + format(r['ppo_max'], ',') if p_same is None else f'{p_same:,}'} | {ratio(d_same, p_same, r['ppo_max'])} | "
            f"{r['dream_s']:.0f} | {r['ppo_s']:.0f} |"
        )
    return head + "\n".join(lines) + "\n"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--worlds", default="cartpole,gym_cartpole")
    p.add_argument("--seeds", default="500,501,502", help="reported seeds (docs/lab/dream.md lists the seeds choices were made on)")
    p.add_argument("--real-steps", type=int, default=5000)
    p.add_argument("--episodes", type=int, default=20, help="fresh real episodes scoring each final agent")
    p.add_argument("--curve-episodes", type=int, default=3, help="real episodes per point of the curves")
    p.add_argument("--recipe", default="default", help="the dream's named settings (fwm_gym.training.dream.RECIPES), in both arms where they apply")
    p.add_argument("--imagined-steps", type=int, default=None, help="default: the recipe's")
    p.add_argument("--members", type=int, default=1)
    p.add_argument("--penalty", type=float, default=0.0)
    p.add_argument("--cost", type=float, default=0.0, help="the dream's cost per imagined unsafe step (fwm-gym dream --cost)")
    p.add_argument("--unsafe-ends", action="store_true", help="an imagined unsafe step ends the dream's imagined episode")
    p.add_argument(
        "--rollout", type=int, default=None, help="the dream's world model also trains on its own rollouts of this many steps (default: the recipe's)"
    )
    p.add_argument("--gamma", type=float, default=None, help="PPO's discount, in both arms (default: the recipe's, else 0.995)")
    p.add_argument("--lr", type=float, default=None, help="PPO's learning rate, in both arms (default: the recipe's, else 3e-4)")
    p.add_argument(
        "--anneal",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="learning rate and clip range fall linearly to 0 (dream: over its imagined steps; PPO on real: over --ppo-max)",
    )
    p.add_argument("--horizon", type=int, default=None, help="imagined steps before an imagined episode is cut (default: the recipe's)")
    p.add_argument("--first-share", type=float, default=0.0, help="share of imagined episodes started from a real reset state")
    p.add_argument("--freeze-norm", action="store_true", help="the dream's observation normalisation stops learning after its first round")
    p.add_argument(
        "--keep", choices=("last", "best"), default=None, help="the dream's saved agent (fwm_gym.training.dream's keep; default: the recipe's)"
    )
    p.add_argument("--observe", default="true")
    p.add_argument("--reach", type=float, default=475.0)
    p.add_argument("--ppo-max", type=int, default=50_000)
    p.add_argument("--ppo-every", type=int, default=5000)
    p.add_argument("--n-envs", type=int, default=None, help="envs of both arms (default: the recipe's, else 8)")
    p.add_argument("--no-ppo", action="store_true")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=Path("runs/bench_dream"))
    p.add_argument("--table-only", action="store_true", help="rewrite dream.md from the rows in --out/dream.json, running nothing")
    return p


def main() -> None:
    a = _parser().parse_args()
    torch.set_num_threads(a.threads)
    a.out.mkdir(parents=True, exist_ok=True)
    store = a.out / "dream.json"
    rows: list[dict[str, Any]] = json.loads(store.read_text())["rows"] if store.is_file() else []
    if a.table_only:
        first = (a.out / "dream.md").read_text().splitlines()[0] if (a.out / "dream.md").is_file() else "# bench_dream"
        (a.out / "dream.md").write_text(f"{first}\n\n" + table(rows, a.reach))
        print(table(rows, a.reach))
        return
    load = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    machine = (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, {a.threads} thread(s); at start: {load}"
    )
    for world in a.worlds.split(","):
        for seed in (int(s) for s in a.seeds.split(",")):
            run_dir = a.out / "runs" / f"{world}_seed{seed}"
            tic = time.perf_counter()
            given = {"imagined_steps": a.imagined_steps, "members": a.members, "penalty": a.penalty, "cost": a.cost, "unsafe_ends": a.unsafe_ends, "rollout": a.rollout, "eval_episodes": a.curve_episodes,
                     "observe": a.observe, "anneal": a.anneal, "horizon": a.horizon, "first_share": a.first_share, "freeze_norm": a.freeze_norm,
                     "keep": a.keep, "n_envs": a.n_envs, "agent_kwargs": {k: v for k, v in (("gamma", a.gamma), ("learning_rate", a.lr)) if v is not None}}  # fmt: skip
            given = {k: v for k, v in given.items() if v is not None}
            settings = recipe_settings(a.recipe, **given)
            agent = {**DREAM_PPO, **settings.get("agent_kwargs", {})}  # what both arms' PPO is made with
            result = dream(world, a.real_steps, seed, run_dir, recipe=a.recipe, **given)
            mean, std, _ = evaluate(run_dir, a.episodes, EVAL_SEED + 1000 * seed)
            dream_s = time.perf_counter() - tic
            curve = [(r["real_transitions"], r["real_return_mean"]) for r in result.rows]
            row: dict[str, Any] = {"world": world, "seed": seed, "real_steps": a.real_steps, "dream_mean": mean, "dream_std": std,
                                   "dream_curve": curve, "dream_reach": first_reach(curve, a.reach), "dream_s": dream_s,
                                   "settings": {"recipe": a.recipe, **settings, "agent_kwargs": agent}}  # fmt: skip
            if not a.no_ppo:
                ppo = ppo_real(world, a.observe, a.real_steps, a.ppo_max, a.ppo_every, seed, settings.get("n_envs", DreamConfig.n_envs), a.episodes,
                               a.curve_episodes, agent, settings.get("anneal", DreamConfig.anneal))  # fmt: skip
                row.update(ppo_mean=ppo["at_budget"], ppo_std=ppo["at_budget_std"], ppo_curve=ppo["curve"], ppo_s=ppo["seconds"])
                row.update(ppo_reach=first_reach(ppo["curve"], a.reach), ppo_max=a.ppo_max)
            else:
                row.update(ppo_mean=float("nan"), ppo_std=float("nan"), ppo_curve=[], ppo_s=0.0, ppo_reach=None, ppo_max=0)
            rows = [r for r in rows if (r["world"], r["seed"], r["real_steps"]) != (world, seed, a.real_steps)] + [row]
            print(table([row], a.reach).splitlines()[-1], flush=True)
            text = f"# bench_dream ({machine})\n\n" + table(rows, a.reach)
            (a.out / "dream.md").write_text(text)
            store.write_text(json.dumps({"args": {k: str(v) for k, v in vars(a).items()}, "rows": rows}, indent=2))
    print(f"wrote {a.out / 'dream.md'}")


if __name__ == "__main__":
    main()
