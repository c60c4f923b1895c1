"""Integrators: the guarded rk4 near a singular field (issue 12: two agents 1e-9 apart jumped to
+-1.7e5 in one step of the 1/r repelling field) against the exact solution; dopri5 against it."""
import math

import numpy as np
import pytest
import torch

from netalt import HamiltonFilter, InputBounds, Network, QuadraticGoal, Repulsion, SingleIntegrator, simulate
from netalt import integrators
from netalt.integrators import dopri5, euler, rk4
from netalt.local_edges import edges_into
from netalt.scenarios import apply_overrides, build, get_builtin

f64 = torch.float64
GAMMA = 0.1


def _pair(r0):
    """Two single integrators ``r0`` apart along a diagonal, the repelling field only (u = 0).
    Exact: ``r(t)^2 = r0^2 + 4 gamma t`` (each moves at ``gamma / r`` away from the other) while
    ``r < Delta``, with the midpoint and the direction fixed."""
    net = Network(SingleIntegrator(), n=2, couplings=[Repulsion(gamma=GAMMA, delta=0.5)],
                  certificate=QuadraticGoal(torch.zeros(2, 2, dtype=f64)))
    e = torch.tensor([0.6, 0.8], dtype=f64)
    c = torch.tensor([0.3, -0.2], dtype=f64)
    x = torch.stack([c + 0.5 * r0 * e, c - 0.5 * r0 * e])[None]
    return net, x, torch.zeros(1, 2, 2, dtype=f64), e, c


@pytest.mark.parametrize("r0", [1e-9, 1e-6, 1e-3, 0.05])
@pytest.mark.parametrize("step", [rk4, dopri5], ids=["rk4", "dopri5"])
def test_separation_matches_the_exact_solution(step, r0):
    dt = 0.01
    net, x, u, e, c = _pair(r0)
    xn = step(net, x, u, dt)[0]
    r = math.sqrt(r0 ** 2 + 4 * GAMMA * dt)
    # Far from the singularity rk4 is the classical step, with its truncation error (~1e-4 at
    # r0 = 0.05, where dt gamma / r0^2 = 0.4); near it, the guard's substeps, whose local error
    # is held below GUARD_RTOL of the gap (the integrator dopri5: 1e-9 of |x|).
    rtol = 1e-3 if (step is rk4 and r0 >= 0.05) else integrators.GUARD_RTOL if step is rk4 else 1e-7
    np.testing.assert_allclose(xn[0] - xn[1], r * e, rtol=rtol, atol=1e-12)
    np.testing.assert_allclose(0.5 * (xn[0] + xn[1]), c, rtol=0, atol=1e-12)


def test_plain_rk4_jumps_over_the_singularity():
    """What the guard is for: the unguarded classical step lands orders of magnitude too far."""
    net, x, u, e, c = _pair(1e-9)
    dt = 0.01
    k1 = net.xdot(x, u)
    k2 = net.xdot(x + 0.5 * dt * k1, u)
    k3 = net.xdot(x + 0.5 * dt * k2, u)
    k4 = net.xdot(x + dt * k3, u)
    plain = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert float((plain[0, 0] - plain[0, 1]).norm()) > 1e3


def test_guard_is_silent_on_smooth_runs(monkeypatch):
    """swap8-weighted (repulsion, 8 agents crossing): rk4 never hands a step to dopri5, so runs
    are the classical rk4 bit for bit."""
    calls = []
    real = integrators.dopri5
    monkeypatch.setattr(integrators, "dopri5", lambda *a, **k: calls.append(1) or real(*a, **k))
    b = build(apply_overrides(get_builtin("swap8-weighted"), ["steps=300"]))
    traj = simulate(b.filter, b.x0, steps=300, progress=False)
    assert not traj.cut and calls == []


