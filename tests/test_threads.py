"""Thread policy: the library changes no global torch state at import; the CLI picks a count
that never oversubscribes, overridable by --threads and NETALT_THREADS."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from netalt.cli import main
from netalt.threads import ENV, SMALL_ROWS, available_cores, idle_cores, pick_threads

ROOT = Path(__file__).resolve().parent.parent

_IMPORT_ALL = """
import importlib, pkgutil, torch
torch.set_num_threads(3)
before = (torch.get_num_threads(), torch.get_default_dtype(), torch.is_grad_enabled())
import netalt
names = [m.name for m in pkgutil.walk_packages(netalt.__path__, "netalt.")]
for name in names:
    importlib.import_module(name)
after = (torch.get_num_threads(), torch.get_default_dtype(), torch.is_grad_enabled())
print(len(names), before == after, after)
"""


def test_importing_every_module_leaves_torch_settings_alone():
    r = subprocess.run([sys.executable, "-c", _IMPORT_ALL], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr
    count, same, after = r.stdout.split(" ", 2)
    assert int(count) > 30 and same == "True", after


def test_pick_threads_policy():
    assert pick_threads(8, environ={}) == 1
    assert pick_threads(SMALL_ROWS - 1, environ={}) == 1
    big = pick_threads(10 * SMALL_ROWS, environ={})
    assert big == max(1, min(idle_cores(), torch.get_num_threads())) and idle_cores() <= available_cores()
    assert pick_threads(8, environ={ENV: "2"}) == 2
    assert pick_threads(10 * SMALL_ROWS, requested=1, environ={ENV: "2"}) == 1  # the option wins
    with pytest.raises(ValueError, match=r"Invalid value for NETALT_THREADS: got 'many', expected a positive integer"):
        pick_threads(8, environ={ENV: "many"})
    with pytest.raises(ValueError, match=r"Invalid value for --threads: got 0"):
        pick_threads(8, requested=0)


def test_cli_sets_the_count_it_picks(tmp_path, monkeypatch):
    before = torch.get_num_threads()
    try:
        monkeypatch.delenv(ENV, raising=False)
        torch.set_num_threads(2)
        assert main(["run", "swap2", "--out", str(tmp_path / "a"), "--quiet", "--no-figures", "--set", "steps=2"]) == 0
        assert torch.get_num_threads() == 1  # two agents: one thread
        monkeypatch.setenv(ENV, "2")
        assert main(["run", "swap2", "--out", str(tmp_path / "b"), "--quiet", "--no-figures", "--set", "steps=2"]) == 0
        assert torch.get_num_threads() == 2
        assert main(["run", "swap2", "--out", str(tmp_path / "c"), "--quiet", "--no-figures", "--set", "steps=2",
                     "--threads", "1"]) == 0
        assert torch.get_num_threads() == 1
        monkeypatch.setenv(ENV, "zero")
        assert main(["run", "swap2", "--out", str(tmp_path / "d"), "--quiet", "--no-figures"]) == 2
    finally:
        torch.set_num_threads(before)
