"""The second campaign's dynamics fuzz (scripts/fuzz_dynamics.py), bounded for CI: a few small
families pass every invariant, and each invariant can fail (it is not an identity)."""
from __future__ import annotations

import importlib.util
import pathlib
import sys

import numpy as np
import pytest
import torch

from netalt import HamiltonFilter, InputBounds, Network, QuadraticGoal, SingleIntegrator, simulate
from netalt.barriers import PairwiseDistance

_ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(_ROOT / "scripts"))
_spec = importlib.util.spec_from_file_location("netalt_fuzz_dynamics", _ROOT / "scripts" / "fuzz_dynamics.py")
fd = importlib.util.module_from_spec(_spec)
sys.modules["netalt_fuzz_dynamics"] = fd
_spec.loader.exec_module(fd)

F64 = torch.float64


def _small(seed, **over):
    fam = fd.draw_family(seed)
    fam.update(B=min(fam["B"], 4), steps=min(fam["steps"], 4), **over)
    return fam


@pytest.mark.parametrize("seed", [0, 1, 2, 5])
def test_small_families_pass(seed):
    """Bounded replay of campaign families (4 scenarios, at most 4 steps each)."""
    rows = fd.run_family(_small(seed))
    bad = [r for r in rows if r["status"] != "pass"]
    assert not bad, bad[:2]
    assert sum(r["qp_checked"] for r in rows) > 0 or not fd.draw_family(seed)["rule"]["enabled"]


def test_every_axis_is_drawn():
    """The families cover every agent type, bounds kind and placement, solver, rule mode and
    barriers on/off (the categories of the campaign's counts)."""
    seen = {}
    for s in range(120):
        for axis, val in fd._category(fd.draw_family(s)).items():
            seen.setdefault(axis, set()).add(val)
    assert seen["team"] == {"si", "uni", "di", "mixed"}
    assert seen["solver"] == {"exact", "auto", "qpth"}
    assert seen["rule"] == {"off", "paper", "options", "team"}
    assert seen["barriers"] == {"on", "off"}
    assert {b.split("/")[0] for b in seen["bounds"]} == {"none", "box", "norm"}


def test_per_agent_bounds_in_a_batch_equal_single_runs():
    """Per-agent box bounds (n, m) on a batch of 3 scenarios: each scenario's inputs equal its
    own single run (the batch failed at step 0: bounds not broadcastable to (B n, m))."""
    n = 3
    goals = torch.tensor([[[2.0, 0.0], [0.0, 2.0], [-2.0, -1.0]]], dtype=F64).repeat(3, 1, 1) * torch.tensor([1.0, 0.5, -1.0], dtype=F64)[:, None, None]
    x0 = torch.zeros(3, n, 2, dtype=F64) + torch.tensor([0.0, 0.3, -0.2], dtype=F64)[:, None, None]
    lo = -torch.tensor([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]], dtype=F64)
    bounds = InputBounds("box", lower=lo, upper=-lo)

    def run(g, x):
        net = Network(SingleIntegrator(), n=n, certificate=QuadraticGoal(g))
        return simulate(HamiltonFilter(net, weights=[1.0, 2.0, 3.0], dt=0.05, bounds=bounds), x, steps=4, progress=False)

    batch = run(goals, x0)
    assert not batch.cut
    for b in range(3):
        single = run(goals[b : b + 1], x0[b : b + 1])
        np.testing.assert_allclose(batch.steps["u"][:, b], single.steps["u"][:, 0], rtol=0, atol=1e-12)
    assert (np.abs(batch.steps["u"]) <= np.abs(lo.numpy()) + 1e-12).all()


def _family_of(filt, n, B, steps, barrier=None):
    return dict(seed=0, n=n, B=B, steps=steps, barrier=barrier, bounds=dict(kind=filt.bounds.kind),
                rule=dict(enabled=True))


