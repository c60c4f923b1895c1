"""Goal-free certificates (issue 12 class 6): a run whose certificate has no goal output is
saved, loaded and measured (``Trajectory.load`` raised KeyError 'goals', ``compute_metrics``
TypeError on ``goals[None]``)."""
import json

import numpy as np
import torch

from netalt import HamiltonFilter, Network, SingleIntegrator, simulate
from netalt.certificates import Certificate
from netalt.metrics import compute_metrics
from netalt.trajectory import Trajectory


class Disc(Certificate):
    """V_i = |y_i|^2 / 2: every agent is pulled to the origin, but there is no goal output."""

    def V(self, x, y):
        return 0.5 * (y * y).sum(-1)


def _run():
    net = Network(SingleIntegrator(), n=2, certificate=Disc())
    filt = HamiltonFilter(net, weights=[1.0, 2.0], dt=0.05)
    x0 = torch.tensor([[1.0, 0.0], [0.0, 1.0]], dtype=torch.float64)
    return simulate(filt, x0, steps=6, progress=False)


def test_goal_free_run_round_trips(tmp_path):
    traj = _run()
    assert traj.goals is None
    back = Trajectory.load(traj.save(tmp_path / "trajectory.npz"))
    assert back.goals is None
    np.testing.assert_array_equal(back.x, traj.x)


def test_goal_free_metrics(tmp_path):
    traj = _run()
    m = compute_metrics(traj)
    y = traj.x[:, 0]  # single integrators: the output is the state
    seg = np.linalg.norm(np.diff(y, axis=0), axis=-1)
    np.testing.assert_allclose(m["path_length"], seg.sum(0), rtol=1e-12)
    np.testing.assert_allclose(m["detour"], seg.sum(0) - np.linalg.norm(y[0] - y[-1], axis=-1), rtol=1e-12, atol=1e-15)
    assert m["arrival_time"] == [None, None] and m["all_arrived"] is None and m["final_distance"] == [None, None]
    assert m["steps"] == 6 and not m["cut"]
    json.dumps(m, allow_nan=False)  # strict JSON (metrics.json)
    loaded = compute_metrics(Trajectory.load(traj.save(tmp_path / "t.npz")))
    assert loaded["path_length"] == m["path_length"] and loaded["all_arrived"] is None


def test_goal_free_sweep_row():
    from netalt.sweep import _scalar_metrics

    row = _scalar_metrics(compute_metrics(_run()), 2)
    assert row["all_arrived"] is None and np.isnan(row["arrival_max"]) and row["deadlock"] is False
