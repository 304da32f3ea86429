"""Recorded data: datasets of real sequences (:mod:`~fwm_gym.data.dataset`) and the experience
banks a nearest-neighbour predictor retrieves from (:mod:`~fwm_gym.data.experience`)."""