def test_near_coincident_agents_in_a_run_stay_sane():
    """Issue 12: two agents 1e-9 apart, |u| <= 1 on the filtered input (``bounds_on="input"``,
    the issue's case). One step now separates them by the exact field's amount (plus at most
    2 |u| dt), instead of +-1.7e5."""
    x0 = torch.tensor([[0.0, 0.0], [1e-9, 0.0]], dtype=f64)
    net = Network(SingleIntegrator(), n=2, couplings=[Repulsion(gamma=GAMMA, delta=0.5)],
                  certificate=QuadraticGoal(torch.tensor([[1.0, 0.0], [-1.0, 0.0]], dtype=f64)))
    filt = HamiltonFilter(net, weights=[1.0, 1.0], dt=0.01, bounds=InputBounds("norm", radius=1.0),
                          bounds_on="input")
    traj = simulate(filt, x0, steps=20, progress=False)
    assert not traj.cut and not traj.health.any()
    r1 = float(np.linalg.norm(traj.x[1, 0, 0] - traj.x[1, 0, 1]))
    assert abs(r1 - math.sqrt(4 * GAMMA * 0.01)) <= 2 * 0.01 + 1e-9
    assert np.abs(traj.x).max() < 2


def test_dopri5_gives_up_loudly():
    net, x, u, e, c = _pair(1e-9)
    with pytest.raises(RuntimeError, match="substeps"):
        dopri5(net, x, u, 0.01, max_substeps=3)


def test_euler_is_unchanged():
    net, x, u, e, c = _pair(0.1)
    np.testing.assert_array_equal(euler(net, x, u, 0.01), x + 0.01 * net.xdot(x, u))


def _held_pair(r0, a):
    """Two agents ``r0`` apart on the x axis, each pushed towards the other at speed ``a``
    (the held input), in the ``1/r`` field: ``r' = 2 gamma / r - 2 a``, a stiff stable
    equilibrium at ``r* = gamma / a`` with eigenvalue ``-2 a^2 / gamma``."""
    net, _, _, _, _ = _pair(r0)
    x = torch.tensor([[[0.0, 0.0], [r0, 0.0]]], dtype=f64)
    u = torch.tensor([[[a, 0.0], [-a, 0.0]]], dtype=f64)
    return net, x, u


def test_stiff_step_settles_on_the_exact_equilibrium():
    """Bounds on the command hold u = v - u_N(x_k), which cancels the field at x_k: the
    explicit substeps stall (stability limit h ~ 1e-17) and the implicit ones take over.
    After one step of 0.01 (1e15 time constants) the exact solution sits on r* = gamma / a;
    the classical step and the explicit substeps alone cannot get there."""
    for r0, rstar in [(1e-9, 1.25e-9), (1e-9, 0.8e-9), (1e-6, 2e-6)]:
        net, x, u = _held_pair(r0, GAMMA / rstar)
        xn = rk4(net, x, u, 0.01)[0]
        r = float(xn[1, 0] - xn[0, 0])
        assert abs(r - rstar) <= integrators.IMPLICIT_RTOL * rstar, (r0, rstar, r)
        assert abs(float(xn[:, 1].abs().max())) == 0.0 and abs(float(xn[:, 0].sum()) - r0) <= 1e-3 * rstar
        with pytest.raises(RuntimeError, match="substeps"):
            dopri5(net, x, u, 0.01)


def test_guard_redoes_only_the_scenarios_in_trouble():
    """A batch of a near-coincident pair and a far one: the far scenario gets the classical
    RK4 step bit for bit (its result does not depend on its batch companion)."""
    net, x1, u1, _, _ = _pair(1e-9)
    _, x2, u2, _, _ = _pair(0.3)
    both = rk4(net, torch.cat([x1, x2]), torch.cat([u1, u2]), 0.01)
    alone = rk4(net, x2, u2, 0.01)
    assert torch.equal(both[1], alone[0])
    np.testing.assert_allclose(float((both[0, 0] - both[0, 1]).norm()), math.sqrt(1e-18 + 4 * GAMMA * 0.01),
                               rtol=integrators.GUARD_RTOL)


def _command_bounded_pair(offset):
    """Two single integrators, agent 1 at ``offset`` from agent 0, their goals swapped across
    (1, 0) and (-1, 0), the default bounds on the command ``|u + u_N| <= 1``."""
    x0 = torch.tensor([[0.0, 0.0], list(offset)], dtype=f64)
    net = Network(SingleIntegrator(), n=2, couplings=[Repulsion(gamma=GAMMA, delta=0.5)],
                  certificate=QuadraticGoal(torch.tensor([[1.0, 0.0], [-1.0, 0.0]], dtype=f64)))
    return HamiltonFilter(net, weights=[1.0, 1.0], dt=0.01, bounds=InputBounds("norm", radius=1.0)), x0


