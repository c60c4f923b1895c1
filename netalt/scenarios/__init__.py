"""Scenarios: built-in ones from the paper, and TOML files.

``load_scenario`` reads a spec, ``validate_spec`` checks it, ``build`` turns one spec (or,
``batched=True``, a batch of specs) into objects through the registries, ``register`` makes a
user's class reachable from TOML.
"""
from __future__ import annotations

import importlib
import os

from .builtin import BUILTIN, get_builtin
from .errors import ScenarioError
from .files import read_toml

# The rest needs torch: resolved on first use, so that `netalt list` starts fast.
_WHERE = {"BATCHABLE": "builder", "Built": "builder", "build": "builder", "initial_states": "builder",
          "structure_key": "builder", "CERTIFICATES": "registry", "register": "registry", "DEFAULTS": "spec",
          "apply_overrides": "spec", "set_path": "spec", "validate_spec": "spec"}

__all__ = ["BUILTIN", "get_builtin", "load_scenario", "build", "Built", "ScenarioError", "apply_overrides",
           "validate_spec", "DEFAULTS", "register", "CERTIFICATES", "BATCHABLE", "structure_key", "initial_states",
           "set_path"]


def load_scenario(name_or_file: str) -> dict:
    """A scenario spec by built-in name or from a TOML file path."""
    if not isinstance(name_or_file, str):
        raise ScenarioError(f"scenario must be a built-in name or a .toml path, got {name_or_file!r}")
    if not (os.path.exists(name_or_file) or name_or_file.endswith(".toml")):
        try:
            return get_builtin(name_or_file)
        except KeyError as exc:
            raise ScenarioError(exc.args[0]) from None
    spec = read_toml(name_or_file, what="scenario file", expected="a .toml file or a built-in name")
    spec.setdefault("name", os.path.splitext(os.path.basename(name_or_file))[0])
    return spec


def __getattr__(name):
    mod = _WHERE.get(name)
    if mod is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{mod}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_WHERE))
