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


# ---- finite-difference reference of the Lie terms (test_terms, test_agents)
def assert_close_scaled(got: torch.Tensor, want: torch.Tensor, name: str, rel: float = 1e-10):
    """``|got - want| <= rel * scale`` with ``scale = max(1, max |want|)`` (relative-ish)."""
    assert got.shape == want.shape, f"{name}: shape {tuple(got.shape)} != {tuple(want.shape)}"
    scale = max(1.0, float(want.abs().max())) if want.numel() else 1.0
    err = float((got - want).abs().max()) if want.numel() else 0.0
    assert err <= rel * scale, f"{name}: max error {err:.3e} > {rel:.0e} * scale {scale:.3e}"


def F_and_G(net, x: torch.Tensor, edges):
    """``F_i = dV_i/dx_i . fbar_i`` (B, n) and ``G_i = dV_i/dx_i g_i`` (B, n, m), first order only."""
    with torch.enable_grad():
        X = x.detach().clone().requires_grad_(True)
        (gradV,) = torch.autograd.grad(net.V(X).sum(), X)
    with torch.no_grad():
        fbar = net.drift(x, edges)
        G = torch.einsum("bnd,bndm->bnm", gradV, net.g(x))
    return (gradV * fbar).sum(-1), G


def fd_jacobians(net, x: torch.Tensor, edges, h: float = 1e-5):
    """Central differences: ``dF[b, i, k, c] = dF_i/dx_k[c]``, ``dG[b, i, mm, k, c] = dG_i,mm/dx_k[c]``.

    The edge list is held fixed at ``edges`` (the terms are Lie derivatives of the drift on a
    given interaction graph).
    """
    B, n, d = x.shape
    F0, G0 = F_and_G(net, x, edges)
    m = G0.shape[-1]
    dF = torch.zeros(B, n, n, d, dtype=torch.float64)
    dG = torch.zeros(B, n, m, n, d, dtype=torch.float64)
    for k in range(n):
        for c in range(d):
            xp, xm = x.clone(), x.clone()
            xp[:, k, c] += h
            xm[:, k, c] -= h
            Fp, Gp = F_and_G(net, xp, edges)
            Fm, Gm = F_and_G(net, xm, edges)
            dF[:, :, k, c] = (Fp - Fm) / (2 * h)
            dG[:, :, :, k, c] = (Gp - Gm) / (2 * h)
    return dF, dG


def fd_terms(net, x: torch.Tensor, edges, h: float = 1e-5):
    """Every field of LieTerms (but V, LfV, LgV) from finite differences, plus the full dF."""
    from netalt.terms import lie_terms

    terms = lie_terms(net, x, edges=edges)
    dF, dG = fd_jacobians(net, x, edges, h)
    B, n, d = x.shape
    fbar, g = terms.fbar, terms.g
    idx = torch.arange(n)
    dF_self = dF[:, idx, idx]  # (B, n, d)
    dG_self = dG.permute(0, 1, 3, 2, 4)[:, idx, idx]  # (B, n, m, d)
    e = terms.edges
    dF_edge = dF[e.batch, e.dst, e.src]  # (E, d): d F_dst / d x_src
    ref = dict(
        Lf2V=(dF_self * fbar).sum(-1),
        LgLfV=torch.einsum("bnd,bndm->bnm", dF_self, g),
        LfLgV=torch.einsum("bnkd,bnd->bnk", dG_self, fbar),
        Lg2V=torch.einsum("bnkd,bndl->bnkl", dG_self, g),
        cross_f=(dF_edge * fbar[e.batch, e.src]).sum(-1),
        cross_g=torch.einsum("ed,edm->em", dF_edge, g[e.batch, e.src]),
    )
    return terms, ref, dF


def assert_matches_fd(terms, ref, rel=1e-6):
    for name, want in ref.items():
        assert_close_scaled(getattr(terms, name), want, name, rel=rel)


def crash_filter_at_call(monkeypatch, k: int = 6):
    """Patch ``HamiltonFilter.__call__`` to raise ``RuntimeError("boom")`` at its ``k``-th call
    (the filter of step ``k - 1`` when a run starts with no other call); returns the original."""
    from netalt import HamiltonFilter

    real = HamiltonFilter.__call__
    calls = {"n": 0}

    def crashing(self, *a, **kw):
        calls["n"] += 1
        if calls["n"] == k:
            raise RuntimeError("boom")
        return real(self, *a, **kw)

    monkeypatch.setattr(HamiltonFilter, "__call__", crashing)
    return real
