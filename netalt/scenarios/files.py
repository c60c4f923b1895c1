"""Reading the scenario layer's TOML files (scenarios, sweeps), with errors naming the file."""
from __future__ import annotations

from .errors import ScenarioError

__all__ = ["read_toml"]


def read_toml(path: str, *, what: str, expected: str = "a .toml file") -> dict:
    """The table in the TOML file ``path``; a :class:`ScenarioError` names ``what`` (e.g.
    ``"sweep file"``) and ``path`` when it does not exist, is a folder (``expected`` says what
    was wanted instead), cannot be read, is not UTF-8 text or is not valid TOML."""
    import tomllib

    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ScenarioError(f"{what} {path!r} does not exist") from None
    except IsADirectoryError:
        raise ScenarioError(f"{what} {path!r} is a folder, expected {expected}") from None
    except OSError as exc:
        raise ScenarioError(f"{what} {path!r} cannot be read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ScenarioError(f"{what} {path!r} is not a text (UTF-8 TOML) file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{what} {path!r} is not valid TOML: {exc}") from None
