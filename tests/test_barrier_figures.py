"""Barriers drawn in figures and in Rerun: the shapes are where the barriers are, not a pixel hash."""
import numpy as np
import pytest
import torch

matplotlib = pytest.importorskip("matplotlib")
matplotlib.use("Agg")

from netalt import HamiltonFilter, InputBounds, Network, QuadraticGoal, SingleIntegrator, simulate  # noqa: E402
from netalt.barriers import ArenaWalls, CircularObstacles, PairwiseDistance  # noqa: E402
from netalt.barriers.shapes import barrier_shapes, shapes_of  # noqa: E402
from netalt.plots import plot_trajectories  # noqa: E402
from netalt.runview import as_view  # noqa: E402
from netalt.trajectory import load_trajectory  # noqa: E402

D, CENTER, RADIUS, MARGIN = 0.4, (0.0, 0.05), 0.3, 0.05
LO, HI, WALL_MARGIN = (-1.5, -1.0), (1.5, 1.0), 0.1


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """Three agents crossing an obstacle towards each other's side, inside walls."""
    goals = torch.tensor([[1.2, 0.0], [-1.2, 0.1], [0.0, 0.8]], dtype=torch.float64)
    x0 = torch.tensor([[[-1.2, 0.0], [1.2, 0.1], [0.0, -0.8]]], dtype=torch.float64)
    net = Network(SingleIntegrator(), n=3, certificate=QuadraticGoal(goals))
    bars = [PairwiseDistance(D, alpha1=5.0), CircularObstacles([CENTER], RADIUS, margin=MARGIN, alpha1=5.0),
            ArenaWalls(LO, HI, margin=WALL_MARGIN, alpha1=5.0)]
    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        f = HamiltonFilter(net, weights=[4.0, 1.0, 1.0], dt=0.05, bounds=InputBounds("norm", radius=1.0), barriers=bars)
        tr = simulate(f, x0, steps=60)
    finally:
        torch.set_num_threads(n_threads)
    path = tmp_path_factory.mktemp("bar") / "trajectory.npz"
    tr.save(str(path))
    return {"traj": tr, "file": str(path)}


def test_the_run_keeps_its_barriers_and_a_saved_file_too(run):
    for src in (run["traj"], load_trajectory(run["file"])):
        sh = shapes_of(as_view(src))
        assert sh.distance == D
        (c, r, m), = sh.obstacles
        np.testing.assert_allclose(c, CENTER)
        assert (r, m) == (RADIUS, MARGIN)
        (lo, hi, wm), = sh.walls
        np.testing.assert_allclose(lo, LO)
        np.testing.assert_allclose(hi, HI)
        assert wm == WALL_MARGIN


def test_figure_draws_obstacle_walls_and_distance_circles_where_they_are(run):
    v = as_view(run["traj"])
    ax = plot_trajectories(v)
    by = {}
    for p in ax.patches:
        by.setdefault(p.get_gid(), []).append(p)
    (obs,), (mar,) = by["barrier_obstacle"], by["barrier_obstacle_margin"]
    np.testing.assert_allclose(obs.center, CENTER)
    assert obs.radius == RADIUS and mar.radius == RADIUS + MARGIN
    (wall,), (inner,) = by["barrier_wall"], by["barrier_wall_margin"]
    np.testing.assert_allclose(wall.get_xy(), LO)
    assert (wall.get_width(), wall.get_height()) == pytest.approx((HI[0] - LO[0], HI[1] - LO[1]))
    assert (inner.get_width(), inner.get_height()) == pytest.approx((HI[0] - LO[0] - 2 * WALL_MARGIN, HI[1] - LO[1] - 2 * WALL_MARGIN))
    circles = by["barrier_distance"]
    assert len(circles) == 3 and all(c.radius == D / 2 for c in circles)
    # drawn at the closest approach: circles of the closest pair (nearly) touch and never overlap
    # by more than the barrier's discretisation tolerance (docs/barriers.md)
    cen = np.array([c.center for c in circles])
    k = int(np.argmin(v.fields["min_separation"]))
    np.testing.assert_allclose(cen, v.plane()[k])
    gaps = [np.linalg.norm(cen[a] - cen[b]) - D for a in range(3) for b in range(a + 1, 3)]
    assert -0.01 <= min(gaps) < 0.05
    import matplotlib.pyplot as plt

    plt.close(ax.figure)
    ax2 = plot_trajectories(v, barriers=False)
    assert not [p for p in ax2.patches if str(p.get_gid()).startswith("barrier")]
    plt.close(ax2.figure)


def test_no_plane_shapes_for_riders_and_unknown_kinds():
    assert not barrier_shapes([{"type": "wheel_gap", "agents": [0], "max_gap": 1.0}], 1)
    assert not barrier_shapes([{"type": "pairwise", "distance": 0.5}], 1)  # 1-D outputs: a road, no discs
    assert not barrier_shapes([{"type": "MyBarrier", "foo": 1}], 2)


