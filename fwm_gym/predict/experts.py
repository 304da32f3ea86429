"""Pretrained experts, one per kind of scene, the expert of an episode chosen from its history
(``"pretrained-experts"``).

The universal pretrained model, trained on all of the universe's scene templates at once, stays
blind to the actions: with the templates' indices meaning different things, the average effect
of "action 0" over them is about nothing, and a few frames do not tell it which kind of world
it is in (``docs/lab/pretrained.md``). A model trained on one template's scenes alone does learn
what its actions do. :class:`ExpertsPredictor` holds one such model per template (the same
architecture, ``fwm-gym pretrain --experts``; the shipped point-robot expert starts from the universal
weights, ``--init``, with the action head grown) and chooses, for every episode, one expert from
the real rows of its history alone, so that the choice is zero-shot as the universal model's
is. The choice is the mode of

    log p(template | layout) - likelihood * NLL(real rows | template's expert)

where the first term is :class:`~fwm_gym.foundation.template_prior.TemplatePrior`'s (a
classifier of the template from how the objects are laid out and move, trained on universe
scenes; the folder's ``prior.pt``) and the second each expert's teacher-forced Gaussian
negative log-likelihood of the observed steps
(:meth:`~fwm_gym.predict.pretrained.PretrainedPredictor.history_nll`); without a prior the
choice is the likelihood's alone. With ``confidence``, an episode whose chosen expert has a
probability (the scores' softmax) below it goes to the universal model instead. The slot keeps its expert while its history grows by one row
a step; a reset, or a history that does not extend the last one, chooses again.

**A real episode's evidence** (:meth:`ExpertsPredictor.observe`). Where real frames keep coming
(the shield over a real env), the predictor can be shown the episode's real history so far:
it chooses from it, by the prior's log-probability less each expert's whole NLL of the real
steps (``evidence=1``: Bayes' rule, the evidence of many steps outweighs the layout's), and
every request is answered by that expert until the next ``observe`` or
:meth:`~ExpertsPredictor.unpin`. On the cart poles the one-step likelihood of 32 real steps
picks the cart-pole expert where four rows often do not; on the landers and the robot it
chooses worse than the prior's four rows (``docs/lab/pretrained.md``, stop 47).

Every request of a call is one forward pass per expert that answers some of them; the answers
are the chosen experts' own (their guard, constraints and caches), with the expert's name, and
on the step that chose it every expert's score, in the prediction's stats.

Example:
    >>> from fwm_gym.world.spec import load_spec
    >>> p = ExpertsPredictor(load_spec("cartpole_pymunk"))
    >>> req = PredictionRequest(("cart", "pole"), [[[70.0 + t, 80.0], [70.0 + t, 60.0]] for t in range(4)], [0, 1, 0, 1], (96, 144), observed=4)
    >>> p.predict([req])[0].stats["expert"] in p.names
    True
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from importlib import resources
from pathlib import Path

import numpy as np

from fwm_gym.foundation.template_prior import TemplatePrior, layout_features, load_prior
from fwm_gym.predict.base import BasePredictor, Prediction, PredictionRequest
from fwm_gym.predict.pretrained import PretrainedPredictor
from fwm_gym.world.spec import WorldSpec

__all__ = ["ExpertsPredictor", "PRIOR", "expert_files", "shipped_experts"]

PRIOR = "prior.pt"
"""The template prior's file name in an experts folder."""


def shipped_experts() -> Path:
    """The package's experts folder (``fwm_gym/foundation/weights/experts``)."""
    folder = Path(str(resources.files("fwm_gym.foundation") / "weights" / "experts"))
    if not any(folder.glob("*.pt")):
        raise FileNotFoundError(f"No expert weights in {folder}; reinstall fwm-gym or give weights=")
    return folder


def expert_files(weights: str | Path | Sequence[str | Path] | None = None) -> list[Path]:
    """The experts' files of a folder (``prior.pt`` left out), or the files given; default: the shipped ones."""
    if weights is None or isinstance(weights, (str, Path)):
        path = shipped_experts() if weights is None else Path(weights)
        return sorted(f for f in path.glob("*.pt") if f.name != PRIOR) if path.is_dir() else [path]
    return [Path(w) for w in weights]


