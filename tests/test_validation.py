"""Bad input gets a clear error naming the field and the value (docs/reliability.md).

Complements tests/test_reliability.py (weights 0 / NaN, dt < 0, steps 0, x0 inf, box bounds
excluding 0, V of the wrong shape) and tests/test_agents.py (g of the wrong shape, a
graph-breaking g, output of the wrong shape, mixed output dims, goals of the wrong shape,
Repulsion gamma/delta, Formation gain).

Some bad inputs are accepted by the constructors and only rejected when the first step runs;
simulate then raises :class:`netalt.SimulationError` (a RuntimeError, with the partial
trajectory) whose message carries the original ValueError. Those tests say so.
"""
from __future__ import annotations

import json
import math
import os
import re

import networkx as nx
import numpy as np
import pytest
import torch

from netalt import (Agent, Certificate, Formation, HamiltonFilter, InputBounds, Network, QuadraticGoal, Repulsion,
                    RuleOptions, SimulationError, SingleIntegrator, Unicycle, simulate)
from netalt.qp import solve
from netalt.scenarios import ScenarioError, apply_overrides, build, validate_spec

DT = torch.float64
X0 = torch.tensor([[0.0, 0.0], [1.0, 0.0]], dtype=DT)


def _net(**kw):
    return Network(SingleIntegrator(), n=2, couplings=kw.pop("couplings", [Repulsion(0.1, 0.5)]),
                   certificate=kw.pop("cert", QuadraticGoal(-X0)))


def _filt(**kw):
    return HamiltonFilter(_net(), **(dict(weights=[1.0, 1.0], dt=0.01) | kw))


def _first_step_error(filt, match, x0=X0):
    """simulate raises SimulationError at step 0, its message carrying ``match``, and keeps the
    (empty) partial trajectory."""
    with pytest.raises(SimulationError, match=match) as info:
        simulate(filt, x0, steps=2)
    assert info.value.trajectory.T == 0 and info.value.trajectory.cut
    assert "error at step 0" in str(info.value)


# ----------------------------------------------------------------------------- user dynamics / certificates
class _Base(Agent):
    state_dim = input_dim = output_dim = 2

    def f(self, x):
        return torch.zeros_like(x)

    def g(self, x):
        return torch.eye(2, dtype=x.dtype).expand(x.shape[0], 2, 2)


class F32Drift(_Base):
    def f(self, x):
        return torch.zeros_like(x, dtype=torch.float32)


class WideDrift(_Base):
    def f(self, x):
        return torch.zeros(x.shape[0], 3, dtype=x.dtype)


class NumpyDrift(_Base):
    def f(self, x):
        return x.detach().numpy() * 0


class F32G(_Base):
    def g(self, x):
        return torch.eye(2, dtype=torch.float32).expand(x.shape[0], 2, 2)


class ZeroDim(_Base):
    state_dim = 0


@pytest.mark.parametrize("agent, match", [
    (F32Drift(), r"Invalid dtype for f\(x\) of F32Drift: got torch.float32, expected torch.float64"),
    (WideDrift(), r"Invalid shape for f\(x\) of WideDrift: got \(5, 3\), expected \(N, d\) = \(5, 2\)"),
    (NumpyDrift(), r"f\(x\) of NumpyDrift must return a torch.Tensor, got ndarray"),
    (F32G(), r"Invalid dtype for g\(x\) of F32G: got torch.float32, expected torch.float64"),
    (ZeroDim(), r"ZeroDim.state_dim must be a positive int, got 0"),
])
def test_bad_user_agent(agent, match):
    with pytest.raises(ValueError, match=match):
        Network(agent, n=2, certificate=QuadraticGoal(-X0))


class V32(QuadraticGoal):
    def V(self, x, y):
        return super().V(x, y).float()


class GoalFreeV32(Certificate):  # no goal_output(): not probed when the network is built
    def V(self, x, y):
        return (y * y).sum(-1).float()


class GoalFreeScalarV(Certificate):
    def V(self, x, y):
        return (y * y).sum()


def test_float32_V_rejected_when_network_is_built():
    with pytest.raises(ValueError, match=r"Invalid dtype for V\(x, y\) of V32: got torch.float32, expected torch.float64"):
        Network(SingleIntegrator(), n=2, certificate=V32(-X0))


@pytest.mark.parametrize("cert, match", [
    (GoalFreeV32(), r"Invalid dtype for V\(x, y\) of GoalFreeV32: got torch.float32"),
    (GoalFreeScalarV(), r"Invalid shape for V\(x, y\) of GoalFreeScalarV: got \(\), expected \(B, n\) = \(1, 2\)"),
])
def test_bad_goal_free_V_rejected_when_network_is_built(cert, match):
    # (These used to pass construction and fail at the first step; the certificate probe
    # now calls V when the Network is built, with or without goals.)
    with pytest.raises(ValueError, match=match):
        Network(SingleIntegrator(), n=2, certificate=cert)


# ----------------------------------------------------------------------------- non-finite data
def test_nan_state_rejected():
    x0 = torch.tensor([[0.0, 0.0], [float("nan"), 0.0]], dtype=DT)
    with pytest.raises(ValueError, match=r"x0 must be finite, got nan at scenario 0, agent 1, coordinate 0"):
        simulate(_filt(), x0, steps=1)


