"""``phi2`` from the Lie terms equals ``V'' + (s1+s2) V' + s1 s2 V`` measured along a trajectory.

A short trajectory is integrated with a fine RK4 (written here, on ``net.xdot``) under smooth
time-varying inputs ``u_i(t) = A_i sin(w_i t + p_i)`` whose derivative is known exactly.  At
interior samples, central differences of ``V_i(t)`` give ``V_i'`` and ``V_i''``; ``cclf.phi``
evaluated at ``(x(t), u(t), u'(t))`` must agree.

Tolerance.  The samples are ``h = dt = 1e-3`` apart and the derivatives use five-point
central stencils: truncation ``h^4/30 |V^(5)|`` and ``h^4/90 |V^(6)|`` where ``V(t)`` is smooth.
The smooth cutoff is only ``C^2`` in the state, so ``V(t)`` is ``C^3`` and at a crossing of
``Delta`` the error of the second difference is ``O(h^2)`` times the jump of the fourth
derivative, about ``1e-7`` of the compared magnitude for these gains.  Rounding of the second
difference is ``~ 64/12 eps |V| / h^2 ~ 1e-9 |V|`` and RK4's global error ``O(dt^4) ~ 1e-12``
(checked below) is smooth in ``t``.  ``rtol = 1e-5`` of the magnitude of the compared
quantities leaves a margin of 100 or more; the omitted ``|u|^2`` of the linear variant (docs/theory.md
erratum 1) is far larger.  (A three-point stencil fails this tolerance for fast-turning
unicycles: its ``h^2/12 |V''''|`` error was measured at ``2e-5`` relative.  The five-point
error shrinks 16-fold per halving of ``h``; the worst case seen, lookahead 0.2, reached 0.36 of
the tolerance, hence lookahead >= 0.3 below.  Hypothesis later found seed 1, n = 4, lookahead
0.3125 at 4x the tolerance with h = 1e-3; halving h cut that error 16-fold twice (5.1e-4,
3.1e-5, 2.0e-6: truncation, not a wrong term), so the unicycle test samples at h = 2.5e-4.)

The repulsion uses ``cutoff="smooth"``: the hard cutoff makes ``V'`` jump when agents cross
``Delta`` (docs/theory.md erratum 4), where no finite difference can agree with a Lie derivative.
"""
from __future__ import annotations

import math

import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from netalt import cclf
from netalt.agents import SingleIntegrator, Unicycle
from netalt.certificates import QuadraticGoal
from netalt.couplings import Repulsion
from netalt.edges import EdgeIndex
from netalt.network import Network
from netalt.terms import lie_terms

DT = torch.float64
STEP = 1e-3
STEPS = 150
B = 4  # scenarios simulated at once per example
RTOL = 1e-5


class Sinusoids:
    """``u(t) = A sin(w t + p)`` per scenario, agent and input slot, with the exact ``u'(t)``."""

    def __init__(self, gen, B, n, m, amp=0.8, wmax=6.0):
        self.A = (torch.rand(B, n, m, generator=gen, dtype=DT) * 2 - 1) * amp
        self.w = torch.rand(B, n, m, generator=gen, dtype=DT) * wmax + 0.5
        self.p = torch.rand(B, n, m, generator=gen, dtype=DT) * 2 * math.pi

    @staticmethod
    def _t(t):
        t = torch.as_tensor(t, dtype=DT)
        return t.reshape(-1, 1, 1, 1) if t.ndim else t

    def u(self, t):
        """``t``: scalar -> (B, n, m); (K,) -> (K, B, n, m)."""
        return self.A * torch.sin(self.w * self._t(t) + self.p)

    def udot(self, t):
        return self.A * self.w * torch.cos(self.w * self._t(t) + self.p)


def all_pairs(B: int, n: int) -> list[EdgeIndex]:
    """Every ordered pair. Exact for the smooth cutoff, whose pair() vanishes beyond Delta,
    and it spares a neighbour search per RK4 stage (checked in test_rk4_helper_is_accurate)."""
    pairs = [(j, i) for i in range(n) for j in range(n) if i != j]
    src = torch.tensor([p[0] for p in pairs], dtype=torch.int64)
    dst = torch.tensor([p[1] for p in pairs], dtype=torch.int64)
    return [EdgeIndex.from_pairs(src, dst, B, n)]


