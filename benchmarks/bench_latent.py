"""How precise is the segmented latent? Centroids and velocities against the true state.

For every world with a true latent (:meth:`fwm_gym.world.worlds.World.true_latent`), real episodes
under a random policy and under the world's controller are segmented by the perception the
imagined env resets from (:class:`fwm_gym.pipeline.perception.Perception`, colour segmenter) and
compared with the exact centroids. Printed per world and policy:

* centroid error (segmented - exact) mean and std, per object and axis, in pixels of the
  spec's frame;
* the mean per-frame motion ``|z_t - z_{t-1}|`` of the exact latent, per object and axis;
* the velocity error std of a difference of 2 frames and of a least-squares fit over ``m``
  frames (:func:`fwm_gym.pipeline.latent.fit_velocity`), each against the same estimator on the exact
  latent, and its ratio to the mean motion;
* the ``k``-step open-loop error (RMS over the spec's predicted coordinates, pixels) of the
  kinematic predictors on segmented and on exact reset histories, against the exact future.

Variants (``--variant``): ``soft`` (the default perception: coverage-weighted centroids),
``core`` (the mean pixel of each mask: the perception before), ``soft-nopairs`` (coverage
from one colour per pixel: no unmixing where two objects meet), ``soft-native`` (Gymnasium's
envs: segmented at the native 600x400 render, centroids mapped to the spec's frame).

On CartPole-v1 it also prints what the frames hold: the two-frame cart velocity error of an
oracle that knows the cart's screen x to a whole pixel (what the cart is drawn at) and to half a
pixel (what the pole's anti-aliased edges show), and of the cart x refined by the pole's axis
(:func:`pivot_axis_cart`).

    python benchmarks/bench_latent.py [--frames 600] [--k 10] [--variant soft core ...]
"""

from __future__ import annotations

import argparse
import os
import platform
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import numpy as np

from fwm_gym.pipeline.latent import fit_velocity
from fwm_gym.pipeline.perception import Perception
from fwm_gym.pipeline.segment import ColorSegmenter, ColorSegmenterConfig
from fwm_gym.predict.kinematic import KINDS
from fwm_gym.world.predicates import holds
from fwm_gym.world.worlds import get_world

__all__ = ["Episode", "collect", "segmented", "measure", "WORLDS", "VARIANTS"]

WORLDS = ("cartpole", "gym_cartpole", "lunar_lander", "gym_lunar_lander")
VARIANTS: dict[str, dict[str, Any]] = {
    "soft": {},
    "core": {"soft": False},
    "soft-nopairs": {"pair_margin": float("inf")},
    "soft-native": {"native": True},
}
PREDICTORS = ("frozen", "constant-velocity", "linear-fit", "quadratic-fit")


@dataclass
class Episode:
    """One real episode: its frames (the observations), exact ``(T, n, 2)`` latent, true
    states, and for Gymnasium's envs the frames at their native size."""

    frames: list[np.ndarray]
    exact: np.ndarray
    states: np.ndarray
    native: list[np.ndarray]


def collect(world_name: str, policy: str, frames: int, seed: int = 0, max_len: int = 150, native: bool = False) -> list[Episode]:
    """``frames`` real frames of ``world_name`` under ``"random"`` actions or the world's
    ``"controller"``, in episodes of at most ``max_len`` frames, each ending where the spec's
    termination predicate (if any) fails on the true latent; ``native`` also keeps Gymnasium's
    frames at their native size."""
    from fwm_gym.experiments.data import make_controller, make_real_world

    world = get_world(world_name)
    spec = world.world_spec
    names, term = spec.object_names, spec.termination
    env = make_real_world(world)
    env.action_space.seed(seed)
    controller = make_controller(world, seed) if policy == "controller" else None
    act: Callable[[np.ndarray], Any] = controller if controller is not None else (lambda frame: env.action_space.sample())
    out: list[Episode] = []
    total, episode = 0, 0
    while total < frames:
        obs, info = env.reset(seed=seed + episode)
        if controller is not None:
            controller.reset()
        # Gymnasium's envs are resized to the spec's size by make_real_world: render again at full size.
        keep = native and not world.own_env
        big = [env.unwrapped.render()] if keep else []
        shots, states = [obs], [info["state"]]
        while len(shots) < min(max_len, frames - total):
            obs, _, terminated, truncated, info = env.step(act(shots[-1]))
            if term is not None and not holds(term, world.true_latent(info["state"]), spec.frame_size):
                break  # the pymunk cart pole runs on past the spec's termination: stop there too
            shots.append(obs)
            states.append(info["state"])
            if keep:
                big.append(env.unwrapped.render())
            if terminated or truncated:
                break
        exact = np.asarray([[world.true_latent(s)[n] for n in names] for s in states], float)
        out.append(Episode(shots, exact, np.asarray(states, float), big))
        total += len(shots)
        episode += 1
    env.close()
    return out


