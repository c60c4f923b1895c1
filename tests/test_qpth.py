"""The qpth layer (netalt.qp._qpth): SQP with the Lagrangian's Hessian, one batched qpth call
per iteration. Its answers against the exact solver on general agents, its call count, that an
agent's answer does not depend on its batch, that a step must decrease the merit, and that a
wrong qpth point is caught by the certificate and replaced (and counted)."""
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import netalt.qp as Q
from netalt.qp import InputBounds, _qpth, _sqp

DT = torch.float64
HSET = settings(max_examples=10, deadline=None, suppress_health_check=list(HealthCheck))
pytestmark = pytest.mark.usefixtures("one_thread")


def general(seed, N, m, kind, k=0, h_kind="mixed"):
    """Random agents: PSD, rank-one (the unicycle's), indefinite and h I rules; some with an
    empty rule set; the bounds of ``kind``; ``k`` extra rows through a point of U."""
    rng = np.random.default_rng(seed)
    H = np.zeros((N, m, m))
    for i in range(N):
        M = rng.normal(size=(m, m))
        t = rng.integers(4) if h_kind == "mixed" else {"psd": 0, "rank1": 1, "indef": 2}[h_kind]
        v = rng.normal(size=m)
        H[i] = [M @ M.T / m, np.outer(v, v), (M + M.T) / 2, rng.uniform(0, 2) * np.eye(m)][t]
    p = rng.normal(size=(N, m)) * 2.0
    s = rng.normal(size=N) * 1.5
    u0 = rng.normal(size=(N, m)) * 2.0
    if kind == "box":
        b = InputBounds("box", lower=torch.tensor(-rng.uniform(0.3, 1.5, size=(N, m))),
                        upper=torch.tensor(rng.uniform(0.3, 1.5, size=(N, m))))
    elif kind == "norm":
        b = InputBounds("norm", radius=torch.tensor(rng.uniform(0.5, 1.5, size=N)))
    else:
        b = InputBounds("none")
    A = bb = None
    if k:
        A = rng.normal(size=(N, k, m))
        bb = rng.uniform(0.1, 1.0, size=(N, k))  # through 0, which is in U
        A, bb = torch.tensor(A), torch.tensor(bb)
    return torch.tensor(H), torch.tensor(p), torch.tensor(s), torch.tensor(u0), b, A, bb


@HSET
@given(seed=st.integers(0, 10_000), m=st.integers(1, 4), kind=st.sampled_from(["none", "box", "norm"]),
       k=st.sampled_from([0, 0, 2]))
def test_sqp_agrees_with_exact_and_answers_most_agents_itself(seed, m, kind, k):
    N = 48
    H, p, s, u0, b, A, bb = general(seed, N, m, kind, k)
    re = Q.solve(H, p, s, u0, bounds=b, A=A, b=bb, solver="exact", nonconvex="convexify")
    rq = Q.solve(H, p, s, u0, bounds=b, A=A, b=bb, solver="qpth", nonconvex="convexify")
    assert (rq.solver == Q.SOLVER_QPTH).all()
    assert torch.equal(re.feasible, rq.feasible)
    scale = 1 + re.u.norm(dim=-1)
    assert ((rq.u - re.u).norm(dim=-1) / scale).max() < 1e-8
    own = (rq.fallback == Q.FALLBACK_NONE) & rq.feasible
    assert own.sum() >= 0.8 * re.feasible.sum()  # qpth itself, not its fallback (measured >= 90 %)
    assert 1 <= rq.qpth_calls <= _qpth.MAX_CALLS
    # the count of answers qpth did not certify is reported: exactly the non-own agents
    assert rq.info["qpth_check_failed"] == int((~own).sum())
    assert rq.counts()["fallback:qpth_failed_exact"] == int((rq.fallback == Q.FALLBACK_EXACT).sum())


def test_linear_rule_takes_one_call_and_a_ball_rule_a_handful():
    """A half-space rule: the QP is the problem, one call. A ball rule on a box (curved): the
    SQP with its Newton phase on the active set, <= 4 calls (measured 4: the last agents are
    infeasible ones), every feasible agent answered by qpth itself."""
    rng = np.random.default_rng(0)
    N, m = 200, 2
    p = torch.tensor(rng.normal(size=(N, m)) * 2)
    u0 = torch.tensor(rng.normal(size=(N, m)) * 2)
    b = InputBounds("box", lower=-1.0, upper=1.0)
    r = Q.solve(torch.zeros(N, m, m, dtype=DT), p, torch.full((N,), 0.5, dtype=DT), u0, bounds=b, solver="qpth", nonconvex="convexify")
    assert r.qpth_calls == 1 and r.info["qpth_check_failed"] == int((~r.feasible).sum())
    H = torch.eye(m, dtype=DT).expand(N, m, m)
    s = (p * p).sum(-1) / 4 - 0.5  # ball of radius^2 0.5 around -p/2: feasible where it meets the box
    r = Q.solve(H, p, s, u0, bounds=b, solver="qpth", nonconvex="convexify")
    ex = Q.solve(H, p, s, u0, bounds=b, solver="exact", nonconvex="convexify")
    assert r.qpth_calls <= 4
    assert ((r.fallback == Q.FALLBACK_NONE) == r.feasible).all()
    assert (r.u - ex.u).norm(dim=-1).max() < 1e-9


