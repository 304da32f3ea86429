"""Zero-shot prompt modes: what each history line says, and how an answer becomes a latent.

A base model of 270M parameters mostly continues the last line of a table. What it copies
decides the world it imagines:

* ``absolute`` (the paper's format): each line is the frame's centroids, then the action taken
  there; copying gives a *frozen* world.
* ``velocity``: each line is the action taken at the previous frame, then how far each object
  moved since (``dx``, ``dy``, shifted by 15 so that no minus sign is written); the open line
  starts with the action the predicted step answers to. Copying gives *constant velocity*;
  ``smooth-velocity`` writes the observed frames' motion as their least-squares slope.
* ``state``: ``smooth-velocity``'s lines, each also saying where the objects were when the
  action was applied (``at cart x=75.2, pole x=0.4 y=-22.1``: the first object's position, the
  others' offsets from it). A cart pole's next motion depends on the pole's lean, which motions
  alone do not show; zero-shot the model mostly copies the last motion, and the positions are
  for a fine-tuned model (``fwm-gym finetune --mode state``) to use.
* ``acceleration``: the same with the change of that motion (``ddx``, ``ddy``); copying gives
  *constant acceleration*, writing zeros constant velocity.

Each mode's draft (what a backend verifies in the same forward pass) is the copy of the last
line, so steps take one or two passes while the model agrees with the kinematic guess.

Example:
    >>> import numpy as np
    >>> history = np.array([[[10.0, 5.0]], [[11.0, 5.0]], [[13.0, 5.0]]])
    >>> MODES["velocity"].values(history).tolist()
    [[[1.0, 0.0]], [[2.0, 0.0]]]
    >>> MODES["velocity"].decode(history, np.array([[2.0, 0.0]])).tolist()
    [[15.0, 5.0]]
    >>> MODES["acceleration"].decode(history, np.array([[0.0, 0.0]])).tolist()
    [[15.0, 5.0]]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fwm_gym.pipeline.latent import fit_velocity
from fwm_gym.predict.kinematic import constant_velocity, frozen

__all__ = ["Mode", "MODES", "DEFAULT_MODE", "get_mode"]


@dataclass(frozen=True)
class Mode:
    """A prompt mode.

    Attributes:
        name: its name (``predictor_kwargs={"mode": name}``).
        order: which difference of the centroids the lines hold (0: the centroids themselves).
        note: a sentence added to the spec's instructions, saying what the numbers are.
        smooth: write the motion over the observed (segmented, noisy) frames as their
            least-squares slope, the same on each of their lines: a velocity from two noisy
            centroids is as large as the motion itself.
        offset: added to every number written (and taken off the answer). Gemma's tokenizer
            merges ``=-`` into one token in the prompt, while constrained decoding feeds ``=``
            and then draws ``-`` alone: the model never reproduces a minus it was shown and
            writes ``0.05`` for ``-0.05``. Motions shifted to around ``offset`` are plain digits,
            and 15 keeps motions of up to 5 px per frame in one decade (a copying model
            copies ``14.95`` and ``15.05`` alike; ``9.95`` next to ``10.05`` it gets wrong).
        max_change: in a difference mode, the largest change of an object's motion from one
            step to the next that an answer may make, in pixels per frame (``None``: unbounded).
            An answer beyond it is clipped to it and the clip is counted
            (``stats["motion_clipped"]``): one wrong leading digit of a motion is otherwise
            copied ever after. In the true states of the cart poles an object's per-frame
            motion never changed by more than 0.4 px in one step; in the lander's 99% of steps
            by less than 0.05 px, at most 1.3 px at touchdown (docs/lab/fidelity.md). Segmented
            centroids add a few tenths.
        positions: each line also says where the objects were at the frame the action was applied
            at (:class:`~fwm_gym.predict.llm.prompt.PromptFormat`'s ``positions``).
    """

    name: str
    order: int
    note: str = ""
    smooth: bool = False
    offset: float = 0.0
    max_change: float | None = None
    positions: bool = False

    @property
    def prefix(self) -> str:
        """Written before each coordinate's name: ``x``, ``dx``, ``ddx``."""
        return "d" * self.order

    @property
    def action_first(self) -> bool:
        """Whether a line starts with the action that led to it (the difference modes) rather
        than ending with the action taken at that frame (the paper's)."""
        return self.order > 0

    def values(self, history: np.ndarray, observed: int = 0) -> np.ndarray:
        """What the lines of ``history`` (``(T, n, 2)``) hold: ``T - order`` rows; the first
        ``observed`` rows of ``history`` are real frames (smoothed in a ``smooth`` mode)."""
        history = np.asarray(history, float)
        if not self.order:
            return history
        values = np.diff(history, n=self.order, axis=0)
        if self.smooth and self.order == 1 and observed >= 3:
            values[: observed - 1] = fit_velocity(history[:observed])
        return values

    def base(self, history: np.ndarray) -> np.ndarray:
        """The kinematic guess that an answer of zeros means (differences are added to it)."""
        if self.order == 0:
            return np.zeros_like(history[-1])
        return frozen(history) if self.order == 1 or len(history) < 2 else constant_velocity(history)

    def decode(self, history: np.ndarray, values: np.ndarray) -> np.ndarray:
        """The next latent from the answer's values."""
        return self.base(history) + values

    def bound(self, history: np.ndarray, values: np.ndarray, observed: int = 0) -> np.ndarray:
        """``values`` with each motion's change since the last line clipped to ``max_change``
        (a motion in ``velocity`` modes, the change itself in ``acceleration``)."""
        values = np.asarray(values, float)
        if not self.order or self.max_change is None:
            return values
        if self.order == 1:
            lines = self.values(history, observed)
            ref = lines[-1] if len(lines) else np.zeros_like(values)
        else:
            ref = np.zeros_like(values)
        return np.clip(values, ref - self.max_change, ref + self.max_change)

    def draft(self, history: np.ndarray, observed: int = 0) -> np.ndarray:
        """The values a copying model writes: constant velocity in ``absolute`` (the model's
        repeated last line, moved on where it has been moving), else the last line."""
        if self.order == 0:
            return constant_velocity(history)
        values = self.values(history, observed)
        return values[-1] if len(values) else np.zeros_like(history[-1])


_MOTION = (
    "In the lines below, each line gives the action applied at the previous frame, then how many pixels each object moved since it, "
    "plus 15 (15.00: no motion)."
)
_CHANGE = (
    "In the lines below, each line gives the action applied at the previous frame, then how much each object's motion changed since it, "
    "plus 15 (15.00: no change)."
)

_STATE = (
    "In the lines below, each line gives the action applied at the previous frame, where the objects were then "
    "(the first object's position, the others' offsets from it), then how many pixels each object moved since, "
    "plus 15 (15.00: no motion)."
)

_MAX_CHANGE = 1.0

MODES: dict[str, Mode] = {
    "absolute": Mode("absolute", 0),
    "velocity": Mode("velocity", 1, _MOTION, offset=15.0, max_change=_MAX_CHANGE),
    "smooth-velocity": Mode("smooth-velocity", 1, _MOTION, smooth=True, offset=15.0, max_change=_MAX_CHANGE),
    "state": Mode("state", 1, _STATE, smooth=True, offset=15.0, max_change=_MAX_CHANGE, positions=True),
    "acceleration": Mode("acceleration", 2, _CHANGE, offset=15.0, max_change=_MAX_CHANGE),
}


# smooth-velocity is the default because its motions are bounded (max_change): without the bound a
# wrong leading digit of a motion is copied ever after and the rollout blows up. The comparison of
# the modes that chose it is in docs/lab/fidelity.md.
DEFAULT_MODE = "smooth-velocity"


def get_mode(name: str) -> Mode:
    """A mode by name, or a ``ValueError`` listing the modes."""
    if name not in MODES:
        raise ValueError(f"Expected a prompt mode in {sorted(MODES)}, got {name!r}")
    return MODES[name]
