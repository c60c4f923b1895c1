"""The documentation does not lie: its Python blocks run and the API page is current."""
import pathlib
import re
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAGES = [p for p in sorted((ROOT / "docs").glob("*.md")) if "```python" in p.read_text()]


@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES])
def test_doc_blocks_run(page, tmp_path, monkeypatch):
    """A page's blocks run in order in one namespace, as a reader would paste them."""
    monkeypatch.chdir(tmp_path)
    ns = {"__name__": "__doc__"}
    for i, code in enumerate(re.findall(r"```python\n(.*?)```", page.read_text(), flags=re.S)):
        exec(compile(code, f"{page.name} block {i}", "exec"), ns)


def test_api_reference_is_current():
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "gen_api.py"), "--check"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_every_doc_page_is_linked_from_the_readme():
    readme = (ROOT / "README.md").read_text()
    for p in (ROOT / "docs").glob("*.md"):
        assert f"docs/{p.name}" in readme, p.name