def test_invariants_can_fail():
    """An unmonitored blow-up (x' = 20 x + u) is an unbounded state; inputs outside U are
    caught; a barrier distance that the run never kept is caught."""
    from test_health import UNSTABLE, _run

    traj = _run({**UNSTABLE, "steps": 100}, health=False)

    class F:  # what check_scenario reads of the filter
        bounds_on, rule, scales = "input", type("R", (), {"enabled": False})(), []

    errs, _ = fd.check_scenario(dict(barrier=None), F(), traj, 0, dict(kind="none"))
    assert any("unbounded state" in e or "finite divergence" in e for e in errs), errs
    errs, _ = fd.check_scenario(dict(barrier=None), F(), traj, 0, dict(kind="norm", radius=[1e-9]))
    assert any("outside U" in e for e in errs), errs

    net = Network(SingleIntegrator(), n=2, certificate=QuadraticGoal(torch.tensor([[1.0, 0.0], [-1.0, 0.0]], dtype=F64)))
    x0 = torch.tensor([[-1.0, 0.0], [1.0, 0.0]], dtype=F64)
    swap = simulate(HamiltonFilter(net, weights=[1.0, 1.0], dt=0.05), x0, steps=30, progress=False)
    swap.steps["barrier_violated"] = np.zeros((swap.T, 1, 2), dtype=bool)
    F.net = net
    errs = fd._check_barrier(dict(barrier=dict(distance=0.5)), F(), swap, 0, swap.T, {})
    assert errs and "closest approach" in errs[0]
    held = simulate(HamiltonFilter(net, weights=[1.0, 1.0], dt=0.05, barriers=[PairwiseDistance(0.5, alpha1=5.0)]),
                    x0, steps=30, progress=False)
    assert fd._check_barrier(dict(barrier=dict(distance=0.5)), F(), held, 0, held.T, {}) == []


def test_guarded_step_of_a_scenario_does_not_depend_on_its_batch():
    """Two scenarios of a batch whose pairs need the rk4 guard at different substep sizes (1e-6
    and 1e-2 apart, bounds on the command): each scenario equals its own single run. The guard
    shared one substep size and one stall test across the batch, and the healthy 1e-2 pair
    ended 7e-5 away from its single run (found by the dynamics fuzz's batch check, family 30002)."""
    from netalt import Repulsion

    goals = torch.tensor([[[1.0, 0.3], [-1.0, 0.2]]], dtype=F64).repeat(2, 1, 1)
    x0 = torch.tensor([[[0.0, 0.0], [1e-6, 0.0]], [[0.0, 0.0], [1e-2, 0.0]]], dtype=F64)

    def run(g, x):
        net = Network(SingleIntegrator(), n=2, couplings=[Repulsion(0.1, 0.5)], certificate=QuadraticGoal(g))
        filt = HamiltonFilter(net, weights=[1.0, 2.0], dt=0.01, bounds=InputBounds("norm", radius=1.0))
        return simulate(filt, x, steps=3, progress=False)

    batch = run(goals, x0)
    healthy = run(goals[1:], x0[1:])
    assert not healthy.cut
    np.testing.assert_allclose(batch.x[:, 1], healthy.x[:, 0], rtol=0, atol=1e-12)
    # The 1e-6 pair was a saddle of the held input u = v - u_N(x_k) and was cut by run health;
    # with the bounded command held over the guarded step it moves by dt v and runs on.
    alone = run(goals[:1], x0[:1])
    assert not alone.cut and not batch.meta.get("scenario_cuts")
    np.testing.assert_allclose(batch.x[:, 0], alone.x[:, 0], rtol=0, atol=1e-12)


def _held_unicycle(x, v, w, l, dt):
    """Look-ahead point of a unicycle ``(px, py, theta)`` after ``(v, w)`` held over ``dt``,
    in closed form (the arc of radius ``v / w``)."""
    px, py, th = x
    th1 = th + w * dt
    if abs(w) > 1e-12:
        px, py = px + v / w * (np.sin(th1) - np.sin(th)), py - v / w * (np.cos(th1) - np.cos(th))
    else:
        px, py = px + v * dt * np.cos(th), py + v * dt * np.sin(th)
    return np.array([px + l * np.cos(th1), py + l * np.sin(th1)])


