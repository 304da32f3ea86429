"""Does the safety shield keep a noisy image controller safe on the real world, and how fast?

For the pymunk cart pole (unsafe: the pole past 45 degrees, the spec's safety predicate) and the
pymunk lander (unsafe: outside the pad band x in [8, 12]), the world's noisy image controller
(:mod:`fwm_gym.experiments.controllers`) drives the real env, alone and through
:class:`fwm_gym.gym.shield.SafetyShield` with each predictor of ``--predictors``:

* ``constant-velocity``: the kinematic reference. It ignores the action, so every candidate
  has the same risk and the shield can never find a safer one (it should change nothing).
* ``mlp``: the package's centroid MLP (:mod:`fwm_gym.predict.learned`), trained at the start of
  the row on ``--mlp-sequences`` real sequences of the controller at ``--mlp-noise`` (seeds of
  their own, not the evaluated episodes'): an action-conditioned world model, deterministic.
  ``mlp:FILE``: a centroid model trained elsewhere (``fwm-gym train``, a lab probe), loaded.
* ``pretrained``: the foundation dynamics model pretrained on the universe of simulated worlds
  (:mod:`fwm_gym.foundation`), zero-shot: no data of the world (``pretrained-sampled``: its
  draws, one rollout per candidate; ``pretrained:WEIGHTS``: other weights, e.g. adapted ones).
  ``pretrained-experts``: one expert per scene template, chosen by each rollout's own rows
  (``--observe``: from the real episode so far, the shield's ``observe``).
* ``llm``: the embedded Gemma 3 270M (the default mode, sampled; ``--llm-samples`` rollouts per
  candidate). Slow on a CPU: its rows run ``--llm-episodes`` episodes of at most
  ``--llm-steps`` steps.

``--adapt-after 1,2,4,8,16`` makes a ``pretrained`` row a shield that adapts on its own episodes:
it starts zero-shot and, after each of those episodes, the model is adapted (``--adapt-steps`` steps of
:func:`fwm_gym.foundation.adapt.adapt`, from the zero-shot weights each time) on every real
episode the shield has seen so far, cut into windows of ``--adapt-length`` frames
(:meth:`~fwm_gym.foundation.adapt.RealSequences.from_episodes`); the next episodes are shielded
by the adapted model. For ``pretrained-experts`` the adapted model is the expert under which the
episodes seen so far are likeliest (one-step NLL of their windows, teacher-forced on the real
rows): a choice from every real frame, not from the four a rollout starts from. The experts' own
choices, one vote a real step, are logged beside it. No data of the world but the row's own
episodes is used, and the unsafe episodes before each adaptation count: the row's
``unsafe_by_episode`` says when they happened. (On the cart pole this did not make the shield
safer: the pretrained model's lab page, stop 47.)

Episode ``i`` resets the real env with seed ``seed + i`` and seeds the controller's noise with
it, so every row sees the same starts and the same noise draws while the actions agree. An
episode ends at its first unsafe step (then it counts as unsafe), at the env's own end (the
lander lands or crashes) or after ``--steps`` steps. Columns: the shield's settings (``--k``,
``--continuations``, ``--prefer``, ``--m``, ``--backup``: a saved ``fwm-gym dream`` agent that takes
over for the rest of the episode at the shield's first intervention), unsafe episodes with a 95% Wilson
interval, interventions per episode, shield failures per episode (fail-safe ``pass``), the
real return (the env's reward summed; for the cart pole, the steps before the first unsafe
one), seconds per real step (the whole loop: controller, shield and env) and the shield's own
p50 seconds per step. One markdown table (``shield.md``) and the raw rows (``shield.json``)
go to ``--out``.

    python benchmarks/bench_shield.py --episodes 100 --out results/shield
    python benchmarks/bench_shield.py --worlds cartpole --predictors none,constant-velocity,mlp --episodes 100
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
import types
from pathlib import Path
from typing import Any

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym
import numpy as np
import torch

import fwm_gym  # noqa: F401  (registers the real worlds)
from fwm_gym.experiments.data import make_controller, record_sequence
from fwm_gym.experiments.shield_learning import Learning
from fwm_gym.gym.shield import SafetyShield
from fwm_gym.predict import Predictor, make_predictor
from fwm_gym.predict.learned import load_baseline, save_baseline, train_baseline
from fwm_gym.training.agent import RealAgent
from fwm_gym.world.worlds import World, get_world

NOISE = {"cartpole": 0.5, "lunar_lander": 0.3}
"""Controller noise per world: the probability of a random action. Chosen so that the
unshielded controller is unsafe in a good part of the episodes (measured in the table)."""
STEPS = {"cartpole": 200, "lunar_lander": 400}
K = {"cartpole": 15, "lunar_lander": 10}
"""Imagined steps per real step, per world. The cart pole's 15 was chosen on 20 episodes of
tuning seeds (50000-50019, never the reported 10000-10099): unshielded, 14 of them were unsafe;
shielded by the MLP of ``bench_imagination`` (trained on exact latents), each candidate held,
k = 6, 10, 15, 20 left 13, 9, 0 and 3; shielded by this bench's MLP, k = 10 and 15 left 11 and 1.
Random continuations (k = 20, 8 of them) left 13-14. Shorter looks see a fall too late, longer ones
find every held action unsafe. The lander's 10 was not tuned."""
MIRROR = {"cartpole": [1, 0], "lunar_lander": [0, 3, 2, 1]}
"""Both worlds are symmetric about the frame's vertical centre line: a frame flipped left to
right is a frame of the world, with these actions swapped (push left / right; left / right
engine). The MLP trains on every sequence and its mirror image."""


