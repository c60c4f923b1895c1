"""Tests of the batched rule-filter QP (netalt.qp): exact vs reference, qpth vs exact,
fallbacks, non-convex policy, fault injection, validation."""
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize

import netalt.qp as Q
from netalt.qp import InputBounds

DT = torch.float64
TOL = 1e-9
HSET = settings(max_examples=8, deadline=None, suppress_health_check=list(HealthCheck))


pytestmark = pytest.mark.usefixtures("one_thread")


def make_bounds(kind, N, m, rng):
    if kind == "none":
        return InputBounds("none")
    if kind == "box":
        lo = -rng.uniform(0.3, 1.5, size=(N, m))
        hi = rng.uniform(0.3, 1.5, size=(N, m))
        return InputBounds("box", lower=torch.tensor(lo), upper=torch.tensor(hi))
    return InputBounds("norm", radius=torch.tensor(rng.uniform(0.5, 1.5, size=N)))


def make_problem(seed, N, m, kind, h_choice="mixed"):
    """Random scalar rules: ball (h > 0) or half-space (h = 0); many conflict with U."""
    rng = np.random.default_rng(seed)
    if h_choice == "mixed":
        h = rng.choice([0.0, 1.0, 0.5, 2.0], size=N)
    else:
        h = np.full(N, float(h_choice))
    H = torch.tensor(h)[:, None, None] * torch.eye(m, dtype=DT)
    p = torch.tensor(rng.normal(size=(N, m)) * 2.5)
    s = torch.tensor(rng.normal(size=N) * 1.5)
    u0 = torch.tensor(rng.normal(size=(N, m)) * 2.0)
    return H, p, s, u0, make_bounds(kind, N, m, rng)


def _bounds_cons(b, i, m):
    if b.kind == "box":
        lo, hi = (np.asarray(x, dtype=float) for x in (b.lower, b.upper))
        lo = lo[i] if lo.ndim == 2 else np.broadcast_to(lo, (m,))
        hi = hi[i] if hi.ndim == 2 else np.broadcast_to(hi, (m,))
        return [{"type": "ineq", "fun": lambda u, lo=lo: u - lo}, {"type": "ineq", "fun": lambda u, hi=hi: hi - u}]
    if b.kind == "norm":
        rr = np.asarray(b.radius, dtype=float)
        r = float(rr[i] if rr.ndim == 1 else rr)
        return [{"type": "ineq", "fun": lambda u, r=r: r * r - u @ u}]
    return []


def slsqp_reference(H, p, s, u0, b, i, A=None, bb=None):
    """Independent per-agent reference: SLSQP from several starts, best feasible objective."""
    Hi, pi, si, ui = (np.asarray(x[i], dtype=float) for x in (H, p, s, u0))
    m = ui.size
    cons = [{"type": "ineq", "fun": lambda u: -(u @ Hi @ u + pi @ u + si),
             "jac": lambda u: -(2 * Hi @ u + pi)}] + _bounds_cons(b, i, m)
    if A is not None:
        Ai, bi = np.asarray(A[i]), np.asarray(bb[i])
        cons.append({"type": "ineq", "fun": lambda u: bi - Ai @ u, "jac": lambda u: -Ai})
    best = None
    rng = np.random.default_rng(i)
    for x0 in [ui, np.zeros(m)] + [rng.normal(size=m) for _ in range(3)]:
        res = minimize(lambda u: (u - ui) @ (u - ui), x0, jac=lambda u: 2 * (u - ui), method="SLSQP",
                       constraints=cons, options={"ftol": 1e-15, "maxiter": 500})
        viol = max([0.0] + [-c["fun"](res.x).min() if np.ndim(c["fun"](res.x)) else -c["fun"](res.x) for c in cons])
        if viol < 1e-10 and (best is None or res.fun < best.fun - 1e-14):
            best = res
    return None if best is None else best.x


