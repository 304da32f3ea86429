"""The paper's pipeline: frames to latents, the imagined step, and latents back to frames.

* :mod:`~fwm_gym.pipeline.segment`: Ω, the segmenters (colour, SAM);
* :mod:`~fwm_gym.pipeline.latent`: z, mask centroids, object identity, the static filter;
* :mod:`~fwm_gym.pipeline.perception`: a real env's frames to named masks and latents;
* :mod:`~fwm_gym.pipeline.imagination`: the imagined step (request, one batched predictor call
  through the guard, constraints, Algorithm 2, predicates), the engine every imagined env, the
  rollouts and the shield step through;
* :mod:`~fwm_gym.pipeline.render`: Algorithm 2's frame rebuild;
* :mod:`~fwm_gym.pipeline.observation`: what an imagined env observes (frame or latent vector).

The predictors (P) the imagined step calls are their own room, :mod:`fwm_gym.predict`.
"""
