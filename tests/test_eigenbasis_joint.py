"""The rules without bounds or rows in one eigenbasis batch (netalt/qp/_spectral.solve_none):
indefinite rules on the original rule and PSD ones on the convexified rule share one
eigendecomposition, one multiplier search (each row its own parametrisation, end and stopping
band: netalt/qp/_gtrs._y_den) and one certificate, with the numbers of the two solves apart; the
multiplier search drops the agents already done from a large batch (netalt/qp/_search) without
changing any agent's answer."""
from __future__ import annotations

import pytest
import torch

import netalt.qp as Q
from netalt.qp import _gtrs, _search, _spectral
from netalt.qp._common import validate
from netalt.qp.types import InputBounds

from support import load_script

DT = torch.float64
BENCH = load_script("benchmarks/multiplier_search.py", "netalt_multiplier_search_joint")


def _rank_one(seed, N, m):
    g = torch.Generator().manual_seed(seed)
    v = torch.randn(N, m, generator=g, dtype=DT)
    return BENCH._scaled(g, v[:, :, None] * v[:, None, :], N, m)


def _mixed(seed, N, m):
    """Indefinite (three shapes), positive definite (condition 1 .. 1e8) and rank-one PSD rules,
    scales 1e-6 .. 1e12, shuffled together: a validated Problem without bounds."""
    parts = [BENCH.indefinite(seed, N, m), BENCH.definite(seed + 1, N, m), _rank_one(seed + 2, N, m)]
    perm = torch.randperm(3 * N, generator=torch.Generator().manual_seed(seed + 3))
    H, p, s, t = (torch.cat([x[i] for x in parts])[perm] for i in range(4))
    return validate(H, p, s, t, InputBounds(), None, None, 1e-9, 50)


@pytest.mark.parametrize("m", [1, 2, 3, 6])
def test_one_batch_gives_the_answers_of_the_two_solves_apart(m):
    """Every agent's answer and verdict from the joint batch is the separate solve's bit for
    bit: ``_gtrs.exact_indefinite`` for the indefinite ones, ``_spectral.solve_convex_unbounded``
    for the PSD ones (the paths ``qp.solve`` took before the joint batch)."""
    P = _mixed(10 + m, 150, m)
    orig = P.convexified
    assert 50 < int(orig.sum()) < P.N
    u, ok, feas, infeas = _spectral.solve_none(P, orig, 1e-9)
    ii, dd = orig.nonzero().squeeze(-1), (~orig).nonzero().squeeze(-1)
    ui, oki = _gtrs.exact_indefinite(P.subset(ii))
    assert torch.equal(ok[ii], oki) and int(oki.sum()) > 20
    assert torch.equal(u[ii][oki], ui[oki])
    ud, fd, nd = _spectral.solve_convex_unbounded(P.subset(dd), 1e-9)
    assert torch.equal(feas[dd], fd) and torch.equal(infeas[dd], nd) and int(fd.sum()) > 20
    done = fd | nd
    assert torch.equal(u[dd][done], ud[done])
    assert not bool(feas[ii].any() | infeas[ii].any() | ok[dd].any())


def test_mixed_parametrisation_is_each_kinds_own_to_the_last_bit():
    """``_gtrs._g_and_slope`` with a per-row kind gives, row by row, the numbers of the
    indefinite (``rho``) and the PSD (``lam``) parametrisation each called alone, and so does
    ``_g_at`` on a grid of points per row (the bracket's broadcast evaluation)."""
    P = _mixed(3, 100, 3)
    ind = P.convexified
    ev, V = torch.linalg.eigh(P.H)
    ev = torch.where(ind.unsqueeze(-1), ev, ev.clamp(min=0))
    d, _, a, q, s, _, _ = _gtrs.scaled_eig(P, (ev, V))
    t = 10.0 ** torch.empty(P.N, dtype=DT).uniform_(-8, 8, generator=torch.Generator().manual_seed(4))
    mixed = _gtrs._g_and_slope(t, d, a, q, s, ind, *_gtrs._mixed_constants(d, ind))
    for rows, kind in ((ind, True), (~ind, False)):
        alone = _gtrs._g_and_slope(t[rows], d[rows], a[rows], q[rows], s[rows], kind)
        for x, y in zip(mixed, alone):
            assert torch.equal(x[rows], y)
    grid = 2.0 ** torch.arange(-40, 40, 7, dtype=DT).expand(P.N, -1)
    args = (d, a, q, s, ind) + _gtrs._mixed_constants(d, ind)
    on_grid = _gtrs._g_at(grid, *[x.unsqueeze(1) for x in args])
    for j in range(grid.shape[1]):
        assert torch.equal(on_grid[:, j], _gtrs._g_at(grid[:, j].contiguous(), *args))