def test_answer_does_not_depend_on_the_batch():
    """The same agents alone, reversed, and mixed with infeasible and hard agents: identical
    answers to 1e-12 (the batch-wide stopping rule of qpth's interior point must not leak)."""
    H, p, s, u0, b, A, bb = general(5, 40, 3, "box")
    base = Q.solve(H, p, s, u0, bounds=b, solver="qpth", nonconvex="convexify")
    Hx, px, sx, ux, bx, _, _ = general(6, 40, 3, "box")
    sx = sx.abs() + 50.0  # mostly empty rule sets
    mixed = Q.solve(torch.cat([Hx, H]), torch.cat([px, p]), torch.cat([sx, s]), torch.cat([ux, u0]),
                    bounds=InputBounds("box", lower=torch.cat([bx.lower, b.lower]),
                                       upper=torch.cat([bx.upper, b.upper])), solver="qpth", nonconvex="convexify")
    alone = [Q.solve(H[i:i + 1], p[i:i + 1], s[i:i + 1], u0[i:i + 1],
                     bounds=InputBounds("box", lower=b.lower[i:i + 1], upper=b.upper[i:i + 1]),
                     solver="qpth", nonconvex="convexify").u[0] for i in range(0, 40, 5)]
    tol = 1e-12 * (1 + base.u.norm(dim=-1))
    assert ((mixed.u[40:] - base.u).norm(dim=-1) <= tol).all()
    for j, i in enumerate(range(0, 40, 5)):
        assert (alone[j] - base.u[i]).norm() <= tol[i]


def _scaled(H, p, s, u0, b):
    from netalt.qp._common import validate
    from netalt.qp._scale import Scaled

    P = validate(H, p, s, u0, b, None, None, 1e-9, 50)
    S = Scaled(P)
    return P, S, S.conic


def test_a_step_that_does_not_decrease_the_merit_is_rejected():
    """The acceptance test compares merits: a feasible step AWAY from the target (which the old
    SQP polish accepted: it checked feasibility only) is rejected at every step length; a step
    towards the optimum is accepted."""
    N, m = 3, 2
    H = torch.eye(m, dtype=DT).expand(N, m, m)
    p = torch.zeros(N, m, dtype=DT)
    s = torch.full((N,), -4.0, dtype=DT)  # |u|^2 <= 4
    u0 = torch.tensor([[3.0, 0.0], [0.0, 3.0], [-3.0, 0.0]], dtype=DT)
    P, S, K = _scaled(H, p, s, u0, InputBounds("none"))
    e = S.to_e(0.5 * u0)  # feasible, between 0 and the target
    worse = S.to_e(torch.zeros_like(u0))  # feasible, farther from the target
    rho = torch.full((N,), 1e4, dtype=DT)
    d = worse - e
    pred = torch.ones(N, dtype=DT)
    out, ok = _sqp._accept(K, e, d, worse, worse, rho, pred)
    assert not ok.any() and torch.equal(out, e)
    better = S.to_e(2.0 * u0 / 3.0)  # the optimum (on the circle of radius 2)
    out, ok = _sqp._accept(K, e, better - e, better, better, rho, pred * 1e-3)
    assert ok.all() and torch.allclose(S.to_u(out), 2.0 * u0 / 3.0)


def test_wrong_point_from_qpth_is_caught_and_replaced(monkeypatch):
    """qpth returns a wrong point without an error (here half its answer): steps may still be
    accepted, but no agent whose optimum needs a row is certified on it, so the exact answer
    replaces those and the count says so."""
    H, p, s, u0, b, A, bb = general(3, 30, 2, "norm", h_kind="psd")
    ex = Q.solve(H, p, s, u0, bounds=b, solver="exact", nonconvex="convexify")
    real = _qpth.qp_call

    def wrong(Qm, q, G, h, stats):
        x = real(Qm, q, G, h, stats)
        return 0.5 * x

    monkeypatch.setattr(_qpth, "qp_call", wrong)
    r = Q.solve(H, p, s, u0, bounds=b, solver="qpth", nonconvex="convexify")
    assert torch.equal(r.feasible, ex.feasible)
    assert (r.u - ex.u).norm(dim=-1).max() < 1e-9
    assert r.counts()["fallback:qpth_failed_exact"] > 0
    assert r.info["qpth_check_failed"] >= r.counts()["fallback:qpth_failed_exact"]


def test_max_iter_caps_the_calls():
    H, p, s, u0, b, A, bb = general(4, 30, 2, "box")
    for cap in (1, 2, 3):
        r = Q.solve(H, p, s, u0, bounds=b, solver="qpth", max_iter=cap, nonconvex="convexify")
        assert r.qpth_calls <= cap
        ex = Q.solve(H, p, s, u0, bounds=b, solver="exact", nonconvex="convexify")
        assert (r.u - ex.u).norm(dim=-1).max() < 1e-8 and torch.equal(r.feasible, ex.feasible)


def test_bounded_campaign_against_exact_and_clarabel():
    """scripts/qpth_campaign.py, bounded (120 problems of every kind, seed 3): every answer
    equals the exact solver's to 1e-6 relative with the same verdict, no answer qpth certified
    is suboptimal against cvxpy + Clarabel by 1e-8, no batch dependence, at most MAX_CALLS
    calls, and qpth itself answers most feasible agents (the rest: its fallback, counted)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    import qpth_campaign

    c = qpth_campaign.collect(120, 60, 3)
    assert c["problems"] == 120 and c["agree_exact"] == 120, c["examples"][:5]
    assert c["suboptimal_1e-8"] == 0 and c["batch_dependent"] == 0
    feasible = c["problems"] - c["infeasible"]
    assert c["qpth_own"] + c["fallback_exact"] == feasible
    assert c["qpth_own"] >= 0.75 * feasible
    assert max(c["calls"]) <= _qpth.MAX_CALLS
    # no wrong verdict on qpth's own answers (measured: one false 'feasible' at seed 3, on an
    # answer of the exact fallback: the exact solver's own, counted by scripts/qp_campaign.py)
    assert all(ex[2] != Q.FALLBACK_NONE for ex in c["examples"] if ex[0] in ("false_feasible", "false_infeasible"))