def test_nonfinite_u_init_rejected():
    with pytest.raises(ValueError, match="u_init must be finite"):
        simulate(_filt(), X0, steps=1, u_init=torch.full((2, 2), math.inf, dtype=DT))


def test_u_init_checked_the_same_by_simulate_and_rollout():
    from netalt.diff import rollout

    for run in (simulate, rollout):
        with pytest.raises(ValueError, match=r"u_init must broadcast to \(B, n, m\) = \(1, 2, 2\), got shape \(3,\)"):
            run(_filt(), X0, steps=1, u_init=torch.zeros(3, dtype=DT))
        with pytest.raises(ValueError, match="u_init must be finite"):
            run(_filt(), X0, steps=1, u_init=torch.tensor([math.nan, 0.0], dtype=DT))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nonfinite_goals_rejected(bad):
    with pytest.raises(ValueError, match=rf"goals must be finite, got {bad} at index \[1, 0\]"):
        QuadraticGoal([[0.0, 0.0], [bad, 0.0]])


@pytest.mark.parametrize("weights, match", [
    ([1.0, math.inf], r"weights must be finite, got \[1.0, inf\]"),
    ([1.0, -2.0], r"weights must be > 0 \(r_ij = w_j / w_i\), got -2.0"),
    ([-0.0, 1.0], r"weights must be > 0"),
    ([(0.0, [1.0, 1.0]), (1.0, [1.0, 0.0])], r"weights schedule entry at t=1.0 must be > 0"),
    ([(1.0, [1.0, 1.0]), (0.0, [1.0, 1.0])], r"weights schedule times must be increasing, got \[1.0, 0.0\]"),
])
def test_bad_weights_rejected(weights, match):
    with pytest.raises(ValueError, match=match):
        _filt(weights=weights)


def test_bad_weights_at_run_time():
    # a callable is only evaluated while running, and its size only checked against (B, n) then
    _first_step_error(_filt(weights=lambda t: [1.0, math.nan]), r"weights\(0.0\) must be finite, got \[1.0, nan\]")
    _first_step_error(_filt(weights=lambda t: [1.0, 2.0, 3.0]), r"weights of shape \(3,\) do not fit \(B, n\) = \(1, 2\)")
    # a batch of weights that does not match the batch of states
    _first_step_error(_filt(weights=[[1.0, 2.0]] * 3), r"weights of shape \(3, 2\) do not fit \(B, n\) = \(1, 2\)")


@pytest.mark.parametrize("weights, name", [
    ([1.0, 2.0, 3.0], r"weights: got \(3,\)"),
    ([[1.0, 2.0, 3.0]], r"weights: got \(1, 3\)"),
    ([(0.0, [1.0, 2.0]), (1.0, [1.0, 2.0, 3.0])], r"weights schedule entry at t=1.0: got \(3,\)"),
])
def test_weights_of_the_wrong_size_rejected_at_construction(weights, name):
    with pytest.raises(ValueError, match=r"Invalid shape for " + name + r", expected \(n,\), \(B, n\) or \(1,\) with n = 2 agents"):
        _filt(weights=weights)
    _filt(weights=[1.0, 2.0])  # the right size (and a scalar, and a batch) are accepted
    _filt(weights=3.0)
    _filt(weights=[[1.0, 2.0], [2.0, 1.0]])


# ----------------------------------------------------------------------------- dt, steps, gains
@pytest.mark.parametrize("dt", [0, 0.0, -1e-9, math.nan, math.inf, "0.01", None])
def test_bad_dt_rejected(dt):
    with pytest.raises(ValueError, match=r"dt must be a finite number > 0, got "):
        _filt(dt=dt)


@pytest.mark.parametrize("steps", [-1, 2.5, True, "3", None])
def test_bad_steps_rejected(steps):
    with pytest.raises(ValueError, match=r"steps must be an int >= 1, got "):
        simulate(_filt(), X0, steps=steps)


def test_bad_integrator_rejected():
    with pytest.raises(ValueError, match=r"integrator must be one of \['dopri5', 'euler', 'rk4'\], got 'rk5'"):
        simulate(_filt(), X0, steps=1, integrator="rk5")


@pytest.mark.parametrize("kw, match", [
    (dict(sigma1=-1.0), r"sigma1 must be >= 0 \(a linear class-K gain, Assumption 2\), got -1.0"),
    (dict(sigma2=-1e-12), r"sigma2 must be >= 0"),
    (dict(sigma2=[1.0, -0.5]), r"sigma2 must be >= 0 .*got \[1.0, -0.5\]"),
    (dict(sigma1=math.nan), r"sigma1 must be finite, got nan"),
    (dict(sigma2=math.inf), r"sigma2 must be finite, got inf"),
])
def test_bad_gains_rejected(kw, match):
    with pytest.raises(ValueError, match=match):
        QuadraticGoal(-X0, **kw)


def test_gains_of_the_wrong_size_rejected():
    with pytest.raises(ValueError, match=r"sigma1/sigma2 of shape \(3,\)/\(\) do not broadcast to \(B, n\) = \(1, 2\)"):
        simulate(HamiltonFilter(_net(cert=QuadraticGoal(-X0, sigma1=[1.0, 1.0, 1.0])), weights=[1, 1], dt=0.01), X0, steps=1)


