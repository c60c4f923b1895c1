"""The multiplier search of the exact indefinite solve (netalt/qp/_gtrs.py): Newton within the
octave against the plain bisection of the same monotone function, and an agent's answer
independent of its batch (easy, near-hard and hard agents, scales 1e-6 .. 1e12)."""
from __future__ import annotations

import torch

from netalt.qp import _gtrs
from netalt.qp._common import validate
from netalt.qp.types import InputBounds

from support import load_script

DT = torch.float64
BENCH = load_script("benchmarks/multiplier_search.py", "netalt_multiplier_search")


def _problems(seed, N, m):
    """Indefinite rules of three shapes (random; rank one minus a small rank one, the unicycle's;
    ``u_t`` and ``p`` almost orthogonal to the negative eigenvector, the near-hard case), every
    coefficient scaled by 1e-6 .. 1e12 (benchmarks/multiplier_search.py's generator), as a
    validated Problem of the agents with an indefinite H."""
    H, p, s, t = BENCH.indefinite(seed, N, m)
    P = validate(H, p, s, t, InputBounds(), None, None, 1e-9, 50)
    return P.subset((torch.linalg.eigvalsh(P.H)[:, 0] < 0).nonzero().squeeze(-1))


def _search(args, newton):
    kw = dict(exp_lo=_gtrs._EXP_LO, exp_hi=_gtrs._EXP_HI)
    if newton:
        return _gtrs.smallest_feasible_newton(_gtrs._g_at, _gtrs._g_and_slope, args, max_steps=_gtrs._BISECTIONS, **kw)
    return _gtrs.smallest_feasible(_gtrs._g_at, args, bisections=_gtrs._BISECTIONS, **kw)


def test_slope_is_the_derivative_of_g():
    """``_g_and_slope``'s value is ``_g_at``'s bit for bit, its slope the central difference."""
    P = _problems(0, 200, 3)
    d, _, a, q, s, _, _ = _gtrs.scaled_eig(P)
    rho = 10.0 ** torch.empty(P.N, dtype=DT).uniform_(-6, 6, generator=torch.Generator().manual_seed(1))
    g, slope, size = _gtrs._g_and_slope(rho, d, a, q, s)
    assert torch.equal(g, _gtrs._g_at(rho, d, a, q, s))
    h = 1e-6 * rho
    fd = (_gtrs._g_at(rho + h, d, a, q, s) - _gtrs._g_at(rho - h, d, a, q, s)) / (2 * h)
    assert bool((slope <= 0).all())
    assert bool(((slope - fd).abs() <= 1e-6 * (fd.abs() + size / rho)).all())


def test_newton_finds_the_bisections_multiplier():
    """On 4000 random problems (m = 1 .. 6): the same end of the bracket (2^-1000 or 2^60) where
    the bisection stops there; elsewhere a feasible multiplier within 1e-11 relative of the
    bisection's (the rounding of g near its root, where Newton stops once g is within 2^-48 of
    the size of its terms of 0), and unbounded answers within 1e-13 relative, the same hard cases."""
    checked = 0
    for seed, m in [(1, 1), (2, 2), (3, 3), (4, 4), (5, 6)]:
        P = _problems(seed, 800, m)
        d, _, a, q, s, _, _ = _gtrs.scaled_eig(P)
        args = (d, a, q, s)
        active = ~(_gtrs._g(a, d, q, s) <= 0)
        old, new = _search(args, False), _search(args, True)
        ends = (old == 2.0**_gtrs._EXP_HI) | (old == 2.0**_gtrs._EXP_LO)
        assert torch.equal(old[ends], new[ends])
        inner = active & ~ends
        assert bool((_gtrs._g_at(new, *args)[inner] <= 0).all())  # feasible, as the bisection's
        assert bool(((new - old).abs() <= 1e-11 * old)[inner].all()), float(((new - old).abs() / old)[inner].max())
        u_new, hard_new = _gtrs.solve_unbounded(P)
        _gtrs_newton = _gtrs.smallest_feasible_newton
        try:
            _gtrs.smallest_feasible_newton = lambda g_at, g_slope, args, **kw: _gtrs.smallest_feasible(
                g_at, args, exp_lo=kw["exp_lo"], exp_hi=kw["exp_hi"], bisections=kw["max_steps"])
            u_old, hard_old = _gtrs.solve_unbounded(P)
        finally:
            _gtrs.smallest_feasible_newton = _gtrs_newton
        assert torch.equal(hard_new, hard_old)
        scale = torch.maximum(u_old.abs().amax(-1), u_new.abs().amax(-1))
        assert bool(((u_new - u_old).abs().amax(-1) <= 1e-13 * scale).all())
        checked += int(inner.sum())
    assert checked > 1000


def test_an_agents_multiplier_does_not_depend_on_its_batch():
    """Easy, near-hard and hard agents mixed: each agent's unbounded answer is the same bit for
    bit alone, in the whole batch and in the batch reversed."""
    P = _problems(7, 300, 3)
    u, hard = _gtrs.solve_unbounded(P)
    rev = torch.arange(P.N - 1, -1, -1)
    ur, _ = _gtrs.solve_unbounded(P.subset(rev))
    assert torch.equal(ur, u[rev])
    for i in range(0, P.N, 23):
        ui, _ = _gtrs.solve_unbounded(P.subset(torch.tensor([i])))
        assert torch.equal(ui[0], u[i])


def test_eigenbasis_solve_with_newton_where_well_conditioned_matches_the_bisection(monkeypatch):
    """netalt/qp/_spectral.py takes Newton for agents whose scaled eigenvalues are all at least
    2^-20 (positive definite H+, e.g. the README's SlowInTheMud): on 2000 random positive
    definite rules (condition 1 .. 1e8, scales 1e-6 .. 1e12) the same verdicts as with the
    bisection everywhere and answers within 1e-10 relative."""
    import netalt.qp as Q
    from netalt.qp import _spectral

    g = torch.Generator().manual_seed(11)
    N, m = 2000, 3
    V = torch.linalg.qr(torch.randn(N, m, m, generator=g, dtype=DT))[0]
    ev = 10.0 ** (-8 * torch.rand(N, m, generator=g, dtype=DT) * torch.rand(N, 1, generator=g, dtype=DT))
    sc = 10.0 ** torch.randint(-6, 13, (N, 4), generator=g).to(DT)
    H = V @ torch.diag_embed(ev) @ V.transpose(1, 2) * sc[:, 0, None, None]
    p = torch.randn(N, m, generator=g, dtype=DT) * sc[:, 1:2]
    s = torch.randn(N, generator=g, dtype=DT) * 3 * sc[:, 2]
    t = torch.randn(N, m, generator=g, dtype=DT) * sc[:, 3:4]
    new = Q.solve(H, p, s, t)
    monkeypatch.setattr(_spectral, "smallest_feasible_newton", lambda g_at, g_slope, args, **kw: _gtrs.smallest_feasible(
        g_at, args, exp_lo=kw["exp_lo"], exp_hi=kw["exp_hi"], bisections=kw["max_steps"]))
    old = Q.solve(H, p, s, t)
    assert torch.equal(new.feasible, old.feasible) and torch.equal(new.fallback, old.fallback)
    scale = torch.maximum(new.u.abs().amax(-1), old.u.abs().amax(-1))
    assert bool(((new.u - old.u).abs().amax(-1) <= 1e-10 * scale).all())
    assert int(new.feasible.sum()) > N // 4
