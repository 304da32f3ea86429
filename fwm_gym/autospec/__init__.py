"""Any pixel env in one command: a world spec proposed from a rollout (``fwm-gym spec ENV_ID``).

:func:`propose_spec` rolls an env, finds its objects (:mod:`fwm_gym.autospec.discover`) and
proposes a spec (:mod:`fwm_gym.autospec.propose`); :func:`write_proposal` writes the spec JSON,
a preview PNG with every object's mask labelled, and the report
(:mod:`fwm_gym.autospec.preview`); :func:`fwm_gym.autospec.check.coverage` measures how often a
spec finds every moving thing in fresh frames.
"""

from __future__ import annotations

from fwm_gym.autospec.preview import write_proposal
from fwm_gym.autospec.propose import DEFAULT_STEPS, propose_spec

__all__ = ["DEFAULT_STEPS", "propose_spec", "write_proposal"]