# ----------------------------------------------------------------------------- misspelt options
_BASE = dict(agents=dict(initial=[[0.0, 0.0], [1.0, 0.0]], goals=[[1.0, 0.0], [0.0, 0.0]]), steps=2)


def _spec(**kw):
    spec = {k: (dict(v) if isinstance(v, dict) else v) for k, v in _BASE.items()}
    for k, v in kw.items():
        if isinstance(v, dict) and isinstance(spec.get(k), dict):
            spec[k].update(v)
        else:
            spec[k] = v
    return spec


@pytest.mark.parametrize("spec, match", [
    (_spec(stepz=3), r"unknown key 'stepz'; did you mean 'steps'\?"),
    (_spec(rule=dict(quadratik=True)), r"unknown key rule.'quadratik'; did you mean 'quadratic'\?"),
    (_spec(rule=dict(order="secnd")), r"rule.order must be one of \('second', 'first'\), got 'secnd'; did you mean 'second'\?"),
    (_spec(rule=dict(rate="backwards")), r"rule.rate .* got 'backwards'; did you mean 'backward'\?"),
    (_spec(rule=dict(accounting="in-out")), r"rule.accounting .* got 'in-out'; did you mean 'in_out'\?"),
    (_spec(rule=dict(quadratic="yes")), r"rule.quadratic must be true or false, got 'yes'"),
    (_spec(solver="qpht"), r"solver must be one of \['auto', 'exact', 'qpth'\], got 'qpht'; did you mean 'qpth'\?"),
    (_spec(integrator="rk5"), r"integrator must be one of \['dopri5', 'euler', 'rk4'\], got 'rk5'; did you mean 'rk4'\?"),
    (_spec(bounds=dict(kind="norm", raduis=1.0)), r"unknown key bounds.'raduis'; did you mean 'radius'\?"),
    (_spec(couplings=[dict(type="repulsoin")]), r"couplings\[0\].type must be one of .*got 'repulsoin'; did you mean 'repulsion'\?"),
    (_spec(couplings=[dict(type="repulsion", gama=0.1)]), r"unknown key couplings\[0\].'gama'; did you mean 'gamma'\?"),
    (_spec(agents=dict(typ="unicycle")), r"unknown key agents.'typ'; did you mean 'type'\?"),
    (_spec(agents=dict(type="unicyle")), r"agents.type must be one of .*got 'unicyle'; did you mean 'unicycle'\?"),
    (_spec(dt=0), r"dt must be a finite number > 0, got 0"),
    (_spec(dt=True), r"dt must be a finite number > 0, got True"),
    (_spec(steps=0), r"steps must be an integer >= 1, got 0"),
    (apply_overrides(_spec(), ["rule.quadratc=false"]), r"unknown key rule.'quadratc'; did you mean 'quadratic'\?"),
])
def test_validate_spec_names_field_and_suggests(spec, match):
    with pytest.raises(ScenarioError, match=match):
        validate_spec(spec)


@pytest.mark.parametrize("spec, match", [
    (_spec(bounds=dict(kind="nrom", radius=1.0)), r"bounds.kind .*got 'nrom'.*did you mean 'norm'\?"),
    (_spec(certificate=dict(sigma1=-1)), r"sigma1 must be >= 0"),
    (_spec(agents=dict(weights=[1.0, 0.0])), r"weights must be > 0"),
    (_spec(agents=dict(weights=[1.0, math.nan])), r"weights must be finite"),
    (_spec(agents=dict(initial=[[0.0, math.nan], [1.0, 0.0]])), r"agents.initial must be finite"),
    (_spec(agents=dict(goals=[[0.0, math.inf], [1.0, 0.0]])), r"agents.goals must be finite"),
    (_spec(agents=dict(goals=[[0.0, 0.0]])), r"agents.goals has 1 rows but agents.initial has 2"),
    (_spec(couplings=[dict(type="formation", edges=[[0, 0]])]), r"graph has self-loops at nodes: \[0\]"),
    (_spec(couplings=[dict(type="formation", edges=[[0, 5]])]), r"couplings\[0\].edges\[0\] = \[0, 5\]: agent index 5 is not in 0..1"),
    (_spec(couplings=[dict(type="formation", edges=[[0, 1]], offsets=[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])]),
     r"Invalid shape for Formation offsets: got \(2, 3\), expected \(n, p\) = \(2, 2\)"),
    (_spec(bounds=dict(kind="box", lower=[0.1, -1.0], upper=[1.0, 1.0])), r"bounds exclude u = 0"),
])
def test_build_names_field(spec, match):
    with pytest.raises(ScenarioError, match=match):
        build(spec)


@pytest.mark.parametrize("kw, match", [
    (dict(order="secnod"), r"rule.order must be one of \('second', 'first'\), got 'secnod'; did you mean 'second'\?"),
    (dict(rate="nominl"), r"did you mean 'nominal'\?"),
    (dict(accounting="ot"), r"rule.accounting .* got 'ot'; did you mean 'out'\?"),
    (dict(quadratic=1), r"rule.quadratic must be true or false, got 1"),
    (dict(enabled="no"), r"rule.enabled must be true or false, got 'no'"),
])
def test_rule_options_suggest(kw, match):
    with pytest.raises(ValueError, match=match):
        RuleOptions(**kw)