def segmented(world_name: str, episodes: list[Episode], native: bool = False, **config: Any) -> list[np.ndarray]:
    """Each episode's ``(T, n, 2)`` segmented latent, NaN where an object is not in view.

    Args:
        native: segment the frames at the env's native size (Gymnasium's envs only) and map the
            centroids to the spec's frame, pixel centres to pixel centres.
        config: :class:`ColorSegmenterConfig` fields.
    """
    spec = get_world(world_name).world_spec
    eye = Perception(spec, ColorSegmenter.from_spec(spec, ColorSegmenterConfig(**config)))
    out = []
    for ep in episodes:
        frames = ep.native if native else ep.frames
        if not frames:
            raise ValueError(f"No native frames of {world_name}: collect them with native=True (Gymnasium's envs only)")
        f = spec.frame_size[1] / frames[0].shape[1]
        points = [eye.points(s) for s in eye.segment(frames)]
        z = np.asarray([[p if p is not None else (np.nan, np.nan) for p in zt] for zt in points], float)
        out.append((z + 0.5) * f - 0.5)
    return out


def gym_cart_quantisation(episodes: list[Episode], seg: list[np.ndarray]) -> tuple[float, float]:
    """CartPole-v1's cart x error std, as it is and less the error of drawing the cart at the
    integer part of its screen x (pygame's polygons take integer vertices): what is left is
    the segmentation's own error."""
    e, q = [], []
    for ep, z in zip(episodes, seg):
        sx = ep.states[:, 0] * 125.0 + 300.0
        e.append(z[:, 0, 0] - ep.exact[:, 0, 0])
        q.append(-(sx - np.floor(sx)) * 150.0 / 600.0)
    err, drawn = np.concatenate(e), np.concatenate(q)
    ok = np.isfinite(err)
    return float(err[ok].std()), float((err - drawn)[ok].std())


def gym_render_floor(episodes: list[Episode], step: float) -> float:
    """CartPole-v1's two-frame cart velocity error / mean motion of an oracle that knows the
    cart's screen x to ``step`` screen px (pygame draws the cart at whole pixels; the pole's
    anti-aliased edges change every half pixel): no estimator on these frames does better
    than the oracle of what they hold."""
    d, motion = [], []
    for ep in episodes:
        sx = ep.states[:, 0] * 125.0 + 300.0
        d.append(np.diff(np.floor(sx / step) * step - sx) * 150.0 / 600.0)
        motion.append(np.abs(np.diff(sx)) * 150.0 / 600.0)
    return float(np.concatenate(d).std() / np.concatenate(motion).mean())


def pivot_axis_cart(world_name: str, episodes: list[Episode], blend: float = 0.5) -> float:
    """CartPole-v1's two-frame cart velocity error / mean motion when the cart's x is the mean
    of its mask's centroid and the point where the pole's principal axis (coverage-weighted
    second moments) crosses the pivot's row: the pole's half-pixel detail added to the cart's
    whole pixels."""
    spec = get_world(world_name).world_spec
    eye = Perception(spec, ColorSegmenter.from_spec(spec))
    cart, pole = spec.object_names.index("cart"), spec.object_names.index("pole")
    dy = spec.object("pole").pivot.offset[1] * spec.frame_size[0] if spec.object("pole").pivot else 0.0
    d, motion = [], []
    for ep in episodes:
        xs = []
        for s in eye.segment(ep.frames):
            assert s.weights is not None
            wc, wp = s.weights[cart], s.weights[pole]
            gy, gx = np.indices(wc.shape)
            cx, cy = (gx * wc).sum() / wc.sum(), (gy * wc).sum() / wc.sum()
            px, py = (gx * wp).sum() / wp.sum(), (gy * wp).sum() / wp.sum()
            mxx, myy, mxy = ((gx - px) ** 2 * wp).sum(), ((gy - py) ** 2 * wp).sum(), ((gx - px) * (gy - py) * wp).sum()
            angle = 0.5 * np.arctan2(2 * mxy, mxx - myy)  # the axis, from the x axis
            xs.append((cx, px + (cy + dy - py) * np.cos(angle) / np.sin(angle)))
        z = np.asarray(xs)
        est = (1 - blend) * z[:, 0] + blend * (z[:, 1] - np.mean(z[:, 1] - z[:, 0]))
        d.append(np.diff(est) - np.diff(ep.exact[:, cart, 0]))
        motion.append(np.abs(np.diff(ep.exact[:, cart, 0])))
    return float(np.concatenate(d).std() / np.concatenate(motion).mean())


def _rollout(kind: str, history: np.ndarray, k: int) -> np.ndarray:
    rule, h = KINDS[kind], np.array(history, float)
    for _ in range(k):
        h = np.concatenate([h, rule(h)[None]])
    return h[-1]


