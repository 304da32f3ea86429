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

__all__ = ["demo"]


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
    :func:`~fwm_gym.predict.make_predictor`; ``temperature`` (LLM predictors) is merged into
    their ``sampling``. The picture has a row for the real frames and one for each predictor.
    """
    import cv2
    import gymnasium as gym

    from fwm_gym.experiments.controllers import PoleLeanController
    from fwm_gym.latent import centroids
    from fwm_gym.predicates import holds
    from fwm_gym.registration import headless_pygame
    from fwm_gym.wrapper import FoundationWorldEnv

    kwargs: dict[str, Any] = dict(predictor_kwargs or {})
    if predictor.startswith("llm") and temperature is not None:
        kwargs["sampling"] = {**kwargs.get("sampling", {}), "temperature": temperature}
    names = [predictor, *[b for b in beside if b != predictor]]
    t0 = time.perf_counter()
    headless_pygame()
    real = gym.make("CartPole-v1", render_mode="rgb_array")
    envs = {}
    for name in names:  # each imagined world resets from the same real frames (one seed)
        env_real = real if name == predictor else gym.make("CartPole-v1", render_mode="rgb_array")
        envs[name] = FoundationWorldEnv(
            env_real, world_spec="cartpole", predictor=name, predictor_kwargs=kwargs if name == predictor else {}, history=history, info_latency=True
        )
    frames, infos = {}, {}
    for name, env in envs.items():
        frames[name], infos[name] = env.reset(seed=seed)
    lead = envs[predictor]
    spec = lead.world_spec
    print(f"reset from {infos[predictor]['real_frames']} real frames in {time.perf_counter() - t0:.1f} s")
    print(f"real latent at reset: {_fmt(infos[predictor]['latent'])}  safe={infos[predictor]['safe']}")
    controller = PoleLeanController(spec)
    segment = controller.segmenter
    real_frame = frames[predictor]
    rows: dict[str, list[np.ndarray]] = {"real": [real_frame], **{name: [frames[name]] for name in names}}
    errors: dict[str, list[float]] = {name: [] for name in names}
    ended: set[str] = set()
    last: dict[str, Any] = {}
    for t in range(1, steps + 1):
        action = controller(real_frame)
        obs, _, real_done, _, _ = real.step(action)
        real_frame = lead.real_frame(obs)
        z_real = centroids(segment.segment_frame(real_frame))
        seen = {k: xy for k, xy in z_real.items() if xy is not None}
        real_safe = holds(spec.safety, seen, spec.frame_size) if len(seen) == len(z_real) else None
        print(f"step {t:2d} action={action} real      {_fmt(seen)} safe={real_safe}")
        rows["real"].append(real_frame)
        for name, env in envs.items():
            if name in ended:
                rows[name].append(rows[name][-1])
                continue
            t_step = time.perf_counter()
            frame, _, terminated, _, info = env.step(action)
            if t == 1:  # a model is loaded on first use
                print(f"        {name}: first imagined step in {time.perf_counter() - t_step:.1f} s (model load included)")
            z = info["latent"]
            err = [math.dist(z[k], v) for k, v in seen.items() if k in z]
            errors[name].append(float(np.mean(err)) if err else float("nan"))
            fb = info["prediction"]["fallback"]
            print(
                f"        {name:9s} predicted {_fmt(z)} error {errors[name][-1]:5.2f} px safe={info['safe']} "
                f"predictor {info['predictor'].get('latency_s', 0.0):.2f} s" + (f" fallback={fb}" if fb else "")
            )
            rows[name].append(frame)
            last[name] = info
            if terminated:
                print(f"        {name}: imagined episode ended")
                ended.add(name)
        if real_done:
            print("real episode ended")
            break
    out.mkdir(parents=True, exist_ok=True)
    picture = np.concatenate([np.concatenate(r, axis=1) for r in rows.values()], axis=0)
    path = out / "real_vs_imagined.png"
    cv2.imwrite(str(path), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))
    summary = {name: float(np.nanmean(e)) if e else None for name, e in errors.items()}
    record = {"steps": len(rows["real"]) - 1, "fallbacks": last.get(predictor, {}).get("fallbacks", {}), "mean_error_px": summary, "rows": list(rows)}
    (out / "rollout.json").write_text(json.dumps(record))
    print("mean centroid error, px: " + ", ".join(f"{k} {v:.2f}" for k, v in summary.items() if v is not None))
    print(f"wrote {path} (rows: {', '.join(rows)})")
    for env in envs.values():
        env.close()
    return 0


def _fmt(latent: Mapping[str, Sequence[float]]) -> str:
    return ", ".join(f"{k}=({v[0]:.1f}, {v[1]:.1f})" for k, v in latent.items())
