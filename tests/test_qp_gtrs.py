"""The exact solve of the original rule with an indefinite H (netalt/qp/_gtrs.py): analytic
cases (easy, hard, outside a ball), the S-lemma SDP as an independent reference, U and rows
(exact where the answer lies inside, convexified and flagged elsewhere), implicit gradients
against finite differences."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import netalt.qp as Q

DT = torch.float64


def _t(x):
    return torch.tensor(x, dtype=DT)


def _indefinite(seed, N, m):
    g = torch.Generator().manual_seed(seed)
    M = torch.randn(N, m, m, generator=g, dtype=DT)
    H = (M + M.transpose(1, 2)) / 2
    p = torch.randn(N, m, generator=g, dtype=DT)
    s = torch.randn(N, generator=g, dtype=DT) * 3
    t = torch.randn(N, m, generator=g, dtype=DT)
    return H, p, s, t


def sdp_value(H, p, s, t):
    """min |u - t|^2 s.t. u^T H u + p.u + s <= 0 by the S-lemma SDP (cvxpy + Clarabel)."""
    import cvxpy as cp

    m = t.size
    lam, gam = cp.Variable(nonneg=True), cp.Variable()
    c = (-t + lam * p / 2)
    M = cp.bmat([[np.eye(m) + lam * H, cp.reshape(c, (m, 1), order="C")],
                 [cp.reshape(c, (1, m), order="C"), cp.reshape(t @ t + lam * s - gam, (1, 1), order="C")]])
    cp.Problem(cp.Maximize(gam), [(M + M.T) / 2 >> 0]).solve(solver=cp.CLARABEL)
    return float(gam.value)


def test_hard_case_analytic():
    """H = diag(-1, 1), p = 0, s = 1, u_t = (0, 1): u_t has no component on the negative
    eigenvector and y(lam) = (0, 1/(1+lam)) never reaches the rule on [0, 1): the hard case.
    Optimum: lam = 1, u = (+-sqrt(5)/2, 1/2), distance^2 3/2."""
    r = Q.solve(_t([[[-1.0, 0.0], [0.0, 1.0]]]), _t([[0.0, 0.0]]), _t([1.0]), _t([[0.0, 1.0]]))
    assert not bool(r.convexified[0]) and int(r.fallback[0]) == Q.FALLBACK_NONE
    assert abs(float(r.u[0, 0]).__abs__() - 5 ** 0.5 / 2) < 1e-14 and abs(float(r.u[0, 1]) - 0.5) < 1e-14
    assert abs(float(r.rule_value[0])) < 1e-14
    # the convexified rule y1^2 + 1 <= 0 is empty: the old answer is "infeasible"
    rc = Q.solve(_t([[[-1.0, 0.0], [0.0, 1.0]]]), _t([[0.0, 0.0]]), _t([1.0]), _t([[0.0, 1.0]]),
                 nonconvex="convexify")
    assert bool(rc.convexified[0]) and not bool(rc.feasible[0])


def test_one_dimensional_closed_form():
    """m = 1: -h u^2 + p u + s <= 0 holds outside the roots; the nearest root to u_t."""
    h, p, s = 2.0, 1.0, 3.0
    roots = np.roots([-h, p, s])
    for t in (-0.3, 0.2, 0.9, 5.0):
        r = Q.solve(_t([[[-h]]]), _t([[p]]), _t([s]), _t([[t]]))
        g = -h * t * t + p * t + s
        want = t if g <= 0 else roots[np.argmin(np.abs(roots - t))]
        assert abs(float(r.u[0, 0]) - want) <= 1e-14 * (1 + abs(want)), (t, float(r.u[0, 0]), want)


@pytest.mark.parametrize("m", [1, 2, 3, 5])
def test_matches_the_s_lemma_sdp(m):
    H, p, s, t = _indefinite(m, 40, m)
    r = Q.solve(H, p, s, t)
    neg = torch.linalg.eigvalsh(H)[:, 0] < 0
    assert bool(neg.any())
    assert not bool(r.convexified.any())  # no U, no rows: every indefinite agent is exact
    assert bool((r.rule_value[neg] <= 1e-12 * (1 + (r.u[neg] ** 2).sum(-1) * H[neg].abs().amax((-1, -2)))).all())
    for i in neg.nonzero().flatten().tolist():
        f = float(((r.u[i] - t[i]) ** 2).sum())
        ref = sdp_value(H[i].numpy(), p[i].numpy(), float(s[i]), t[i].numpy())
        assert abs(f - ref) <= 1e-6 * (1 + f), (i, f, ref)


def test_bounds_inactive_exact_active_convexified():
    """A box containing the unbounded answer: that answer, exact. A box that cuts it off:
    the convexified problem's answer, flagged, and the original rule still holds."""
    H, p, s, t = _indefinite(7, 60, 2)
    free = Q.solve(H, p, s, t)
    big = float(free.u.abs().max()) * 2 + 1
    rb = Q.solve(H, p, s, t, bounds=Q.InputBounds("box", lower=-big, upper=big))
    assert torch.equal(rb.convexified, free.convexified) and torch.allclose(rb.u, free.u, rtol=0, atol=1e-13)
    small = Q.InputBounds("box", lower=-0.05, upper=0.05)
    rs = Q.solve(H, p, s, t, bounds=small)
    rc = Q.solve(H, p, s, t, bounds=small, nonconvex="convexify")
    conv = rs.convexified
    assert bool(conv.any()) and bool((~conv & (torch.linalg.eigvalsh(H)[:, 0] < 0)).any())
    assert torch.allclose(rs.u[conv], rc.u[conv], rtol=0, atol=1e-12)
    feas = rs.feasible
    assert bool((rs.rule_value[feas] <= 1e-9).all())
    # exact agents inside the small box: optimal over U because optimal without it
    ex = ~conv & (torch.linalg.eigvalsh(H)[:, 0] < 0)
    assert bool((rs.u[ex].abs() <= 0.05).all())
    d_ex = ((rs.u[ex] - t[ex]) ** 2).sum(-1)
    d_cv = ((rc.u[ex] - t[ex]) ** 2).sum(-1)
    assert bool((d_ex <= d_cv * (1 + 1e-12) + 1e-300).all())  # never worse than the convexified answer