def rk4(net: Network, x0: torch.Tensor, inputs: Sinusoids, dt: float, steps: int) -> torch.Tensor:
    """``(steps + 1, B, n, d)`` states of the closed loop ``x' = fbar(x) + g(x) u(t)``."""
    edges = all_pairs(x0.shape[0], x0.shape[1])

    def f(xx, tt):
        return net.xdot(xx, inputs.u(tt), edges)

    xs = [x0]
    x = x0
    for k in range(steps):
        t = k * dt
        k1 = f(x, t)
        k2 = f(x + 0.5 * dt * k1, t + 0.5 * dt)
        k3 = f(x + 0.5 * dt * k2, t + 0.5 * dt)
        k4 = f(x + dt * k3, t + dt)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        xs.append(x)
    return torch.stack(xs, 0)


def fd_and_phi(net, x0, inputs, s1, s2, *, quadratic=True, stride=10, step=STEP):
    """Finite-difference ``V'' + (s1+s2) V' + s1 s2 V`` and ``phi2`` at interior samples.

    Returns tensors over ``(K * B, n)``: the K samples of the B scenarios form one batch for
    ``lie_terms`` (which finds the neighbours itself, with the real radius search).
    """
    _, n, d = x0.shape
    steps = int(round(STEPS * STEP / step))
    stride = max(2, int(round(stride * STEP / step)))
    with torch.no_grad():
        traj = rk4(net, x0, inputs, step, steps)  # (T, B, n, d)
        V = net.V(traj.reshape(-1, n, d)).reshape(-1, x0.shape[0], n)
    k = torch.arange(stride, steps - 1, stride)  # interior samples, >= 2 steps from either end
    h = step
    Vd = (-V[k + 2] + 8 * V[k + 1] - 8 * V[k - 1] + V[k - 2]) / (12 * h)
    Vdd = (-V[k + 2] + 16 * V[k + 1] - 30 * V[k] + 16 * V[k - 1] - V[k - 2]) / (12 * h**2)
    lhs = (Vdd + (s1 + s2) * Vd + s1 * s2 * V[k]).reshape(-1, n)
    t = k.to(DT) * h
    xs = traj[k].reshape(-1, n, d)
    terms = lie_terms(net, xs)
    KB, m = xs.shape[0], net.m
    u, ud = inputs.u(t).reshape(KB, n, m), inputs.udot(t).reshape(KB, n, m)
    ph = cclf.phi(terms, u, ud, s1.expand(KB, n), s2.expand(KB, n), quadratic=quadratic)
    return lhs, ph, terms, u


def _scale(*ts):
    return max(1.0, *(float(t.abs().max()) for t in ts))


def _separated(gen, n, box, min_dist):
    pts = []
    while len(pts) < n:
        p = torch.rand(2, generator=gen, dtype=DT) * box
        if all(float((p - q).norm()) >= min_dist for q in pts):
            pts.append(p)
    return torch.stack(pts)


def _gains(gen, n):
    return torch.rand(n, generator=gen, dtype=DT) * 3, torch.rand(n, generator=gen, dtype=DT) * 3


def _si_setup(seed, n):
    gen = torch.Generator().manual_seed(seed)
    goals = torch.randn(n, 2, generator=gen, dtype=DT)
    net = Network(
        SingleIntegrator(2), n=n, couplings=[Repulsion(0.05, 0.7, cutoff="smooth")], certificate=QuadraticGoal(goals)
    )
    x0 = torch.stack([_separated(gen, n, 0.6, 0.15) for _ in range(B)])
    inputs = Sinusoids(gen, B, n, 2)
    s1, s2 = _gains(gen, n)
    return net, x0, inputs, s1, s2