def _assert_matches_reference(H, p, s, u0, b, i, u, ref):
    """``u`` equals the SLSQP reference to 1e-7; or, where SLSQP stopped on a constraint with
    its ~1e-10 slack (seed 3623, m 3, box: 1.2e-7 apart), ``u`` is feasible, no worse than the
    reference beyond that slack, and still within 1e-6 of it."""
    d = np.linalg.norm(ref - u)
    if d < 1e-7:
        return
    Hi, pi, si, ui = (np.asarray(x[i], dtype=float) for x in (H, p, s, u0))
    rule = u @ Hi @ u + pi @ u + si
    feas = rule <= 1e-12 and all(
        (c["fun"](u) >= -1e-12).all() for c in _bounds_cons(b, i, u.size))
    f_u, f_ref = (u - ui) @ (u - ui), (ref - ui) @ (ref - ui)
    assert d < 1e-6 and feas and f_u <= f_ref + 1e-9, (i, ref, u, d, rule, f_u - f_ref)


# ---------------------------------------------------------------- exact vs reference
@HSET
@given(seed=st.integers(0, 10_000), m=st.integers(1, 3), kind=st.sampled_from(["none", "box", "norm"]))
def test_exact_matches_slsqp_reference(seed, m, kind):
    N = 12
    H, p, s, u0, b = make_problem(seed, N, m, kind)
    r = Q.solve(H, p, s, u0, bounds=b, solver="exact")
    assert (r.solver == Q.SOLVER_EXACT).all()
    checked = 0
    for i in range(N):
        if not r.feasible[i]:
            continue
        ref = slsqp_reference(H, p, s, u0, b, i)
        if ref is None:
            continue
        _assert_matches_reference(H, p, s, u0, b, i, r.u[i].numpy(), ref)
        checked += 1
    assert checked >= N // 3


# ---------------------------------------------------------------- qpth vs exact
@HSET
@given(seed=st.integers(0, 10_000), kind=st.sampled_from(["none", "box", "norm"]),
       h=st.sampled_from(["mixed", 0.0, 1.0]))
@example(seed=3394, kind="none", h=1.0)  # qpth itself solved only 27 of 55 feasible agents here
def test_qpth_agrees_with_exact(seed, kind, h):
    N = 64
    H, p, s, u0, b = make_problem(seed, N, 2, kind, h)
    re = Q.solve(H, p, s, u0, bounds=b, solver="exact")
    rq = Q.solve(H, p, s, u0, bounds=b, solver="qpth")
    assert (rq.solver == Q.SOLVER_QPTH).all()
    assert torch.equal(re.feasible, rq.feasible)
    assert (rq.u - re.u).norm(dim=-1).max() < 1e-8
    # the qpth path is really exercised: a good share of the feasible agents are solved by
    # qpth itself, not replaced by the exact answer (measured 49-89 % of them)
    own = (rq.fallback == Q.FALLBACK_NONE) & rq.feasible
    assert own.sum() >= 0.25 * rq.feasible.sum()
    for r in (re, rq):
        assert (r.rule_value[r.feasible] <= TOL).all()
        assert r.max_primal_residual <= 1e-9


def test_raw_qpth_is_wrong_but_checked_result_is_right():
    """A single raw batched qpth call (half-space rule + box, some agents infeasible) returns
    wrong points for some FEASIBLE agents; the checked solve does not."""
    from qpth.qp import QPFunction

    torch.manual_seed(0)
    N, m = 1000, 2
    u0 = torch.randn(N, m, dtype=DT) * 2
    a = torch.randn(N, m, dtype=DT)
    s = torch.randn(N, dtype=DT) * 2
    eye = torch.eye(m, dtype=DT).expand(N, m, m)
    G = torch.cat([a[:, None], eye, -eye], 1)
    h = torch.cat([-s[:, None], torch.ones(N, 2 * m, dtype=DT)], 1)
    e = torch.empty(0, dtype=DT)
    raw = QPFunction(verbose=-1, eps=1e-12, maxIter=20)((2 * eye).contiguous(), -2 * u0, G, h, e, e)
    b = InputBounds("box", lower=-1.0, upper=1.0)
    H0 = torch.zeros(N, m, m, dtype=DT)
    ex = Q.solve(H0, a, s, u0, bounds=b, solver="exact")
    chk = Q.solve(H0, a, s, u0, bounds=b, solver="qpth")
    f = ex.feasible
    assert ((raw - ex.u).norm(dim=-1)[f] > 1e-3).any()  # raw qpth is silently wrong
    assert (chk.u - ex.u).norm(dim=-1).max() < 1e-8
    assert torch.equal(chk.feasible, ex.feasible)


