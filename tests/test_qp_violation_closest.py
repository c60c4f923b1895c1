"""Issue 10, item 4: "the violation minimiser of an infeasible rule is the minimum-norm one where
it is not unique" (docs/solvers.md: the closest point to ``u_t`` with the least violation) and,
without bounds, within the documented trust ball.

The problems are exact in binary floating point, so the reference is analytic: a rank-one rule
``h (w.u)^2 + c (w.u) + s`` with an integer vector ``w``, ``h`` a power of two, ``c`` a multiple
of a power of two and ``s = c^2 / (4h) + 2^k``: its least value is ``2^k > 0`` (infeasible
everywhere), attained on the hyperplane ``w.u = -c / (2h)``, and the minimiser closest to ``u_t``
is ``u_t + (-c/(2h) - w.u_t) w / |w|^2``. ``H = h w w^T`` and ``p = c w`` are computed exactly, so
``p`` lies in the range of ``H`` exactly and no far point meets the rule.

Audit (review, 2026-12-15, main at deb013c; ``pytest --runxfail`` prints the misses): without
bounds 5, 16 and 24 of 24 agents missed at m = 2, 3, 6, with certified *feasible* answers where
the rule's exact value is positive (up to 3e14 times the reference's distance away),
safe inputs (fallback 3) and other violation minimisers (up to 5x farther from ``u_t``); in a
box or ball 10x larger than every answer, 24 of 24 got a violation minimiser that is not the
closest (0.05-12x its distance). Cause, as far as read:
``_spectral`` decides the null space of ``H+`` by ``d > 0`` on eigenvalues that carry ``eps |H|``
of rounding (``y_i = -q_i / (2 d_i)`` with ``d_i`` of order ``eps |H|``), and the eigenbasis ``q = V^T p``
has rounding-size components on that null space along which the bisection finds "feasible"
points 1e15 away; with bounds (not read, a guess from docs/solvers.md) the closest-point stage is degenerate on the
minimisers' hyperplane and the first stage's minimiser is returned. Owner: netalt/qp (qpfix).

Without bounds fixed (qpfix, same session): the convexified rule's eigenvalues within ``m eps
max|d|`` of 0 are 0 on that path too (``_spectral._zeroed``, as ``_rotate`` had it), and ``V^T p``
at the rounding level of the rotation on their directions is 0 (``_gtrs.scaled_eig(flat=)``,
``_rotate.eigenbasis``); the box and ball cases are still open (strict xfails).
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
    assert not wrong, f"{len(wrong)} of {N} not the closest violation minimiser (agent, feasible, fallback, gap): {wrong[:6]}"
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


@pytest.mark.xfail(strict=True, reason="gap in netalt/qp (owner qpfix): see the module docstring")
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
