"""Probes of user callables at construction (issue 12, class 2), and the double integrator's
velocity tracking.

Each case is a user function that returns the right values but is wrong for netalt (cut from
the autograd graph, negative, or reading other agents), which used to be accepted and gave
silently wrong terms; each must now be rejected with a ValueError naming the function.
"""
from __future__ import annotations

import networkx as nx
import pytest
import torch

from netalt import HamiltonFilter, Network, simulate
from netalt.agents import Agent, DoubleIntegrator, SingleIntegrator
from netalt.certificates import Certificate, LookaheadGoal, QuadraticGoal
from netalt.couplings import Coupling, Formation, Repulsion
from netalt.edges import EdgeIndex
from netalt.nominal import GoToGoal
from netalt.probes import check_graph
from netalt.rule import RuleOptions
from netalt.terms import lie_terms

DT = torch.float64


class Decay(Agent):
    """x' = -x + u."""

    state_dim = input_dim = output_dim = 2

    def f(self, x):
        return -x

    def g(self, x):
        return torch.eye(2, dtype=x.dtype).expand(x.shape[0], 2, 2)


class DecayCut(Decay):
    def f(self, x):  # the same values, copied out of the autograd graph
        return torch.tensor((-x).tolist(), dtype=x.dtype)


class DecayHalfCut(Decay):
    def f(self, x):  # one coordinate cut from the graph
        return torch.stack([-x[:, 0], -x[:, 1].detach()], -1)


class OutputCut(Decay):
    def output(self, x):
        return x.detach() * 1.0


class Steer(Agent):
    state_dim, input_dim, output_dim = 3, 2, 2

    def f(self, x):
        return torch.zeros_like(x)

    def g(self, x):
        c, s = torch.cos(x[:, 2]), torch.sin(x[:, 2])
        z, o = torch.zeros_like(c), torch.ones_like(c)
        return torch.stack([torch.stack([c, z], -1), torch.stack([s, z], -1), torch.stack([z, o], -1)], -2)

    def velocity_to_input(self, x, v):  # cos/sin of theta taken out of the graph
        th = x[:, 2].detach()
        return torch.stack([torch.cos(th) * v[:, 0] + torch.sin(th) * v[:, 1], v[:, 1]], -1)


def _goal(n=2):
    return QuadraticGoal(torch.zeros(n, 2, dtype=DT))


def test_graph_breaking_drift_gave_wrong_terms_and_is_rejected():
    x = torch.tensor([[[0.3, -0.2]]], dtype=DT)
    good = lie_terms(Network(Decay(), n=1, certificate=_goal(1)), x)
    # V = |x|^2 / 2, f = -x: L_f V = -|x|^2, L_f^2 V = 2 |x|^2 (the cut f gives half of it)
    assert torch.allclose(good.Lf2V, 2 * (x * x).sum(-1), rtol=1e-14)
    for cls in (DecayCut, DecayHalfCut):
        with pytest.raises(ValueError, match=rf"f\(x\) of {cls.__name__} does not depend on x through autograd"):
            Network(cls(), n=1, certificate=_goal(1))


def test_graph_breaking_output_and_velocity_to_input_are_rejected():
    with pytest.raises(ValueError, match=r"output\(x\) of OutputCut does not depend on x through autograd"):
        Network(OutputCut(), n=1, certificate=_goal(1))
    with pytest.raises(ValueError, match=r"velocity_to_input\(x, v\) of Steer does not depend on x through autograd"):
        Network(Steer(), n=1, certificate=_goal(1))


def test_check_graph_accepts_constant_and_smooth_functions():
    x = torch.randn(5, 3, dtype=DT)
    check_graph(lambda t: torch.ones_like(t), [x], "const")  # no graph, but nothing to differentiate
    check_graph(lambda t: torch.sin(t) * t.sum(-1, keepdim=True), [x], "smooth")
    with pytest.raises(ValueError, match="cut"):
        check_graph(lambda t: torch.sin(t).detach() + t, [x], "cut")


class Signed(Certificate):
    def V(self, x, y):
        return y[..., 0]


class Mixing(Certificate):
    def V(self, x, y):  # agent i's value reads everyone's first coordinate
        return 0.5 * (y * y).sum(-1) + 0.1 * y[..., 0].sum(-1, keepdim=True) ** 2


class CutV(Certificate):
    def V(self, x, y):
        return torch.tensor((0.5 * (y * y).sum(-1)).tolist(), dtype=y.dtype)