def test_zero_padding_row_breaks_raw_qpth():
    """Documented qpth pitfall that the implementation avoids: an all-zero row 0.u <= 1."""
    from qpth.qp import QPFunction

    torch.manual_seed(0)
    N = 16
    u0 = torch.randn(N, 2, dtype=DT) * 3
    a = torch.nn.functional.normalize(torch.randn(N, 2, dtype=DT), dim=-1)
    ref = u0 - torch.clamp((a * u0).sum(-1), min=0)[:, None] * a
    G = torch.cat([a[:, None], torch.zeros(N, 1, 2, dtype=DT)], 1)
    h = torch.cat([torch.zeros(N, 1, dtype=DT), torch.ones(N, 1, dtype=DT)], 1)
    e = torch.empty(0, dtype=DT)
    x = QPFunction(verbose=-1, eps=1e-12, maxIter=60)((2 * torch.eye(2, dtype=DT)).expand(N, 2, 2), -2 * u0, G, h, e, e)
    assert ((x - ref).norm(dim=-1) > 1e-3).any()
    r = Q.solve(torch.zeros(N, 2, 2, dtype=DT), a, torch.zeros(N, dtype=DT), u0, solver="qpth")
    assert (r.u - ref).norm(dim=-1).max() < 1e-8


# ---------------------------------------------------------------- feasibility, bounds
@HSET
@given(seed=st.integers(0, 10_000), kind=st.sampled_from(["none", "box", "norm"]),
       solver=st.sampled_from(["exact", "qpth"]))
def test_rule_and_bounds_hold(seed, kind, solver):
    H, p, s, u0, b = make_problem(seed, 40, 2, kind)
    r = Q.solve(H, p, s, u0, bounds=b, solver=solver)
    u = r.u
    assert torch.isfinite(u).all()
    assert (r.rule_value[r.feasible] <= TOL).all()
    if kind == "box":
        assert (u >= b.lower - 1e-12).all() and (u <= b.upper + 1e-12).all()
    if kind == "norm":
        assert (u.norm(dim=-1) <= b.radius + 1e-12).all()
    assert torch.equal(r.fallback == Q.FALLBACK_INFEASIBLE, ~r.feasible)


def _violation_min_reference(Hi, pi, si, ui, b, i):
    m = ui.size
    cons = _bounds_cons(b, i, m)
    best = None
    for x0 in [np.zeros(m), ui, -pi]:
        res = minimize(lambda u: u @ Hi @ u + pi @ u + si, x0, method="SLSQP", constraints=cons,
                       options={"ftol": 1e-15, "maxiter": 500})
        if best is None or res.fun < best.fun:
            best = res
    return best


@pytest.mark.parametrize("kind", ["box", "norm", "none"])
@pytest.mark.parametrize("solver", ["exact", "qpth"])
def test_infeasible_fallback_is_violation_minimiser(kind, solver):
    H, p, s, u0, b = make_problem(7, 60, 2, kind, 1.0)
    s = s.abs() * 0 + (p * p).sum(-1) / 4 - 0.3  # ball of radius^2 0.3 around -p/2
    s[::2] += 0.6  # every other agent: empty rule
    r = Q.solve(H, p, s, u0, bounds=b, solver=solver)
    inf = ~r.feasible
    assert inf[::2].all()
    if kind == "none":
        assert r.feasible[1::2].all()
    assert (r.fallback[inf] == Q.FALLBACK_INFEASIBLE).all()
    for i in inf.nonzero().squeeze(-1).tolist():
        ref = _violation_min_reference(H[i].numpy(), p[i].numpy(), s[i].item(), u0[i].numpy(), b, i)
        assert abs(ref.fun - r.rule_value[i].item()) < 1e-8
        assert np.linalg.norm(ref.x - r.u[i].numpy()) < 1e-5  # unique minimiser (h > 0)


