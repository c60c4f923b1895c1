"""docs/scenarios.md documents the whole command line and every rule option value."""
import contextlib
import io
import pathlib
import re

import pytest

from netalt.cli import main

DOC = (pathlib.Path(__file__).resolve().parents[1] / "docs" / "scenarios.md").read_text()


def _help(*argv) -> str:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), pytest.raises(SystemExit):
        main([*argv, "--help"])
    return buf.getvalue()


def _subcommands() -> list[str]:
    m = re.search(r"\{([a-z,]+)\}", _help())
    return m.group(1).split(",")


def test_the_cli_has_the_documented_subcommands():
    assert set(_subcommands()) >= {"list", "run", "sweep", "animate", "plot"}


@pytest.mark.parametrize("cmd", _subcommands())
def test_every_subcommand_option_and_choice_is_in_scenarios_md(cmd):
    assert re.search(rf"^netalt {cmd}\b", DOC, flags=re.M), f"no `netalt {cmd}` line in the synopsis"
    text = _help(cmd)
    options = set(re.findall(r"(?<![\w-])(--[a-z][a-z-]*)", text)) - {"--help"}
    for opt in sorted(options):
        assert re.search(rf"{re.escape(opt)}(?![\w-])", DOC), f"`netalt {cmd} {opt}` is not in docs/scenarios.md"
    for group in re.findall(r"\{([a-z_,|-]+)\}", text):
        for value in group.split(","):
            assert value in DOC, f"`netalt {cmd}`: choice {value!r} is not in docs/scenarios.md"


def test_every_rule_option_value_is_in_scenarios_md():
    from netalt.rule import _CHOICES

    for key, allowed in _CHOICES.items():
        for value in allowed:
            assert re.search(rf'{key} = .*"{re.escape(value)}"', DOC), f"rule.{key} = {value!r} undocumented"
