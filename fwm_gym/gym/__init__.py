"""The Gymnasium side: an imagined world as an env, many of them as a vector env, the ``FWM-*``
ids, and the safety shield over a real env.

* :mod:`~fwm_gym.gym.wrapper`: :class:`~fwm_gym.gym.wrapper.FoundationWorldEnv`;
* :mod:`~fwm_gym.gym.vector`: the batched SB3 and Gymnasium vector envs;
* :mod:`~fwm_gym.gym.registration` (with :mod:`~fwm_gym.gym.envspec`): the registered ids
  and their JSON-safe specs;
* :mod:`~fwm_gym.gym.shield`: :class:`~fwm_gym.gym.shield.SafetyShield`, the runtime monitor.
"""
