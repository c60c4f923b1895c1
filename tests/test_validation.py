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

import math

import networkx as nx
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
def test_bad_goal_free_V_rejected_at_first_step(cert, match):
    filt = HamiltonFilter(Network(SingleIntegrator(), n=2, certificate=cert), weights=[1.0, 1.0], dt=0.01)
    _first_step_error(filt, match)


# ----------------------------------------------------------------------------- non-finite data
def test_nan_state_rejected():
    x0 = torch.tensor([[0.0, 0.0], [float("nan"), 0.0]], dtype=DT)
    with pytest.raises(ValueError, match=r"x0 must be finite, got nan at scenario 0, agent 1, coordinate 0"):
        simulate(_filt(), x0, steps=1)


def test_nonfinite_u_init_rejected():
    with pytest.raises(ValueError, match="u_init must be finite"):
        simulate(_filt(), X0, steps=1, u_init=torch.full((2, 2), math.inf, dtype=DT))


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
    with pytest.raises(ValueError, match=r"integrator must be one of \['euler', 'rk4'\], got 'rk5'"):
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
    (_spec(integrator="rk5"), r"integrator must be one of \['euler', 'rk4'\], got 'rk5'; did you mean 'rk4'\?"),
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
    with pytest.raises(ValueError, match=r"objective must be 'track' or 'min_norm', got 'trak'"):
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
