"""The autospec matrix: propose a spec per env, check it on fresh frames, imagine with it.

For every env id: ``propose_spec`` on ``--steps`` frames (seed ``--seed``), then
:func:`fwm_gym.autospec.check.coverage` on as many fresh frames (seed ``--seed + 1000``), then
30 imagined steps (``constant-velocity``) from two resets. Printed as a Markdown table with the
CPU and the load average.

    python benchmarks/bench_autospec.py [--envs MountainCar-v0 ALE/Pong-v5 ...] [--steps 200]
"""

from __future__ import annotations

import argparse
import os
import platform
import time

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

from fwm_gym.autospec import propose_spec
from fwm_gym.autospec.check import coverage
from fwm_gym.autospec.rollout import make_env, roll
from fwm_gym.gym.wrapper import FoundationWorldEnv
from fwm_gym.world.spec import WorldSpec

ENVS = ("MountainCar-v0", "Acrobot-v1", "Pendulum-v1", "ALE/Pong-v5", "ALE/Breakout-v5", "ALE/Freeway-v5", "ALE/Boxing-v5", "ALE/Tennis-v5")


def imagine(env_id: str, spec: WorldSpec, steps: int = 30) -> tuple[int, int]:
    """Imagined steps run and crashes (exceptions) over two resets."""
    done, crashes = 0, 0
    env = FoundationWorldEnv(make_env(env_id), spec, predictor="constant-velocity")
    env.action_space.seed(0)
    for seed in (1, 2):
        try:
            env.reset(seed=seed)
            for _ in range(steps):
                env.step(env.action_space.sample())
                done += 1
        except Exception:  # a crash is what this counts
            crashes += 1
    env.close()
    return done, crashes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=list(ENVS))
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print(f"CPU: {platform.processor() or platform.machine()} ({os.cpu_count()} cores), load average {os.getloadavg()[0]:.1f}")
    print("| env | propose s | objects (instances) | static | crop | all found | with 1-px slivers | least visible | imagined steps / crashes |")
    print("|---|---|---|---|---|---|---|---|---|")
    for env_id in args.envs:
        env = make_env(env_id)
        start = time.perf_counter()
        data, report = propose_spec(env, args.steps, args.seed, env_id=env_id)
        took = time.perf_counter() - start
        spec = WorldSpec.from_dict(data)
        got = coverage(spec, roll(env, args.steps, seed=args.seed + 1000).frames)
        env.close()
        done, crashes = imagine(env_id, spec)
        names = ", ".join(f"{o['names'][0]}{' x' + str(o['instances']) if o['instances'] > 1 else ''}" for o in report["objects"])
        low = min(got["visible"], key=lambda n: got["visible"][n])
        print(
            f"| {env_id} | {took:.1f} | {names} | {len(spec.static)} | {list(spec.crop) if spec.crop else '-'} | "
            f"{got['all_found']:.1%} | {got['all_found_with_thin']:.1%} | {low} {got['visible'][low]:.1%} | {done} / {crashes} |"
        )


if __name__ == "__main__":
    main()
