# ruff: noqa  (a helper of the lander-shield probes; run from the repository root)
"""A centroid model whose drift is a line through the frames and whose action effect is the MLP's.

``Hybrid(mlp, n)`` answers ``z + v + (mlp(a) - mlp(no-op))``: the least-squares line through
the last ``n`` rows of the history carried one step on (``fwm_gym.pipeline.latent.fit_line``),
plus the difference the MLP predicts between the action taken and no-op (action 0) from the
same history. ``load("hybrid:N:FILE")`` builds one on a saved MLP; any other path is
``load_baseline``'s.
"""

import dataclasses

import numpy as np

from fwm_gym.pipeline.latent import fit_line
from fwm_gym.predict.base import BasePredictor, Prediction
from fwm_gym.predict.learned import load_baseline


class Hybrid(BasePredictor):
    batched = True
    deterministic = True

    def __init__(self, mlp, n):
        super().__init__()
        self.mlp, self.n = mlp, int(n)

    def predict(self, requests):
        took = self.mlp.predict(requests)
        idle = self.mlp.predict([dataclasses.replace(r, actions=[*list(r.actions)[:-1], 0]) for r in requests])
        out = []
        for r, a, b in zip(requests, took, idle):
            z, v = fit_line(np.asarray(r.history, float), self.n)
            out.append(Prediction(z + v + (a.xy - b.xy), None, {}))
        return out


def load(path, world="lunar_lander"):
    if path.startswith("hybrid:"):
        _, n, file = path.split(":", 2)
        return Hybrid(load_baseline(file, world=world), int(n))
    return load_baseline(path, world=world)