@pytest.mark.parametrize("kw, match", [
    (dict(kind="nrom", radius=1.0), r"Invalid value for bounds.kind: got 'nrom', .*did you mean 'norm'\?"),
    (dict(kind="bx", lower=-1, upper=1), r"did you mean 'box'\?"),
    (dict(kind="box", lower=-1), r"bounds.kind='box' requires both bounds.lower and bounds.upper"),
    (dict(kind="norm"), r"bounds.kind='norm' requires bounds.radius"),
    (dict(kind="none", radius=1.0), r"bounds.kind='none' takes no lower/upper/radius"),
])
def test_input_bounds_kind(kw, match):
    with pytest.raises(ValueError, match=match):
        InputBounds(**kw)


def test_solver_name_suggestion_in_qp_layer():
    with pytest.raises(ValueError, match=r"Invalid value for solver: got 'exakt', .*did you mean 'exact'\?"):
        solve(torch.zeros(1, 2, 2), torch.zeros(1, 2), torch.zeros(1), torch.zeros(1, 2), solver="exakt")


def test_solver_name_in_filter_rejected_at_construction():
    """HamiltonFilter checks ``solver`` itself (not only the QP layer at the first step)."""
    with pytest.raises(ValueError, match=r"Invalid value for solver: got 'exakt', expected one of "
                                         r"\('exact', 'qpth', 'auto'\); did you mean 'exact'\?"):
        _filt(solver="exakt")


@pytest.mark.parametrize("solver", ["gurobi", None, 3])
def test_solver_name_without_close_match_rejected(solver):
    with pytest.raises(ValueError, match=r"Invalid value for solver: got .*expected one of \('exact'") as info:
        _filt(solver=solver)
    assert "did you mean" not in str(info.value)


def test_objective_name_rejected():
    with pytest.raises(ValueError, match=r"objective must be one of \('track', 'min_norm', 'inclusive'\), got 'trak'"):
        _filt(objective="trak")


def test_exact_solver_takes_non_scalar_H():
    """Unicycles have H != h I: solver='exact' (interior point) solves them; no error."""
    from netalt.simulate import simulate

    x0 = torch.tensor([[0.0, 0.0, 0.3], [1.0, 0.0, 2.0]], dtype=DT)
    net = Network(Unicycle(0.1), n=2, certificate=QuadraticGoal(torch.tensor([[1.0, 1.0], [-1.0, 0.5]], dtype=DT)))
    tr = simulate(HamiltonFilter(net, weights=[1, 1], dt=0.01, solver="exact"), x0, steps=3)
    assert tr.T == 3 and (tr.steps["solver"] == 0).all() and (tr.steps["fallback"] == 0).all()


@pytest.mark.parametrize("kw, match", [
    (dict(cutoff="smoth"), r"Repulsion: cutoff must be 'hard' or 'smooth', got 'smoth'"),
    (dict(eps=math.nan), r"Repulsion: eps must be a finite number >= 0, got nan"),
    (dict(eps=-1.0), r"Repulsion: eps must be a finite number >= 0, got -1.0"),
])
def test_repulsion_options(kw, match):
    with pytest.raises(ValueError, match=match):
        Repulsion(0.1, 0.5, **kw)


@pytest.mark.parametrize("lookahead", [0.0, -0.1, math.nan])
def test_unicycle_lookahead(lookahead):
    with pytest.raises(ValueError, match=r"Unicycle: lookahead must be a number > 0, got "):
        Unicycle(lookahead)


# ----------------------------------------------------------------------------- graphs
@pytest.mark.parametrize("graph, nodelist, n, match", [
    (nx.Graph([(0, 0), (0, 1)]), None, 2, r"graph has self-loops at nodes: \[0\]"),
    (nx.DiGraph([("a", "a"), ("a", "b")]), ["a", "b"], 2, r"graph has self-loops at nodes: \['a'\]"),
    (nx.Graph([(0, 1), (1, 7)]), None, 2, r"graph nodes not in nodelist: \[7\]"),
    (nx.Graph([("a", "b"), ("b", "c")]), ["a", "b"], 2, r"graph nodes not in nodelist: \['c'\]"),
    (nx.Graph([(0, 1)]), [0, 1], 3, r"Formation: nodelist has 2 nodes but offsets has 3 rows"),
    (nx.Graph([(0, 1)]), [0, 0], 2, r"nodelist has duplicated entries: \[0\]"),
])
def test_formation_graph_rejected(graph, nodelist, n, match):
    with pytest.raises(ValueError, match=match):
        Formation(graph, torch.zeros(n, 2, dtype=DT), nodelist=nodelist)


@pytest.mark.parametrize("offsets, match", [
    ([[0.0, 0.0], [0.0, math.nan]], r"Formation: offsets must be finite"),
    ([0.0, 0.0], r"Formation: offsets must have shape \(n, p\), got \(2,\)"),
])
def test_formation_offsets_rejected(offsets, match):
    with pytest.raises(ValueError, match=match):
        Formation(nx.Graph([(0, 1)]), offsets)


def test_formation_for_another_team_size_rejected_at_construction():
    # Network asks every coupling whether it fits the team (Coupling.check) when it is built
    with pytest.raises(ValueError, match=r"Formation was built for n = 2 agents, the network has 3"):
        Network(SingleIntegrator(), n=3, couplings=[Formation(nx.path_graph(2), torch.zeros(2, 2))],
                certificate=QuadraticGoal(torch.zeros(3, 2)))


