"""Helpers shared by test files (imported as ``support``: pytest puts tests/ on the path)."""
from __future__ import annotations

import importlib.util
import pathlib
import sys

import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]


def load_script(relpath: str, name: str):
    """The module of the script ``ROOT/relpath`` (e.g. ``scripts/fuzz.py``), registered as ``name``."""
    spec = importlib.util.spec_from_file_location(name, ROOT / relpath)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def riders(seed: int, B: int):
    """Four riders in single file, drafting (the wake acts backwards only), ``B`` scenarios:
    ``(net, x (B, 4, 2), generator)``; the generator continues the draws."""
    from netalt import CruiseGoal, Drafting, Network, Rider

    g = torch.Generator().manual_seed(seed)
    n = 4
    s = torch.arange(n, dtype=torch.float64) * 2.3 + torch.rand(B, n, generator=g, dtype=torch.float64) * 0.8
    v = 10.0 + torch.rand(B, n, generator=g, dtype=torch.float64)
    x = torch.stack([s, v], -1)
    cert = CruiseGoal(torch.tensor([11.2, 10.5, 10.5, 10.5], dtype=torch.float64), sigma1=0.5, sigma2=0.5)
    net = Network(Rider(), n=n, couplings=[Drafting(0.30, 3.0, range=10.0, mode="all")], certificate=cert)
    return net, x, g


def cli_run_rejected(scenario: str, sets, out, capsys) -> str:
    """``netalt run scenario --out out --quiet --set steps=2 --set s ...`` for every ``s`` in
    ``sets``: asserts exit status 2 and a single line on stderr, and returns that line."""
    from netalt.cli import main as cli_main

    argv = ["run", scenario, "--out", str(out), "--quiet", "--set", "steps=2"]
    for s in sets:
        argv += ["--set", s]
    assert cli_main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]