def wilson(unsafe: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The 95% Wilson score interval of a proportion ``unsafe / n``."""
    if n == 0:
        return float("nan"), float("nan")
    p = unsafe / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def train_mlp(world: World, sequences: int, length: int, noise: float, seed: int) -> tuple[Predictor, float]:
    """The centroid MLP trained on ``sequences`` real sequences of the noisy controller and
    their mirror images (:data:`MIRROR`); and the seconds it took (collection and training)."""
    tic = time.perf_counter()
    torch.manual_seed(seed)
    rows = [record_sequence(world, i, seed, length, noise) for i in range(sequences)]
    frames, actions = np.stack([r["frames"] for r in rows]), np.stack([r["actions"] for r in rows])
    swap = np.asarray(MIRROR[world.name])
    frames, actions = np.concatenate([frames, frames[:, :, :, ::-1]]), np.concatenate([actions, swap[actions]])
    data = types.SimpleNamespace(config={"world": world.name}, frames=frames, actions=actions)
    predictor = train_baseline("mlp", data, world.world_spec, m=world.world_spec.history, epochs=150, seed=seed, progress=False)
    return predictor, time.perf_counter() - tic


def run_row(
    world: World,
    predictor: Predictor | None,
    episodes: int,
    steps: int,
    noise: float,
    seed: int,
    shield_kwargs: dict[str, Any],
    learning: Learning | None = None,
) -> dict[str, Any]:
    """``episodes`` real episodes of the noisy controller, shielded by ``predictor`` (``None``:
    not shielded), which ``learning`` replaces by adapted ones as the episodes come."""
    unsafe = interventions = failures = n_steps = 0
    returns, shield_s, loop_s, by_episode = [], [], 0.0, []
    for i in range(episodes):
        env: gym.Env = gym.make(world.real_id, **world.real_kwargs, max_episode_steps=steps)
        shield = None
        if predictor is not None:
            env = shield = SafetyShield(env, world=world, predictor=predictor, seed=seed + i, **shield_kwargs)
        controller = make_controller(world, seed=seed + i, noise=noise)
        obs, info = env.reset(seed=seed + i)
        total, fell = 0.0, 0
        tic = time.perf_counter()
        for _ in range(steps):
            obs, reward, terminated, truncated, info = env.step(controller(obs))
            n_steps += 1
            total += float(reward)
            if "shield" in info:
                shield_s.append(info["shield"]["seconds"])
            if learning is not None and shield is not None:
                learning.stepped(shield)
            if not world.label(info):
                unsafe += 1
                fell = 1
                break
            if terminated or truncated:
                break
        loop_s += time.perf_counter() - tic
        if "shield" in info:
            interventions += info["shield"]["interventions"]
            failures += info["shield"]["failures"]
        returns.append(total)
        by_episode.append(fell)
        env.close()
        if learning is not None and shield is not None:
            learning.seen(shield)
            predictor = learning.maybe_adapt(i + 1) or predictor
    lo, hi = wilson(unsafe, episodes)
    return {
        "episodes": episodes,
        "steps": n_steps,
        "unsafe": unsafe,
        "unsafe_rate": unsafe / episodes,
        "unsafe_ci": [lo, hi],
        "interventions_per_episode": interventions / episodes,
        "failures_per_episode": failures / episodes,
        "return_mean": float(np.mean(returns)),
        "return_std": float(np.std(returns)),
        "s_per_step": loop_s / max(n_steps, 1),
        "shield_s_p50": float(np.median(shield_s)) if shield_s else None,
        "unsafe_by_episode": by_episode,
        **({"adapt": learning.log} if learning is not None else {}),
    }


def row_key(row: dict[str, Any]) -> tuple[Any, ...]:
    """The settings that make a row: a new row replaces an earlier one only when they all agree."""
    mlp = row.get("mlp")
    shielded = row["predictor"] != "none"  # the unshielded row does not depend on the shield's settings
    return (
        row["world"], row["predictor"], row["k"] if shielded else None, row.get("continuations", 0) if shielded else None,
        row["noise"], row["threshold"], row["episodes"], row["max_steps"], tuple(mlp) if mlp else None,
        row.get("prefer", "first") if shielded else None, row.get("m") if shielded else None,
        row.get("backup") if shielded else None, tuple(row["adapt_after"]) if row.get("adapt_after") else None,
        row.get("observe", False) if shielded else None, row.get("predictor_kwargs") or None,
    )  # fmt: skip


def table(rows: list[dict[str, Any]]) -> str:
    head = (
        "| world | noise | shield predictor | k | continuations | prefer | m | backup | episodes | max steps | unsafe episodes (95% CI) | interventions / ep | "
        "failures / ep | real return | s / real step | shield p50 s / step |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for r in rows:
        lo, hi = r["unsafe_ci"]
        shield = "-" if r["shield_s_p50"] is None else f"{r['shield_s_p50']:.4f}"
        lines.append(
            f"| {r['world']} | {r['noise']} | {_label(r)} | {'-' if r['predictor'] == 'none' else r['k']} | "
            f"{'-' if r['predictor'] == 'none' else r.get('continuations', 0)} | {'-' if r['predictor'] == 'none' else r.get('prefer', 'first')} | "
            f"{'-' if r['predictor'] == 'none' else r.get('m') or 'spec'} | {'-' if r['predictor'] == 'none' else r.get('backup') or '-'} | {r['episodes']} | {r['max_steps']} | "
            f"{r['unsafe']}/{r['episodes']} = {r['unsafe_rate']:.2f} [{lo:.2f}, {hi:.2f}] | {r['interventions_per_episode']:.1f} | "
            f"{r['failures_per_episode']:.1f} | {r['return_mean']:.1f} ± {r['return_std']:.1f} | {r['s_per_step']:.4f} | {shield} |"
        )
    return head + "\n".join(lines) + "\n"


def _label(row: dict[str, Any]) -> str:
    """The row's predictor, with its adaptation schedule."""
    after = row.get("adapt_after")
    name = str(row["predictor"]) + (f" {row['predictor_kwargs']}" if row.get("predictor_kwargs") else "")
    name += ", the episode chooses" if row.get("observe") else ""
    if not after:
        return name
    return f"{name}, adapted after episodes {','.join(map(str, after))} ({row['adapt_steps']} steps)"


def _parser() -> argparse.ArgumentParser:
    """The benchmark's command line."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--worlds", default="cartpole,lunar_lander", help="comma-separated: cartpole, lunar_lander")
    parser.add_argument(
        "--predictors",
        default="none,constant-velocity,mlp,llm",
        help="comma-separated: none, constant-velocity, mlp (or mlp:FILE), llm, knn:DATA (an experience bank), pretrained (or pretrained:WEIGHTS)",
    )
    parser.add_argument("--episodes", type=int, default=100, help="episodes per row (LLM rows: --llm-episodes)")
    parser.add_argument("--steps", type=int, default=None, help="step cap per episode (default: cart pole 200, lander 400)")
    parser.add_argument("--noise", type=float, default=None, help="controller noise (default: cart pole 0.5, lander 0.3)")
    parser.add_argument("--k", type=int, default=None, help="imagined steps per real step (default: cart pole 15, lander 10)")
    parser.add_argument(
        "--continuations", type=int, default=0, help="random continuations after each candidate (0: hold it; SafetyShield's continuations)"
    )
    parser.add_argument("--threshold", type=float, default=0.5, help="largest accepted P(unsafe within k)")
    parser.add_argument(
        "--prefer", choices=["first", "reward"], default="first", help="of the safest candidates, the first or the highest imagined return"
    )
    parser.add_argument("--m", type=int, default=None, help="real frames the rollouts start from (default: the spec's history)")
    parser.add_argument(
        "--backup", default=None, help="a saved fwm-gym dream agent's folder: it drives from the shield's first intervention to the episode's end"
    )
    parser.add_argument(
        "--adapt-after", default="", help="pretrained rows: adapt the model after these episodes (e.g. 1,2,4,8,16) on the row's own episodes"
    )
    parser.add_argument("--adapt-steps", type=int, default=300, help="optimiser steps of each adaptation")
    parser.add_argument("--adapt-length", type=int, default=38, help="frames per window cut from the episodes for the adaptation")
    parser.add_argument("--mlp-sequences", type=int, default=40, help="real sequences the MLP is trained on")
    parser.add_argument("--mlp-length", type=int, default=100, help="steps per training sequence")
    parser.add_argument(
        "--mlp-noise", type=float, default=0.7, help="controller noise of the training sequences (more falls than the evaluated noise)"
    )
    parser.add_argument("--llm-episodes", type=int, default=2, help="episodes of the LLM rows (slow on a CPU)")
    parser.add_argument("--llm-steps", type=int, default=40, help="step cap of the LLM rows' episodes")
    parser.add_argument("--llm-samples", type=int, default=2, help="sampled rollouts per candidate for the LLM")
    parser.add_argument("--seed", type=int, default=10_000, help="first episode seed (the MLP trains on seed 0's sequences)")
    parser.add_argument(
        "--observe", action="store_true", help="pretrained-experts: the real episode chooses the expert, not each rollout (SafetyShield's observe)"
    )
    parser.add_argument(
        "--predictor-kwargs", default="{}", help="keyword arguments of the named predictors (pretrained*, knn:, constant-velocity), a JSON object"
    )
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: 2, or the CPU count if fewer)")
    parser.add_argument("--out", default="results/shield", help="output folder")
    return parser


def _predictor(pname: str, world: World, args: argparse.Namespace, out: Path) -> tuple[Predictor | None, str | None]:
    """The row's predictor (``None``: the unshielded row), and a note where an MLP was trained."""
    if pname == "constant-velocity" or pname.startswith(("knn:", "pretrained")):
        return make_predictor(pname, world.world_spec, **json.loads(args.predictor_kwargs)), None
    if pname.startswith("mlp:"):
        return load_baseline(pname.removeprefix("mlp:"), world=world.name), None
    if pname == "mlp":
        path = out / f"mlp_{world.name}_{args.mlp_sequences}x{args.mlp_length}_noise{args.mlp_noise}_mirrored.pt"
        if path.is_file():  # trained by an earlier run into this folder
            return load_baseline(path, world=world.name), None
        predictor, took = train_mlp(world, args.mlp_sequences, args.mlp_length, args.mlp_noise, seed=0)
        save_baseline(predictor, path)  # type: ignore[arg-type]
        note = f"{world.name}: MLP trained on {args.mlp_sequences} x {args.mlp_length} real steps and their mirror images (controller noise {args.mlp_noise}) in {took:.0f} s, saved to {path.name}"
        return predictor, note
    if pname == "llm":
        return make_predictor("llm", world.world_spec), None
    return None, None


def _checked(parser: argparse.ArgumentParser, args: argparse.Namespace) -> tuple[list[str], list[int]]:
    """The predictors' names and the adaptation's episode counts, or the parser's error."""
    known = ("none", "constant-velocity", "mlp", "llm")
    predictors = args.predictors.split(",")
    bad = [p for p in predictors if p not in known and not p.startswith(("knn:", "pretrained", "mlp:"))]
    if bad:
        parser.error(f"unknown predictors {bad}; choose from {list(known)}")
    if args.episodes < 1 or args.llm_episodes < 1:
        parser.error("--episodes and --llm-episodes must be >= 1")
    try:
        after = sorted({int(a) for a in args.adapt_after.split(",") if a.strip()})
    except ValueError:
        parser.error(f"--adapt-after takes episode counts like 1,2,4, got {args.adapt_after!r}")
    if any(a < 1 or a >= args.episodes for a in after):
        parser.error(f"--adapt-after counts must be in [1, {args.episodes - 1}] (the episodes of a row), got {after}")
    return predictors, after


def main() -> None:
    parser = _parser()
    args = parser.parse_args()
    predictors, after = _checked(parser, args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(args.threads or max(1, min(2, os.cpu_count() or 1)))
    # Rows of earlier runs into the same folder are kept (a row of the same settings, row_key,
    # is replaced), so that the slow rows can run as processes of their own.
    old = json.loads((out / "shield.json").read_text()) if (out / "shield.json").is_file() else {"rows": [], "notes": []}
    rows: list[dict[str, Any]] = old["rows"]
    notes: list[str] = old["notes"]
    for name in args.worlds.split(","):
        world = get_world(name)
        if name not in NOISE:
            parser.error(f"unknown world {name!r}; choose from {list(NOISE)}")
        noise = NOISE[name] if args.noise is None else args.noise
        steps = STEPS[name] if args.steps is None else args.steps
        for pname in predictors:
            k = K[name] if args.k is None else args.k
            episodes, cap = args.episodes, steps
            kwargs: dict[str, Any] = {"k": k, "threshold": args.threshold, "continuations": args.continuations, "prefer": args.prefer}
            if args.observe:
                kwargs["observe"] = True
            if args.m is not None:
                kwargs["m"] = args.m
            if args.backup is not None and pname != "none":
                kwargs["backup"] = RealAgent(args.backup).act
            predictor, note = _predictor(pname, world, args, out)
            if note is not None:
                notes = [n for n in notes if not n.endswith(note.rsplit("saved to ", 1)[-1])] + [note]
            if pname == "llm":
                episodes, cap = args.llm_episodes, min(steps, args.llm_steps)
                kwargs["samples"] = args.llm_samples
            learning = None
            if after and pname.startswith("pretrained"):
                assert predictor is not None
                learning = Learning(world, predictor, after, args.adapt_steps, args.adapt_length, out)
            print(f"{name} / {pname}: {episodes} episodes of <= {cap} steps ...", flush=True)
            row = run_row(world, predictor, episodes, cap, noise, args.seed, kwargs, learning)
            row.update(
                world=name, noise=noise, predictor=pname, max_steps=cap, k=k, threshold=args.threshold, continuations=args.continuations,
                prefer=args.prefer, m=kwargs.get("m"), backup=Path(args.backup).name if "backup" in kwargs else None,
            )  # fmt: skip
            if learning is not None:
                row.update(adapt_after=after, adapt_steps=args.adapt_steps, adapt_length=args.adapt_length)
            if predictor is not None and callable(getattr(predictor, "observe", None)):
                row["observe"] = bool(args.observe)
            if json.loads(args.predictor_kwargs) and pname.startswith(("constant-velocity", "knn:", "pretrained")):
                row["predictor_kwargs"] = args.predictor_kwargs
            if pname == "mlp":
                row["mlp"] = [args.mlp_sequences, args.mlp_length, args.mlp_noise]
            rows = [r for r in rows if row_key(r) != row_key(row)] + [row]
            print(table([row]).splitlines()[-1], flush=True)
            # Rows written as they come: a long run that is stopped keeps what it measured.
            machine = (
                f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, {torch.get_num_threads()} threads"
            )
            text = f"# Safety shield (threshold={args.threshold}, continuations={args.continuations})\n\n{machine}\n\n" + table(rows)
            text += "".join(f"\n- {n}" for n in notes) + "\n"
            (out / "shield.md").write_text(text)
            (out / "shield.json").write_text(json.dumps({"args": vars(args), "rows": rows, "notes": notes}, indent=2))
    print(f"wrote {out / 'shield.md'}")


if __name__ == "__main__":
    main()
