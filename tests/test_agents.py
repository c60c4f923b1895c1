"""User-defined agents, couplings and certificates; shape probing and validation messages.

The custom-dynamics example is the code of ``docs/custom_dynamics.md``, executed from the
file, so the documentation is tested.
"""
from __future__ import annotations

import math
import re
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from netalt.agents import Agent, DoubleIntegrator, SingleIntegrator, Unicycle
from netalt.certificates import LookaheadGoal, QuadraticGoal
from netalt.couplings import Formation, Repulsion
from netalt.network import Network
from support import assert_close_scaled, fd_terms

DT = torch.float64
DOC = Path(__file__).resolve().parents[1] / "docs" / "custom_dynamics.md"


# ----------------------------------------------------------------------------- FD reference
def assert_terms_match_fd(net, x, h=1e-5, rel=1e-6):
    """Rebuild every second-order term from central differences of F_i and G_i
    (``support.fd_terms``)."""
    edges = net.edges(x)
    t, ref, dF = fd_terms(net, x, edges, h)
    Bn, n, d = x.shape
    e = t.edges
    for name, want in ref.items():
        got = getattr(t, name)
        assert torch.isfinite(got).all(), name
        assert_close_scaled(got, want, name, rel=rel)
    # edge-locality: dF_i/dx_k = 0 unless k == i or k -> i is an edge
    allowed = torch.eye(n, dtype=torch.bool).unsqueeze(0).repeat(Bn, 1, 1)
    allowed[e.batch, e.dst, e.src] = True
    off = dF.abs().amax(-1)[~allowed]
    assert off.numel() == 0 or float(off.max()) < 1e-8
    return t


# ----------------------------------------------------------------------------- the doc example
def doc_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)


def run_doc() -> dict:
    ns: dict = {}
    for block in doc_blocks():
        exec(compile(block, str(DOC), "exec"), ns)
    return ns


def test_doc_agent_example_is_short():
    blocks = doc_blocks()
    agent_block = next(b for b in blocks if "(Agent)" in b)
    lines = [ln for ln in agent_block.strip().splitlines()]
    assert len(lines) < 20, f"the agent example has {len(lines)} lines"


def test_doc_examples_run_and_match_fd():
    ns = run_doc()
    net, x, terms = ns["net"], ns["x"], ns["terms"]
    assert terms.edges.num_edges > 0
    t = assert_terms_match_fd(net, x)
    assert torch.allclose(t.Lg2V, terms.Lg2V, rtol=0, atol=0)
    # the state-dependent gain gives L_g^2 V != k^2 I (the dg/dx part)
    k = 1 + 0.5 * torch.sin(x[0, :, 0])
    plain = k[:, None, None] ** 2 * torch.eye(2, dtype=DT)
    assert float((terms.Lg2V[0] - plain).abs().max()) > 1e-2
    # custom coupling + certificate
    net2, terms2 = ns["net2"], ns["terms2"]
    assert [(int(s), int(d)) for s, d in zip(terms2.edges.src, terms2.edges.dst)] == [(0, 1), (1, 2)]
    assert_terms_match_fd(net2, x)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 5), B=st.integers(1, 2))
def test_doc_agent_random_states(seed, n, B):
    ns = run_doc()
    gen = torch.Generator().manual_seed(seed)
    goals = torch.randn(n, 2, generator=gen, dtype=DT)
    net = Network(ns["WobblyIntegrator"](), n=n, couplings=[Repulsion(0.2, 1.5, cutoff="smooth")],
                  certificate=QuadraticGoal(goals))
    x = torch.rand(B, n, 2, generator=gen, dtype=DT) * 2
    d = (x[:, :, None] - x[:, None]).norm(dim=-1) + torch.eye(n) * 9
    if n > 1 and float(d.min()) < 0.1:
        x = x + torch.arange(n, dtype=DT)[None, :, None] * 0.3  # spread near-coincident agents
    assert_terms_match_fd(net, x)


def test_double_integrator_with_lookahead_goal():
    """Built-in relative-degree-two agent made relative degree one by LookaheadGoal."""
    gen = torch.Generator().manual_seed(5)
    goals = torch.randn(3, 2, generator=gen, dtype=DT)
    net = Network(DoubleIntegrator(2), n=3, couplings=[Repulsion(0.2, 2.0, cutoff="smooth")],
                  certificate=LookaheadGoal(goals, tau=0.5))
    x = torch.tensor([[[0.0, 0.0, 0.3, -0.1], [0.5, 0.2, -0.2, 0.1], [0.1, 0.7, 0.0, 0.4]]], dtype=DT)
    t = assert_terms_match_fd(net, x)
    assert float(t.LgV.abs().min()) > 0  # relative degree one
    assert torch.allclose(t.Lg2V, 0.25 * torch.eye(2, dtype=DT).expand(1, 3, 2, 2))  # tau^2 I


