"""What a newcomer follows exists: the README's and getting_started's tools, files and the
example scenario file."""
import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", ROOT / "docs" / "getting_started.md"]


@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES])
def test_named_tools_and_files_exist(page):
    text = page.read_text()
    venv_bin = ROOT / ".venv" / "bin"
    if not venv_bin.is_dir():
        pytest.skip("no .venv (scripts/setup.sh makes it)")
    for tool in sorted(set(re.findall(r"\.venv/bin/([A-Za-z0-9_-]+)", text))):
        assert (venv_bin / tool).exists(), f"{page.name} names .venv/bin/{tool}, which is not installed"
    for rel in sorted(set(re.findall(r"\b((?:scripts|examples|tests)/[\w./-]+\.(?:sh|py|toml|ipynb))", text))):
        assert (ROOT / rel).is_file(), f"{page.name} names {rel}, which does not exist"


def test_example_scenario_file_runs():
    from netalt.scenarios import apply_overrides, build, load_scenario
    from netalt.simulate import simulate

    spec = load_scenario(str(ROOT / "examples" / "my_scenario.toml"))
    assert spec["name"] == "my-swap"
    b = build(apply_overrides(spec, ["steps=5"]))
    traj = simulate(b.filter, b.x0, steps=5)
    assert traj.x.shape[0] == 6
