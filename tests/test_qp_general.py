"""The exact solver on general agents: gradients vs finite differences, scale robustness, the
bounded campaign against Clarabel, and the 12-unicycle run without bounds that used to blow up."""

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import netalt.qp as Q
from netalt.qp import InputBounds

DT = torch.float64
pytestmark = pytest.mark.usefixtures("one_thread")


def _data(seed, N, m, kind, k):
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(N, m, m))
    H = torch.tensor(M @ M.transpose(0, 2, 1) / m + 0.1 * np.eye(m))  # PD, not h I
    p = torch.tensor(rng.normal(size=(N, m)))
    s = torch.tensor(rng.uniform(-0.5, 0.5, size=N))
    u0 = torch.tensor(rng.normal(size=(N, m)) * 2)
    if kind == "box":
        b = InputBounds("box", lower=-1.5, upper=1.5)
    elif kind == "norm":
        b = InputBounds("norm", radius=1.5)
    else:
        b = InputBounds("none")
    A = bb = None
    if k:
        A = torch.tensor(rng.normal(size=(N, k, m)))
        bb = torch.tensor(rng.uniform(0.2, 1.0, size=(N, k)))
    return H, p, s, u0, b, A, bb


@pytest.mark.parametrize("kind, k", [("none", 0), ("box", 0), ("norm", 0), ("none", 2), ("box", 1)])
def test_gradient_matches_finite_differences(kind, k):
    """d(sum c.u)/d(data) by implicit differentiation vs central differences, for agents the
    interior point solves (H not h I); agents at an active-set switch are skipped."""
    N, m = 12, 3
    H, p, s, u0, b, A, bb = _data(3, N, m, kind, k)
    c = torch.tensor(np.random.default_rng(9).normal(size=(N, m)))
    leaves = {"p": p, "s": s, "u0": u0, "H": H} | ({"A": A, "b": bb} if k else {})

    def f(**kw):
        d = {**leaves, **kw}
        r = Q.solve(d["H"], d["p"], d["s"], d["u0"], bounds=b, A=d.get("A"), b=d.get("b"))
        return r, (c * r.u).sum(-1)

    grads = {}
    var = {n: t.clone().requires_grad_(True) for n, t in leaves.items()}
    r0, val = f(**var)
    ok = r0.feasible & (r0.fallback == 0)
    assert ok.sum() >= N // 2
    total = val[ok].sum()
    g = torch.autograd.grad(total, list(var.values()), allow_unused=True)
    grads = dict(zip(var, g))
    h = 1e-6
    checked = 0
    for name, t in leaves.items():
        for idx in np.ndindex(*t.shape[1:]):
            e = torch.zeros_like(t)
            e[(slice(None),) + idx] = h
            if name == "H":  # keep H symmetric: perturb both entries, the gradient sums them
                e = e + e.transpose(-1, -2) if idx[0] != idx[1] else e
            rp, vp = f(**{name: t + e})
            rm, vm = f(**{name: t - e})
            same = ok & rp.feasible & rm.feasible & (rp.fallback == 0) & (rm.fallback == 0)
            fd = (vp - vm) / (2 * h)
            an = (grads[name] * e / h).reshape(N, -1).sum(-1)
            # an active-set switch inside [-h, h] shows as a one-sided kink: skip such agents
            smooth = (vp + vm - 2 * val.detach()).abs() < 1e-7
            sel = same & smooth
            assert torch.allclose(an[sel], fd[sel], rtol=1e-5, atol=1e-6), (name, idx, an[sel], fd[sel])
            checked += int(sel.sum())
    assert checked > 0


@pytest.mark.parametrize("scale", [1e-6, 1.0, 1e6, 1e12, 1e200, 1e300])
def test_rule_scale_does_not_change_the_answer(scale):
    """The rule divided or multiplied by any positive number has the same feasible set: the
    answer must not change (the old exact path gave NaN for |p| > 1e154)."""
    H, p, s, u0, b, A, bb = _data(5, 16, 2, "box", 1)
    r1 = Q.solve(H, p, s, u0, bounds=b, A=A, b=bb)
    r2 = Q.solve(H * scale, p * scale, s * scale, u0, bounds=b, A=A, b=bb)
    assert torch.isfinite(r2.u).all()
    assert torch.equal(r1.feasible, r2.feasible) and torch.equal(r1.fallback, r2.fallback)
    f = r1.feasible
    assert (r1.u - r2.u)[f].norm(dim=-1).max() <= 1e-9 * (1 + r1.u.norm(dim=-1).max())
    # infeasible agents: the same least violation; a unique interior violation minimiser is
    # located to ~sqrt(eps) only (the violation is flat to second order there)
    assert torch.allclose(r1.rule_value[~f], r2.rule_value[~f] / scale, rtol=1e-9, atol=0)
    assert (r1.u - r2.u)[~f].norm(dim=-1).max() <= 1e-5