class ExpertsPredictor(BasePredictor):
    """See the module docstring.

    Args:
        spec: the world (checked by every expert against what it can encode); ``None``: unchecked.
        weights: a folder of experts (``NAME.pt``, and ``prior.pt`` for the template prior),
            or the experts' files; default: the shipped experts. An expert is named by its
            file's stem.
        sample: draw each answer from the chosen expert's predicted distribution.
        threads: torch threads (default: torch's).
        cache: keep each expert's per-slot keys and values (see :class:`PretrainedPredictor`).
        likelihood: the weight of the experts' NLL beside the prior's log-probability (without
            a prior: the NLL alone chooses).
        confidence: where the chosen expert's probability (the softmax of the scores) is below
            this, the universal model (``universal``) answers the episode instead; 0: never.
        universal: the universal model's weights (default: the shipped ``pretrained``), loaded
            only with ``confidence > 0``.
        evidence: the weight of a real episode's NLL beside the prior in :meth:`observe` (1:
            Bayes' rule; below 1, a tempered likelihood that trusts the prior more).
    """

    batched = True

    def __init__(
        self,
        spec: WorldSpec | None = None,
        weights: str | Path | Sequence[str | Path] | None = None,
        sample: bool = False,
        threads: int | None = None,
        cache: bool = True,
        likelihood: float = 0.0,
        confidence: float = 0.0,
        universal: str | Path | None = None,
        evidence: float = 1.0,
    ):
        super().__init__()
        folder: Path | None = None
        if weights is None or isinstance(weights, (str, Path)):
            path = shipped_experts() if weights is None else Path(weights)
            folder = path if path.is_dir() else None
        files = expert_files(weights)
        if not files:
            raise ValueError(f"No expert weights in {weights!r}")
        self.files = files
        self.names = [f.stem for f in files]
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"Expert weights must have distinct file names, got {self.names}")
        self.prior: TemplatePrior | None = None
        if folder is not None and (folder / PRIOR).is_file():
            self.prior = load_prior(folder / PRIOR)
            if sorted(self.prior.templates) != sorted(self.names):
                raise ValueError(f"{folder / PRIOR} tells apart {sorted(self.prior.templates)}, the experts are {sorted(self.names)}")
        if likelihood < 0:
            raise ValueError(f"Expected likelihood >= 0, got {likelihood}")
        self.likelihood = float(likelihood) if self.prior is not None else 1.0
        if not 0.0 <= confidence < 1.0:
            raise ValueError(f"Expected 0 <= confidence < 1, got {confidence}")
        self.confidence = float(confidence)
        if evidence < 0:
            raise ValueError(f"Expected evidence >= 0, got {evidence}")
        self.evidence_weight = float(evidence)
        self.experts = [PretrainedPredictor(spec, f, sample=sample, threads=threads, cache=cache) for f in files]
        # the universal model, answering where no expert is likely enough: index len(names)
        self.universal = PretrainedPredictor(spec, universal, sample=sample, threads=threads, cache=cache) if confidence > 0 else None
        self._answer = [*self.experts, *([self.universal] if self.universal is not None else [])]
        self._answer_names = [*self.names, *(["universal"] if self.universal is not None else [])]
        self.sample = bool(sample)
        self._choice: dict[int, tuple[int, int, int]] = {}  # slot -> (expert, history length, observed rows)
        self.pinned: str | None = None  # the expert of observe(), answering every request
        self.evidence: dict[str, float] = {}  # observe()'s scores, by expert

    @property
    def sampled(self) -> bool:
        return self.sample

    @property
    def context(self) -> int:
        """The most rows an expert reads (:meth:`observe` needs no more)."""
        return int(self.experts[0].config.context)

    @property
    def chosen(self) -> dict[int, str]:
        """Each slot's expert (its name; ``"universal"`` for the fallback), as last chosen."""
        return {slot: self._answer_names[c[0]] for slot, c in self._choice.items()}

    def log_prior(self, requests: Sequence[PredictionRequest]) -> np.ndarray:
        """``(requests, experts)``: the prior's log-probability of each expert's template from each
        request's observed rows (zeros without a prior)."""
        if self.prior is None:
            return np.zeros((len(requests), len(self.experts)))
        rows = [r.history[: max(1, r.observed)] for r in requests]
        dims = [0 if np.ndim(r.actions[0]) == 0 else int(np.size(r.actions[0])) for r in requests]
        logp = self.prior.log_prob(layout_features(rows, dims, [r.frame_size for r in requests], self.prior.rows))
        return logp[:, [self.prior.templates.index(n) for n in self.names]]

    def nll(self, requests: Sequence[PredictionRequest]) -> np.ndarray:
        """``(requests, experts)``: each expert's teacher-forced NLL of each request's real steps
        (:meth:`~fwm_gym.predict.pretrained.PretrainedPredictor.history_nll`)."""
        return np.stack([e.history_nll(requests) for e in self.experts], axis=1)

    def observe(self, request: PredictionRequest) -> str:
        """Choose the expert from a real history (``request``: an episode's real rows so far,
        every one observed) and pin it: the prior's log-probability less each expert's
        teacher-forced NLL of all the real steps, weighted by ``evidence`` (not ``likelihood``).
        Returns its name; the scores are in :attr:`evidence`."""
        real = replace(request, observed=len(request.history))
        score = (self.log_prior([real]) - self.evidence_weight * self.nll([real]))[0]
        self.evidence = dict(zip(self.names, score.round(3).tolist()))
        self.pinned = self.names[int(score.argmax())]
        return self.pinned

    def unpin(self) -> None:
        """Forget :meth:`observe`'s choice: each episode chooses from its own history again."""
        self.pinned, self.evidence = None, {}

    def reset(self, slot: int, seed: int | None) -> None:
        """A new episode on ``slot``: every expert resets it, and its expert is chosen again."""
        for expert in self._answer:
            expert.reset(slot, seed)
        self._choice.pop(slot, None)

    def choose(self, requests: Sequence[PredictionRequest]) -> tuple[np.ndarray, np.ndarray]:
        """Each request's chosen expert (its index) and the ``(requests, experts)`` scores it
        was chosen by (the prior's log-probability less the weighted NLL; the larger, the likelier).
        With ``confidence``, an index of ``len(names)`` is the universal model's."""
        score = self.log_prior(requests)
        if self.likelihood > 0:
            score = score - self.likelihood * self.nll(requests)
        picks = score.argmax(axis=1)
        if self.universal is not None:
            p = np.exp(score - score.max(axis=1, keepdims=True))
            picks = np.where(p.max(axis=1) / p.sum(axis=1) < self.confidence, len(self.experts), picks)
        return picks, score

    def predict(self, requests: Sequence[PredictionRequest]) -> list[Prediction]:
        if not requests:
            return []
        chosen = np.zeros(len(requests), int)
        scores: dict[int, list[float]] = {}
        again = []
        for i, r in enumerate(requests):
            kept = self._choice.get(r.slot)
            if self.pinned is not None:
                chosen[i] = self.names.index(self.pinned)
            elif kept is not None and kept[1] + 1 == len(r.history) and kept[2] == r.observed:
                chosen[i] = kept[0]
            else:
                again.append(i)
        if again:
            picks, score = self.choose([requests[i] for i in again])
            for j, i in enumerate(again):
                chosen[i] = picks[j]
                scores[i] = score[j].round(3).tolist()
        out: list[Prediction | None] = [None] * len(requests)
        for e in (int(v) for v in np.unique(chosen)):
            index = [int(i) for i in np.flatnonzero(chosen == e)]
            for i, p in zip(index, self._answer[e].predict([requests[i] for i in index])):
                stats = {**p.stats, "expert": self._answer_names[e]}
                if i in scores:
                    stats["choice"] = dict(zip(self.names, scores[i]))
                out[i] = replace(p, stats=stats)
        for i, r in enumerate(requests):
            self._choice[r.slot] = (int(chosen[i]), len(r.history), r.observed)
        return [p for p in out if p is not None]
