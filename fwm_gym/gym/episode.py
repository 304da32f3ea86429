"""What a shield saw of its real episode (:class:`EpisodeRecord`).

:class:`~fwm_gym.gym.shield.SafetyShield` keeps, for the episode since its last reset, one row of
real segmented centroids per real frame and the actions the env took between them
(``env.episode.recorded()``): the data a model is adapted on
(:meth:`fwm_gym.foundation.adapt.RealSequences.from_episodes`). ``benchmarks/bench_shield.py
--adapt-after`` measures a shield that starts zero-shot and adapts on its own episodes; on the
cart pole that did not make it safer (the pretrained model's lab page, stop 47).

A predictor that reads real episodes (an ``observe(request)`` method: the pretrained experts,
:meth:`fwm_gym.predict.experts.ExpertsPredictor.observe`) can be shown the episode's last rows
after every real step (:meth:`EpisodeRecord.request`, ``SafetyShield(observe=True)``): the
experts then choose their expert from the real episode rather than from each rollout's four
rows. On the cart poles that picks the cart-pole expert and removes the guard's fallbacks; on
the landers and the robot 32 real rows chose worse than the prior's four, so it is off by default.

Example:
    >>> import numpy as np
    >>> ep = EpisodeRecord()
    >>> ep.see(np.array([[1.0, 2.0]])); ep.took(0); ep.see(np.array([[1.5, 2.0]]))
    >>> xy, actions = ep.recorded()
    >>> xy.shape, actions
    ((2, 1, 2), [0])
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from fwm_gym.pipeline.perception import Perception
from fwm_gym.pipeline.segment import Segmentation
from fwm_gym.predict.base import PredictionRequest
from fwm_gym.world.spec import WorldSpec

__all__ = ["EpisodeRecord"]


class EpisodeRecord:
    """The real rows of one episode (``(n, 2)`` pixels each, NaN: an object not seen yet) and
    the actions taken between them."""

    def __init__(self) -> None:
        self.rows: list[np.ndarray] = []
        self.actions: list[Any] = []

    def clear(self) -> None:
        self.rows, self.actions = [], []

    def see(self, row: np.ndarray) -> None:
        """A real frame's centroids."""
        self.rows.append(np.asarray(row, float))

    def see_frames(self, perception: Perception, segs: Sequence[Segmentation]) -> None:
        """The last of ``segs``' centroids, read with the frames before it (a heading point's
        turn; an object not found: its last seen place); an object not yet seen at all is NaN."""
        try:
            row = perception.latents(segs, last_in_view=False)[0][-1]
        except ValueError:
            row = np.full((len(perception.world_spec.object_names), 2), np.nan)
        self.see(row)

    def took(self, action: Any) -> None:
        """The action the env took after the last frame."""
        self.actions.append(action)

    def recorded(self) -> tuple[np.ndarray, list[Any]]:
        """``(T, n, 2)`` real centroids and the ``T - 1`` actions between them."""
        return np.stack(self.rows), list(self.actions)

    def request(self, spec: WorldSpec, context: int) -> PredictionRequest | None:
        """The episode's last ``context`` rows (from the first with every object seen), every one
        observed, as a request of ``spec``'s world; ``None`` with fewer than two such rows. The last row's action,
        which nothing reads, repeats the one before it."""
        xy = np.stack(self.rows)
        start = max(0, len(xy) - int(context))
        while start < len(xy) and not np.isfinite(xy[start:]).all():
            start += 1
        if len(xy) - start < 2:
            return None
        taken = self.actions[start:]
        return PredictionRequest(spec.object_names, xy[start:], [*taken, taken[-1]], spec.frame_size, observed=len(xy) - start)
