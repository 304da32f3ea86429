"""``fwm-gym demo``: an imagined CartPole rollout from real frames, beside the real env.

The reset frames are real Gymnasium ``CartPole-v1`` frames; each predictor (the LLM by default,
the pretrained dynamics model beside it) imagines the same steps under the same actions, chosen
by one controller on the real frames, and every step prints the real centroids and each
imagined world's with its error. The picture has a row for the real frames and one for each
predictor.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["check_temperature", "demo"]


def check_temperature(predictor: str, temperature: float | None) -> None:
    """Refuse a sampling ``temperature`` that is negative or not finite, or one given to a
    predictor that does not sample from an LLM (it would have no effect); ``None`` passes."""
    from fwm_gym.predict import LLM_PREDICTORS

    if temperature is None:
        return
    if not math.isfinite(temperature) or temperature < 0:
        raise ValueError(f"temperature: expected a number >= 0 (0: greedy), got {temperature}")
    if predictor not in LLM_PREDICTORS:
        raise ValueError(f"temperature applies to the LLM predictors ({', '.join(LLM_PREDICTORS)}); {predictor!r} has none, so leave it out")


def demo(
    steps: int,
    out: Path,
    predictor: str,
    seed: int,
    history: int | None,
    temperature: float | None,
    predictor_kwargs: Mapping[str, Any] | None = None,
    beside: Sequence[str] = ("pretrained",),
) -> int:
    """Reset from real CartPole-v1 frames, imagine ``steps`` steps with ``predictor`` and each of
    ``beside``, and compare every imagined latent with the real env's, step by step.

    One controller acts on the real frames; the real env and every imagined world take the same
    actions (open loop), so each printed error is the imagined centroids' distance from the real
    frame's segmented ones, in pixels. ``predictor_kwargs`` go to ``predictor``'s
    :func:`~fwm_gym.predict.make_predictor`; ``temperature`` (LLM predictors only, checked by
    :func:`check_temperature` before anything loads) is merged into its ``sampling``. The
    picture has a row for the real frames and one for each predictor.
    """
    from fwm_gym.experiments.controllers import PoleLeanController

    check_temperature(predictor, temperature)
    kwargs: dict[str, Any] = dict(predictor_kwargs or {})
    if temperature is not None:
        kwargs["sampling"] = {**kwargs.get("sampling", {}), "temperature": temperature}
    names = [predictor, *[b for b in beside if b != predictor]]
    t0 = time.perf_counter()
    real, envs = _imagined_worlds(predictor, names, kwargs, history)
    frames, infos = {}, {}
    for name, env in envs.items():
        frames[name], infos[name] = env.reset(seed=seed)
    print(f"reset from {infos[predictor]['real_frames']} real frames in {time.perf_counter() - t0:.1f} s")
    print(f"real latent at reset: {_fmt(infos[predictor]['latent'])}  safe={infos[predictor]['safe']}")
    run = _Run(
        envs, PoleLeanController(envs[predictor].world_spec), frames[predictor], {"real": [frames[predictor]], **{n: [frames[n]] for n in names}}
    )
    for t in range(1, steps + 1):
        if run.step(t, real, predictor):
            print("real episode ended")
            break
    _write(out, run, predictor)
    for env in envs.values():
        env.close()
    return 0


def _imagined_worlds(predictor: str, names: Sequence[str], kwargs: dict[str, Any], history: int | None) -> tuple[Any, dict[str, Any]]:
    """The real CartPole-v1 and an imagined world of each predictor in ``names`` (``predictor``'s
    over that real env, with ``kwargs``; each other one over its own copy, with the defaults)."""
    import gymnasium as gym

    from fwm_gym.gym.registration import headless_pygame
    from fwm_gym.gym.wrapper import FoundationWorldEnv

    headless_pygame()
    real = gym.make("CartPole-v1", render_mode="rgb_array")
    envs = {}
    for name in names:  # each imagined world resets from the same real frames (one seed)
        env_real = real if name == predictor else gym.make("CartPole-v1", render_mode="rgb_array")
        envs[name] = FoundationWorldEnv(
            env_real, world_spec="cartpole", predictor=name, predictor_kwargs=kwargs if name == predictor else {}, history=history, info_latency=True
        )
    return real, envs


class _Run:
    """The rollout's state: the real frame, each world's picture row, errors and last info."""

    def __init__(self, envs: dict[str, Any], controller: Any, real_frame: np.ndarray, rows: dict[str, list[np.ndarray]]):
        self.envs, self.controller, self.real_frame, self.rows = envs, controller, real_frame, rows
        self.errors: dict[str, list[float]] = {name: [] for name in envs}
        self.ended: set[str] = set()
        self.last: dict[str, Any] = {}

    def step(self, t: int, real: Any, predictor: str) -> bool:
        """Step the real env and every imagined world with the controller's action; whether the
        real episode ended."""
        from fwm_gym.pipeline.latent import centroids
        from fwm_gym.world.predicates import holds

        spec = self.envs[predictor].world_spec
        action = self.controller(self.real_frame)
        obs, _, real_done, _, _ = real.step(action)
        self.real_frame = self.envs[predictor].real_frame(obs)
        z_real = centroids(self.controller.segmenter.segment_frame(self.real_frame))
        seen = {k: xy for k, xy in z_real.items() if xy is not None}
        real_safe = holds(spec.safety, seen, spec.frame_size) if len(seen) == len(z_real) else None
        print(f"step {t:2d} action={action} real      {_fmt(seen)} safe={real_safe}")
        self.rows["real"].append(self.real_frame)
        for name in self.envs:
            self._imagine(t, name, action, seen)
        return bool(real_done)

    def _imagine(self, t: int, name: str, action: Any, seen: Mapping[str, Any]) -> None:
        """One imagined step of world ``name`` (its last frame again once its episode ended)."""
        if name in self.ended:
            self.rows[name].append(self.rows[name][-1])
            return
        t_step = time.perf_counter()
        frame, _, terminated, _, info = self.envs[name].step(action)
        if t == 1:  # a model is loaded on first use
            print(f"        {name}: first imagined step in {time.perf_counter() - t_step:.1f} s (model load included)")
        z = info["latent"]
        err = [math.dist(z[k], v) for k, v in seen.items() if k in z]
        self.errors[name].append(float(np.mean(err)) if err else float("nan"))
        fb = info["prediction"]["fallback"]
        print(
            f"        {name:9s} predicted {_fmt(z)} error {self.errors[name][-1]:5.2f} px safe={info['safe']} "
            f"predictor {info['predictor'].get('latency_s', 0.0):.2f} s" + (f" fallback={fb}" if fb else "")
        )
        self.rows[name].append(frame)
        self.last[name] = info
        if terminated:
            print(f"        {name}: imagined episode ended")
            self.ended.add(name)


def _write(out: Path, run: _Run, predictor: str) -> None:
    """The picture (a row per world) and ``rollout.json`` (steps, fallbacks, mean errors)."""
    import cv2

    out.mkdir(parents=True, exist_ok=True)
    picture = np.concatenate([np.concatenate(r, axis=1) for r in run.rows.values()], axis=0)
    path = out / "real_vs_imagined.png"
    cv2.imwrite(str(path), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))
    summary = {name: float(np.nanmean(e)) if e else None for name, e in run.errors.items()}
    record = {
        "steps": len(run.rows["real"]) - 1,
        "fallbacks": run.last.get(predictor, {}).get("fallbacks", {}),
        "mean_error_px": summary,
        "rows": list(run.rows),
    }
    (out / "rollout.json").write_text(json.dumps(record))
    print("mean centroid error, px: " + ", ".join(f"{k} {v:.2f}" for k, v in summary.items() if v is not None))
    print(f"wrote {path} (rows: {', '.join(run.rows)})")


def _fmt(latent: Mapping[str, Sequence[float]]) -> str:
    return ", ".join(f"{k}=({v[0]:.1f}, {v[1]:.1f})" for k, v in latent.items())