# ----------------------------------------------------------------------------- shape probing
class WrongShapeG(Agent):
    state_dim = input_dim = output_dim = 2

    def f(self, x):
        return torch.zeros_like(x)

    def g(self, x):
        return torch.ones_like(x)  # (N, d) instead of (N, d, m)


class GraphBreakingG(Agent):
    state_dim = input_dim = output_dim = 2

    def f(self, x):
        return torch.zeros_like(x)

    def g(self, x):  # copies numbers out of the autograd graph
        return torch.tensor([[[1 + 0.5 * math.sin(float(r[0])), 0.0], [0.0, 1.0]] for r in x], dtype=x.dtype)


class WrongOutput(Agent):
    state_dim, input_dim, output_dim = 3, 2, 2

    def f(self, x):
        return torch.zeros_like(x)

    def g(self, x):
        return torch.zeros(x.shape[0], 3, 2, dtype=x.dtype)

    def output(self, x):
        return x  # (N, 3), not (N, p) = (N, 2)


def _goals(n, p=2):
    return QuadraticGoal(torch.zeros(n, p, dtype=DT))


def test_wrong_shape_g_is_rejected_with_shapes():
    msg = r"Invalid shape for g\(x\) of WrongShapeG: got \(5, 2\), expected \(N, d, m\) = \(5, 2, 2\)"
    with pytest.raises(ValueError, match=msg):
        WrongShapeG().check()
    with pytest.raises(ValueError, match=msg):
        Network(WrongShapeG(), n=3, certificate=_goals(3))


@pytest.mark.filterwarnings("ignore:Converting a tensor")
def test_graph_breaking_g_is_rejected():
    with pytest.raises(ValueError, match=r"g\(x\) of GraphBreakingG does not depend on x through autograd"):
        Network(GraphBreakingG(), n=2, certificate=_goals(2))


def test_constant_g_without_graph_is_accepted():
    # SingleIntegrator's g is a constant expand(): no graph, but nothing to differentiate
    Network(SingleIntegrator(2), n=2, certificate=_goals(2))


def test_wrong_output_shape_is_rejected():
    with pytest.raises(ValueError, match=r"Invalid shape for output\(x\) of WrongOutput: got \(5, 3\)"):
        Network(WrongOutput(), n=2, certificate=_goals(2))


def test_mixed_output_dims_are_rejected():
    with pytest.raises(ValueError, match="must share output_dim"):
        Network([SingleIntegrator(3), Unicycle(0.1)], certificate=_goals(2))


@pytest.mark.parametrize("shape", [(4, 2), (3, 3), (2, 3, 3)])
def test_network_rejects_mismatched_goals(shape):
    with pytest.raises(ValueError, match=r"certificate goals have shape .* expected \(n, p\) = \(3, 2\)"):
        Network(SingleIntegrator(2), n=3, certificate=QuadraticGoal(torch.zeros(shape, dtype=DT)))


def test_network_rejects_bad_state_shape():
    net = Network(SingleIntegrator(2), n=3, certificate=_goals(3))
    with pytest.raises(ValueError, match=r"Invalid shape for x: got \(1, 3, 3\)"):
        net.check_state(torch.zeros(1, 3, 3))


@settings(max_examples=30, deadline=None)
@given(bad=st.one_of(st.floats(max_value=0.0), st.just(math.nan), st.just(math.inf)),
       field=st.sampled_from(["gamma", "delta"]))
def test_repulsion_rejects_nonpositive_parameters(bad, field):
    kwargs = {"gamma": 0.1, "delta": 0.5, field: bad}
    with pytest.raises(ValueError, match=f"Repulsion: {field} must be"):
        Repulsion(**kwargs)


def test_formation_rejects_bad_gain():
    import networkx as nx

    with pytest.raises(ValueError, match="Formation: gain"):
        Formation(nx.path_graph(3), torch.zeros(3, 2), gain=0.0)


class LyingConstantG(Agent):
    state_dim = input_dim = output_dim = 2

    def f(self, x):
        return torch.zeros_like(x)

    def g(self, x):
        return 2.0 * torch.eye(2, dtype=x.dtype).expand(x.shape[0], 2, 2)

    def constant_g(self):
        return torch.eye(2, dtype=torch.float64)


def test_constant_g_must_match_g():
    with pytest.raises(ValueError, match=r"g\(x\) of LyingConstantG differs from its constant_g\(\)"):
        Network(LyingConstantG(), n=2, certificate=_goals(2))
    # the built-in declarations are right, and netalt uses them
    for agent in (SingleIntegrator(3), DoubleIntegrator(2)):
        x = torch.randn(4, agent.state_dim, dtype=DT)
        assert torch.equal(agent.g(x), agent.constant_g().expand(4, -1, -1))
        assert Network(agent, n=4, certificate=_goals(4, agent.output_dim)).constant_g() is not None
    assert Network(Unicycle(0.1), n=2, certificate=_goals(2)).constant_g() is None
