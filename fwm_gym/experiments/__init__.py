"""The paper's experiments, on top of the package (the core never imports this).

* :mod:`~fwm_gym.experiments.controllers`: image-based controllers ``h(y) = u``.
* :mod:`~fwm_gym.experiments.data`: real sequences under a world's controller -> datasets
  (read back by the core's :mod:`fwm_gym.data.dataset`).
* :mod:`~fwm_gym.experiments.evaluate`: the grid of closed-loop imagined rollouts, from its
  pieces: :mod:`~fwm_gym.experiments.cell`, :mod:`~fwm_gym.experiments.rollout`,
  :mod:`~fwm_gym.experiments.summary`, :mod:`~fwm_gym.experiments.predictors`,
  :mod:`~fwm_gym.experiments.tables`, :mod:`~fwm_gym.experiments.eval_parallel`.
* :mod:`~fwm_gym.experiments.fidelity`: the open-loop benchmark (with
  :mod:`~fwm_gym.experiments.fidelity_starts`, :mod:`~fwm_gym.experiments.open_loop`,
  :mod:`~fwm_gym.experiments.fidelity_parallel`, :mod:`~fwm_gym.experiments.fidelity_report`).
* :mod:`~fwm_gym.experiments.executor`: where cells run: local processes or a Ray cluster.
* :mod:`~fwm_gym.experiments.metrics`, :mod:`~fwm_gym.experiments.stats`: centroid distance,
  angle error, MSE, SSIM, F1 / FPR; bootstrap CIs, AUROC, Brier.
* :mod:`~fwm_gym.experiments.world_model`: the VAE + MDN-LSTM baseline, which imagines frames.

What the experiments know of each world (real env, controller, horizons, ground truth) comes
from :mod:`fwm_gym.world.worlds`. The submodules are imported on use: some need torch or matplotlib.
"""

from __future__ import annotations

__all__: list[str] = []