def test_infeasible_linear_rule_box_picks_closest_minimiser():
    # h = 0, p = (1, 0): minimisers over the box are u_0 = lo_0, any u_1 -> closest: clip(u_nom_1)
    H = torch.zeros(1, 2, 2, dtype=DT)
    p = torch.tensor([[1.0, 0.0]], dtype=DT)
    s = torch.tensor([5.0], dtype=DT)
    u0 = torch.tensor([[0.3, 0.4]], dtype=DT)
    b = InputBounds("box", lower=-1.0, upper=1.0)
    for solver in ("exact", "qpth"):
        r = Q.solve(H, p, s, u0, bounds=b, solver=solver)
        assert not r.feasible[0] and r.fallback[0] == Q.FALLBACK_INFEASIBLE
        assert torch.allclose(r.u, torch.tensor([[-1.0, 0.4]], dtype=DT), atol=1e-6)


# ---------------------------------------------------------------- non-convex policy
@HSET
@given(seed=st.integers(0, 10_000), kind=st.sampled_from(["none", "box", "norm"]))
@example(seed=1079, kind="none")  # qpth itself solved 19 of 29 feasible agents here
def test_nonpsd_H_is_convexified_and_original_rule_holds(seed, kind):
    rng = np.random.default_rng(seed)
    N, m = 30, 2
    Hs = rng.normal(size=(N, m, m))
    H = torch.tensor((Hs + Hs.transpose(0, 2, 1)) / 2)
    _, _, s, u0, b = make_problem(seed, N, m, kind)
    p = torch.tensor(rng.normal(size=(N, m)))
    r = Q.solve(H, p, s, u0, bounds=b, nonconvex="convexify")  # H replaced by its PSD part
    neg = torch.linalg.eigvalsh(H)[:, 0] < 0
    assert torch.equal(r.convexified, neg)
    f = r.feasible
    assert (r.rule_value[f] <= TOL).all()  # ORIGINAL H
    # and the answer is the optimum of the convexified problem (independent reference)
    ev, V = torch.linalg.eigh(H)
    Hp = V @ torch.diag_embed(ev.clamp(min=0)) @ V.transpose(-1, -2)
    # agents solved by qpth itself (fallback 0) are optimal; fallback-3 agents are only safe
    own = f & (r.fallback == Q.FALLBACK_NONE)
    assert own.sum() >= 0.5 * f.sum()  # the qpth path is really exercised
    for i in own.nonzero().squeeze(-1).tolist()[:10]:
        ref = slsqp_reference(Hp, p, s, u0, b, i)
        if ref is not None:
            assert np.linalg.norm(ref - r.u[i].numpy()) < 1e-6


def test_negative_scalar_H_goes_exact_as_half_space():
    N = 5
    H = -torch.eye(2, dtype=DT).expand(N, 2, 2)
    p = torch.tensor([[1.0, 0.0]], dtype=DT).expand(N, 2)
    s = torch.ones(N, dtype=DT)
    u0 = torch.zeros(N, 2, dtype=DT)
    r = Q.solve(H, p, s, u0, nonconvex="convexify")
    assert r.convexified.all() and (r.solver == Q.SOLVER_EXACT).all()
    assert torch.allclose(r.u, torch.tensor([[-1.0, 0.0]], dtype=DT).expand(N, 2))
    assert (r.rule_value <= 0).all()
    # the original rule is |u - (1/2, 0)|^2 >= 5/4: its nearest point to 0 is 1/2 - sqrt(5)/2
    r = Q.solve(H, p, s, u0)
    assert not r.convexified.any() and (r.fallback == Q.FALLBACK_NONE).all()
    assert torch.allclose(r.u, torch.tensor([[0.5 - 5 ** 0.5 / 2, 0.0]], dtype=DT).expand(N, 2), atol=1e-14)