def test_qp_solve_of_a_mixed_batch_does_not_depend_on_the_batch():
    """``qp.solve`` on the mixed batch, reversed, and in chunks of 7: the same answers and
    verdicts bit for bit."""
    P = _mixed(5, 120, 2)
    r = Q.solve(P.H, P.p, P.s, P.u_nom)
    rev = torch.arange(P.N - 1, -1, -1)
    rr = Q.solve(P.H[rev], P.p[rev], P.s[rev], P.u_nom[rev])
    assert torch.equal(rr.u, r.u[rev]) and torch.equal(rr.feasible, r.feasible[rev])
    for i in range(0, P.N, 7):
        rc = Q.solve(P.H[i:i + 7], P.p[i:i + 7], P.s[i:i + 7], P.u_nom[i:i + 7])
        assert torch.equal(rc.u, r.u[i:i + 7]) and torch.equal(rc.fallback, r.fallback[i:i + 7])


def test_dropping_done_agents_from_the_search_changes_no_answer(monkeypatch):
    """The Newton search of a batch above ``COMPACT_ROWS`` (done agents dropped from its
    evaluations) gives the multipliers of the search that evaluates every agent to the end."""
    P = _mixed(8, 400, 3)
    ind = P.convexified
    ev, V = torch.linalg.eigh(P.H)
    ev = torch.where(ind.unsqueeze(-1), ev, ev.clamp(min=0))
    d, _, a, q, s, _, _ = _gtrs.scaled_eig(P, (ev, V))
    live = ~(_gtrs._g(a, d, q, s) <= 0)
    calls = []

    def counting(g_at, g_slope, args, **kw):
        def slope(t, *a):
            calls.append(t.shape[0])
            return g_slope(t, *a)
        return _search.smallest_feasible_newton(g_at, slope, args, **kw)

    new = _gtrs._multiplier(d, a, q, s, ind, live, counting, _search.smallest_feasible)
    monkeypatch.setattr(_search, "COMPACT_ROWS", 10**9)
    n_new, calls[:] = list(calls), []
    old = _gtrs._multiplier(d, a, q, s, ind, live, counting, _search.smallest_feasible)
    assert torch.equal(new, old)
    assert min(n_new) < min(calls)  # the first search did drop agents


def test_closed_form_certificate_accepts_only_what_the_general_one_accepts():
    """``_certify.one_row_certificate`` (no bounds, no rows) on answers of random rules, exact
    and moved by 1e-15 .. 1e-5 of their size: wherever it accepts, ``_certify.certificate``
    accepts too; it accepts most exact certified answers (else it would save nothing) and no
    answer moved far off (it is a certificate, not a pass)."""
    from netalt.qp import _certify

    P = _gtrs.relaxed(_mixed(21, 200, 3))
    u, ok, feas, _ = _spectral.solve_none(P, P.convexified, 1e-9)
    good = (ok | feas).nonzero().squeeze(-1)
    Pg, ug = P.subset(good), u[good]
    g = torch.Generator().manual_seed(22)
    for eps in (0.0, 1e-15, 1e-12, 1e-10, 1e-8, 1e-5):
        moved = ug * (1 + eps * torch.randn(ug.shape, generator=g, dtype=DT))
        fast = _certify.one_row_certificate(Pg, moved, 1e-9)
        full = _certify.certificate(Pg, moved, 1e-9)[0]
        assert not bool((fast & ~full).any()), eps
        if eps == 0.0:
            assert int(fast.sum()) > 0.8 * good.numel()
        if eps == 1e-5:
            assert int(fast.sum()) < 0.05 * good.numel()
