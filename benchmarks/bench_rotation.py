"""Does the rotation-aware rebuild draw the pole where the real one is? Mask IoU and SSIM at k.

For each cart pole (``cartpole``: fwm-gym's pymunk world; ``gym_cartpole``: Gymnasium's
CartPole-v1, whose pole runs on past 12 degrees here, ``run_on``), real windows of ``m + k``
frames are recorded under seeded random actions after a seeded random burn-in of 0 to
``--burn-in`` steps (so that some poles are already falling). From the ``m`` reset frames the
frame ``k`` steps after the last one is rebuilt twice with the same centroids:

* ``shift``: Algorithm 2 as before, every object shifted by its centroid change (the spec with
  its ``pivot`` fields removed);
* ``turn``: the pole turned about its pivot on the cart (:mod:`fwm_gym.world.links`).

The centroids are either the ``oracle``'s (the segmented centroids of the real frame at ``k``:
what a perfect predictor would answer) or ``constant-velocity``'s, rolled out ``k`` steps through
:class:`~fwm_gym.pipeline.imagination.Imagination` with the spec's rigid link (the same latents for both
rebuilds; checked). Both the rebuilt frame and the real one are segmented by the world's colour
segmenter; printed per world, source and rebuild: the mean IoU of the pole's masks and the SSIM
of the whole frames (scikit-image, RGB), with 95% bootstrap intervals over windows, and the
paired difference ``turn - shift`` with its interval. The true change of the pole's angle over
the ``k`` steps (median and quartiles, degrees) says how much turning there was to draw.

    python benchmarks/bench_rotation.py [--windows 200] [--seed 10000] [--k 10] [--burn-in 20]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import numpy as np
from skimage.metrics import structural_similarity

from fwm_gym.pipeline.imagination import Imagination, step_all
from fwm_gym.pipeline.perception import Perception
from fwm_gym.pipeline.render import FrameRebuilder, background_plate
from fwm_gym.pipeline.segment import ColorSegmenter
from fwm_gym.predict import make_predictor
from fwm_gym.world.links import link_transforms, resolve_pivots
from fwm_gym.world.spec import WorldSpec
from fwm_gym.world.worlds import get_world

__all__ = ["Window", "record_windows", "without_pivots", "rebuild_oracle", "rebuild_predicted", "pole_iou", "score", "bootstrap"]

WORLDS = ("cartpole", "gym_cartpole")
SOURCES = ("oracle", "constant-velocity")


@dataclass
class Window:
    """``m + k`` real frames (the reset frames, then ``k`` more), the actions between them and
    the true pole angle (radians) at the last reset frame and at the end."""

    frames: list[np.ndarray]
    actions: list[int]
    angles: tuple[float, float]


def record_windows(world_name: str, count: int, seed: int, k: int, burn_in: int) -> Iterator[Window]:
    """``count`` windows of ``world_name``, window ``i`` from a reset with seed ``seed + i``:
    a random burn-in of ``0..burn_in`` steps, then ``m + k`` frames, all actions random (seeded)."""
    from fwm_gym.experiments.data import make_real_world

    world = get_world(world_name)
    spec = world.world_spec
    m = spec.history
    env = make_real_world(world, run_on=True)
    try:
        for i in range(count):
            rng = np.random.default_rng(seed + i)
            obs, info = env.reset(seed=seed + i)
            for _ in range(int(rng.integers(burn_in + 1))):
                obs, *_, info = env.step(int(rng.integers(2)))
            frames, actions, states = [obs], [], [info["state"]]
            while len(frames) < m + k:
                actions.append(int(rng.integers(2)))
                obs, *_, info = env.step(actions[-1])
                frames.append(obs)
                states.append(info["state"])
            yield Window(frames, actions, (float(states[m - 1][2]), float(states[-1][2])))
    finally:
        env.close()


def without_pivots(spec: WorldSpec) -> WorldSpec:
    """The spec with every object's ``pivot`` removed: the shift-only rebuild."""
    return spec.replace(objects=tuple(dataclasses.replace(o, pivot=None) for o in spec.objects))


def _reset(spec: WorldSpec, eye: Perception, window: Window) -> tuple[list[Any], np.ndarray]:
    segs = eye.segment(window.frames[: spec.history])
    xy, _ = eye.latents(segs, window.frames[: spec.history])
    return segs, xy


