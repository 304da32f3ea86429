"""A nearest-neighbour predictor over an experience bank: the no-LLM baseline of retrieval.

For each request, the ``k`` transitions of the bank (:class:`fwm_gym.data.experience.ExperienceBank`)
nearest to the last latent, its last motion and the action being taken (standardised features)
are found, and the next latent is

* ``target="velocity-change"`` (default): the last latent plus its own last motion plus the
  neighbours' mean change of motion ``(z[t + 1] - z[t]) - (z[t] - z[t - 1])`` (constant
  velocity corrected by what similar real states did next);
* ``target="displacement"``: the last latent plus the neighbours' mean next displacement
  ``z[t + 1] - z[t]``. A state moving faster than any in the bank (random actions against a
  bank collected under the controller) then gets the bank's slower motions, which is why it is
  not the default.

Example:
    >>> import numpy as np
    >>> from fwm_gym.data.experience import ExperienceBank
    >>> from fwm_gym.predict.base import PredictionRequest
    >>> xy = np.cumsum(np.ones((8, 1, 2)), axis=0)
    >>> bank = ExperienceBank(("a",), (20, 20), [xy], [np.zeros(8, int)])
    >>> req = PredictionRequest(("a",), xy[:3], [0, 0, 0], (20, 20))
    >>> [KNNPredictor(bank, k=3, target=t).predict([req])[0].xy.tolist() for t in TARGETS]
    [[[4.0, 4.0]], [[4.0, 4.0]]]
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fwm_gym.data.experience import ExperienceBank
from fwm_gym.predict.base import BasePredictor, Prediction, PredictionRequest
from fwm_gym.world.spec import WorldSpec

__all__ = ["KNNPredictor", "TARGETS"]

TARGETS = ("velocity-change", "displacement")


class KNNPredictor(BasePredictor):
    """The mean next motion of the ``k`` nearest real transitions.

    Args:
        bank: the experience bank, or a dataset folder (then ``spec`` is needed).
        k: neighbours averaged.
        target: ``"velocity-change"`` or ``"displacement"`` (see the module docstring).
        spec: the world spec, to build the bank from a folder.
    """

    batched = True  # numpy per row: a batch costs what its rows cost

    def __init__(self, bank: ExperienceBank | str | Path, k: int = 8, target: str = "velocity-change", spec: WorldSpec | None = None):
        super().__init__()
        if int(k) < 1:
            raise ValueError(f"Expected k >= 1 neighbours, got {k!r}")
        if target not in TARGETS:
            raise ValueError(f"Expected target among {list(TARGETS)}, got {target!r}")
        self.bank = bank if isinstance(bank, ExperienceBank) else ExperienceBank.from_dataset(bank, spec)
        self.k, self.target = int(k), target

    def __repr__(self) -> str:
        return f"KNNPredictor({self.bank.source!r}, k={self.k}, target={self.target!r})"

    def predict(self, requests: Sequence[PredictionRequest]) -> list[Prediction]:
        out = []
        for r in requests:
            try:
                idx = [r.names.index(n) for n in self.bank.names]
            except ValueError:
                raise ValueError(f"The experience bank's objects {list(self.bank.names)} are not all in the request's {list(r.names)}") from None
            hist = r.history[:, idx]
            nb = self.bank.neighbours(hist, r.actions, k=self.k)
            step = nb.displacement.mean(0)
            if self.target == "velocity-change":
                v = hist[-1] - hist[-2] if len(hist) > 1 else np.zeros_like(hist[-1])
                step = v + (nb.displacement - nb.velocity).mean(0)
            xy = r.history[-1].copy()
            xy[idx] = hist[-1] + step
            out.append(Prediction(xy, None, {"tokens_generated": 0, "neighbour_distance": float(nb.distance.mean())}))
        return out