@pytest.mark.parametrize("cert, msg", [
    (Signed(), r"V\(x, y\) of Signed is negative"),
    (Mixing(), r"V\(x, y\) of Mixing: V_\d changes when only agent \d's state changes"),
    (CutV(), r"V\(x, y\) of CutV does not depend on x through autograd"),
])
def test_bad_certificates_are_rejected(cert, msg):
    with pytest.raises(ValueError, match=msg):
        Network(SingleIntegrator(2), n=3, certificate=cert)


class MeanField(Coupling):
    """Induced: every edge reads the mean of all sources (not edge-local)."""

    kind = "induced"

    def edges(self, x, y):
        B, n = x.shape[:2]
        src = torch.arange(n).roll(1)
        return EdgeIndex.from_pairs(src, torch.arange(n), B, n)

    def pair(self, x_dst, x_src, y_dst, y_src, edges):
        return y_src.mean(0, keepdim=True) - y_dst


class CutPair(MeanField):
    def pair(self, x_dst, x_src, y_dst, y_src, edges):
        return torch.tensor((y_src - y_dst).tolist(), dtype=y_dst.dtype)


def test_bad_couplings_are_rejected():
    with pytest.raises(ValueError, match=r"pair\(\) of .*MeanField.*: the effect on edge \d changes when only the"):
        Network(SingleIntegrator(2), n=4, couplings=[MeanField()], certificate=_goal(4))
    with pytest.raises(ValueError, match=r"pair\(\) of .*CutPair.* does not depend on x through autograd"):
        Network(SingleIntegrator(2), n=4, couplings=[CutPair()], certificate=_goal(4))


def test_builtin_pieces_pass_the_probes():
    Network(SingleIntegrator(2), n=5, couplings=[Repulsion(0.1, 0.5), Repulsion(0.1, 0.5, cutoff="smooth")],
            certificate=_goal(5))
    Network(DoubleIntegrator(2), n=3, couplings=[Formation(nx.path_graph(3), torch.zeros(3, 2), nodelist=[0, 1, 2])],
            certificate=LookaheadGoal(torch.zeros(3, 2, dtype=DT)))


# ----------------------------------------------------------------------------- double integrator
def _baseline(net):
    return HamiltonFilter(net, weights=torch.ones(net.n), dt=0.01, nominal=GoToGoal(), rule=RuleOptions(enabled=False))


def test_double_integrator_go_to_goal_settles():
    """The go-to baseline used to command accelerations equal to the velocity command: it
    overshot a goal at 1.0 to 2.04 and kept oscillating. It now tracks the velocity."""
    net = Network(DoubleIntegrator(2), n=1, certificate=LookaheadGoal(torch.tensor([[1.0, 0.0]]), tau=0.5))
    traj = simulate(_baseline(net), torch.zeros(1, 4, dtype=DT), steps=2000, progress=False)
    px = torch.as_tensor(traj.x).reshape(traj.x.shape[0], -1)[:, 0]
    assert float(px.max()) <= 1.0 + 1e-6
    assert abs(float(px[-1]) - 1.0) < 1e-6
    assert float(torch.as_tensor(traj.x).reshape(traj.x.shape[0], -1)[-1, 2:].abs().max()) < 1e-6


def test_double_integrator_formation_and_goal_velocities_add_up():
    """GoToGoal and a formation spring each command a velocity; a double integrator tracks
    their sum, so a team whose goals fit the formation settles at rest on its goals."""
    goals = torch.tensor([[0.0, 0.0], [1.0, 0.0]], dtype=DT)
    form = Formation(nx.Graph([(0, 1)]), goals, nodelist=[0, 1], gain=1.0)
    net = Network(DoubleIntegrator(2), n=2, couplings=[form], certificate=LookaheadGoal(goals, tau=0.5))
    x0 = torch.tensor([[0.0, 0.5, 0.0, 0.0], [1.0, -0.5, 0.0, 0.0]], dtype=DT)
    traj = simulate(_baseline(net), x0, steps=2000, progress=False)
    xT = torch.as_tensor(traj.x[-1]).reshape(2, 4)
    assert torch.allclose(xT[:, :2], goals, atol=1e-6)
    assert float(xT[:, 2:].abs().max()) < 1e-6
    # the coupling adds the part of velocity_to_input linear in its velocity: u_N / tau
    x = x0.unsqueeze(0)
    y = net.output(x)[0]
    u_N0 = (y[1] - y[0]) - (goals[1] - goals[0])
    acc = net.drift(x, net.edges(x))[0, :, 2:]
    assert torch.allclose(acc, torch.stack([u_N0, -u_N0]) / 0.25, rtol=1e-14, atol=1e-15)
