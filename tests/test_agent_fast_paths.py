"""Opt-in fast paths of an agent against the plain path a user would write.

``Unicycle`` overrides :meth:`Agent.coupling_input` (its ``velocity_to_input`` is linear in
``v``, so the default's second evaluation at ``v = 0`` is skipped) and builds ``g`` as one
stack; :class:`PlainUnicycle` below is the same dynamics written plainly (nested stacks, the
default ``coupling_input``).  Every Lie term, the coupled drift, the induced command and the
derivatives through the terms (``create_graph``) must agree to 1e-10 relative.
"""
from __future__ import annotations

import math

import pytest
import torch

from netalt.agents import Agent, Unicycle
from netalt.certificates import QuadraticGoal
from netalt.couplings import Repulsion
from netalt.network import Network
from netalt.terms import lie_terms

DT = torch.float64


class PlainUnicycle(Agent):
    """The unicycle as a user would write it, with no override but ``velocity_to_input``."""

    state_dim, input_dim, output_dim = 3, 2, 2

    def __init__(self, lookahead: float):
        self.l = lookahead

    def f(self, x):
        return torch.zeros_like(x)

    def g(self, x):
        c, s = torch.cos(x[:, 2]), torch.sin(x[:, 2])
        z, o = torch.zeros_like(c), torch.ones_like(c)
        return torch.stack([torch.stack([c, z], -1), torch.stack([s, z], -1), torch.stack([z, o], -1)], -2)

    def output(self, x):
        return torch.stack([x[:, 0] + self.l * torch.cos(x[:, 2]), x[:, 1] + self.l * torch.sin(x[:, 2])], -1)

    def velocity_to_input(self, x, v):
        c, s = torch.cos(x[:, 2]), torch.sin(x[:, 2])
        return torch.stack([c * v[:, 0] + s * v[:, 1], (-s * v[:, 0] + c * v[:, 1]) / self.l], -1)


def _team(agent, n: int, B: int, seed: int):
    gen = torch.Generator().manual_seed(seed)
    side = math.sqrt(n * math.pi * 0.5**2 / 4.0)  # a few neighbours within 0.5 each
    x = torch.cat([torch.rand(B, n, 2, generator=gen, dtype=DT) * side,
                   (torch.rand(B, n, 1, generator=gen, dtype=DT) - 0.5) * 4 * math.pi], -1)
    goals = torch.rand(n, 2, generator=gen, dtype=DT) * side
    net = Network(agent, n=n, couplings=[Repulsion(0.1, 0.5)], certificate=QuadraticGoal(goals))
    return net, x


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max()) / max(1.0, float(b.abs().max()))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_unicycle_terms_match_the_plain_agent(seed):
    fast, x = _team(Unicycle(0.1), 24, 2, seed)
    plain, _ = _team(PlainUnicycle(0.1), 24, 2, seed)
    edges = fast.edges(x)
    assert edges[0].num_edges > 10  # the coupling terms are exercised
    a, b = lie_terms(fast, x, edges=edges), lie_terms(plain, x, edges=edges)
    for name in ("V", "LfV", "LgV", "Lf2V", "LgLfV", "LfLgV", "Lg2V", "cross_f", "cross_g", "fbar", "g"):
        assert _rel(getattr(a, name), getattr(b, name)) <= 1e-10, name
    u = torch.randn(x.shape[0], 24, 2, generator=torch.Generator().manual_seed(seed), dtype=DT)
    assert _rel(fast.xdot(x, u, edges), plain.xdot(x, u, edges)) <= 1e-10
    assert _rel(fast.induced_input(x, edges), plain.induced_input(x, edges)) <= 1e-10
    # xdot's single product g (u + u_N) against the drift plus g u, the two-product form
    assert _rel(fast.xdot(x, u, edges), fast.drift(x, edges) + fast.g_times(x, u)) <= 1e-12


def test_unicycle_terms_are_differentiated_like_the_plain_agent():
    fast, x = _team(Unicycle(0.2), 12, 1, 3)
    plain, _ = _team(PlainUnicycle(0.2), 12, 1, 3)
    edges = fast.edges(x)
    grads = []
    for net in (fast, plain):
        xg = x.clone().requires_grad_(True)
        t = lie_terms(net, xg, edges=edges, create_graph=True)
        loss = t.Lg2V.sum() + t.LfLgV.square().sum() + t.cross_g.sum() + t.Lf2V.sum()
        (gx,) = torch.autograd.grad(loss, xg)
        grads.append(gx)
    assert _rel(grads[0], grads[1]) <= 1e-10


def test_coupling_input_override_is_checked():
    class Wrong(Unicycle):
        def coupling_input(self, x, v):
            return 2.0 * self.velocity_to_input(x, v)

    with pytest.raises(ValueError, match="coupling_input.*differs"):
        Wrong(0.1).check()

    class Affine(Unicycle):  # velocity_to_input with an offset: the override must drop it
        def velocity_to_input(self, x, v):
            return super().velocity_to_input(x, v) + 1.0

    with pytest.raises(ValueError, match="coupling_input.*differs"):
        Affine(0.1).check()

    class Honest(Affine):
        def coupling_input(self, x, v):
            return Unicycle.velocity_to_input(self, x, v)

    Honest(0.1).check()
