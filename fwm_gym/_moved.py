"""The modules' names before the layer folders (``fwm_gym.wrapper`` is now
``fwm_gym.gym.wrapper``): importing an old name gives the very module of the new one (the same
object, so classes, pickles and monkeypatches agree), and user code written for the flat
layout keeps working."""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
from importlib.machinery import ModuleSpec
from types import ModuleType
from typing import Any

MOVED = {
    "spec": "world.spec", "spec_fields": "world.spec_fields", "predicates": "world.predicates",
    "predicate_kinds": "world.predicate_kinds", "constraints": "world.constraints", "rewards": "world.rewards",
    "regions": "world.regions", "links": "world.links", "safety": "world.safety", "worlds": "world.worlds",
    "segment": "pipeline.segment", "latent": "pipeline.latent", "perception": "pipeline.perception",
    "render": "pipeline.render", "imagination": "pipeline.imagination", "observation": "pipeline.observation",
    "dataset": "data.dataset", "experience": "data.experience",
    "wrapper": "gym.wrapper", "vector": "gym.vector", "registration": "gym.registration", "envspec": "gym.envspec", "shield": "gym.shield",
    "dream": "training.dream", "finetune": "training.finetune", "finetune_text": "training.finetune_text", "finetune_train": "training.finetune_train",
}  # fmt: skip
"""Old module (under ``fwm_gym.``) -> its place now."""


def new_name(name: str) -> str | None:
    """The module's name now for an old ``fwm_gym.<old>[.<sub>]`` name, else ``None``."""
    head, _, rest = name.partition(".")
    if head != "fwm_gym" or not rest:
        return None
    old, _, sub = rest.partition(".")
    return None if old not in MOVED else f"fwm_gym.{MOVED[old]}" + (f".{sub}" if sub else "")


class _OldNames(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def __init__(self) -> None:
        self._specs: dict[str, ModuleSpec | None] = {}  # old name -> the module's own spec, while it is aliased

    def find_spec(self, fullname: str, path: Any = None, target: Any = None) -> ModuleSpec | None:
        return importlib.util.spec_from_loader(fullname, self) if new_name(fullname) else None

    def create_module(self, spec: ModuleSpec) -> ModuleType:
        target = new_name(spec.name)
        assert target is not None  # find_spec only answers old names
        module = importlib.import_module(target)
        self._specs[spec.name] = module.__spec__
        return module

    def exec_module(self, module: ModuleType) -> None:
        # The module ran under its own name already. Importing it under the old one has set its
        # __spec__ to the alias's: give it back its own.
        assert module.__spec__ is not None  # set by the import system before this call
        module.__spec__ = self._specs.pop(module.__spec__.name)


def install() -> None:
    """Answer the old names from now on (once; ``import fwm_gym`` does it)."""
    if not any(isinstance(f, _OldNames) for f in sys.meta_path):
        sys.meta_path.insert(0, _OldNames())  # before the path finder, which would load an old submodule a second time
