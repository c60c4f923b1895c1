"""The documentation site builds: `mkdocs build --strict` fails on a page missing from the nav,
a nav entry without its page, and a broken link or anchor between pages."""
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_mkdocs_build_strict(tmp_path):
    pytest.importorskip("mkdocs")
    r = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--config-file", str(ROOT / "mkdocs.yml"),
         "--site-dir", str(tmp_path / "site")],
        capture_output=True, text=True, cwd=ROOT,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    for page in ("index", "getting_started", "differentiable", "api"):
        assert (tmp_path / "site" / f"{page}.html").is_file(), page
