"""Training agents on the real task through imagination: the pieces of :func:`fwm_gym.training.dream.dream`.

* :mod:`fwm_gym.training.real`: the real world observed as the surrogate's latent vector, its
  episodes run by a policy, and the experience they leave (centroid tracks and actions);
* :mod:`fwm_gym.training.ensemble`: centroid-MLP world models fitted on that experience;
* :mod:`fwm_gym.training.surrogate`: the batched imagined world they step (an SB3 ``VecEnv``
  whose episodes start from real states);
* :mod:`fwm_gym.training.agent`: SB3 algorithms by name, and the saved agent that acts on the
  real world.
"""