def test_original_beats_convexified_on_the_unicycle_rank_one_case():
    """PSD part of rank one (the unicycle's rule): the convexified optimum can be far from the
    original one; the original answer is never farther."""
    H = _t([[[1.0, 0.0], [0.0, -0.01]]])
    p, s, t = _t([[0.0, 1e-3]]), _t([0.5]), _t([[0.3, 0.1]])
    r, rc = Q.solve(H, p, s, t), Q.solve(H, p, s, t, nonconvex="convexify")
    d, dc = float(((r.u - t) ** 2).sum()), float(((rc.u - t) ** 2).sum())
    assert d < dc and not bool(r.convexified[0]) and bool(rc.convexified[0])
    assert abs(d - sdp_value(H[0].numpy(), p[0].numpy(), 0.5, t[0].numpy())) <= 1e-7 * (1 + d)


def test_gradients_against_finite_differences():
    H, p, s, t = _indefinite(3, 30, 3)
    H, p, s, t = (x.clone().requires_grad_(True) for x in (H, p, s, t))
    r = Q.solve(H, p, s, t)
    neg = (torch.linalg.eigvalsh(H.detach())[:, 0] < 0)
    assert not bool(r.convexified.any())
    w = torch.randn(30, 3, generator=torch.Generator().manual_seed(0), dtype=DT) * neg[:, None]
    grads = torch.autograd.grad((r.u * w).sum(), (H, p, s, t))
    eps = 1e-6
    g = torch.Generator().manual_seed(1)
    for k, x in enumerate((H, p, s, t)):
        D = torch.randn(x.shape, generator=g, dtype=DT)
        if k == 0:
            D = (D + D.transpose(1, 2)) / 2
        args = [y.detach() for y in (H, p, s, t)]
        hi = list(args)
        lo = list(args)
        hi[k], lo[k] = args[k] + eps * D, args[k] - eps * D
        with torch.no_grad():
            fd = (((Q.solve(*hi).u - Q.solve(*lo).u) * w).sum(-1)) / (2 * eps)
        an = torch.stack([(grads[k] * D)[i].sum() for i in range(30)]) if False else None
        del an
        assert abs(float(fd.sum()) - float((grads[k] * D).sum())) <= 1e-5 * (1 + abs(float(fd.sum()))), k


def test_batch_independent():
    H, p, s, t = _indefinite(5, 50, 3)
    r = Q.solve(H, p, s, t)
    for i in range(0, 50, 9):
        ri = Q.solve(H[i:i + 1], p[i:i + 1], s[i:i + 1], t[i:i + 1])
        assert torch.equal(ri.u[0], r.u[i])


def test_nonconvex_option_is_checked():
    H, p, s, t = _indefinite(1, 2, 2)
    with pytest.raises(ValueError, match="nonconvex"):
        Q.solve(H, p, s, t, nonconvex="exactly")


def test_qpth_path_takes_the_exact_indefinite_answers():
    """The qpth SQP solves the convexified rule; with the default nonconvex='exact' its
    indefinite agents get the exact path's proven answers (solver code EXACT)."""
    H, p, s, t = _indefinite(9, 24, 2)
    re = Q.solve(H, p, s, t, solver="exact")
    rq = Q.solve(H, p, s, t, solver="qpth")
    ex = ~re.convexified & (torch.linalg.eigvalsh(H)[:, 0] < 0)
    assert bool(ex.any()) and torch.equal(rq.convexified, re.convexified)
    assert torch.equal(rq.u[ex], re.u[ex]) and bool((rq.solver[ex] == Q.SOLVER_EXACT).all())
    assert bool((rq.solver[~ex] == Q.SOLVER_QPTH).all())
