"""The foundation dynamics model's settings: its shape (:class:`ModelConfig`) and its pretraining
recipe (:class:`PretrainConfig`).

Plain dataclasses without torch, so that the command line builds its options from the defaults
without loading torch (``fwm-gym demo --help`` should not wait for it); the model
(:mod:`fwm_gym.foundation.model`) and the training (:mod:`fwm_gym.foundation.pretrain`) import
them from here.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

__all__ = ["ModelConfig", "PretrainConfig", "UNIVERSE_CANONICAL", "UNIVERSE_POLICIES"]

UNIVERSE_CANONICAL = 0.5
"""The default share of discrete scenes whose action indices keep their template's order."""
UNIVERSE_POLICIES = (0.25, 0.1, 0.35, 0.3)
"""The default weights of the universe's policies: uniform, held, sticky, feedback."""


@dataclass(frozen=True)
class ModelConfig:
    """The model's shape and what it can encode.

    Attributes:
        d_model: token width.
        heads: attention heads (divides ``d_model``).
        layers: blocks of time attention, object attention and MLP.
        context: the most time steps the model reads (older history is dropped).
        max_objects: objects per scene it was trained for.
        max_actions: discrete actions it can encode (indices ``0 .. max_actions - 1``).
        max_action_dims: dimensions of a continuous action it can encode (values in ``[-1, 1]``).
        min_std: the smallest standard deviation of a predicted displacement, px.
        action_head: the head also gives, per object, a gain for every action feature, and the
            action about to be taken moves the mean by those gains times its encoding (the
            effect of each action inferred from the context; off in weights trained before it).
        action_fit: every row also reads an in-context least-squares fit of its object's change
            of motion on the actions over the window so far
            (:func:`fwm_gym.foundation.model.action_fit`), and the head adds the fit's
            prediction for the action about to be taken, gated (off in weights trained before it).
    """

    d_model: int = 64
    heads: int = 4
    layers: int = 4
    context: int = 32
    max_objects: int = 4
    max_actions: int = 8
    max_action_dims: int = 3
    min_std: float = 0.01
    action_head: bool = False
    action_fit: bool = False

    @property
    def action_features(self) -> int:
        """Width of an action's encoding: one-hot index, continuous values, a discrete flag."""
        return self.max_actions + self.max_action_dims + 1

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class PretrainConfig:
    """The recipe (the defaults are the shipped weights').

    Attributes:
        scenes: training scenes of the universe.
        scene_steps: frames per scene.
        val_scenes: validation scenes (the universe of ``seed + 1``).
        steps: optimiser steps.
        batch: windows per step.
        lr: peak learning rate (AdamW; linear warm-up over the first 5% of steps, cosine decay).
        weight_decay: AdamW's.
        imagined_fraction: the fraction of windows cut into observed and imagined rows (the
            others are observed throughout).
        canonical: the universe's share of discrete scenes whose action indices keep their
            template's order (:class:`fwm_gym.foundation.scene_kit.Mix`).
        policies: the weights of its uniform, held, sticky and feedback policies.
        jitter: the largest standard deviation of its observation noise, px.
        drift: the largest per-step standard deviation of its drifting centroid offsets, px
            (0: none, the shipped recipes).
        templates: only these scene templates are drawn (empty: all; a diagnostic: the shipped
            recipe draws all).
        rollout_steps: optimiser steps of the open-loop phase after the teacher-forced one
            (0: none).
        rollout_lr: its peak learning rate.
        rollout_horizon: the imagined steps of each of its rollouts.
        rollout_observed: the range of noisy observed rows a rollout starts from (drawn per
            batch, both ends included).
        rollout_weight: the open-loop error's weight beside the teacher-forced loss.
        branches: steps of each scene also stepped under every other action (the universe's
            counterfactual branches; 0: none, and no branch loss).
        branch_weight: the weight of the branches' relative effect error beside the
            teacher-forced loss (:func:`fwm_gym.foundation.batches.branch_losses`).
        branch_scenes: scenes whose branches are in each step's batch.
        branch_length: the range of history rows before a branch (drawn per batch).
        seed: the one seed.
        model: the model's shape.
    """

    scenes: int = 40_000
    scene_steps: int = 40
    val_scenes: int = 1_000
    steps: int = 6_000
    batch: int = 32
    lr: float = 2e-3
    weight_decay: float = 0.01
    imagined_fraction: float = 0.7
    canonical: float = UNIVERSE_CANONICAL
    policies: tuple[float, float, float, float] = UNIVERSE_POLICIES
    jitter: float = 0.5
    drift: float = 0.0
    templates: tuple[str, ...] = ()
    rollout_steps: int = 0
    rollout_lr: float = 3e-4
    rollout_horizon: int = 10
    rollout_observed: tuple[int, int] = (2, 8)
    rollout_weight: float = 1.0
    branches: int = 0
    branch_weight: float = 1.0
    branch_scenes: int = 16
    branch_length: tuple[int, int] = (2, 16)
    seed: int = 0
    model: ModelConfig = field(default_factory=ModelConfig)
