"""The paper's experiments, on top of the package (the core never imports this).

* :mod:`~fwm_gym.experiments.controllers`: image-based controllers ``h(y) = u``.
* :mod:`~fwm_gym.experiments.data`: real sequences under a world's controller -> datasets.
* :mod:`~fwm_gym.experiments.evaluate`: the grid of closed-loop imagined rollouts, its tables.
* :mod:`~fwm_gym.experiments.metrics`: centroid distance, angle error, MSE, SSIM, F1 / FPR.
* :mod:`~fwm_gym.experiments.world_model`: the VAE + MDN-LSTM baseline, which imagines frames.

What the experiments know of each world (real env, controller, horizons, ground truth) comes
from :mod:`fwm_gym.worlds`. The submodules are imported on use: some need torch or matplotlib.
"""

from __future__ import annotations

__all__: list[str] = []