def _uni_setup(seed, n, lookahead):
    gen = torch.Generator().manual_seed(seed)
    goals = torch.randn(n, 2, generator=gen, dtype=DT)
    net = Network(
        Unicycle(lookahead), n=n, couplings=[Repulsion(0.05, 0.7, cutoff="smooth")], certificate=QuadraticGoal(goals)
    )
    y = torch.stack([_separated(gen, n, 0.6, 0.15) for _ in range(B)])
    th = torch.rand(B, n, 1, generator=gen, dtype=DT) * 2 * math.pi
    inputs = Sinusoids(gen, B, n, 2, amp=0.8, wmax=4.0)
    s1, s2 = _gains(gen, n)
    return net, torch.cat([y, th], -1), inputs, s1, s2


@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 5))
def test_phi2_matches_fd_single_integrators(seed, n):
    net, x0, inputs, s1, s2 = _si_setup(seed, n)
    lhs, ph, terms, _ = fd_and_phi(net, x0, inputs, s1, s2)
    assert terms.edges.num_edges > 0, "the agents should interact along the trajectory"
    assert float(terms.cross_g.abs().max()) > 1e-3
    tol = RTOL * _scale(lhs, ph.phi2)
    err = float((lhs - ph.phi2).abs().max())
    assert err <= tol, f"phi2 vs FD: {err:.3e} > {tol:.3e}"


@settings(max_examples=4, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 5))
def test_dropping_quadratic_term_breaks_the_match(seed, n):
    """``quadratic=False`` (the paper's ``eq:Lgi2_eq_0``) misses exactly ``u^T L_g^2 V u = |u|^2``."""
    net, x0, inputs, s1, s2 = _si_setup(seed, n)
    lhs, ph_lin, terms, u = fd_and_phi(net, x0, inputs, s1, s2, quadratic=False)
    quad = torch.einsum("bnk,bnkl,bnl->bn", u, terms.Lg2V, u)
    assert torch.allclose(quad, (u * u).sum(-1), rtol=0, atol=1e-14)  # L_g^2 V = I here
    discrepancy = lhs - ph_lin.phi2
    tol = RTOL * _scale(lhs, ph_lin.phi2)
    assert float((discrepancy - quad).abs().max()) <= tol
    # ... so the linear phi2 does NOT match the measured second derivative
    assert float(discrepancy.abs().max()) > 100 * tol


UNI_STEP = 2.5e-4


@settings(max_examples=5, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 4), lookahead=st.floats(0.3, 0.6))
@example(seed=1, n=4, lookahead=0.3125)
def test_phi2_matches_fd_unicycles(seed, n, lookahead):
    net, x0, inputs, s1, s2 = _uni_setup(seed, n, lookahead)
    lhs, ph, terms, u = fd_and_phi(net, x0, inputs, s1, s2, step=UNI_STEP)
    tol = RTOL * _scale(lhs, ph.phi2)
    err = float((lhs - ph.phi2).abs().max())
    assert err <= tol, f"phi2 vs FD: {err:.3e} > {tol:.3e}"
    # the quadratic term (with its dg/dx part) matters for unicycles too
    k = torch.arange(40, int(round(STEPS * STEP / UNI_STEP)) - 1, 40)
    ph_lin = cclf.phi(terms, u, inputs.udot(k.to(DT) * UNI_STEP).reshape(u.shape),
                      s1.expand_as(terms.V), s2.expand_as(terms.V), quadratic=False)
    assert float((lhs - ph_lin.phi2).abs().max()) > 100 * tol


def test_rk4_helper_is_accurate():
    """RK4 with dt = 1e-3 is converged far below the tolerance: halving dt moves x by < 1e-10."""
    net, x0, inputs, _, _ = _si_setup(11, 3)
    a = rk4(net, x0, inputs, STEP, 40)[-1]
    b = rk4(net, x0, inputs, STEP / 2, 80)[-1]
    assert float((a - b).abs().max()) < 1e-10
    # and the all-pairs edge list gives the same velocity as the real neighbour search
    u = inputs.u(0.0)
    assert torch.allclose(net.xdot(x0, u, all_pairs(B, 3)), net.xdot(x0, u), rtol=0, atol=1e-15)
