"""Adaptive sigma2 (RuleOptions(sigma2_range=...), netalt.sigma2)."""
import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

from netalt import (HamiltonFilter, InputBounds, Network, QuadraticGoal, Repulsion, RuleOptions,
                    SingleIntegrator, simulate)
from netalt.capability import capability
from netalt.cclf import phi
from netalt.rule import rule_rows
from netalt.sigma2 import SIGMA2_MARGIN, adapt_sigma2
from netalt.terms import lie_terms

LO, HI = 0.2, 5.0


def _scene(seed, n=6, B=3, radius=0.3):
    """Agents 0.5-4 from their goals already moving at the input bound towards them (plus noise):
    the ones far away are behind their exponential schedule, which a smaller sigma2 forgives."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(B, n, 2, generator=g, dtype=torch.float64) * 2
    ang = torch.rand(B, n, generator=g, dtype=torch.float64) * 6.3
    dist = 0.5 + 3.5 * torch.rand(B, n, generator=g, dtype=torch.float64)
    head = torch.stack([torch.cos(ang), torch.sin(ang)], -1)
    goals = x + dist.unsqueeze(-1) * head
    w = torch.exp(torch.randn(B, n, generator=g, dtype=torch.float64) * 2)
    u_prev = radius * head + 0.01 * torch.randn(B, n, 2, generator=g, dtype=torch.float64)
    net = Network(SingleIntegrator(), n=n, couplings=[Repulsion(0.1, 0.6)],
                  certificate=QuadraticGoal(goals, sigma1=1.0, sigma2=1.0))
    return net, x, w, u_prev


def _cap_at(net, x, w, u_prev, u_nom, sig2, bounds):
    """m_i at sigma2 = sig2 (B, n), from freshly built rows (not the module's affine update)."""
    terms = lie_terms(net, x)
    s1, _ = net.certificate.gains(*w.shape)
    rows = rule_rows(terms, w, s1, sig2, u_prev=u_prev, u_nom=u_nom, dt=0.01)
    return capability(rows, u_nom, bounds=bounds)[0]


def _adapted(seed, radius):
    """The scene of ``seed`` in a ball of ``radius`` with ``u_nom = 0``, and the adapted sigma2
    (B, n): ``((net, x, w, u_prev, u_nom, sigma2 of the certificate, bounds), sigma2)``."""
    net, x, w, u_prev = _scene(seed, radius=radius)
    bounds = InputBounds("norm", radius=radius)
    terms = lie_terms(net, x)
    u_nom = torch.zeros_like(u_prev)
    s1, s2 = net.certificate.gains(*w.shape)
    rows = rule_rows(terms, w, s1, s2, u_prev=u_prev, u_nom=u_nom, dt=0.01)
    got = adapt_sigma2(rows, terms, s1, s2, lo=LO, hi=HI, target=u_nom, bounds=bounds)
    return (net, x, w, u_prev, u_nom, s2, bounds), got


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 100_000), radius=st.sampled_from([0.3, 1.0]))
def test_adapted_sigma2_is_the_nearest_feasible_value(seed, radius):
    """Against a grid of sigma2 in [lo, hi] evaluated with fresh rows: feasible agents keep
    sigma2 = 1; an infeasible agent gets a value where its rule is feasible whenever some grid
    value is, no farther from 1 than the nearest feasible grid value (up to the grid step and
    the margin); where no grid value is feasible, the endpoint with the smaller capability."""
    (net, x, w, u_prev, u_nom, s2, bounds), got = _adapted(seed, radius)
    m_got = _cap_at(net, x, w, u_prev, u_nom, got, bounds)
    m0 = _cap_at(net, x, w, u_prev, u_nom, s2, bounds)
    grid = torch.linspace(LO, HI, 241, dtype=torch.float64)
    mg = torch.stack([_cap_at(net, x, w, u_prev, u_nom, torch.full_like(s2, float(g)), bounds) for g in grid], -1)
    step = float(grid[1] - grid[0])
    assert bool((got[m0 <= 0] == 1.0).all())
    for b, i in (m0 > 0).nonzero().tolist():
        feas = mg[b, i] <= 0
        if bool(feas.any()):
            assert float(m_got[b, i]) <= 0.0, (b, i, float(got[b, i]))
            # the nearest grid value with the margin m <= SIGMA2_MARGIN m(endpoint), on either side
            near = []
            for side, end in ((grid <= 1.0, 0), (grid >= 1.0, -1)):
                m_end = float(mg[b, i, end])
                if m_end <= 0 and bool((side & (mg[b, i] <= SIGMA2_MARGIN * m_end)).any()):
                    near.append(float((grid[side & (mg[b, i] <= SIGMA2_MARGIN * m_end)] - 1.0).abs().min()))
            assert abs(float(got[b, i]) - 1.0) <= min(near) + step, (float(got[b, i]), near)
        else:
            assert float(got[b, i]) in (LO, HI)
            m_lo, m_hi = float(mg[b, i, 0]), float(mg[b, i, -1])
            assert float(got[b, i]) == (LO if m_lo <= m_hi else HI)