def _moves_by_the_held_command(traj, steps, dt=0.01):
    """The first ``steps`` steps of a single integrator move by ``dt`` times their recorded
    command (commands in the ball throughout)."""
    dx = np.diff(traj.x[: steps + 1, 0], axis=0)
    np.testing.assert_allclose(dx, dt * traj.steps["command"][:steps, 0], rtol=0, atol=1e-15)
    assert np.linalg.norm(traj.steps["command"], axis=-1).max() <= 1 + 1e-9


def test_near_coincident_agents_with_command_bounds():
    """The issue's pair 1e-9 apart with the default bounds on the command u + u_N (|u + u_N| <=
    1): the guard holds the bounded command over the step, so each agent moves by dt times a
    command in the ball; the run is not cut and nothing blows up. (With u held instead, the field
    it cancelled at x_k pinned the pair in a stiff equilibrium at 1e-9, a command of 0 instead
    of the filter's; a bounded command cannot keep a pair at 1e-9 apart: barriers do that.)"""
    filt, x0 = _command_bounded_pair((1e-9, 0.0))
    traj = simulate(filt, x0, steps=5, progress=False)
    assert not traj.cut and not traj.health.any()
    _moves_by_the_held_command(traj, 5)
    assert np.abs(traj.x).max() < 1e-6


def test_pair_offset_across_the_goal_line_is_not_flung_apart():
    """Campaign finding: a pair 1e-3 apart across the line between their goals, bounds on the
    command (|u + u_N| <= 1). The held input u = v - u_N(x_k) (|u| = 100) cancelled the field at
    x_k only: as the goal commands moved the pair sideways the field faded and the held u pushed
    them through each other, 1.97 apart after one step of 0.01 (each agent 0.99, under the
    monitor's one-step limit L_x = 2; the exact flow of that held-u ODE, not an integration
    error). The guard now holds the bounded command over that step (dt * command); later steps,
    the pair apart, are classical ones."""
    filt, x0 = _command_bounded_pair((0.0, 1e-3))
    traj = simulate(filt, x0, steps=10, progress=False)
    assert not traj.cut and not traj.health.any()
    _moves_by_the_held_command(traj, 1)
    assert np.abs(np.diff(traj.x[:, 0], axis=0)).max() <= 0.01 + 1e-12  # was 0.987 at step 0


def test_the_old_jump_was_the_exact_flow_of_the_held_input():
    """What the held input did over the step (an independent integration by dopri5 at 1e-9 of
    the held-u field): the pair ends ~1.97 apart. The step that holds the command does not."""
    filt, x0 = _command_bounded_pair((0.0, 1e-3))
    out = filt(x0[None], torch.zeros(1, 2, 2, dtype=f64))
    exact = dopri5(filt.net, x0[None], out.u.detach(), 0.01)
    assert float((exact[0, 0] - exact[0, 1]).norm()) > 1.9
    held = rk4(filt.net, x0[None], out.u.detach(), 0.01, command=out.command.detach())
    np.testing.assert_allclose(held, x0[None] + 0.01 * out.command.detach(), rtol=0, atol=1e-15)


def test_guard_redoes_only_the_agents_in_trouble():
    """A near-coincident pair inside a team of 40: only the pair (and whoever interacts with it)
    takes the substeps; every other agent keeps its classical RK4 step bit for bit, and the pair
    separates by the field's exact amount, give or take what the held inputs add."""
    n, r0, dt = 40, 1e-9, 0.01
    g = torch.Generator().manual_seed(3)
    far = torch.rand(n - 2, 2, generator=g, dtype=f64) * 20 + 5  # far from the pair (Delta = 0.5)
    e = torch.tensor([0.6, 0.8], dtype=f64)
    x = torch.cat([torch.stack([0.5 * r0 * e, -0.5 * r0 * e]), far])[None]
    net = Network(SingleIntegrator(), n=n, couplings=[Repulsion(gamma=GAMMA, delta=0.5)],
                  certificate=QuadraticGoal(torch.zeros(n, 2, dtype=f64)))
    u = torch.randn(1, n, 2, generator=g, dtype=f64) * 0.1
    k1 = net.xdot(x, u)
    k2 = net.xdot(x + 0.5 * dt * k1, u)
    k3 = net.xdot(x + 0.5 * dt * k2, u)
    k4 = net.xdot(x + dt * k3, u)
    classical = x + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    xn = rk4(net, x, u, dt)
    lonely = [i for i in range(2, n) if float((far[i - 2:i - 1] - far).norm(dim=-1).sort().values[1]) > 0.5]
    assert len(lonely) > 20
    assert torch.equal(xn[0, lonely], classical[0, lonely])
    r = float((xn[0, 0] - xn[0, 1]).norm())  # the field's separation, give or take the held inputs
    assert abs(r - math.sqrt(r0 ** 2 + 4 * GAMMA * dt)) <= dt * float((u[0, 0] - u[0, 1]).norm()) + 1e-9


