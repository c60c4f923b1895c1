"""The example notebooks in examples/: percent scripts and .ipynb in sync, and every notebook runs.

Every ``examples/*.py`` that contains ``# %%`` cells is a jupytext percent script and must have
a sibling ``.ipynb`` (``.venv/bin/jupytext --to ipynb examples/NAME.py``); every ``.ipynb``
must have its ``.py``.  The code cells of the two must be identical.  Each notebook is then
executed in-process with nbclient (kernel ``python3``, working directory ``examples/``), and
any cell error fails the test.

``NETALT_NOTEBOOK_TIMEOUT`` (seconds per cell, default 600) bounds a stuck cell.
"""
from __future__ import annotations

import os
import re
import time
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
_CELL_MARKER = re.compile(r"^# %%", re.MULTILINE)
REGENERATE = ".venv/bin/jupytext --to ipynb examples/{name}.py  (or --sync)"


def _percent_scripts() -> list[Path]:
    return sorted(p for p in EXAMPLES.glob("*.py") if _CELL_MARKER.search(p.read_text(encoding="utf-8")))


def _notebooks() -> list[Path]:
    return sorted(EXAMPLES.glob("*.ipynb"))


def _ids(paths):
    return [p.name for p in paths]


SCRIPTS = _percent_scripts()
NOTEBOOKS = _notebooks()


def test_examples_exist():
    assert SCRIPTS, f"no percent-format scripts found in {EXAMPLES}"


@pytest.mark.parametrize("script", SCRIPTS, ids=_ids(SCRIPTS))
def test_percent_script_has_notebook(script: Path):
    nb = script.with_suffix(".ipynb")
    assert nb.exists(), f"{script.name} has no {nb.name}; generate it with: {REGENERATE.format(name=script.stem)}"


@pytest.mark.parametrize("notebook", NOTEBOOKS, ids=_ids(NOTEBOOKS))
def test_notebook_has_percent_script(notebook: Path):
    py = notebook.with_suffix(".py")
    assert py.exists(), f"{notebook.name} has no percent script {py.name}; the .py is the source of truth"
    assert _CELL_MARKER.search(py.read_text(encoding="utf-8")), f"{py.name} has no '# %%' cells"


def _code_cells(nb) -> list[str]:
    return [c.source for c in nb.cells if c.cell_type == "code"]


PAIRS = [p for p in SCRIPTS if p.with_suffix(".ipynb").exists()]


@pytest.mark.parametrize("script", PAIRS, ids=_ids(PAIRS))
def test_notebook_in_sync_with_script(script: Path):
    jupytext = pytest.importorskip("jupytext")
    from_py = _code_cells(jupytext.read(script))
    from_nb = _code_cells(jupytext.read(script.with_suffix(".ipynb")))
    hint = f"{script.name} and its .ipynb differ; regenerate with: {REGENERATE.format(name=script.stem)}"
    assert len(from_py) == len(from_nb), f"{hint} ({len(from_py)} vs {len(from_nb)} code cells)"
    for k, (a, b) in enumerate(zip(from_py, from_nb)):
        assert a == b, f"{hint}: code cell {k} differs\n--- .py ---\n{a}\n--- .ipynb ---\n{b}"


@pytest.mark.parametrize("notebook", NOTEBOOKS, ids=_ids(NOTEBOOKS))
def test_notebook_executes(notebook: Path):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    from nbclient.exceptions import CellExecutionError

    timeout = int(os.environ.get("NETALT_NOTEBOOK_TIMEOUT", "600"))
    nb = nbformat.read(notebook, as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=timeout, kernel_name="python3", allow_errors=False,
        resources={"metadata": {"path": str(notebook.parent)}},
    )
    t0 = time.perf_counter()
    try:
        client.execute()
    except CellExecutionError as exc:
        pytest.fail(f"{notebook.name}: a cell raised\n{exc}", pytrace=False)
    except TimeoutError as exc:  # nbclient raises a TimeoutError subclass for a stuck cell
        pytest.fail(f"{notebook.name}: a cell took longer than {timeout} s ({exc})", pytrace=False)
    print(f"{notebook.name}: {time.perf_counter() - t0:.1f} s")
