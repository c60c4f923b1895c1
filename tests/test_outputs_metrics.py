"""Metrics on ``Agent.output`` (not the state's first coordinates), and the unicycle heading
kept in ``[-pi, pi]`` in the recorded states."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from netalt import (DoubleIntegrator, HamiltonFilter, LookaheadGoal, Network, QuadraticGoal, RuleOptions,
                    SingleIntegrator, Trajectory, Unicycle, simulate)
from netalt.metrics import compute_metrics

F64 = torch.float64
GOALS = torch.tensor([[1.0, 0.5], [-1.0, 1.5]], dtype=F64)


def _unicycles():
    x0 = torch.tensor([[0.0, 0.0, 0.0], [0.0, 1.0, math.pi / 2]], dtype=F64)
    net = Network(Unicycle(0.1), n=2, certificate=QuadraticGoal(GOALS))
    return net, x0


@pytest.fixture(scope="module")
def unicycle_run():
    net, x0 = _unicycles()
    filt = HamiltonFilter(net, weights=[1.0, 1.0], dt=0.02, rule=RuleOptions(enabled=False))
    return net, simulate(filt, x0, steps=400)


def test_unicycle_lookahead_arrivals_are_reported(unicycle_run):
    """The look-ahead points reach their goals (0.02 from them) while the bodies stay 0.1
    behind: arrival is judged on the output, so both agents arrive."""
    net, tr = unicycle_run
    y_end = net.output(torch.as_tensor(tr.x[-1]))[0]
    assert float((y_end - GOALS).norm(dim=-1).max()) < 0.03
    body = np.linalg.norm(tr.x[-1, 0, :, :2] - GOALS.numpy(), axis=-1)
    assert body.min() > 0.05  # the first two state coordinates never arrive
    m = compute_metrics(tr)
    assert m["all_arrived"] and all(a is not None for a in m["arrival_time"])
    np.testing.assert_allclose(m["final_distance"], (y_end - GOALS).norm(dim=-1).numpy(), rtol=1e-12)
    # Path length of the look-ahead point, by hand from the outputs of every state.
    Y = net.output(torch.as_tensor(tr.x[:, 0]))
    np.testing.assert_allclose(m["path_length"], (Y[1:] - Y[:-1]).norm(dim=-1).sum(0).numpy(), rtol=1e-12)


def test_trajectory_records_outputs(unicycle_run, tmp_path):
    net, tr = unicycle_run
    assert tr.y.shape == (tr.T + 1, 1, 2, 2)
    np.testing.assert_allclose(tr.y, net.output(torch.as_tensor(tr.x.reshape(-1, 2, 3))).reshape(tr.y.shape).numpy())
    back = Trajectory.load(tr.save(tmp_path / "t.npz"))
    np.testing.assert_array_equal(back.y, tr.y)
    assert compute_metrics(back) == compute_metrics(tr)


def test_unicycle_heading_kept_in_range(unicycle_run):
    """The nominal spins the agents near their goals: unwrapped, the headings reach 4 and
    9 rad; recorded, every heading is in [-pi, pi] and consecutive ones differ by a step's turn."""
    _, tr = unicycle_run
    th = tr.x[..., 2]
    assert np.abs(th).max() <= math.pi
    dth = np.diff(th, axis=0)
    turned = np.abs(dth) > math.pi  # a wrap: the step changed theta by 2 pi minus a small turn
    assert turned.any()
    step = np.where(turned, dth - 2 * math.pi * np.round(dth / (2 * math.pi)), dth)
    assert np.abs(step).max() < 0.5
    # Total turning (unwrapped) beyond one turn: the wrap happened for a reason.
    assert np.abs(step.sum(0)).max() > math.pi


def test_wrap_state_is_the_same_state():
    uni = Unicycle(0.25)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(64, 3, dtype=F64, generator=g) * torch.tensor([1.0, 1.0, 20.0], dtype=F64)
    w = uni.wrap_state(x)
    assert float(w[:, 2].abs().max()) <= math.pi
    torch.testing.assert_close(uni.output(w), uni.output(x), rtol=0, atol=1e-12)
    torch.testing.assert_close(uni.g(w), uni.g(x), rtol=0, atol=1e-12)
    torch.testing.assert_close(torch.remainder(w[:, 2] - x[:, 2] + 1e-9, 2 * math.pi), torch.full((64,), 1e-9, dtype=F64),
                               rtol=0, atol=1e-11)
    inside = x[:, 2].abs() <= math.pi
    assert inside.any() and torch.equal(w[inside], x[inside])  # bit for bit where nothing wraps


def test_heterogeneous_team_wraps_only_unicycle_rows():
    net = Network([(SingleIntegrator(), 2), (Unicycle(0.1), 2)], certificate=QuadraticGoal(torch.zeros(4, 2, dtype=F64)))
    x = torch.tensor([[[0.1, 0.2, 7.0], [0.3, 0.4, -9.0], [1.0, 2.0, 7.0], [1.0, 2.0, -9.0]]], dtype=F64)
    w = net.wrap_state(x)
    assert torch.equal(w[:, :2], x[:, :2])  # single integrators: padding slot untouched
    torch.testing.assert_close(w[0, 2:, 2], torch.tensor([7.0 - 2 * math.pi, -9.0 + 2 * math.pi], dtype=F64))


def test_unicycle_resume_equals_uninterrupted(tmp_path):
    net, x0 = _unicycles()
    make = lambda: HamiltonFilter(net, weights=[1.0, 1.0], dt=0.02, rule=RuleOptions(enabled=False))  # noqa: E731
    full = simulate(make(), x0, steps=300)
    part = simulate(make(), x0, steps=170)
    assert np.abs(part.x[..., 2]).max() <= math.pi and np.abs(full.x[:171] - part.x).max() == 0
    resumed = simulate(make(), x0, steps=300, resume=Trajectory.load(part.save(tmp_path / "p.npz")))
    np.testing.assert_array_equal(resumed.x, full.x)
    np.testing.assert_array_equal(resumed.y, full.y)


def test_double_integrator_metrics_on_position():
    """A double integrator's output is its position (the first p of d = 2p coordinates)."""
    x0 = torch.tensor([[0.0, 0.0, 0.0, 0.0]], dtype=F64)
    net = Network(DoubleIntegrator(), n=1, certificate=LookaheadGoal([[1.0, 0.0]], tau=0.5))
    tr = simulate(HamiltonFilter(net, weights=[1.0], dt=0.05), x0, steps=200)
    np.testing.assert_array_equal(tr.y[:, 0], tr.x[:, 0, :, :2])
    m = compute_metrics(tr)
    assert m["all_arrived"]
