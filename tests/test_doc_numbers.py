"""The demo's numbers quoted in getting_started.md and figures.md are what the demo gives."""
import importlib.util
import pathlib

import pytest

SCRIPT = pathlib.Path(__file__).resolve().parents[1] / "scripts" / "doc_numbers.py"


@pytest.fixture(scope="module")
def doc_numbers():
    spec = importlib.util.spec_from_file_location("doc_numbers", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_demo_numbers_in_the_docs(doc_numbers, tmp_path):
    doc_numbers.run_demo(str(tmp_path))  # swap8-weighted, 1000 steps, and its no-rule baseline
    assert doc_numbers.check(str(tmp_path)) == []


def test_one_significant_digit(doc_numbers):
    assert doc_numbers._ceil1(5.69e-4) == "6e-4"
    assert doc_numbers._ceil1(2.01e8, up=False) == "2e8"
    assert doc_numbers._ceil1(9.2e-4) == "1e-3"
