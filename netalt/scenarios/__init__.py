"""Scenarios: built-in ones from the paper, and TOML files."""
from __future__ import annotations

import os

from .builtin import BUILTIN, get_builtin
from .spec import DEFAULTS, Built, ScenarioError, apply_overrides, build, validate_spec

__all__ = ["BUILTIN", "get_builtin", "load_scenario", "build", "Built", "ScenarioError", "apply_overrides", "validate_spec", "DEFAULTS"]


def load_scenario(name_or_file: str) -> dict:
    """A scenario spec by built-in name or from a TOML file path."""
    if os.path.exists(name_or_file) or name_or_file.endswith(".toml"):
        import tomllib

        try:
            with open(name_or_file, "rb") as fh:
                spec = tomllib.load(fh)
        except FileNotFoundError:
            raise ScenarioError(f"scenario file {name_or_file!r} does not exist") from None
        except tomllib.TOMLDecodeError as exc:
            raise ScenarioError(f"scenario file {name_or_file!r} is not valid TOML: {exc}") from None
        spec.setdefault("name", os.path.splitext(os.path.basename(name_or_file))[0])
        return spec
    try:
        return get_builtin(name_or_file)
    except KeyError as exc:
        raise ScenarioError(exc.args[0]) from None
