"""The rk4 guard's local neighbour query (``integrators.LocalEdges``) gives the edges into
the redone agents that the team's own query gives, the same pairs in the same order, at
states near the step's start (candidates re-tested) and far from it (candidates found again),
for both cutoffs, with a second coupling of another kind, and the guarded step is unchanged."""
import math

import networkx as nx
import pytest
import torch

from netalt import Formation, Network, QuadraticGoal, Repulsion, SingleIntegrator, Unicycle
from netalt import integrators
from netalt.integrators import rk4
from netalt.local_edges import LocalEdges, edges_into

f64 = torch.float64


def _team(agent, n, seed, couplings):
    g = torch.Generator().manual_seed(seed)
    side = math.sqrt(n * math.pi * 0.5**2 / 3.0)
    pos = torch.rand(1, n, 2, generator=g, dtype=f64) * side
    x = pos if agent.state_dim == 2 else torch.cat([pos, 2 * math.pi * torch.rand(1, n, 1, generator=g, dtype=f64)], -1)
    net = Network(agent, n=n, couplings=couplings, certificate=QuadraticGoal(torch.zeros(n, 2, dtype=f64)))
    return net, x, g


def _same(a, b):
    return all(torch.equal(getattr(a, k), getattr(b, k)) for k in ("batch", "src", "dst")) and \
        (a.num_batch, a.num_agents) == (b.num_batch, b.num_agents)


@pytest.mark.parametrize("n", [300, 3000])  # candidates by K n distances, and by the grid search (K n > 2^16)
@pytest.mark.parametrize("cutoff", ["hard", "smooth"])
@pytest.mark.parametrize("agent", [SingleIntegrator(), Unicycle(0.1)], ids=["single", "unicycle"])
def test_local_edges_equal_the_team_query(agent, cutoff, n):
    graph = nx.DiGraph([(0, 1), (1, 0), (2, 5)])
    graph.add_nodes_from(range(n))
    couplings = [Repulsion(0.1, 0.5, cutoff=cutoff), Formation(graph, torch.zeros(n, 2, dtype=f64), nodelist=range(n))]
    net, x0, g = _team(agent, n, 3, couplings)
    active = torch.rand(1, n, generator=g) < 0.1
    local = LocalEdges(net, x0, active)
    checked = 0
    for scale in (0.0, 1e-3, 0.01, 0.02, 0.05, 0.2, 1.0, 3.0):  # within the candidates' margin, and far beyond it
        for _ in range(3):
            x = x0 + scale * torch.randn(x0.shape, generator=g, dtype=f64)
            got = local(x)
            want = [edges_into(e, active) for e in net.edges(x)]
            assert len(got) == len(want) == 2
            for a, b in zip(got, want):
                assert _same(a, b)
                checked += a.num_edges
    assert checked > 100  # the queries did find pairs


def test_guarded_step_unchanged_by_the_local_query(monkeypatch):
    """A team with close pairs (the guard redoes them): the step with the local query is the
    step with the team's query, bit for bit."""
    net, x, g = _team(Unicycle(0.1), 200, 5, [Repulsion(0.1, 0.5)])
    x = x.clone()
    x[0, 1, :2] = x[0, 0, :2] + 1e-3  # a close pair
    x[0, 7, :2] = x[0, 6, :2] + 3e-3
    u = 3 * torch.randn(1, 200, 2, generator=g, dtype=f64)
    guarded = []
    orig = integrators._guarded_step
    monkeypatch.setattr(integrators, "_guarded_step", lambda f, *a: guarded.append(1) or orig(f, *a))
    fast = rk4(net, x, u, 0.01)
    assert guarded  # the guard ran
    monkeypatch.setattr(integrators, "LocalEdges", None)  # the field falls back to the team's query
    monkeypatch.setattr(integrators._Field, "__init__", _field_without_local)
    plain = rk4(net, x, u, 0.01)
    assert torch.equal(fast, plain)


def _field_without_local(self, net, u, active=None, vel=None, pairs=None, x0=None):
    self.net, self.u, self.active, self.vel, self.pairs = net, u, active, vel, pairs
    self.sens = None
    self.local = None


@pytest.mark.parametrize("agent", [SingleIntegrator(), Unicycle(0.1)], ids=["single", "unicycle"])
def test_guard_starts_from_the_first_stage(agent, monkeypatch):
    """rk4 hands its first stage to the guard (``field.start``): in a batch of two scenarios
    with close pairs, it is the guard's own field at the step's start, bit for bit."""
    net, x, g = _team(agent, 200, 5, [Repulsion(0.1, 0.5)])
    x = torch.cat([x, x.flip(1)]).clone()
    x[:, 1, :2] = x[:, 0, :2] + 1e-3  # a close pair in each scenario
    x[1, 7, :2] = x[1, 6, :2] + 3e-3
    u = torch.randn(2, 200, net.m, generator=g, dtype=f64)
    seen = []
    orig = integrators._guarded_step

    def check(field, x0, dt):
        seen.append(torch.equal(field.start, field(x0)))
        return orig(field, x0, dt)

    monkeypatch.setattr(integrators, "_guarded_step", check)
    rk4(net, x, u, 0.01)
    assert seen == [True, True]