def test_extra_rows_against_reference():
    rng = np.random.default_rng(3)
    N, m, k = 20, 2, 2
    H, p, s, u0, b = make_problem(3, N, m, "box", 1.0)
    A = torch.tensor(rng.normal(size=(N, k, m)))
    bb = torch.tensor(rng.uniform(0.2, 1.0, size=(N, k)))
    r = Q.solve(H, p, s, u0, bounds=b, A=A, b=bb)
    assert (r.solver == Q.SOLVER_EXACT).all()  # auto = exact, which takes extra rows
    assert (torch.einsum("nkm,nm->nk", A, r.u) - bb).max() <= 1e-9
    for i in r.feasible.nonzero().squeeze(-1).tolist():
        ref = slsqp_reference(H, p, s, u0, b, i, A.numpy(), bb.numpy())
        if ref is not None:
            assert np.linalg.norm(ref - r.u[i].numpy()) < 1e-6


# ---------------------------------------------------------------- fault injection
@pytest.mark.parametrize("garbage", ["nan", "point"])
def test_fault_injection_detected_and_replaced(monkeypatch, garbage):
    from netalt.qp import _qpth

    H, p, s, u0, b = make_problem(11, 32, 2, "box", "mixed")
    ex = Q.solve(H, p, s, u0, bounds=b, solver="exact")

    def bad_call(Qm, q, G, h, stats):
        stats.calls += 1
        if garbage == "nan":
            return torch.full_like(q, float("nan"))
        return torch.full_like(q, 0.123)

    monkeypatch.setattr(_qpth, "qp_call", bad_call)
    r = Q.solve(H, p, s, u0, bounds=b, solver="qpth")
    assert torch.allclose(r.u, ex.u, atol=1e-12, rtol=0)
    assert torch.equal(r.feasible, ex.feasible)
    assert ((r.fallback == Q.FALLBACK_EXACT) | (r.fallback == Q.FALLBACK_INFEASIBLE)).all()
    assert (r.fallback == Q.FALLBACK_EXACT).sum() == ex.feasible.sum()
    assert r.counts()["fallback:qpth_failed_exact"] == int(ex.feasible.sum())


def test_fault_injection_general_H_gets_the_exact_answer(monkeypatch):
    """qpth returns NaN for agents whose H is not h I: the exact (interior point) answer
    replaces it (fallback 2), equal to solver='exact'."""
    from netalt.qp import _qpth

    rng = np.random.default_rng(5)
    N, m = 10, 2
    H = torch.tensor(np.diag([1.0, 2.0]))[None].expand(N, m, m)  # not h I
    p = torch.tensor(rng.normal(size=(N, m)))
    s = -torch.ones(N, dtype=DT)
    u0 = torch.tensor(rng.normal(size=(N, m)) * 3)
    b = InputBounds("box", lower=-1.0, upper=1.0)
    ex = Q.solve(H, p, s, u0, bounds=b, solver="exact")
    monkeypatch.setattr(_qpth, "qp_call", lambda Qm, q, G, h, stats: torch.full_like(q, float("nan")))
    r = Q.solve(H, p, s, u0, bounds=b, solver="qpth")
    assert ((r.fallback == Q.FALLBACK_EXACT) | (r.fallback == Q.FALLBACK_INFEASIBLE)).all()
    assert (r.fallback == Q.FALLBACK_EXACT).sum() == ex.feasible.sum() > 0
    assert torch.equal(r.u, ex.u)