def rebuild_oracle(spec: WorldSpec, window: Window, timings: list[float] | None = None, interpolation: str = "linear") -> np.ndarray:
    """The frame at ``k`` rebuilt from the reset frames with the real frame's own segmented
    centroids (hinged bodies turned where ``spec`` has pivots); ``timings`` gets the best of 5
    runs of the rebuild itself (the links' transforms and the render), seconds."""
    eye = Perception(spec, ColorSegmenter.from_spec(spec))
    m = spec.history
    segs, xy = _reset(spec, eye, window)
    future, _ = eye.latents(eye.segment([window.frames[-1]]))
    plate = background_plate(window.frames[:m], [s.extents for s in segs], spec.background)
    rebuilder = FrameRebuilder(window.frames[m - 1], segs[-1].extents, plate, interpolation)
    pivots = resolve_pivots([(o.name, o.hinge) for o in spec.objects], spec.frame_size, spec.heading_points)
    best = math.inf
    for _ in range(5 if timings is not None else 1):
        t0 = time.perf_counter()
        turns = link_transforms(pivots, xy[-1], future[0]) if pivots else None
        frame, _ = rebuilder.render(np.rint(future[0] - xy[-1]).astype(int), turns)
        best = min(best, time.perf_counter() - t0)
    if timings is not None:
        timings.append(best)
    return frame


def rebuild_predicted(spec: WorldSpec, window: Window, predictor: str) -> tuple[np.ndarray, np.ndarray]:
    """``(frame, latent)`` after ``k`` imagined steps of ``predictor`` under the window's actions
    (:class:`Imagination`: guard, constraints and rebuild as in the imagined env)."""
    eye = Perception(spec, ColorSegmenter.from_spec(spec))
    m = spec.history
    segs, xy = _reset(spec, eye, window)
    world = Imagination(spec, window.frames[:m], window.actions[: m - 1], segs, xy)
    model = make_predictor(predictor, spec)
    slot = model.open_slot()
    model.reset(slot, 0)
    world.slot = slot
    step = None
    for action in window.actions[m - 1 :]:
        step = step_all(model, [world], [action])[0]
    assert step is not None
    return step.rebuilt(), world.track.xy[-1]


def pole_iou(spec: WorldSpec, real: np.ndarray, imagined: np.ndarray, body: str = "pole") -> float:
    """IoU of ``body``'s colour-segmented masks in two frames (1.0 when both are empty)."""
    eye = Perception(spec, ColorSegmenter.from_spec(spec))
    a, b = (eye.segment([f])[0].mask(body) for f in (real, imagined))
    union = int((a | b).sum())
    return 1.0 if union == 0 else int((a & b).sum()) / union


def score(spec: WorldSpec, window: Window, source: str, interpolation: str = "linear") -> dict[str, float]:
    """IoU and SSIM of both rebuilds of one window against its real frame at ``k`` (and the
    oracle's rebuild time, seconds)."""
    real = window.frames[-1]
    out: dict[str, float] = {}
    latents = []
    for name, s in (("shift", without_pivots(spec)), ("turn", spec)):
        if source == "oracle":
            timing: list[float] = []
            frame = rebuild_oracle(s, window, timing, interpolation)
            out[f"seconds_{name}"] = timing[0]
        else:
            frame, latent = rebuild_predicted(s, window, source)
            latents.append(latent)
        out[f"iou_{name}"] = pole_iou(spec, real, frame)
        out[f"ssim_{name}"] = float(structural_similarity(real, frame, channel_axis=2, data_range=255))
    if latents and not np.array_equal(latents[0], latents[1]):
        raise AssertionError("the two rebuilds were given different latents")
    return out


def bootstrap(values: np.ndarray, seed: int = 0, n: int = 2000) -> tuple[float, float, float]:
    """``(mean, low, high)``: the mean and its 95% percentile bootstrap interval."""
    values = np.asarray(values, float)
    rng = np.random.default_rng(seed)
    means = values[rng.integers(len(values), size=(n, len(values)))].mean(axis=1)
    return float(values.mean()), float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def picture(path: str, seed: int, k: int, burn_in: int, count: int = 4) -> None:
    """A PNG of the ``count`` windows with the largest true turn among the first ``3 * count``
    of each cart pole, one row each: the last reset frame, the real frame at ``k``, the
    oracle's shifted and turned rebuilds, constant velocity's turned one."""
    import cv2

    rows = []
    for world_name in WORLDS:
        spec = get_world(world_name).world_spec
        windows = list(record_windows(world_name, 3 * count, seed, k, burn_in))
        windows.sort(key=lambda w: -abs((w.angles[1] - w.angles[0] + math.pi) % (2 * math.pi) - math.pi))
        for w in windows[:count]:
            tiles = [w.frames[spec.history - 1], w.frames[-1], rebuild_oracle(without_pivots(spec), w), rebuild_oracle(spec, w)]
            tiles.append(rebuild_predicted(spec, w, "constant-velocity")[0])
            size = (150, 100)  # both worlds' tiles at one size (the pymunk frames are 144x96)
            rows.append(np.concatenate([cv2.resize(t, size, interpolation=cv2.INTER_NEAREST) for t in tiles], axis=1))
    cv2.imwrite(path, cv2.cvtColor(np.concatenate(rows, axis=0), cv2.COLOR_RGB2BGR))
    print(f"wrote {path}")