def test_formation_offsets_of_the_wrong_width_named():
    with pytest.raises(ValueError, match=r"Invalid shape for Formation offsets: got \(2, 3\), expected \(n, p\) = \(2, 2\)"):
        Network(SingleIntegrator(), n=2, couplings=[Formation(nx.path_graph(2), torch.zeros(2, 3))],
                certificate=QuadraticGoal(torch.zeros(2, 2)))


def test_formation_offsets_of_the_wrong_width_named_at_first_step_outside_a_network():
    """A Formation evaluated without a Network (which would check it at construction) checks at ``edges``."""
    form = Formation(nx.path_graph(2), torch.zeros(2, 3))
    x = torch.zeros(1, 2, 2, dtype=DT)
    with pytest.raises(ValueError, match=r"Invalid shape for Formation offsets: got \(2, 3\), expected \(n, p\) = \(2, 2\)"):
        form.edges(x, x)
    assert form.edges(x, torch.zeros(1, 2, 3, dtype=DT)).src.numel() == 2


# ----------------------------------------------------------------------------- input bounds
@pytest.mark.parametrize("lower, upper", [([-1.0, -1.0], [1.0, -0.1]), ([1.0, -1.0], [2.0, 1.0])])
def test_box_excluding_zero_rejected(lower, upper):
    with pytest.raises(ValueError, match=r"bounds exclude u = 0 \(lower=.*upper=.*\)"):
        _filt(bounds=InputBounds("box", lower=lower, upper=upper))


def test_degenerate_box_containing_only_zero_accepted():
    tr = simulate(_filt(bounds=InputBounds("box", lower=[0.0, 0.0], upper=[0.0, 0.0])), X0, steps=2)
    assert (tr.steps["u"] == 0).all() and not tr.cut


@pytest.mark.parametrize("bounds, match", [
    (InputBounds("norm", radius=-1.0), r"Invalid value for bounds.radius: radius\[0\] = -1.0, expected > 0 \(an empty ball excludes u = 0"),
    (InputBounds("norm", radius=0.0), r"Invalid value for bounds.radius: radius\[0\] = 0.0, expected > 0"),
    (InputBounds("norm", radius=[1.0, -2.0]), r"Invalid value for bounds.radius: radius\[1\] = -2.0, expected > 0"),
    (InputBounds("norm", radius=math.nan), r"Invalid value for bounds.radius: non-finite entry nan"),
    (InputBounds("norm", radius=math.inf), r"Invalid value for bounds.radius: non-finite entry inf"),
    (InputBounds("box", lower=[math.nan, -1.0], upper=[1.0, 1.0]), r"Invalid value for bounds.lower: non-finite entry nan at index \(0,\)"),
    (InputBounds("box", lower=[-1.0, -1.0], upper=[1.0, math.inf]), r"Invalid value for bounds.upper: non-finite entry inf at index \(1,\)"),
])
def test_bad_bounds_rejected_at_construction(bounds, match):
    with pytest.raises(ValueError, match=match):
        _filt(bounds=bounds)


def test_bounds_of_the_wrong_shape_rejected_at_first_step():
    # the batch size (N = B * n agents) is known only at the first step
    _first_step_error(_filt(bounds=InputBounds("box", lower=[-1.0] * 3, upper=[1.0] * 3)),
                      r"Invalid shape for bounds.lower: got \(3,\), not broadcastable to \(N, m\) = \(2, 2\)")


def test_bounds_not_an_inputbounds_rejected():
    with pytest.raises(TypeError, match=r"Invalid type for bounds: got dict, expected InputBounds"):
        _filt(bounds=dict(kind="norm", radius=1.0))


# ----------------------------------------------------------------------------- CLI: bad input is exit 2 with the field named
from netalt.cli import main as cli_main  # noqa: E402
from support import cli_run_rejected  # noqa: E402