def test_nothing_certified_gives_the_safe_input_labelled_infeasible(monkeypatch):
    """If the interior point certifies nothing, the answer is Proj_U(u_t): labelled feasible
    only where Proj_U(u_t) itself meets the rule (then it is the optimum: it minimises the
    distance over U), else fallback 3 and labelled infeasible (never 'feasible' unchecked)."""
    from netalt.qp import _certify, _violation

    rng = np.random.default_rng(5)
    N, m = 10, 2
    H = torch.tensor(np.diag([1.0, 2.0]))[None].expand(N, m, m)
    p = torch.tensor(rng.normal(size=(N, m)))
    s = -torch.ones(N, dtype=DT)
    u0 = torch.tensor(rng.normal(size=(N, m)) * 3)
    b = InputBounds("box", lower=-1.0, upper=1.0)
    real = _violation.certify

    def never(K, e, z, **kw):
        ok, *rest = real(K, e, z, **kw)
        return (torch.zeros_like(ok), *rest)

    monkeypatch.setattr(_violation, "certify", never)
    monkeypatch.setattr(_certify, "certify", never)
    r = Q.solve(H, p, s, u0, bounds=b)
    proj = u0.clamp(-1, 1)
    meets = torch.einsum("nk,nkl,nl->n", proj, H, proj) + (p * proj).sum(-1) + s <= 0
    assert 0 < int(meets.sum()) < N  # both kinds are exercised
    assert torch.equal(r.feasible, meets)
    assert (r.fallback[~meets] == Q.FALLBACK_SAFE).all() and (r.fallback[meets] == Q.FALLBACK_NONE).all()
    assert torch.equal(r.u, proj)


# ---------------------------------------------------------------- validation
def _ok():
    N, m = 5, 2
    return torch.eye(m, dtype=DT).expand(N, m, m), torch.ones(N, m, dtype=DT), -torch.ones(N, dtype=DT), torch.zeros(N, m, dtype=DT)


def test_validation_errors_name_the_field():
    H, p, s, u0 = _ok()
    with pytest.raises(ValueError, match=r"Invalid shape for H: got \(5, 2\), expected \(N, m, m\) = \(5, 2, 2\)"):
        Q.solve(H[:, 0], p, s, u0)
    with pytest.raises(ValueError, match=r"Invalid shape for p"):
        Q.solve(H, p[:, :1], s, u0)
    with pytest.raises(ValueError, match=r"Invalid shape for s"):
        Q.solve(H, p, s[:3], u0)
    pn = p.clone(); pn[2, 1] = float("nan")
    with pytest.raises(ValueError, match=r"Invalid value for p: non-finite"):
        Q.solve(H, pn, s, u0)
    with pytest.raises(ValueError, match=r"bounds.radius.*expected > 0"):
        Q.solve(H, p, s, u0, bounds=InputBounds("norm", radius=0.0))
    with pytest.raises(ValueError, match=r"bounds.lower/bounds.upper"):
        Q.solve(H, p, s, u0, bounds=InputBounds("box", lower=1.0, upper=0.0))
    with pytest.raises(ValueError, match=r"bounds.lower.*broadcastable"):
        Q.solve(H, p, s, u0, bounds=InputBounds("box", lower=torch.zeros(3), upper=1.0))
    with pytest.raises(ValueError, match=r"did you mean 'qpth'"):
        Q.solve(H, p, s, u0, solver="qpht")
    with pytest.raises(ValueError, match=r"did you mean 'norm'"):
        InputBounds("nrom", radius=1.0)
    with pytest.raises(ValueError, match=r"Invalid shape for A"):
        Q.solve(H, p, s, u0, A=torch.zeros(5, 1, 3), b=torch.zeros(5, 1))
    with pytest.raises(ValueError, match=r"A and b"):
        Q.solve(H, p, s, u0, A=torch.zeros(5, 1, 2))
    Hn = H.clone(); Hn[0, 0, 1] = 1.0
    with pytest.raises(ValueError, match=r"H\[0\] is not symmetric"):
        Q.solve(Hn, p, s, u0)
    # the exact solver takes any H (no "needs H = h I" error any more)
    assert Q.solve(torch.diag(torch.tensor([1.0, 2.0], dtype=DT)).expand(5, 2, 2), p, s, u0,
                   solver="exact").feasible.all()
    with pytest.raises(ValueError, match=r"tol"):
        Q.solve(H, p, s, u0, tol=-1.0)


