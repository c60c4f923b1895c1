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


def test_examples_readme_lists_every_notebook_and_a_runner_that_exists():
    root = pathlib.Path(__file__).resolve().parents[1]
    text = (root / "examples" / "README.md").read_text()
    for nb in sorted((root / "examples").glob("*.ipynb")):
        assert f"`{nb.name}`" in text, f"examples/README.md does not list {nb.name}"
    assert "nbconvert --" not in text  # not installed; `jupyter execute` is
    assert "jupyter execute" in text


def test_no_doc_command_depends_on_one_machines_paths():
    root = pathlib.Path(__file__).resolve().parents[1]
    pages = [*sorted((root / "docs").glob("*.md")), root / "README.md", root / "examples" / "README.md"]
    for page in pages:
        for i, line in enumerate(page.read_text().splitlines(), 1):
            assert not re.search(r"\bcd /|/work/|/home/|/root/", line), f"{page.name}:{i}: {line.strip()}"
