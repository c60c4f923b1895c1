"""Directed couplings: drafting direction, its autograd terms, the platoon effect, the directed study."""
import importlib.util
import os
import sys

import numpy as np
import pytest
import torch

from netalt import CruiseGoal, Drafting, Network, Rider, lie_terms

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _load(name):
    path = os.path.join(ROOT, "examples", f"{name}.py")
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def _net(mode="nearest", guard=0.0):
    return Network(Rider(), n=2, couplings=[Drafting(mode=mode, guard_gap=guard)],
                   certificate=CruiseGoal([12.0, 13.0], finish=1000.0, sigma1=0.7, sigma2=0.4))


@pytest.mark.parametrize("mode", ["nearest", "all"])
def test_rider_behind_does_not_affect_rider_ahead(mode):
    net = _net(mode)
    x = torch.tensor([[[5.0, 11.0], [0.0, 10.0]]], dtype=torch.float64)  # rider 0 is 5 m ahead of rider 1
    t = lie_terms(net, x)
    assert t.edges.src.tolist() == [0] and t.edges.dst.tolist() == [1]  # only 0 -> 1
    # F_0 = L_f V_0 must not change when the rider behind moves or speeds up.
    for k in range(2):
        xp = x.clone()
        xp[0, 1, k] += 0.3
        assert torch.equal(lie_terms(net, xp).LfV[0, 0], t.LfV[0, 0])
    # Out of range (gap > 10 m) or behind: no edge at all.
    assert lie_terms(net, torch.tensor([[[20.0, 11.0], [0.0, 10.0]]], dtype=torch.float64)).edges.num_edges == 0


@pytest.mark.parametrize("guard", [0.0, 0.5])
def test_drafting_cross_terms_match_finite_differences(guard):
    net = _net("all", guard)
    x = torch.tensor([[[3.1, 11.5], [0.0, 10.7]]], dtype=torch.float64)  # wheel gap 1.3 m
    t = lie_terms(net, x)
    e = net.edges(x)
    G = net.g(x)

    def F1(xx):
        xx = xx.clone().requires_grad_(True)
        V = net.V(xx)
        (gV,) = torch.autograd.grad(V.sum(), xx)
        return (gV * net.drift(xx, e)).sum(-1)[0, 1].item()

    h = 1e-6
    grad = np.zeros(2)
    for k in range(2):
        xp, xm = x.clone(), x.clone()
        xp[0, 0, k] += h
        xm[0, 0, k] -= h
        grad[k] = (F1(xp) - F1(xm)) / (2 * h)
    fbar0 = t.fbar[0, 0].numpy()
    assert abs(grad @ fbar0 - t.cross_f[0].item()) < 1e-6 * (1 + abs(t.cross_f[0].item()))
    cg_fd = grad @ G[0, 0].numpy()
    assert np.allclose(cg_fd, t.cross_g[0].numpy(), rtol=1e-6, atol=1e-9)
    # The leader's input enters the follower's V'': a non-zero L_gj L_fi V_i.
    assert abs(t.cross_g[0, 0].item()) > 1e-4


def test_drafting_reduction_units():
    d = Drafting()
    R = d.reduction(torch.tensor([1.8, 2.8, 4.8, 1.8 + 10.0, 0.0], dtype=torch.float64))
    assert R[0].item() == pytest.approx(0.45)  # zero wheel gap
    assert 0.30 < R[1].item() < 0.33 and 0.11 < R[2].item() < 0.14  # 1 m and 3 m gaps
    assert R[3].item() == 0.0 and R[4].item() == 0.0  # out of range, level


@pytest.fixture(scope="module")
def platoon_quick():
    return {r["ratio"]: r for r in _load("platoon_study").run_study(quick=True)}


def test_platoon_measured_effect(platoon_quick):
    # Measured (docs/experiments.md, quick run, 300 m): w_L/w_h = 1e3 makes the domestiques push
    # (mean power 2.4 -> 3.5 W/kg, at their 4.5 W/kg limit ~36 % of the time) but the leader is
    # dropped and arrives 3.6 % LATER than without the rule; equal weights change nothing (< 0.1 %).
    base, eq, hi = platoon_quick["baseline"], platoon_quick[1.0], platoon_quick[1e3]
    assert abs(eq["gain_vs_baseline_pct"]) < 0.5
    assert hi["helper_mean_power_Wkg"] > base["helper_mean_power_Wkg"] + 0.7
    assert hi["gain_vs_baseline_pct"] < -2.0
    assert hi["leader_final_gap_m"] > 8.0


def test_directed_study_headline_reproduces():
    mod = _load("directed_study")
    rows = mod.run_study(quick=True)
    head = mod.headline(rows)
    # Exact out-neighbour accounting: the bound holds on every feasible step, on any digraph.
    assert head["exact_viol_feasible"] == 0
    assert head["exact_max_rel_excess_feasible"] < mod.TOL
    recomputed = sum(r["viol_feasible"] for r in rows if r["variant"] == "out (exact)")
    assert recomputed == head["exact_viol_feasible"]
    # The agent that only knows N_i^+ breaks the bound on directed graphs, not on undirected ones.
    inn = {r["structure"]: r for r in rows if r["variant"].startswith("in (")}
    assert inn["chain"]["viol_frac_feasible"] > 0.05
    assert inn["random rho=1"]["viol_frac"] == 0.0
