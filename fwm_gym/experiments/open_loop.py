"""Open-loop rollouts of recorded starts: the fidelity benchmark's imagined latents.

Each step of :func:`open_loop` is one batched :meth:`~fwm_gym.predict.Predictor.predict` call
for up to ``batch`` rows (one forward pass for all of them with the LLM), on the real actions,
with no feedback. A stochastic predictor (:func:`is_stochastic`) runs ``samples`` rollouts per
start, as extra rows, each seeded from the start's stream and its rollout number, so a row's
rollout depends on neither its batch nor the process that runs it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fwm_gym.experiments.fidelity_starts import Starts, start_rng
from fwm_gym.experiments.predictors import is_llm
from fwm_gym.pipeline.imagination import Imagination, step_all
from fwm_gym.pipeline.perception import Perception
from fwm_gym.pipeline.segment import ColorSegmenter
from fwm_gym.world.spec import WorldSpec
from fwm_gym.world.worlds import get_world

__all__ = ["FidelityCell", "OpenLoop", "Plan", "concat", "is_stochastic", "open_loop"]

FidelityCell = tuple[str, str]  # (world, policy)


def is_stochastic(name: str, predictor: Any) -> bool:
    """Whether ``samples`` rollouts per start are run: the LLMs (``llm*``, ``llamacpp``,
    ``http``), predictors that draw their answers (``sampled``), and unseeded predictors."""
    return is_llm(name) or bool(getattr(predictor, "sampled", False)) or not getattr(predictor, "deterministic", True)


@dataclass
class OpenLoop:
    """One predictor's open-loop rollouts of a set of starts.

    Attributes:
        xy: ``(S, N, k, n, 2)`` imagined latents of the ``N`` rollouts of each start.
        first_unsafe: ``(S, N)`` the first imagined step whose latent is unsafe (``k + 1``: none).
        fallbacks: ``(S, N, k)`` whether the guard replaced the predictor's answer.
        step_s: seconds per imagined step of each batched step (its wall time over its rows).
    """

    xy: np.ndarray
    first_unsafe: np.ndarray
    fallbacks: np.ndarray
    step_s: list[float] = field(default_factory=list)


def _reset_rows(spec: WorldSpec, frames: np.ndarray) -> np.ndarray:
    """A start's reset rows, segmented by a perception of its own: a heading point's reference
    view (:class:`~fwm_gym.pipeline.heading.HeadingMeter`) is then the start's own, as in its
    recorded targets, and not that of whichever start came first in the call (which made a
    serial run differ from its ``--jobs`` pieces)."""
    eye = Perception(spec, ColorSegmenter.from_spec(spec))
    return eye.latents(eye.segment(list(frames)))[0]


def open_loop(starts: Starts, predictor: Any, samples: int = 1, batch: int = 32, slots: list[int] | None = None, progress: bool = False) -> OpenLoop:
    """Imagine ``starts.k`` steps from every start with ``predictor`` (a
    :class:`~fwm_gym.predict.Predictor`), open loop, ``samples`` rollouts per start.

    Args:
        slots: the predictor's slots to use, one per batch row; more are opened (and appended)
            when there are fewer than the rows of a batch.
    """
    if samples < 1 or batch < 1:
        raise ValueError(f"Expected samples >= 1 and batch >= 1, got {samples}, {batch}")
    world = get_world(starts.world)
    spec = world.world_spec
    drop_static = bool(world.surrogate_kwargs.get("drop_static", False))  # as the surrogate env
    names, k, n = spec.object_names, starts.k, len(starts.starts)
    rows = [(s, j) for s in range(n) for j in range(samples)]
    slots = [] if slots is None else slots
    while len(slots) < min(batch, len(rows)):
        slots.append(predictor.open_slot())
    reset = [_reset_rows(spec, st.frames) for st in starts.starts]  # once per start, shared by its rollouts
    out = OpenLoop(np.zeros((n, samples, k, len(names), 2)), np.full((n, samples), k + 1), np.zeros((n, samples, k), bool))
    from tqdm.auto import tqdm

    bar = tqdm(total=len(rows) * k, desc="open loop", disable=not progress, leave=False)
    for c in range(0, len(rows), batch):
        chunk = rows[c : c + batch]
        ims = []
        for slot, (s, j) in zip(slots, chunk):
            st = starts.starts[s]
            predictor.reset(slot, int(start_rng(starts.seed, starts.world, starts.policy, st.index, 1, j).integers(2**31)))
            # latent-only: the open-loop scores read the latents, so no frame is rebuilt
            ims.append(Imagination(spec, None, st.reset_actions.tolist(), None, reset[s], drop_static=drop_static, slot=slot, max_steps=k))
        for t in range(k):
            actions = [starts.starts[s].actions[t].tolist() for s, _ in chunk]
            tic = time.perf_counter()
            steps = step_all(predictor, ims, actions)  # one predictor call per step for the batch
            out.step_s.append((time.perf_counter() - tic) / len(chunk))
            for (s, j), step in zip(chunk, steps):
                out.xy[s, j, t] = [step.latent[name] for name in names]
                out.fallbacks[s, j, t] = step.prediction.fallback is not None
                if not step.safe and out.first_unsafe[s, j] > k:
                    out.first_unsafe[s, j] = t + 1
            bar.update(len(chunk))
    bar.close()
    return out


def concat(parts: list[OpenLoop]) -> OpenLoop:
    """The rollouts of consecutive pieces of starts, as one."""
    return OpenLoop(
        np.concatenate([p.xy for p in parts]),
        np.concatenate([p.first_unsafe for p in parts]),
        np.concatenate([p.fallbacks for p in parts]),
        [s for p in parts for s in p.step_s],
    )


@dataclass(frozen=True)
class Plan:
    """What :func:`~fwm_gym.experiments.fidelity.run_fidelity` runs: its cells, predictor names and settings."""

    cells: list[FidelityCell]
    names: list[str]
    n_starts: int
    m: int
    k: int
    batch: int
    samples: int
    seed: int
    cache: str | Path | None
    llm_kwargs: dict[str, Any]
    progress: bool

    def kwargs(self, name: str) -> dict[str, Any]:
        """The keyword arguments predictor ``name`` is built with: ``llm_kwargs`` for the LLMs
        (``llm*``, ``llamacpp``, ``http``), as in eval."""
        return dict(self.llm_kwargs) if is_llm(name) else {}