def test_adaptation_makes_infeasible_rules_feasible_on_fixed_scenes():
    """Not vacuous: on 12 fixed scenes many infeasible rules become feasible (m_i <= 0 at the
    chosen sigma2, from fresh rows), the rest cannot be (no grid value is feasible either)."""
    fixed = 0
    for seed in range(12):
        (net, x, w, u_prev, u_nom, s2, bounds), got = _adapted(seed, 0.3)
        m0 = _cap_at(net, x, w, u_prev, u_nom, s2, bounds)
        fixed += int(((m0 > 0) & (_cap_at(net, x, w, u_prev, u_nom, got, bounds) <= 0)).sum())
    assert fixed >= 30, fixed


def test_rows_are_affine_in_sigma2_with_slope_phi1():
    """phi2_i(sigma2) = phi2_i(1) + (sigma2 - 1) phi1_i at a fixed input, so the rule row moves by
    (L_g V, L_f V + sigma1 V) per unit of sigma2: the update adapt_sigma2 relies on."""
    net, x, w, u_prev = _scene(3)
    terms = lie_terms(net, x)
    u = torch.randn_like(u_prev)
    udot = (u - u_prev) / 0.01
    s1, s2 = net.certificate.gains(*w.shape)
    for sig in (0.3, 2.5):
        s2b = torch.full_like(s2, sig)
        a, b = phi(terms, u, udot, s1, s2), phi(terms, u, udot, s1, s2b)
        torch.testing.assert_close(b.phi2, a.phi2 + (sig - 1.0) * a.phi1, rtol=1e-12, atol=1e-12)
        ra = rule_rows(terms, w, s1, s2, u_prev=u_prev, u_nom=u, dt=0.01)
        rb = rule_rows(terms, w, s1, s2b, u_prev=u_prev, u_nom=u, dt=0.01)
        torch.testing.assert_close(rb.p, ra.p + (sig - 1.0) * terms.LgV, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(rb.s, ra.s + (sig - 1.0) * (terms.LfV + s1 * terms.V), rtol=1e-12, atol=1e-12)


def test_filter_and_run_use_the_adapted_sigma2():
    """The filter's rows are those at the adapted sigma2, the recorded phi2 is phi at it (monitor
    field sigma2), and where every rule is feasible the option changes nothing (bit for bit)."""
    net, x, w, u_prev = _scene(5, B=2)
    bounds = InputBounds("norm", radius=0.5)
    kw = dict(weights=w, dt=0.01, bounds=bounds)
    out = HamiltonFilter(net, rule=RuleOptions(sigma2_range=(LO, HI)), **kw)(x, u_prev)
    paper = HamiltonFilter(net, rule=RuleOptions(), **kw)(x, u_prev)
    assert out.sigma2 is not None and paper.sigma2 is None
    assert bool((out.sigma2 != 1.0).any()), "the scene should have an infeasible rule"
    s1, _ = net.certificate.gains(*w.shape)
    ref = rule_rows(out.terms, w, s1, out.sigma2, u_prev=u_prev, u_nom=out.u_nom, dt=0.01)
    torch.testing.assert_close(out.rows.p, ref.p, rtol=0, atol=0)
    torch.testing.assert_close(out.rows.s, ref.s, rtol=0, atol=0)
    for b in range(w.shape[0]):
        if bool((out.sigma2[b] == 1.0).all()):
            assert torch.equal(out.u[b], paper.u[b])
    tr = simulate(HamiltonFilter(net, rule=RuleOptions(sigma2_range=(LO, HI)), **kw), x, steps=30, record_edges=False)
    sig = tr.steps["sigma2"]
    assert sig.shape == (30, 2, net.n) and (sig >= LO).all() and (sig <= HI).all()
    assert (sig != 1.0).any()
    # phi2 recorded at the recorded sigma2 (recomputed from the file: state, input, rate)
    moved_differs = False
    for k in range(30):
        terms = lie_terms(net, torch.as_tensor(tr.x[k]))
        U, Ud = torch.as_tensor(tr.steps["u"][k]), torch.as_tensor(tr.steps["udot"][k])
        sk = torch.as_tensor(sig[k])
        rec = torch.as_tensor(tr.steps["phi2"][k])
        torch.testing.assert_close(rec, phi(terms, U, Ud, s1, sk).phi2, rtol=1e-12, atol=1e-12)
        at1 = phi(terms, U, Ud, s1, torch.ones_like(sk)).phi2
        moved_differs |= bool(((rec - at1).abs()[sk != 1.0] > 0).any())
    assert moved_differs


def test_sigma2_range_validation():
    for bad in ((0.0, 1.0), (2.0, 1.0), (0.1, float("inf")), (0.1,), "ab", (True, 2.0)):
        with pytest.raises(ValueError, match="rule.sigma2_range must be two finite numbers"):
            RuleOptions(sigma2_range=bad)
    with pytest.raises(ValueError, match="needs rule.order='second'"):
        RuleOptions(order="first", sigma2_range=(0.1, 1.0))
    assert RuleOptions(sigma2_range=[0.1, 2]).sigma2_range == (0.1, 2.0)