def test_implicit_path_where_the_field_does_not_depend_on_x():
    """Campaign finding (fuzz_dynamics family 601): an implicit substep on agents with no
    neighbour in range asked autograd for the derivative of a field with no graph
    (RuntimeError: element 0 of tensors does not require grad). Now J = 0: the step is x + dt u."""
    net, x, u, e, c = _pair(2.0)  # 2 apart, Delta = 0.5: no interaction
    u = torch.tensor([[[0.1, 0.0], [0.0, -0.2]]], dtype=f64)
    np.testing.assert_allclose(integrators.implicit_euler(net, x, u, 0.01), x + 0.01 * u, rtol=0, atol=1e-15)


def test_guard_that_cannot_finish_keeps_the_classical_step_and_the_monitor_judges_it(monkeypatch):
    """06c721f: where the guard's substeps cannot cover the step, rk4 warns and keeps the
    classical step; that fallback is not trusted blindly: the run-health monitor sees the
    absurd jump over the 1/r field (the plain step's 1e3 separation) and cuts the run."""
    def stalled(field, x, dt):
        raise RuntimeError("implicit_euler: 2000 substeps did not cover dt")

    monkeypatch.setattr(integrators, "_guarded_step", stalled)
    net, x, u, e, c = _pair(1e-9)
    with pytest.warns(RuntimeWarning, match="rk4 guard: implicit_euler"):
        xn = rk4(net, x, u, 0.01)
    assert float((xn[0, 0] - xn[0, 1]).norm()) > 1e3  # the classical step, as the plain test shows
    x0 = torch.tensor([[0.0, 0.0], [1e-9, 0.0]], dtype=f64)
    net = Network(SingleIntegrator(), n=2, couplings=[Repulsion(gamma=GAMMA, delta=0.5)],
                  certificate=QuadraticGoal(torch.tensor([[1.0, 0.0], [-1.0, 0.0]], dtype=f64)))
    filt = HamiltonFilter(net, weights=[1.0, 1.0], dt=0.01, bounds=InputBounds("norm", radius=1.0),
                          bounds_on="input")
    with pytest.warns(RuntimeWarning):
        traj = simulate(filt, x0, steps=20, progress=False)
    assert traj.cut and traj.health.any()


def test_nearest_neighbour_of_the_agents_in_doubt_only():
    """The guard asks the nearest-neighbour distance of the agents whose stages disagree only
    (``only=``, the edges of the step's first stage): the same distances as over the whole
    team for those agents, inf for the others, and a brute-force check of the whole team."""
    g = torch.Generator().manual_seed(4)
    n = 60
    x = torch.rand(2, n, 2, generator=g, dtype=f64) * 3.0
    net = Network(SingleIntegrator(), n=n, couplings=[Repulsion(gamma=GAMMA, delta=0.5)],
                  certificate=QuadraticGoal(torch.zeros(n, 2, dtype=f64)))
    full = integrators._nearest_neighbour(net, x)
    dist = (x[:, :, None] - x[:, None]).norm(dim=-1) + torch.eye(n, dtype=f64) * 1e9
    brute = torch.where(dist <= 0.5, dist, torch.full_like(dist, float("inf"))).amin(-1)
    torch.testing.assert_close(full, brute, rtol=1e-15, atol=0)
    only = torch.rand(2, n, generator=g) < 0.2
    part = integrators._nearest_neighbour(net, x, net.edges(x), only=only)
    assert torch.isfinite(full[only]).sum() > 5
    assert torch.equal(part[only], full[only]) and bool(torch.isinf(part[~only]).all())