def test_rerun_recording_has_the_barriers(run, tmp_path):
    pytest.importorskip("rerun")
    from rerun.chunk import RrdReader

    from netalt.rerun_log import log_run

    path = tmp_path / "bar.rrd"
    log_run(run["traj"], path=str(path), quiet=True)
    data = {}
    for c in RrdReader(str(path)).stream().to_chunks():
        rb = c.to_record_batch()
        cols = {n: rb.column(n).to_pylist() for n in rb.schema.names if n == "step" or ":" in n}
        data.setdefault(c.entity_path, []).append((c.is_static, cols))
    strips = [cols["LineStrips2D:strips"] for st, cols in data["/world/barriers/obstacles"] if st and "LineStrips2D:strips" in cols]
    ring = np.asarray(strips[0][0][0], dtype=np.float64)
    np.testing.assert_allclose(np.linalg.norm(ring - CENTER, axis=1), RADIUS + MARGIN, rtol=1e-6)
    walls = [cols["LineStrips2D:strips"] for st, cols in data["/world/barriers/walls"] if st and "LineStrips2D:strips" in cols]
    box = np.asarray(walls[0][0][0], dtype=np.float64)
    np.testing.assert_allclose(box.min(0), np.add(LO, WALL_MARGIN), atol=1e-6)
    np.testing.assert_allclose(box.max(0), np.subtract(HI, WALL_MARGIN), atol=1e-6)
    # one distance circle per agent per step, centred on the agent
    steps, circ = [], []
    for st, cols in data["/world/barriers/distance"]:
        if not st and "LineStrips2D:strips" in cols:
            steps += cols["step"]
            circ += cols["LineStrips2D:strips"]
    assert sorted(steps) == list(range(run["traj"].T))
    k = steps.index(30)
    x = run["traj"].x[30, 0]
    assert len(circ[k]) == 3
    for i, ring in enumerate(circ[k]):
        ring = np.asarray(ring, dtype=np.float64)
        np.testing.assert_allclose(np.linalg.norm(ring - x[i], axis=1), D / 2, rtol=1e-5, atol=1e-6)


def test_live_logger_draws_the_spec_barriers(tmp_path):
    pytest.importorskip("rerun")
    from rerun.chunk import RrdReader

    from netalt.rerun_log import RerunLogger

    spec = {"barriers": [{"type": "pairwise", "distance": 0.5}, {"type": "obstacles", "centers": [[0.0, 0.0]], "radii": [0.2]}]}
    path = tmp_path / "live.rrd"
    x = np.array([[-1.0, 0.0], [1.0, 0.5]])
    with RerunLogger(2, goals=-x, spec=spec, path=str(path)) as log:
        for k in range(3):
            log.log_step(k, 0.1 * k, x + 0.1 * k)
    rings = {}
    for c in RrdReader(str(path)).stream().to_chunks():
        if c.entity_path == "/world/barriers/distance" and not c.is_static:
            rb = c.to_record_batch()
            for k, s in zip(rb.column("step").to_pylist(), rb.column("LineStrips2D:strips").to_pylist()):
                rings[k] = s
    assert sorted(rings) == [0, 1, 2]
    for i, ring in enumerate(rings[2]):
        np.testing.assert_allclose(np.linalg.norm(np.asarray(ring) - (x[i] + 0.2), axis=1), 0.25, rtol=1e-5)


def test_animation_of_a_run_with_barriers(run, tmp_path):
    from PIL import Image

    from netalt.plots import animate_run

    path = animate_run(run["traj"], str(tmp_path / "bar.gif"), max_frames=4, dpi=40)
    with Image.open(path) as im:
        assert im.n_frames == 4


def test_a_user_barrier_with_tensor_parameters_still_saves(tmp_path):
    """meta['barriers'] holds plain (JSON) values whatever a user's params() returns."""
    from netalt.barriers import Barrier, BarrierIndex

    class Disc(Barrier):
        def __init__(self, center):
            super().__init__(alpha1=2.0)
            self.center = torch.as_tensor(center, dtype=torch.float64)

        def constraints(self, x, y):
            B, n, _ = y.shape
            a = torch.arange(n).repeat(B)
            return BarrierIndex(torch.arange(B).repeat_interleave(n), a, torch.full_like(a, -1), torch.zeros_like(a))

        def h(self, x_a, y_a, x_b, y_b, index):
            return 4.0 - ((y_a - self.center) ** 2).sum(-1)

        def params(self):
            return dict(center=self.center, shape=object(), **super().params())

    net = Network(SingleIntegrator(), n=1, certificate=QuadraticGoal(torch.tensor([[0.5, 0.0]])))
    f = HamiltonFilter(net, weights=[1.0], dt=0.05, barriers=[Disc([0.0, 0.0])])
    tr = simulate(f, torch.zeros(1, 1, 2, dtype=torch.float64), steps=3)
    import json

    json.dumps(tr.meta["barriers"])  # plain values in memory too, for any consumer of the meta
    path = tmp_path / "t.npz"
    tr.save(str(path))
    for meta in (tr.meta, load_trajectory(str(path))["meta"]):
        (tab,) = meta["barriers"]
        assert tab["type"] == "Disc" and tab["center"] == [0.0, 0.0] and tab["shape"].startswith("<object")