def measure(world_name: str, episodes: list[Episode], seg: list[np.ndarray], k: int = 10) -> dict[str, Any]:
    """The figures of the module docstring for one world and one set of episodes."""
    spec = get_world(world_name).world_spec
    m = spec.history
    coords = np.zeros((len(spec.object_names), 2), bool)
    for i, n in enumerate(spec.object_names):
        for axis in spec.object(n).coords:
            coords[i, "xy".index(axis)] = True
    err, motion, v2, vfit = [], [], [], []
    kstep: dict[str, dict[str, list[float]]] = {p: {"seg": [], "exact": []} for p in PREDICTORS}
    for ep, z in zip(episodes, seg):
        x = ep.exact
        err.append(z - x)
        motion.append(np.abs(np.diff(x, axis=0)))
        v2.append(np.diff(z, axis=0) - np.diff(x, axis=0))
        for t in range(m - 1, len(x)):
            window = slice(t - m + 1, t + 1)
            if np.isfinite(z[window]).all():
                vfit.append(fit_velocity(z[window]) - fit_velocity(x[window]))
            if t + k < len(x) and np.isfinite(z[window]).all():
                for p in PREDICTORS:
                    for which, h in (("seg", z[window]), ("exact", x[window])):
                        e = _rollout(p, h, k) - x[t + k]
                        kstep[p][which].append(float(np.sqrt(np.mean(e[coords] ** 2))))
    e_all = np.concatenate(err)
    mo = np.concatenate(motion)
    v2a = np.concatenate(v2)
    vfa = np.asarray(vfit)
    return {
        "names": spec.object_names,
        "m": m,
        "k": k,
        "frames": len(e_all),
        "seen": float(np.isfinite(e_all).all(axis=(1, 2)).mean()),
        "err_mean": np.nanmean(e_all, axis=0),
        "err_std": np.nanstd(e_all, axis=0),
        "motion": mo.mean(axis=0),
        "v2_std": np.nanstd(v2a, axis=0),
        "vfit_std": vfa.std(axis=0) if len(vfa) else np.full(e_all.shape[1:], np.nan),
        "coords": coords,
        "kstep": {p: {w: float(np.sqrt(np.mean(np.square(v)))) if v else float("nan") for w, v in d.items()} for p, d in kstep.items()},
    }


def report(world_name: str, policy: str, variant: str, r: dict[str, Any]) -> None:
    """Print one world's figures."""
    print(f"\n== {world_name} / {policy} / {variant}: {r['frames']} frames, all objects seen in {r['seen']:.0%}, m={r['m']}, k={r['k']}")
    print(f"  {'object.axis':<12} {'err mean':>9} {'err std':>8} {'motion':>7} {'v2 std':>7} {'ratio':>6} {'vfit std':>8} {'ratio':>6}")
    for i, n in enumerate(r["names"]):
        for a, axis in enumerate("xy"):
            mo = r["motion"][i, a] or np.nan  # a held coordinate does not move: no ratio
            flag = "" if r["coords"][i, a] else "  (held)"
            print(
                f"  {n + '.' + axis:<12} {r['err_mean'][i, a]:9.3f} {r['err_std'][i, a]:8.3f} {mo:7.3f} "
                f"{r['v2_std'][i, a]:7.3f} {r['v2_std'][i, a] / mo:6.2f} {r['vfit_std'][i, a]:8.3f} {r['vfit_std'][i, a] / mo:6.2f}{flag}"
            )
    print(f"  {r['k']}-step open-loop RMS error (px, predicted coords): segmented / exact = ratio")
    for p, d in r["kstep"].items():
        print(f"    {p:<22} {d['seg']:7.3f} / {d['exact']:7.3f} = {d['seg'] / d['exact']:5.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=600)
    parser.add_argument("--k", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--worlds", nargs="+", default=list(WORLDS), choices=WORLDS)
    parser.add_argument("--variant", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    args = parser.parse_args()
    print(f"CPU: {platform.processor() or platform.machine()} ({os.cpu_count()} cores)")
    for name in args.worlds:
        for policy in ("random", "controller"):
            native = any(VARIANTS[v].get("native") for v in args.variant)
            episodes = collect(name, policy, args.frames, args.seed, native=native)
            for variant in args.variant:
                config = VARIANTS[variant]
                if config.get("native") and get_world(name).own_env:
                    continue
                seg = segmented(name, episodes, **config)
                report(name, policy, variant, measure(name, episodes, seg, args.k))
                if name == "gym_cartpole":
                    raw, left = gym_cart_quantisation(episodes, seg)
                    print(f"  cart.x error std {raw:.3f} px; less pygame's integer cart position: {left:.3f} px")
            if name == "gym_cartpole":
                floor = ", ".join(f"{gym_render_floor(episodes, step):.2f} ({step:g} px)" for step in (1.0, 0.5))
                print(f"  cart.x two-frame velocity error / motion: oracle of the rendered position {floor}; "
                      f"mask + pole-axis pivot {pivot_axis_cart(name, episodes):.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