_RUN_CASES = [
    # (scenario, overrides, a regex the one-line message must match: field and value)
    ("swap2", ["bounds.radius=\"x\""], r"bounds.radius must be a numeric array, got 'x'"),
    ("swap2", ["bounds.kind=\"box\"", "bounds.radius=null", "bounds.lower=\"a\"", "bounds.upper=1"], r"bounds.lower must be a numeric array, got 'a'"),
    ("swap2", ["agents.weights=[\"a\",1]"], r"agents.weights must be a numeric array .*\['a', 1\]"),
    ("swap2", ["agents.weights={\"a\":1}"], r"agents.weights must be a numeric array, got \{'a': 1\}"),
    ("swap2", ["agents.weights=[1e308,1e308]"], r"agents.weights must be in \[1e-150, 1e\+150\] .*got \[1e\+308, 1e\+308\]"),
    ("swap2", ["nominal.gain=\"x\""], r"nominal.gain must be a number, got 'x'"),
    ("swap2", ["agents.groups=\"x\""], r"agents.groups must be a list of tables .*got 'x'"),
    ("swap2", ["agents.groups=[\"x\"]"], r"agents.groups\[0\] must be a table .*got 'x'"),
    ("swap2", ["agents.groups=[{\"type\": \"unicycle\", \"count\": 0}]"], r"agents.groups\[0\].count must be an integer >= 1, got 0"),
    ("swap2", ["couplings.5.gamma=1"], r"'couplings.5.gamma' in --set .*couplings has 1 entries, index 5 is out of range"),
    ("swap2", ["dt.x=1"], r"'dt.x' in --set .*dt is 0.01, not a table or a list"),
    ("swap2", ["couplings.0.gamma.x=1"], r"couplings.0.gamma is 0.1, not a table or a list"),
    ("swap2", ["couplings.a=1"], r"couplings is a list, 'a' is not an index"),
    ("swap2", ["certificate.sigma1=[1,2,3]"], r"certificate.sigma1 must have one entry per agent \(n = 2\).*got 3 entries"),
    ("swap2", ["certificate.type=\"lookahead\""], r"certificate.type = 'lookahead' needs agents whose state is \(position, velocity\).*SingleIntegrator has state_dim 2, output_dim 2"),
    ("platoon", ["certificate.speeds=[1,2]"], r"certificate.speeds must have one entry per agent \(n = 4\), got 2 entries: \[1, 2\]"),
    ("formation-chain", ["couplings.0.edges=[[0]]"], r"couplings\[0\].edges\[0\] must be a pair \[src, dst\] of agent indices, got \[0\]"),
    ("formation-chain", ["couplings.0.directed=\"yes\""], r"couplings\[0\].directed must be true or false, got 'yes'"),
    ("swap2", ["colors=[\"notacolor\",\"red\"]"], r"colors\[0\] is not a matplotlib colour: 'notacolor'"),
    ("swap2", ["colors=\"red\""], r"colors must be a list of matplotlib colours, one per agent, got 'red'"),
    ("swap2", ["arrive_tol=\"x\""], r"arrive_tol must be a finite number > 0, got 'x'"),
    ("swap2", ["arrive_tol=-1"], r"arrive_tol must be a finite number > 0, got -1"),
    ("swap2", ["arrive_tol=NaN"], r"arrive_tol must be a finite number > 0, got nan"),
    ("swap2", ["dt=1e-300"], r"dt must be >= 1e-09 .*got 1e-300"),
    ("swap2", ["steps=1e20"], r"steps must be an integer >= 1, got 1e\+20"),
    ("swap2", ["steps=9000000000000000000"], r"steps must be <= 10000000 .*got 9000000000000000000"),
    ("swap2", ["seed=-1"], r"seed must be an integer >= 0, got -1"),
    ("swap2", ["name=[1]"], r"name must be a string, got \[1\]"),
    ("swap2", ["agents.lookahead=\"x\""], r"agents.lookahead must be a finite number > 0, got 'x'"),
    ("swap2", ["couplings.0.gamma=\"x\""], r"couplings\[0\].gamma must be a number, got 'x'"),
    ("swap2", ["couplings.0.cutoff=3"], r"couplings\[0\].cutoff must be a string, got 3"),
    ("swap2", ["nominal.type=\"clf\"", "nominal.gain=2"], r"unknown key nominal.'gain' \(allowed: \['eps'\]\)"),
    ("swap2", ["agents.type=\"mypkg_does_not_exist:Robot\""], r"agents.type = 'mypkg_does_not_exist:Robot': cannot import module"),
    ("swap2", ["bounds.kind=\"norm\"", "bounds.radius=[1,1,1]"], r"bounds.radius must have one entry per agent \(n = 2\)"),
    ("swap2", ["agents.weights=[[0, [1, 1]], [0, [1, 2]]]"], r"agents.weights schedule times must be increasing, got 0.0 after 0.0"),
    ("swap2", ["rule.team=\"everyone\""], r"rule.team"),
    # found by scripts/fuzz_cli.py (seeds 1233, 1655): NumPy read "1.0" as a number, torch did not
    ("swap2-weighted", ["agents.weights.0=\"1.0\""], r"agents.weights must be a numeric array, got strings in \['1.0', 10.0\]"),
    # found by scripts/fuzz_cli.py (seeds 101594, 200043): finite but huge coordinates overflowed the rule's rows
    ("swap8-weighted", ["agents.goals.6.1=1e308"], r"agents.goals must have entries of magnitude <= 1e\+100 .*got 1e\+308"),
    ("swap8", ["agents.initial.3.1=7e299"], r"agents.initial must have entries of magnitude <= 1e\+100 .*got 7e\+299"),
    ("swap8", ["agents.jitter=1e300"], r"agents.jitter must be <= 1e\+100 .*got 1e\+300"),
    ("platoon", ["certificate.speeds.1=1e301"], r"certificate.speeds must have entries of magnitude <= 1e\+100"),
    ("swap8", ["certificate.sigma2=1e308"], r"certificate.sigma2 must be <= 1e\+50 .*got 1e\+308"),  # seed 105179
    # found by scripts/fuzz_cli.py (seed 200581): failed at step 0 with the run started
    ("platoon-equal", ["bounds.upper=[]"], r"bounds.upper of shape \(0,\) does not fit the team: expected one number, \(m,\) = \(1,\) or \(n, m\) = \(4, 1\)"),
    ("swap2", ["bounds.kind=\"box\"", "bounds.radius=null", "bounds.lower=[-1, -1, -1]", "bounds.upper=1"], r"bounds.lower of shape \(3,\) does not fit"),
]