def test_registry_and_counts():
    assert set(Q.SOLVERS) == {"exact", "qpth", "auto"}
    H, p, s, u0 = _ok()
    r = Q.SOLVERS["auto"](H, p, s, u0)
    c = r.counts()
    assert c["solver:exact"] == 5 and c["fallback:none"] == 5 and c["infeasible"] == 0
    with pytest.raises(Exception):
        r.u = None  # frozen


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), m=st.integers(1, 4))
def test_convexify_is_the_psd_projection_with_and_without_the_diagonal_shortcut(seed, m):
    """Diagonal H skip eigh (clip the diagonal); others go through eigh. Both must give the
    nearest PSD matrix (Frobenius): eigenvalues clipped at 0, computed here independently."""
    from netalt.qp._common import convexify

    gen = torch.Generator().manual_seed(seed)
    A = torch.randn(12, m, m, generator=gen, dtype=torch.float64)
    H = 0.5 * (A + A.transpose(-1, -2))
    H[:6] = torch.diag_embed(torch.randn(6, m, generator=gen, dtype=torch.float64))  # half diagonal
    H[0] = torch.eye(m, dtype=torch.float64)
    Hc, neg = convexify(H)
    ev, U = np.linalg.eigh(H.numpy())
    ref = np.einsum("nij,nj,nkj->nik", U, np.clip(ev, 0, None), U)
    assert np.allclose(Hc.numpy(), ref, rtol=0, atol=1e-12)
    assert neg.tolist() == (ev.min(-1) < -1e-13 * (1 + np.abs(H.numpy()).reshape(12, -1).max(-1))).tolist()
    keep = ~neg
    assert torch.equal(Hc[keep], H[keep])  # untouched agents keep H bit for bit


def test_point_sized_rule_balls_answer_the_ball_not_the_safe_input():
    """Agents resting at their goals (examples/directed_study.py, the rows of
    tests/test_team.py::_degenerate_rows): H = I, rule balls of radius^2 -2.8e-12, -3.8e-10,
    -4.6e-13 (least violation f* within tol = 1e-9). The solver answered Proj_U(u_t)
    (fallback 3), violating the rule by up to 4; now the rule holds to tol at the answer, which
    lies at the ball's point -p/2 (to the tolerance's radius)."""
    p = torch.tensor([[1.5899467018520852e-06, -2.361844873011165e-06],
                      [-1.011599472411362e-05, 1.948760507342051e-05],
                      [3.510275244783534e-07, -9.487898404714201e-07]], dtype=DT)
    s = torch.tensor([4.863665026277886e-12, 4.982454449020679e-10, 7.16315895488151e-13], dtype=DT)
    t = torch.tensor([[1.8776205820731957, 1.429575809378134], [0.48012555919175504, 0.37881707571183265],
                      [0.0313901373194862, -1.3799897671281693]], dtype=DT)
    H = torch.eye(2, dtype=DT).expand(3, 2, 2)
    fstar = s - (p * p).sum(-1) / 4
    assert bool((fstar > 0).all() and (fstar <= 1e-9).all())  # empty, but within tol
    r = Q.solve(H, p, s, t, bounds=Q.InputBounds("norm", radius=2.0), solver="exact", tol=1e-9)
    assert bool((r.fallback != Q.FALLBACK_SAFE).all()) and bool(r.feasible.all())
    assert bool((r.rule_value <= 1e-9).all()), r.rule_value
    # the rule's set to tol is the ball of radius sqrt(tol - f*) <= 3.2e-5 around -p/2
    assert bool(((r.u + p / 2).norm(dim=-1) <= (1e-9 - fstar).sqrt() * (1 + 1e-9)).all())