def test_turn_allowance_bounds_the_exact_arc():
    """The look-ahead point's deviation from the straight line along its sampled velocity, for
    (v, omega) held over dt (the exact arc), is within turn_allowance's per-agent bound, and the
    bound is tight to second order for small turns."""
    rng = np.random.default_rng(0)
    for _ in range(300):
        x = np.array([*rng.uniform(-1, 1, 2), rng.uniform(-np.pi, np.pi)])
        v, w, l, dt = rng.uniform(-3, 3), 10 ** rng.uniform(-2, 2) * rng.choice([-1, 1]), rng.uniform(0.05, 0.3), 0.05
        y0 = x[:2] + l * np.array([np.cos(x[2]), np.sin(x[2])])
        ydot = np.array([np.cos(x[2]) * v - l * np.sin(x[2]) * w, np.sin(x[2]) * v + l * np.cos(x[2]) * w])
        dev = np.linalg.norm(_held_unicycle(x, v, w, l, dt) - y0 - dt * ydot)
        traj = type("T", (), {"steps": {"command": np.array([[[[v, w], [0.0, 0.0]]]])}})()
        bound = fd.turn_allowance(dict(team="uni", dt=dt, lookahead=l), traj, 0, 1)
        assert dev <= bound * (1 + 1e-9) + 1e-15
        if abs(w) * dt < 0.05:
            assert dev >= 0.9 * bound  # |dev| = s |w| dt^2 / 2 + O(dt^3)
    single = fd.turn_allowance(dict(team="si", dt=dt, lookahead=l), traj, 0, 1)
    assert single == 0.0


def test_stress_family_57033_shortfall_is_the_look_ahead_turn():
    """Campaign finding (--stress family 57033, scenario 3: five unicycles, no bounds): closest
    approach 0.9723 D, 0.0277 D below D, beyond BARRIER_TOL = 0.02 with no row reported. The
    rows held at every sample: the straight-line prediction the barrier sees kept every pair
    >= 1.027 D; the held (v, omega) turned two look-ahead points (omega dt = 0.61 rad) and
    moved them 0.031 off that line. The rows' sampled-data margin (netalt.barriers.sampled) now
    allows for that turn: the closest approach is above D itself (1.164 D), and the check's
    allowance is only the turn the margin did not cover (below 0.02 D here, 0.137 D before)."""
    fam = fd.draw_family(57033, stress=True)
    filt, x0, _ = fd.build(fam, only=3)
    traj = simulate(filt, x0, steps=fam["steps"], integrator=fam["integrator"], progress=False)
    D = fam["barrier"]["distance"]
    y = filt.net.output(torch.as_tensor(traj.x[:, 0])).numpy()
    iu = np.triu_indices(fam["n"], 1)
    closest = np.linalg.norm(y[:, :, None] - y[:, None], axis=-1)[:, iu[0], iu[1]].min()
    assert closest >= D  # 0.9723 D before the margin
    assert not traj.steps["barrier_violated"].any()
    assert (traj.steps["barrier_held_dev"] > 0).any()
    turn = fd.turn_allowance(fam, traj, 0, traj.T)
    assert turn < 0.02 * D
    assert fd._check_barrier(fam, filt, traj, 0, traj.T, {}) == []


def test_batch_gap_is_measured_against_the_states_own_size():
    """The batch-independence check's gap: a real difference (1e-6 of the scale at states of
    size 1) is far above BATCH_RTOL; round-off of states that grew to 8e8 (one ulp of them, 1e-7
    of a scale of 1) is not, because each step is measured against its own largest state."""
    x = np.ones((3, 2, 2))
    moved = x.copy()
    moved[2, 1, 0] += 1e-6
    assert fd.state_gap(moved, x, 2.0) > 100 * fd.BATCH_RTOL
    big = np.full((3, 2, 2), 8.35e8)
    nudged = big.copy()
    nudged[2, 0, 1] = np.nextafter(big[2, 0, 1], np.inf)
    assert fd.state_gap(nudged, big, 2.0) < 1e-15
    assert np.abs(nudged - big).max() / 2.0 > fd.BATCH_RTOL  # the old measure flagged it
