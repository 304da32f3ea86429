"""Soak: many imagined steps without a crash, with the memory growth and every fallback counted.

    python benchmarks/soak.py [--cv-steps 10000] [--llm-steps 500]

Prints, per predictor: steps, episodes, steps/s, fallbacks by kind, resident memory after the
first episode and at the end (the growth should stay small: histories are per episode and the
prompt window is bounded).
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym

import fwm_gym  # noqa: F401


def rss_mib() -> float:
    """Current resident set size of this process (Linux /proc)."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    import os

    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def soak(env_id: str, steps: int, seed: int = 0, **kwargs) -> dict:
    env = gym.make(env_id, **kwargs)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    fallbacks: dict[str, int] = {}
    episodes, rss_first = 1, None
    t = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        if terminated or truncated:
            for kind, n in info["fallbacks"].items():
                fallbacks[kind] = fallbacks.get(kind, 0) + n
            if rss_first is None:
                rss_first = rss_mib()
            env.reset()
            episodes += 1
    for kind, n in info["fallbacks"].items():
        fallbacks[kind] = fallbacks.get(kind, 0) + n
    wall = time.perf_counter() - t
    end = rss_mib()
    return {
        "steps": steps,
        "episodes": episodes,
        "steps_per_s": steps / wall,
        "fallbacks": fallbacks,
        "rss_first_episode_mib": rss_first or end,
        "rss_end_mib": end,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--cv-steps", type=int, default=10_000)
    parser.add_argument("--llm-steps", type=int, default=500)
    args = parser.parse_args()
    for name, steps, kwargs in (
        ("constant-velocity", args.cv_steps, {"predictor": "constant-velocity"}),
        ("embedded LLM", args.llm_steps, {}),
    ):
        r = soak("FWM-CartPole-v0", steps, **kwargs)
        print(
            f"{name:<18} {r['steps']:>6} steps, {r['episodes']:>4} episodes, {r['steps_per_s']:8.1f} steps/s, "
            f"fallbacks {r['fallbacks'] or 'none'}, RSS {r['rss_first_episode_mib']:.0f} -> {r['rss_end_mib']:.0f} MiB "
            f"(+{r['rss_end_mib'] - r['rss_first_episode_mib']:.0f})"
        )


if __name__ == "__main__":
    main()
