"""The world as data: what a world is, before any frame is seen.

* :mod:`~fwm_gym.world.spec` (with :mod:`~fwm_gym.world.spec_fields`): the world spec, its
  objects, prompt and predicates, validated by JSON path; the shipped specs are data in
  ``fwm_gym/specs/``;
* :mod:`~fwm_gym.world.predicates` (with :mod:`~fwm_gym.world.predicate_kinds` and
  :mod:`~fwm_gym.world.regions`): the registry of safety and termination predicates (φ);
* :mod:`~fwm_gym.world.rewards`: the registry of rewards on latents;
* :mod:`~fwm_gym.world.constraints` and :mod:`~fwm_gym.world.links`: rigid links and hinged
  bodies (the pole on its cart);
* :mod:`~fwm_gym.world.safety`: a latent's verdicts;
* :mod:`~fwm_gym.world.worlds`: the registry of worlds (real env id, spec, ground truth).
"""
