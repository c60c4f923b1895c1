"""Issue 10, item 4: "the violation minimiser of an infeasible rule is the minimum-norm one where
it is not unique" (docs/solvers.md: the closest point to ``u_t`` with the least violation) and,
without bounds, within the documented trust ball.

The problems are exact in binary floating point, so the reference is analytic: a rank-one rule
``h (w.u)^2 + c (w.u) + s`` with an integer vector ``w``, ``h`` a power of two, ``c`` a multiple
of a power of two and ``s = c^2 / (4h) + 2^k``: its least value is ``2^k > 0`` (infeasible
everywhere), attained on the hyperplane ``w.u = -c / (2h)``, and the minimiser closest to ``u_t``
is ``u_t + (-c/(2h) - w.u_t) w / |w|^2``. ``H = h w w^T`` and ``p = c w`` are computed exactly, so
``p`` lies in the range of ``H`` exactly and no far point meets the rule.

Audit (review, 2026-12-15, main at deb013c): without bounds 5, 16 and 24 of 24 agents missed at
m = 2, 3, 6, with certified *feasible* answers where the rule's exact value is positive (up to
3e14 times the reference's distance away), safe inputs (fallback 3) and other violation
minimisers (up to 5x farther from ``u_t``); in a box or ball 10x larger than every answer,
24 of 24 got a violation minimiser that is not the closest (0.05-12x its distance).

Causes and fixes. Without bounds (qpfix, f7e8a41): ``_spectral``'s eigenbasis took ``eigh``'s
rounding at face value: eigenvalues of order ``eps |H|`` and components of ``q = V^T p`` of
order ``eps |p|`` on ``H``'s null space, along which the multiplier search found "feasible"
points 1e14 away and the closed form ``-q_i / (2 d_i)`` a ratio of two rounding errors; both now
count as zero (``_spectral._zeroed``, ``_gtrs.scaled_eig(flat=)``), with the bound on ``q``
widened by the eigenvectors' rounding (``netalt/qp/_minimisers.rounding_null``, rankone: the
rounded cases below had certified "feasible" answers 3e10 .. 8e14 times the reference's distance
away with ``m eps max|q|`` alone). With bounds (rankone): stage 2 of the general solver (the
closest point with ``rule <= f* + 1e-12 terms``) answers within a slab ``sqrt(1e-12)`` wide and
is rejected for violating the rule more than stage 1's minimiser, which is returned; now the
closest one is projected onto the minimisers' set (``_minimisers.closest_answers``). Found on
the way (rankone, the rounded cases below): ``_common.scalar_part`` took every ``H`` of ~1e-13
for ``h I`` (an absolute tolerance), and the scalar closed form certified "feasible" answers
where the rule's value was positive.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

import netalt.qp as Q
from netalt.qp import InputBounds
from netalt.qp._scale import TRUST_FACTOR

DT = torch.float64
N = 24


def _problems(seed: int, m: int):
    """``N`` exact rank-one infeasible rules in ``R^m`` and their closest violation minimisers."""
    rng = np.random.default_rng(seed)
    H, p, s, u0, ref = [], [], [], [], []
    for _ in range(N):
        w = rng.integers(-3, 4, size=m).astype(float)
        if not w.any():
            w[0] = 1.0
        h = 2.0 ** int(rng.integers(-6, 6))
        c = float(rng.integers(-20, 21)) * 2.0 ** int(rng.integers(-6, 6))
        s.append(c * c / (4 * h) + 2.0 ** int(rng.integers(-6, 6)))
        u = rng.normal(size=m) * 10 ** rng.uniform(-2, 3)
        H.append(h * np.outer(w, w))
        p.append(c * w)
        u0.append(u)
        ref.append(u + (-c / (2 * h) - w @ u) * w / (w @ w))
    return [np.array(a) for a in (H, p, s, u0, ref)]


def _check(r, u0, ref, trust=None):
    u = r.u.numpy()
    gap = np.linalg.norm(u - ref, axis=-1)
    size = np.linalg.norm(ref - u0, axis=-1) + 1e-12 * np.linalg.norm(u0, axis=-1)
    wrong = [(i, bool(r.feasible[i]), int(r.fallback[i]), float(gap[i] / size[i]))
             for i in range(N) if bool(r.feasible[i]) or int(r.fallback[i]) != Q.FALLBACK_INFEASIBLE
             or gap[i] > 1e-8 * size[i]]
    assert not wrong, (f"{len(wrong)} of {N} not the closest violation minimiser, {sum(w[1] for w in wrong)} "
                       f"certified feasible (agent, feasible, fallback, gap): {wrong[:6]}")
    if trust is not None:
        assert (np.linalg.norm(u - u0, axis=-1) <= trust * (1 + 1e-9)).all()


@pytest.mark.parametrize("m", [2, 3, 6])
def test_rank_one_infeasible_rule_without_bounds_gives_the_closest_minimiser(m):
    H, p, s, u0, ref = _problems(10 + m, m)
    r = Q.solve(torch.tensor(H), torch.tensor(p), torch.tensor(s), torch.tensor(u0))
    g0 = np.einsum("ni,nij,nj->n", u0, H, u0) + (p * u0).sum(-1) + s
    grad = np.linalg.norm(2 * np.einsum("nij,nj->ni", H, u0) + p, axis=-1)
    trust = TRUST_FACTOR * np.maximum(np.linalg.norm(u0, axis=-1), g0 / np.maximum(grad, 1e-300))
    _check(r, u0, ref, trust)


@pytest.mark.parametrize("kind", ["box", "norm"])
def test_rank_one_infeasible_rule_in_a_large_set_gives_the_closest_minimiser(kind):
    """The same rules inside a box / ball 10x larger than every answer and target: U does not
    bind, so the closest minimiser over U is the unbounded one."""
    H, p, s, u0, ref = _problems(20, 3)
    big = 10 * np.maximum(np.abs(ref).max(-1), np.abs(u0).max(-1))
    if kind == "box":
        b = InputBounds("box", lower=torch.tensor(-big[:, None].repeat(3, 1)), upper=torch.tensor(big[:, None].repeat(3, 1)))
    else:
        b = InputBounds("norm", radius=torch.tensor(big))
    r = Q.solve(torch.tensor(H), torch.tensor(p), torch.tensor(s), torch.tensor(u0), bounds=b)
    _check(r, u0, ref)


# --- rounded data: random non-integer w, rank two, scales 1e-6 .. 1e6, feasible agents mixed in ---
#
# ``H = sum_j h_j w_j w_j^T`` computed in float64 is singular only up to its rounding (``eps
# |H|``) and ``p = sum_j c_j w_j`` lies in its range only up to rounding: docs/solvers.md's
# policy counts those rounding-level parts as zero, so the reference is still the projection
# of ``u_t`` onto ``{W^T u = -c / (2h)}`` (the rule's least value ``s - sum c_j^2 / (4 h_j)``,
# positive by at least 1e-2 of its terms, is far above that rounding).


def _rank_k(rng, m: int, k: int, feasible: bool, lscale: float, rscale: float):
    """One rule ``h (W^T u)^2 + c.(W^T u) + s`` of rank ``k`` in ``R^m`` with its closest
    violation minimiser (infeasible) or, for ``k = 1``, its optimum (feasible: a slab),
    in lengths of ``lscale`` and rule units of ``rscale``."""
    while True:
        W = rng.normal(size=(m, k))
        if k == 1 or np.linalg.cond(W) < 10:
            break
    h = 2.0 ** rng.uniform(-6, 6, size=k)
    c = rng.normal(size=k) * 2.0 ** rng.uniform(-4, 4, size=k)
    cc = float((c * c / (4 * h)).sum())
    gap = 10 ** rng.uniform(-2, 0.5) * (1 + cc)
    s = cc - gap if feasible else cc + gap
    u0 = rng.normal(size=m) * 10 ** rng.uniform(-1, 2)
    b = -c / (2 * h)
    if feasible:  # |w.u - b| <= sqrt(gap / h): project onto the slab
        w, t = W[:, 0], W[:, 0] @ u0
        half = np.sqrt(gap / h[0])
        ref = u0 + (np.clip(t, b[0] - half, b[0] + half) - t) * w / (w @ w)
    else:
        ref = u0 + W @ np.linalg.solve(W.T @ W, b - W.T @ u0)
    H = (W * h) @ W.T
    H = 0.5 * (H + H.T)
    p = W @ c
    # u = lscale v, rule times rscale
    return H * rscale / lscale**2, p * rscale / lscale, s * rscale, u0 * lscale, ref * lscale


def _mixed(seed: int, n: int = 30):
    """A batch of rank-one and rank-two infeasible rules (m = 2..6 and 3..6) and rank-one
    feasible ones, in random order, at scales 1e-6 .. 1e6: ``(H, p, s, u0, ref, infeasible)``."""
    rng = np.random.default_rng(seed)
    m = int(rng.integers(3, 7))
    rows = []
    for i in range(n):
        kind = i % 3
        rows.append(_rank_k(rng, m, 2 if kind == 1 else 1, kind == 2, 10 ** rng.uniform(-6, 6),
                            10 ** rng.uniform(-6, 6)) + (kind != 2,))
    order = rng.permutation(n)
    return [np.array([rows[i][j] for i in order]) for j in range(6)]


def _solve(H, p, s, u0, kind, big):
    bounds = {}
    if kind == "box":
        bounds = {"bounds": InputBounds("box", lower=torch.tensor(-big[:, None].repeat(H.shape[-1], 1)),
                                        upper=torch.tensor(big[:, None].repeat(H.shape[-1], 1)))}
    elif kind == "norm":
        bounds = {"bounds": InputBounds("norm", radius=torch.tensor(big))}
    return Q.solve(torch.tensor(H), torch.tensor(p), torch.tensor(s), torch.tensor(u0), **bounds)


def _misses(r, u0, ref, infeasible):
    u = r.u.numpy()
    gap = np.linalg.norm(u - ref, axis=-1)
    size = np.linalg.norm(ref - u0, axis=-1) + 1e-12 * np.linalg.norm(u0, axis=-1)
    fb = r.fallback.numpy()
    want = np.where(infeasible, Q.FALLBACK_INFEASIBLE, 0)
    return [(i, bool(r.feasible[i]), int(fb[i]), float(gap[i] / size[i])) for i in range(len(u0))
            if bool(r.feasible[i]) == bool(infeasible[i]) or fb[i] != want[i] or gap[i] > 1e-8 * size[i]]


@pytest.mark.parametrize("kind", ["none", "box", "norm"])
@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_rounded_rank_one_and_two_rules_mixed_with_feasible_agents(seed, kind):
    """Rounded rank-one and rank-two rules, infeasible (the closest violation minimiser, never
    "feasible") and feasible slabs (the optimum), in one batch at scales 1e-6 .. 1e6 (a box /
    ball 10x larger than every answer and target: not binding); without bounds, every answer
    within the trust ball."""
    H, p, s, u0, ref, infeasible = _mixed(100 * seed + len(kind))
    big = 10 * np.maximum(np.abs(ref).max(-1), np.abs(u0).max(-1))
    r = _solve(H, p, s, u0, kind, big)
    beyond = np.zeros(len(u0), dtype=bool)
    if kind == "none":
        # the violation minimiser without bounds is sought within the trust ball: where a
        # rank-two rule's closest one lies beyond it (g(u_t)/|grad g(u_t)| bounds the distance
        # to a rank-one rule's minimisers, not to a rank-two one's), the answer is the least
        # violation within the ball: infeasible, in the ball, not the reference
        g0 = np.einsum("ni,nij,nj->n", u0, H, u0) + (p * u0).sum(-1) + s
        grad = np.linalg.norm(2 * np.einsum("nij,nj->ni", H, u0) + p, axis=-1)
        trust = TRUST_FACTOR * np.maximum(np.linalg.norm(u0, axis=-1), g0 / np.maximum(grad, 1e-300))
        beyond = infeasible & (np.linalg.norm(ref - u0, axis=-1) > trust * (1 - 1e-9))
    wrong = [w for w in _misses(r, u0, ref, infeasible) if not beyond[w[0]]]
    ff = sum(1 for w in wrong if w[1] and infeasible[w[0]])
    assert not wrong, f"{len(wrong)} of {len(u0)} missed, {ff} infeasible certified feasible (agent, feasible, fallback, gap): {wrong[:6]}"
    if kind == "none":
        far = np.linalg.norm(r.u.numpy() - u0, axis=-1) > trust * (1 + 1e-9)
        assert not far[infeasible].any()
        assert beyond.sum() <= 3 and not r.feasible[torch.tensor(beyond)].any()
        assert (r.fallback.numpy()[beyond] == Q.FALLBACK_INFEASIBLE).all()


@pytest.mark.parametrize("kind", ["none", "box", "norm"])
def test_rank_deficient_answers_do_not_depend_on_the_batch(kind):
    """Every agent of a mixed batch (the rules above and the exact rank-one ones) gets the
    same answer, bit for bit, and the same verdicts alone as in its batch."""
    H, p, s, u0, ref, _ = _mixed(7 + len(kind), n=18)
    m = H.shape[-1]
    He, pe, se, ue, refe = _problems(40 + m, m)
    H, p, s = np.concatenate([H, He[:9]]), np.concatenate([p, pe[:9]]), np.concatenate([s, se[:9]])
    u0, ref = np.concatenate([u0, ue[:9]]), np.concatenate([ref, refe[:9]])
    big = 10 * np.maximum(np.abs(ref).max(-1), np.abs(u0).max(-1))
    r = _solve(H, p, s, u0, kind, big)
    differ = []
    for i in range(len(u0)):
        a = _solve(H[i:i + 1], p[i:i + 1], s[i:i + 1], u0[i:i + 1], kind, big[i:i + 1])
        if not (torch.equal(a.u[0], r.u[i]) and bool(a.feasible[0]) == bool(r.feasible[i])
                and int(a.fallback[0]) == int(r.fallback[i])):
            differ.append(i)
    assert not differ, f"agents {differ} differ alone and in their batch"


@pytest.mark.xfail(strict=True, reason="open (rankone, 2026-12-15): where U binds, the closest point of "
                   "the minimisers' set within U is a projection onto (uv + N) ∩ U, not computed; see below")
def test_rank_one_infeasible_rule_in_a_binding_box_gives_the_closest_minimiser():
    """Exact rank-one infeasible rules whose minimisers' hyperplane crosses a box that ``u_t``
    lies outside of: the closest violation minimiser is the projection of ``u_t`` onto the
    hyperplane within the box (Clarabel on that projection). ``_minimisers.closest_minimiser``
    only takes the unbounded projection where it lies in U, so the answer is a violation
    minimiser but not the closest (22 of 24 at 0.08-1.2x the reference's distance, on
    c134829). Fix: solve ``min |u - u_t|^2`` over ``uv + B z`` (``B`` a basis of ``N``) within
    U and the rows, a QP in ``z`` with rows only."""
    cp = pytest.importorskip("cvxpy")
    rng = np.random.default_rng(5)
    m = 3
    H, p, s, u0, lo, hi, ref = [], [], [], [], [], [], []
    for _ in range(N):
        w = rng.integers(-3, 4, size=m).astype(float)
        if not w.any():
            w[0] = 1.0
        h = 2.0 ** int(rng.integers(-3, 3))
        c = float(rng.integers(-8, 9)) * 0.25
        b = -c / (2 * h)
        x = rng.normal(size=m)
        x = x + (b - w @ x) * w / (w @ w)  # a point of the hyperplane, the box around it
        half = rng.uniform(0.5, 2, size=m)
        ut = x + rng.normal(size=m) * 5
        v = cp.Variable(m)
        cp.Problem(cp.Minimize(cp.sum_squares(v - ut)), [w @ v == b, v >= x - half, v <= x + half]).solve(solver=cp.CLARABEL)
        H.append(h * np.outer(w, w))
        p.append(c * w)
        s.append(c * c / (4 * h) + 0.25)
        u0.append(ut)
        lo.append(x - half)
        hi.append(x + half)
        ref.append(v.value)
    H, p, s, u0, lo, hi, ref = (np.array(a) for a in (H, p, s, u0, lo, hi, ref))
    r = Q.solve(torch.tensor(H), torch.tensor(p), torch.tensor(s), torch.tensor(u0),
                bounds=InputBounds("box", lower=torch.tensor(lo), upper=torch.tensor(hi)))
    gap = np.linalg.norm(r.u.numpy() - ref, axis=-1) / np.linalg.norm(ref - u0, axis=-1)
    assert not bool(r.feasible.any()) and (r.fallback.numpy() == Q.FALLBACK_INFEASIBLE).all()
    assert (gap <= 1e-6).all(), f"{int((gap > 1e-6).sum())} of {N} not the closest (worst {gap.max():.3g})"


@pytest.mark.xfail(strict=True, reason="open (review, 2026-12-15): where a ball binds, the closest point of "
                   "the minimisers' set within U is not computed either; see the binding-box test above")
def test_rank_one_infeasible_rule_in_a_binding_ball_gives_the_closest_minimiser():
    """The ball's version of the binding-box case: the exact rank-one rules of ``_problems``
    inside a ball centred at 0 whose radius is 1.05-3 times the distance from 0 to the
    minimisers' hyperplane, so the hyperplane crosses the ball and the ball cuts off the
    unbounded projection of ``u_t`` for most agents. Reference: Clarabel's projection of ``u_t``
    onto hyperplane ∩ ball. Measured on ed8e47c: 7 of 24 answers are violation minimisers but
    up to 2.5x the reference's distance from ``u_t`` (no safe input, no false verdict)."""
    cp = pytest.importorskip("cvxpy")
    m = 2
    H, p, s, u0, ref = _problems(300, m)
    rng = np.random.default_rng(300)
    radius, plane = np.zeros(N), []
    for i in range(N):
        k = int(np.argmax(np.abs(H[i]).diagonal()))
        w = H[i][k] / np.sqrt(abs(H[i][k, k]))  # sqrt(h) w, up to its sign
        t = float(w @ ref[i])  # the hyperplane w.u = t of the least violation
        radius[i] = abs(t) / np.linalg.norm(w) * rng.uniform(1.05, 3.0)
        plane.append((w, t))
    r = Q.solve(torch.tensor(H), torch.tensor(p), torch.tensor(s), torch.tensor(u0),
                bounds=InputBounds("norm", radius=torch.tensor(radius)))
    assert not bool(r.feasible.any()) and (r.fallback.numpy() == Q.FALLBACK_INFEASIBLE).all()
    far = []
    for i, (w, t) in enumerate(plane):
        v = cp.Variable(m)
        cp.Problem(cp.Minimize(cp.sum_squares(v - u0[i])), [w @ v == t, cp.norm(v, 2) <= radius[i]]).solve(
            solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
        d, dref = np.linalg.norm(r.u[i].numpy() - u0[i]), np.linalg.norm(np.asarray(v.value) - u0[i])
        if d > dref * (1 + 1e-6):
            far.append((i, round(d / dref - 1, 4)))
    assert not far, f"{len(far)} of {N} farther than the closest violation minimiser (agent, extra): {far}"