def _mixed_team():
    """Single integrators and unicycles with repulsion and a formation, a close pair inside."""
    import networkx as nx

    from netalt import Formation, Unicycle

    g = torch.Generator().manual_seed(7)
    n = 12
    x = torch.cat([torch.rand(1, n, 2, generator=g, dtype=f64) * 1.5, torch.randn(1, n, 1, generator=g, dtype=f64)], -1)
    x[0, :6, 2] = 0.0
    x[0, 1, :2] = x[0, 0, :2] + 1e-6
    net = Network([(SingleIntegrator(), 6), (Unicycle(0.1), 6)],
                  couplings=[Repulsion(gamma=GAMMA, delta=0.5),
                             Formation(nx.cycle_graph(n), torch.zeros(n, 2, dtype=f64), nodelist=list(range(n)), gain=0.2)],
                  certificate=QuadraticGoal(torch.zeros(n, 2, dtype=f64)))
    u = torch.randn(1, n, 2, generator=g, dtype=f64) * 0.1
    active = torch.zeros(1, n, dtype=torch.bool)
    active[0, [0, 1, 2, 7]] = True
    return net, x, u, active


def test_guard_field_sums_the_edges_into_its_agents_only():
    """The guard's field sums the couplings over the edges into the agents it redoes: their
    slopes are those of the whole team's xdot bit for bit, the others move at their velocity;
    its Jacobian (one batched backward pass) is autograd's dense Jacobian of that field."""
    net, x, u, active = _mixed_team()
    vel = torch.randn(x.shape, generator=torch.Generator().manual_seed(1), dtype=f64)
    field = integrators._Field(net, u, active, vel)
    full = net.xdot(x, u)
    assert sum(e.num_edges for e in net.edges(x)) > 2 * sum(edges_into(e, active).num_edges for e in net.edges(x))
    assert torch.equal(field(x), torch.where(active.unsqueeze(-1), full, vel))
    idx = field.entries(x)
    f, J = integrators._slope_and_jacobian(field, x, idx)
    assert torch.equal(f, field(x).reshape(-1))
    dense = torch.autograd.functional.jacobian(lambda z: field(z).reshape(-1), x).reshape(f.numel(), -1)
    assert float(J.abs().max()) > 1.0  # the close pair's 1/r^2 entries
    torch.testing.assert_close(J, dense[idx][:, idx], rtol=1e-12, atol=1e-12)


def test_rule_off_command_of_a_pair_1e_12_apart_stays_in_U():
    """Campaign finding (fuzz_dynamics family 92065, rule disabled, |u + u_N| <= 0.148): with the
    pair 1e-12 apart (|u_N| = 6e10) the recorded command was u + u_N recomputed from u = v - c,
    2e-6 (relative) outside U; and the guard holds that command. It is v itself now, as with
    the rule on."""
    from netalt import RuleOptions

    x0 = torch.tensor([[[0.0, 0.0], [1e-12, 0.0]]], dtype=f64)
    net = Network(SingleIntegrator(), n=2, couplings=[Repulsion(gamma=0.0613, delta=1.19)],
                  certificate=QuadraticGoal(torch.tensor([[1.0, 0.3], [-1.0, 0.2]], dtype=f64)))
    r = 0.14805006783302685
    for rule in (RuleOptions(enabled=False), RuleOptions()):
        filt = HamiltonFilter(net, weights=[1.0, 1.0], dt=0.02, bounds=InputBounds("norm", radius=r), rule=rule)
        out = filt(x0, torch.zeros(1, 2, 2, dtype=f64))
        assert float(out.command.norm(dim=-1).max()) <= r * (1 + 1e-12)
        traj = simulate(filt, x0, steps=2, progress=False)
        assert np.linalg.norm(traj.steps["command"], axis=-1).max() <= r * (1 + 1e-12)
        assert np.abs(np.diff(traj.x[:2, 0], axis=0)).max() <= 0.02 * r * (1 + 1e-9)