@pytest.mark.parametrize("scenario, sets, match", _RUN_CASES, ids=[" ".join(c[1]) for c in _RUN_CASES])
def test_cli_bad_input_exit_2_with_field_named(scenario, sets, match, tmp_path, capsys):
    """Each of these used to end in a traceback or was accepted (issue 12, classes 5 and 6)."""
    line = cli_run_rejected(scenario, sets, tmp_path / "o", capsys)
    assert line.startswith("netalt: error: ") and re.search(match, line), line
    assert not (tmp_path / "o").exists()  # rejected before anything was written


def _toml(tmp_path, text):
    f = tmp_path / "s.toml"
    f.write_text(text)
    return str(f)


def _err(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("netalt: error: "), err
    return err[0]


def test_out_that_is_a_file(tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    assert cli_main(["run", "swap2", "--out", str(tmp_path / "f"), "--quiet", "--set", "steps=2"]) == 2
    assert "is a file, expected a folder" in _err(capsys)
    assert cli_main(["sweep", _toml(tmp_path, 'base = "swap2"\n[set]\nsteps = 2\n'), "--out", str(tmp_path / "f"), "--quiet"]) == 2
    assert "is a file, expected a folder" in _err(capsys)


@pytest.mark.skipif(not os.path.isdir("/sys/kernel"), reason="needs a read-only /sys (Linux)")
def test_out_that_cannot_be_written(capsys):
    # /sys refuses new folders even to root (chmod does not stop root, so no tmp_path trick)
    assert cli_main(["run", "swap2", "--out", "/sys/netalt-out", "--quiet", "--set", "steps=2"]) == 2
    assert re.search(r"--out '/sys/netalt-out' is not a writable folder: ", _err(capsys))


def test_disk_full_mid_run_leaves_no_temp_file(tmp_path, capsys, monkeypatch):
    """A full disk: one-line message, exit 1, no ``.tmp.npz`` left behind."""
    real = np.savez_compressed

    def full(path, **arrays):
        with open(path, "wb") as fh:  # a partial file, as a full disk leaves it
            fh.write(b"PK\x03\x04partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez_compressed", full)
    out = tmp_path / "o"
    assert cli_main(["run", "swap2", "--out", str(out), "--quiet", "--no-figures", "--set", "steps=2"]) == 1
    line = _err(capsys)
    assert "cannot write the outputs" in line and "No space left on device" in line, line
    assert sorted(p.name for p in out.iterdir()) == []
    monkeypatch.setattr(np, "savez_compressed", real)


def test_scenario_path_that_is_a_folder_or_binary(tmp_path, capsys):
    assert cli_main(["run", str(tmp_path), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "is a folder, expected a .toml file" in _err(capsys)
    b = tmp_path / "b.toml"
    b.write_bytes(bytes(range(256)) * 4)
    assert cli_main(["run", str(b), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "is not a text (UTF-8 TOML) file" in _err(capsys)
    assert cli_main(["sweep", str(tmp_path), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "is a folder" in _err(capsys)


def test_metrics_json_is_strict_json(tmp_path, monkeypatch):
    """A non-finite metric is written as null (json.dump wrote 'Infinity' / 'NaN', which is not JSON)."""
    import netalt.metrics
    import netalt.runner

    real = netalt.metrics.compute_metrics

    def with_nonfinite(traj, **kw):
        m = real(traj, **kw)
        m.update(max_sum_w_phi2=math.inf, detour=[math.nan, 0.1])
        return m

    monkeypatch.setattr(netalt.runner, "compute_metrics", with_nonfinite)
    out = tmp_path / "o"
    assert cli_main(["run", "swap2", "--out", str(out), "--quiet", "--no-figures", "--set", "steps=3"]) == 0

    def strict(c):
        raise ValueError(f"not JSON: {c}")

    m = json.loads((out / "metrics.json").read_text(), parse_constant=strict)
    assert m["max_sum_w_phi2"] is None and m["detour"] == [None, 0.1]
    assert not [p.name for p in out.iterdir() if p.name.startswith(".tmp") or p.name.endswith(".tmp.npz")]


# ----------------------------------------------------------------------------- --resume compares the request
def _run(out, *sets, resume=False):
    argv = ["run", "swap2", "--out", str(out), "--quiet", "--no-figures"] + (["--resume"] if resume else [])
    for s in sets:
        argv += ["--set", s]
    return cli_main(argv)


def test_resume_refuses_another_scenario(tmp_path, capsys):
    out = tmp_path / "o"
    assert _run(out, "steps=20") == 0
    capsys.readouterr()
    assert _run(out, "steps=20", "dt=0.02", resume=True) == 2
    assert re.search(r"--resume: the run saved in .* was made with another scenario \(dt: saved 0.01, requested 0.02\)", _err(capsys))
    assert cli_main(["run", "swap8-weighted", "--out", str(out), "--quiet", "--no-figures", "--resume"]) == 2
    assert re.search(r"another scenario \(.*name: saved 'swap2', requested 'swap8-weighted'", _err(capsys))
    assert _run(out, "steps=10", resume=True) == 2
    assert "has 20 steps, more than the requested steps = 10" in _err(capsys)
    from netalt import Trajectory

    assert Trajectory.load(out / "trajectory.npz").T == 20  # refused: nothing rewritten


def test_resume_with_more_steps_extends_the_run(tmp_path):
    """``--resume --set steps=30`` on a 12-step run continues to 30 steps, equal to a 30-step run."""
    from netalt import Trajectory

    a, b = tmp_path / "a", tmp_path / "b"
    assert _run(a, "steps=12") == 0
    assert _run(a, "steps=30", resume=True) == 0
    assert _run(b, "steps=30") == 0
    ta, tb = Trajectory.load(a / "trajectory.npz"), Trajectory.load(b / "trajectory.npz")
    assert ta.T == 30
    np.testing.assert_array_equal(ta.x, tb.x)
    np.testing.assert_array_equal(ta.t, tb.t)


def test_resume_from_a_corrupt_trajectory(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "trajectory.npz").write_bytes(b"PK\x03\x04 not really a zip")
    assert _run(out, "steps=5", resume=True) == 2
    assert re.search(r"--resume: '.*trajectory.npz' is not a readable trajectory \(.*\); remove it or run without --resume", _err(capsys))


# ----------------------------------------------------------------------------- sweeps
def test_sweep_bad_grid_point_after_the_first_is_named_before_anything_runs(tmp_path, capsys):
    f = _toml(tmp_path, 'base = "swap2"\n[set]\nsteps = 3\n[grid]\n"agents.weights.1" = [1.0, 10.0, "x"]\n')
    out = tmp_path / "o"
    assert cli_main(["sweep", f, "--out", str(out), "--quiet"]) == 2
    assert re.search(r"grid point 2 \(agents.weights.1 = 'x', seed = 0\): agents.weights must be a numeric array", _err(capsys))
    assert not out.exists()
    # a point that only the built objects reject (a start of the wrong size) is named too
    f = _toml(tmp_path, 'base = "swap2"\n[set]\nsteps = 3\n[grid]\n"agents.initial.1" = [[1.0, 0.0], [1.0, 0.0, 0.0]]\n')
    assert cli_main(["sweep", f, "--out", str(out), "--quiet"]) == 2
    assert re.search(r"grid point 1 \(agents.initial.1 = \[1.0, 0.0, 0.0\], seed = 0\): agents.initial", _err(capsys))


@pytest.mark.parametrize("where", ["file", "cli"])
def test_sweep_chunk_zero(tmp_path, capsys, where):
    f = _toml(tmp_path, 'base = "swap2"\n' + ("chunk = 0\n" if where == "file" else "") + '[set]\nsteps = 3\n')
    argv = ["sweep", f, "--out", str(tmp_path / "o"), "--quiet"] + (["--chunk", "0"] if where == "cli" else [])
    assert cli_main(argv) == 2
    assert "chunk must be an integer >= 1, got 0" in _err(capsys)


def test_sweep_resume_refuses_another_sweep(tmp_path, capsys):
    out = tmp_path / "o"
    f1 = _toml(tmp_path, 'base = "swap2"\n[set]\nsteps = 3\n[grid]\n"agents.weights.1" = [1.0, 10.0]\n')
    assert cli_main(["sweep", f1, "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    f2 = _toml(tmp_path, 'base = "swap2"\n[set]\nsteps = 3\n[grid]\n"agents.weights.1" = [1.0, 100.0]\n')
    assert cli_main(["sweep", f2, "--out", str(out), "--quiet", "--resume"]) == 2
    assert re.search(r"--resume: .* holds another sweep \(its grid differ", _err(capsys))


def test_sweep_over_per_agent_bounds_broadcasts(tmp_path):
    """A batch with per-agent radii (and the platoon's per-rider box) used to fail at step 0."""
    from netalt.sweep import sweep

    base = apply_overrides(_spec(), ["bounds.kind=\"norm\"", "bounds.radius=[0.5, 1.0]", "steps=3", "agents.weights=[1, 1]"])
    rows = sweep(base, {"agents.weights.1": [1.0, 10.0]}, progress=False)
    assert len(rows) == 2
    one = build(apply_overrides(base, ["agents.weights.1=10.0"]))
    tr = simulate(one.filter, one.x0, steps=3, progress=False)
    from netalt.metrics import compute_metrics

    assert rows[1]["detour_1"] == pytest.approx(compute_metrics(tr)["detour"][1], rel=1e-12)


@pytest.mark.parametrize("tol", [math.nan, -1e-9, math.inf, "1e-9", None, 0, -0.0])
def test_theorem_tol_rejected(tol):
    """theorem_tol = NaN used to switch the Theorem 1 check off (every comparison False)."""
    with pytest.raises(ValueError, match=r"theorem_tol must be a finite number > 0, got "):
        simulate(_filt(), X0, steps=1, theorem_tol=tol)


@pytest.mark.parametrize("bad", [1e-300, 1e-160, 1e200, 0.0, -1.0, float("nan"), float("inf"), True, "2"])
def test_horizon_whose_square_is_not_a_normal_float_is_refused(bad):
    """The look-ahead terms scale by 2 / horizon^2: horizon = 1e-300 used to fail at step 0
    with a ZeroDivisionError (scripts/fuzz_api.py --case 52565); it is refused at construction."""
    from netalt import HamiltonFilter, Network, QuadraticGoal, SingleIntegrator

    net = Network(SingleIntegrator(), n=2, certificate=QuadraticGoal(torch.zeros(2, 2, dtype=torch.float64)))
    with pytest.raises(ValueError, match="horizon must be"):
        HamiltonFilter(net, weights=[1.0, 1.0], dt=0.01, horizon=bad)
    HamiltonFilter(net, weights=[1.0, 1.0], dt=0.01, horizon=1.5e-154)  # the smallest accepted