def step_rates(world_name: str, steps: int = 2000, rounds: int = 3) -> dict[str, float]:
    """Imagined env-steps per second of ``world_name``'s surrogate with constant velocity, the
    spec with and without its pivots (rounds interleaved, the best of each kept)."""
    import gymnasium as gym

    import fwm_gym  # noqa: F401  (registers the surrogates)

    world = get_world(world_name)
    best = {"shift": 0.0, "turn": 0.0}
    envs = {
        name: gym.make(world.surrogate_id, predictor="constant-velocity", world_spec=s, **world.surrogate_kwargs)
        for name, s in (("shift", without_pivots(world.world_spec)), ("turn", world.world_spec))
    }
    for r in range(rounds):
        for name, env in envs.items():
            env.reset(seed=r)
            t0 = time.perf_counter()
            for i in range(steps):
                *_, terminated, truncated, _ = env.step(i % 2)
                if terminated or truncated:
                    env.reset()
            best[name] = max(best[name], steps / (time.perf_counter() - t0))
    for env in envs.values():
        env.close()
    return best


def _cpu() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return "unknown CPU"


def _fmt(ci: tuple[float, float, float]) -> str:
    return f"{ci[0]:.3f} [{ci[1]:.3f}, {ci[2]:.3f}]"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--windows", type=int, default=200)
    parser.add_argument("--seed", type=int, default=10_000, help="first reset seed (windows use seed .. seed + windows - 1)")
    parser.add_argument("--k", type=int, default=10)
    parser.add_argument("--burn-in", type=int, default=20)
    parser.add_argument("--worlds", nargs="+", default=list(WORLDS), choices=WORLDS)
    parser.add_argument("--sources", nargs="+", default=list(SOURCES), choices=SOURCES)
    parser.add_argument(
        "--interpolation",
        default="linear",
        choices=("nearest", "linear"),
        help="the oracle rows' resampling of a turned body (the predicted rows: the rebuilder's default, linear)",
    )
    parser.add_argument("--picture", metavar="PNG", help="only write a picture of 4 windows per world (see picture())")
    parser.add_argument("--step-rates", action="store_true", help="only time the constant-velocity surrogates' env steps, with and without pivots")
    args = parser.parse_args()
    if args.step_rates:
        print(f"# {_cpu()}, load {os.getloadavg()[0]:.2f}")
        for world_name in args.worlds:
            rates = step_rates(world_name)
            print(f"| {world_name} | {rates['shift']:.0f} | {rates['turn']:.0f} |", flush=True)
        print(f"# load at the end {os.getloadavg()[0]:.2f}")
        return
    if args.picture:
        picture(args.picture, args.seed, args.k, args.burn_in)
        return
    print(f"# {_cpu()}, load {os.getloadavg()[0]:.2f}; windows={args.windows} seed={args.seed} k={args.k} burn-in={args.burn_in}")
    print(
        "| world | centroids | true turn, deg (median [q1, q3]) | pole IoU shift | pole IoU turn | IoU turn - shift | SSIM shift | SSIM turn | SSIM turn - shift |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    timing_rows: list[str] = []
    for world_name in args.worlds:
        spec = get_world(world_name).world_spec
        windows = list(record_windows(world_name, args.windows, args.seed, args.k, args.burn_in))
        turn = np.degrees([abs((w.angles[1] - w.angles[0] + math.pi) % (2 * math.pi) - math.pi) for w in windows])
        q1, med, q3 = np.percentile(turn, [25, 50, 75])
        for source in args.sources:
            rows = [score(spec, w, source, args.interpolation) for w in windows]
            col = {key: np.array([r[key] for r in rows]) for key in rows[0]}
            cells = [
                _fmt(bootstrap(col["iou_shift"])),
                _fmt(bootstrap(col["iou_turn"])),
                _fmt(bootstrap(col["iou_turn"] - col["iou_shift"])),
                _fmt(bootstrap(col["ssim_shift"])),
                _fmt(bootstrap(col["ssim_turn"])),
                _fmt(bootstrap(col["ssim_turn"] - col["ssim_shift"])),
            ]
            print(f"| {world_name} | {source} | {med:.1f} [{q1:.1f}, {q3:.1f}] | " + " | ".join(cells) + " |", flush=True)
            if source == "oracle":
                us = {name: 1e6 * float(np.median(col[f"seconds_{name}"])) for name in ("shift", "turn")}
                timing_rows.append(f"| {world_name} | {us['shift']:.0f} | {us['turn']:.0f} |")
    print("\n| world | rebuild, shift (us, median) | rebuild, turn (us, median) |\n|---|---|---|")
    print("\n".join(timing_rows))
    print(f"# load at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