def test_scalar_rule_with_huge_p_is_finite_and_right():
    """H = I with |p| = 1e200: a ball of radius ~|p|/2 centred at -p/2 meets the origin's
    neighbourhood like the half-space p.u + s <= 0: the answer is the projection onto it."""
    p = torch.tensor([[1e200, 0.0]], dtype=DT)
    r = Q.solve(torch.eye(2, dtype=DT)[None], p, torch.tensor([1e200], dtype=DT), torch.tensor([[0.0, 0.5]], dtype=DT))
    assert torch.isfinite(r.u).all() and bool(r.feasible[0])
    assert torch.allclose(r.u, torch.tensor([[-1.0, 0.5]], dtype=DT), atol=1e-12)


def test_bounded_campaign_against_clarabel():
    """A few hundred random problems of every kind (scripts/qp_campaign.py, bounded), judged as
    issue 10's "Done when" asks of the full campaign: no suboptimal answer, no false 'feasible'
    and no false 'infeasible', every infeasible answer a minimiser of the violation, no batch
    dependence (qpth's included), no unbounded answer, no indefinite answer off the S-lemma
    bound, and no safe input (nothing certified). Seed 11: 1 false 'infeasible' (a safe input)
    at f258501 and c2d65e6, 1 certified violation minimiser 2.5e-7 above the minimum at 3791d6c
    (docs/solvers.md); all 0 at f7e8a41 (review, which tightened this test from "only where
    the answer is a safe input" to 0)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    import argparse

    import qp_campaign

    args = argparse.Namespace(problems=300, batch=100, seed=11, solver="auto", verbose=False, dump="")
    counts = qp_campaign.collect(args)
    for key in ("suboptimal", "false_feasible", "false_infeasible", "not_violation_minimiser", "batch_dependent",
                "batch_dependent_qpth", "unbounded_answer", "original_above_sdp", "original_below_sdp", "safe"):
        assert counts[key] == 0, (key, [ex for ex in counts["examples"] if ex[0] == key], counts)
    assert counts["feasible"] > 100 and counts["infeasible"] > 10 and counts["original"] > 20


def test_twelve_unicycles_without_bounds_stay_bounded():
    """Issue 10: 12 unicycles, random starts/goals/weights (seed 3), bounds 'none': the old
    qpth path's unverified fallback applied inputs of 1.9e24 and reached states of 7.7e21
    within 50 steps. Every answer is now certified (fallback 0 or 1) and the run stays finite
    and bounded."""
    from netalt.scenarios import build
    from netalt.simulate import simulate

    n = 12
    rng = np.random.default_rng(3)
    init = [[float(x), float(y), float(t)] for x, y, t in zip(rng.uniform(-1, 1, n), rng.uniform(-1, 1, n),
                                                              rng.uniform(0, 6.28, n))]
    goals = [[float(x), float(y)] for x, y in zip(rng.uniform(-1, 1, n), rng.uniform(-1, 1, n))]
    w = [float(10 ** k) for k in rng.uniform(0, 3, n)]
    spec = {"name": "uni12", "dt": 0.01, "steps": 50,
            "agents": {"type": "unicycle", "initial": init, "goals": goals, "weights": w},
            "certificate": {"sigma1": 1.0, "sigma2": 1.0},
            "couplings": [{"type": "repulsion", "gamma": 0.1, "delta": 0.5, "cutoff": "hard"}],
            "bounds": {"kind": "none"}}
    b = build(spec)
    tr = simulate(b.filter, b.x0, steps=b.steps)
    assert np.isfinite(tr.x).all() and np.isfinite(tr.steps["u"]).all()
    assert np.isin(tr.steps["fallback"], [0, 1]).all()
    assert np.abs(tr.x).max() < 1e3  # measured 366 (the exact optimum itself asks for |u| up to 4.7e4)
    feas = tr.steps["feasible"].astype(bool)
    assert (tr.steps["rule_lhs"][feas] <= 1e-6).all()

