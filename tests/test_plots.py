"""Figures: properties a reader relies on (legend rows, ticks, shaded spans, markers), not pixels."""
import copy
import json
import os
import subprocess
import sys

import numpy as np
import pytest

matplotlib = pytest.importorskip("matplotlib")
matplotlib.use("Agg")

from netalt.plots import plot_comparison, plot_graph, plot_phi2, plot_road, plot_trajectories  # noqa: E402
from netalt.plots._base import runs_of, tick_indices  # noqa: E402
from netalt.plots.road import gaps_ahead  # noqa: E402
from netalt.plots.world import graph_instants  # noqa: E402
from netalt.runner import run_scenario  # noqa: E402
from netalt.runview import RunView, as_view  # noqa: E402
from netalt.scenarios import apply_overrides, get_builtin  # noqa: E402


@pytest.fixture(scope="module")
def s8(tmp_path_factory):
    out = tmp_path_factory.mktemp("s8")
    spec = apply_overrides(get_builtin("swap8-weighted"), ["steps=120"])
    res = run_scenario(spec, str(out), figures=True, progress=False)
    return {"dir": str(out), "traj": res["rule"]["trajectory"]}


def _close(fig):
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_run_writes_the_figures(s8):
    for name in ("trajectories.png", "graph.png", "phi2.png"):
        assert os.path.getsize(os.path.join(s8["dir"], name)) > 10_000, name


def test_view_from_memory_equals_view_from_file(s8):
    a, b = as_view(s8["traj"]), as_view(s8["dir"])
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.goals, b.goals)
    assert set(a.fields) == set(b.fields)
    for k in a.fields:
        np.testing.assert_array_equal(a.fields[k], b.fields[k], err_msg=k)
    assert len(a.edges) == len(b.edges) == a.T
    for (s1, d1), (s2, d2) in zip(a.edges, b.edges):
        assert sorted(zip(s1.tolist(), d1.tolist())) == sorted(zip(s2.tolist(), d2.tolist()))
    assert a.labels()[:2] == ["agent 0 (w=1e+06)", "agent 1 (w=1e+03)"]


def test_trajectories_legend_markers_arrows_ticks(s8):
    v = as_view(s8["dir"])
    ax = plot_trajectories(v)
    texts = [t.get_text() for t in ax.get_legend().get_texts()]
    assert texts[:8] == v.labels()
    assert {"start", "goal", "direction"} <= set(texts)
    dots = [t for t in texts if t.startswith("dot every")]
    assert len(dots) == 1
    # starts drawn above goals (a swap starts each agent on another one's goal), at x_0
    by_gid = {c.get_gid(): c for c in ax.collections}
    assert by_gid["start"].get_zorder() > by_gid["goal"].get_zorder()
    np.testing.assert_allclose(by_gid["start"].get_offsets(), v.x[0, :, :2])
    np.testing.assert_allclose(by_gid["goal"].get_offsets(), v.goals)
    # two direction arrows per agent that moves
    arrows = [a for a in ax.texts if a.arrow_patch is not None]
    assert len(arrows) == 2 * v.n
    # time dots every `step` seconds along each path
    idx, step = tick_indices(v.t)
    ticks = [ln for ln in ax.lines if ln.get_gid() == "time_tick"]
    assert len(ticks) == v.n and len(ticks[0].get_xdata()) == len(idx) >= 3
    np.testing.assert_allclose(v.t[idx], step * np.arange(1, len(idx) + 1))
    _close(ax.figure)


def test_many_agents_get_a_colour_bar_of_log_w():
    n, T = 20, 30
    rng = np.random.default_rng(0)
    x = np.cumsum(rng.normal(size=(T + 1, n, 2)) * 0.01, axis=0)
    w = 10.0 ** np.arange(n) / 1e5
    ax = plot_trajectories(x, x[-1], weights=w, t=np.linspace(0, 3, T + 1))
    assert ax.get_legend() is None
    cbars = [a for a in ax.figure.axes if a is not ax]
    assert len(cbars) == 1 and "log_{10} w" in cbars[0].get_ylabel()
    lo, hi = cbars[0].get_ylim()
    assert lo == pytest.approx(-5) and hi == pytest.approx(14)
    _close(ax.figure)


def _labels_overlap(fig, ax):
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    boxes = [t.get_window_extent(r) for t in ax.get_yticklabels() if t.get_visible() and t.get_text()]
    return any(a.overlaps(b) for i, a in enumerate(boxes) for b in boxes[i + 1:])


def test_phi2_axes_readable_and_infeasible_steps_shaded(s8):
    v = copy.deepcopy(as_view(s8["dir"]))
    feas = np.ones((v.T, v.n), dtype=bool)
    feas[10:15, 2] = False
    feas[40, 0] = False
    feas[41:60, 5] = False
    feas[100:, 1] = False
    v.fields["feasible"] = feas
    fig = plot_phi2(v)
    top, bottom = fig.axes[:2]
    for ax in (top, bottom):
        ticks = ax.get_yticks()
        lo, hi = ax.get_ylim()
        shown = [y for y in ticks if lo <= y <= hi]
        assert 3 <= len(shown) <= 7, shown
        assert 0.0 in shown
        assert not _labels_overlap(fig, ax)
        spans = [p for p in ax.patches if p.get_gid() == "infeasible"]
        assert len(spans) == 3 == len(runs_of(~feas.all(-1)))  # [10,15), [40,60), [100,120)
        assert spans[0].get_x() == pytest.approx(v.t[10])
        assert spans[0].get_width() == pytest.approx(v.t[15] - v.t[10])
    labels = [t.get_text() for t in bottom.get_legend().get_texts()]
    assert any("45 of 120 steps" in s for s in labels)
    _close(fig)
    for k in ("team_bound", "bound_holds", "residual_alarm"):
        v.fields.pop(k, None)
    fig = plot_phi2(v)  # an older file without the monitor's fields
    assert not [ln for ln in fig.axes[1].lines if ln.get_gid() in ("team_bound", "bound_holds")]
    _close(fig)


def test_phi2_team_bound_hook(s8):
    v = copy.deepcopy(as_view(s8["dir"]))
    v.fields["team_bound"] = np.maximum(v.fields["sum_w_phi2"], 0.0) + 1.0
    fig = plot_phi2(v)
    (line,) = [ln for ln in fig.axes[1].lines if ln.get_gid() == "team_bound"]
    np.testing.assert_array_equal(line.get_ydata(), v.fields["team_bound"])
    _close(fig)
    holds = np.ones(v.T, dtype=bool)
    holds[[3, 50, 51]] = False
    v.fields["bound_holds"] = holds
    fig = plot_phi2(v)
    (marks,) = [ln for ln in fig.axes[1].lines if ln.get_gid() == "bound_holds"]
    np.testing.assert_array_equal(marks.get_xdata(), v.t[[3, 50, 51]])
    assert "(3 steps)" in marks.get_label()
    _close(fig)


def test_phi2_array_api(s8):
    tr = s8["traj"]
    fig = plot_phi2(tr.t[:-1], tr.phi2[:, 0], tr.sum_w_phi2[:, 0], feasible=tr.feasible[:, 0])
    n_runs = len(runs_of(~tr.feasible[:, 0].all(-1)))
    assert len([p for p in fig.axes[1].patches if p.get_gid() == "infeasible"]) == n_runs
    _close(fig)


def test_graph_draws_the_recorded_edges(s8):
    v = as_view(s8["dir"])
    ks = graph_instants(v, 3)
    sizes = [len(e[0]) for e in v.edges]
    assert int(np.argmax(sizes)) in ks and all(sizes[k] > 0 for k in ks)
    fig = plot_graph(v, instants=ks)
    axes = fig.axes[:3]
    for ax, k in zip(axes, ks):
        src, dst, mutual = v.graph(k)
        assert len([ln for ln in ax.lines if ln.get_gid() == "edge_mutual"]) == len(mutual)
        assert len([a for a in ax.texts if a.get_gid() == "edge_oneway"]) == len(src)
        assert 2 * len(mutual) + len(src) == sizes[k]
        assert f"step {k}," in ax.get_title()
    _close(fig)


def test_graph_split_one_way_and_mutual():
    v = RunView(t=np.zeros(2), x=np.zeros((2, 4, 2)), y=np.zeros((2, 4, 2)), goals=None,
                edges=[(np.array([0, 1, 2, 3]), np.array([1, 0, 3, 1]))])
    src, dst, mutual = v.graph(0)
    assert mutual.tolist() == [[0, 1]]
    assert sorted(zip(src.tolist(), dst.tolist())) == [(2, 3), (3, 1)]


def test_formation_edges_drawn(tmp_path):
    spec = apply_overrides(get_builtin("formation-chain"), ["steps=20"])
    run_scenario(spec, str(tmp_path), progress=False)
    v = as_view(str(tmp_path))
    fig = plot_graph(v, instants=[5])
    # the chain 0 -> 1 -> 2 -> 3 -> 4 is directed: four one-way arrows
    assert len([a for a in fig.axes[0].texts if a.get_gid() == "edge_oneway"]) == 4
    _close(fig)


def test_gaps_ahead_by_hand():
    y = np.array([[0.0, 3.0, 10.0], [1.0, 1.5, 0.0]])  # second row: the order changes
    g = gaps_ahead(y, length=1.0)
    np.testing.assert_allclose(g[0], [2.0, 6.0, np.nan])
    np.testing.assert_allclose(g[1], [-0.5, np.nan, 0.0])


def test_platoon_run_draws_road_figures(tmp_path):
    """`netalt run platoon` used to crash in the plots on a 2-D assumption."""
    out = tmp_path / "pl"
    res = subprocess.run([sys.executable, "-m", "netalt.cli", "run", "platoon", "--out", str(out), "--quiet",
                          "--set", "steps=40", "--baseline"], capture_output=True, text=True, timeout=300,
                         env=dict(os.environ, MPLBACKEND="Agg"))
    assert res.returncode == 0, res.stderr
    for name in ("trajectories.png", "phi2.png", "comparison.png", "baseline/trajectories.png"):
        assert os.path.getsize(out / name) > 10_000, name
    json.loads(res.stdout.strip().splitlines()[-1])
    v = as_view(str(out))
    fig = plot_road(v)
    assert len(fig.axes) == 4
    labels = [ax.get_ylabel() for ax in fig.axes]
    assert labels[1].startswith("speed") and labels[2].startswith("power") and labels[3].startswith("wheel gap")
    gap_lines = fig.axes[3].lines
    np.testing.assert_allclose(gap_lines[1].get_ydata(), gaps_ahead(v.y[..., 0], length=1.8)[:, 1])
    assert [t.get_text() for t in fig.axes[0].get_legend().get_texts()][0] == "agent 0 (w=1e+03)"
    _close(fig)
    with pytest.raises(ValueError, match="p = 2"):
        plot_road(RunView(t=np.zeros(2), x=np.zeros((2, 1, 2)), y=np.zeros((2, 1, 2)), goals=None))


def test_comparison_array_api_and_legend_once(s8):
    tr = s8["traj"]
    fig = plot_comparison({"a": tr.x[:, 0], "b": tr.x[:, 0]}, tr.goals[0])
    assert fig.axes[0].get_legend() is None and fig.axes[1].get_legend() is not None
    _close(fig)


def test_animate_cli_on_a_run_folder(s8, tmp_path):
    """`netalt animate RUN_DIR` writes a GIF with the requested number of frames."""
    from PIL import Image

    gif = tmp_path / "a.gif"
    res = subprocess.run([sys.executable, "-m", "netalt.cli", "animate", s8["dir"], "--output", str(gif),
                          "--frames", "6", "--dpi", "40"], capture_output=True, text=True, timeout=300,
                         env=dict(os.environ, MPLBACKEND="Agg"))
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["animation"] == str(gif)
    with Image.open(gif) as im:
        assert im.format == "GIF" and im.n_frames == 6
    res = subprocess.run([sys.executable, "-m", "netalt.cli", "animate", str(tmp_path / "nothing")],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "no trajectory" in res.stderr


def test_frame_steps():
    from netalt.plots.animate import frame_steps

    assert frame_steps(1000, 5).tolist() == [0, 250, 500, 750, 1000]
    assert frame_steps(3, 120).tolist() == [0, 1, 2, 3]
    assert frame_steps(0, 10).tolist() == [0]


def test_run_animate_flag_on_a_platoon(tmp_path):
    """`netalt run --animate` (1-D outputs: one lane per rider)."""
    from PIL import Image

    out = tmp_path / "pl"
    res = subprocess.run([sys.executable, "-m", "netalt.cli", "run", "platoon", "--out", str(out), "--quiet",
                          "--no-figures", "--set", "steps=8", "--animate"], capture_output=True, text=True,
                         timeout=300, env=dict(os.environ, MPLBACKEND="Agg"))
    assert res.returncode == 0, res.stderr
    with Image.open(out / "animation.gif") as im:
        assert im.n_frames == 9  # steps 0..8


def _synthetic_sweep(d):
    """A results.csv as `netalt sweep` writes it, with a metric known in closed form."""
    from netalt.sweep import write_rows

    rows, i = [], 0
    for w in (0.1, 1.0, 10.0, 100.0):
        for off in (0.0, 0.05):
            for seed in (0, 1, 2):
                rows.append({"index": i, "agents.weights.1": w, "agents.initial.1.1,agents.goals.1.1": off,
                             "seed": seed, "detour_0": np.log10(w) + 10 * off + seed, "arrival_max": 5.0,
                             "all_arrived": True, "detour_1": float("nan") if w == 100.0 else 1.0})
                i += 1
    write_rows(rows, os.path.join(d, "results.csv"))
    return rows


def test_sweep_table_and_parameters(tmp_path):
    from netalt.plots import read_results, sweep_parameters
    from netalt.plots.sweep import sweep_table

    _synthetic_sweep(tmp_path)
    rows = read_results(str(tmp_path))
    assert sweep_parameters(rows) == ["agents.initial.1.1,agents.goals.1.1", "agents.weights.1"]
    xs, ys, mean, std, count = sweep_table(rows, x="agents.weights.1", y="agents.initial.1.1,agents.goals.1.1",
                                           metric="detour_0")
    assert xs == [0.1, 1.0, 10.0, 100.0] and ys == [0.0, 0.05]
    want = np.log10(np.array(xs))[None, :] + 10 * np.array(ys)[:, None] + 1.0  # mean of seeds 0, 1, 2
    np.testing.assert_allclose(mean, want, atol=1e-12)
    np.testing.assert_allclose(std, np.sqrt(2 / 3), atol=1e-12)
    assert (count == 3).all()
    _, _, m1, _, c1 = sweep_table(rows, x="agents.weights.1", metric="detour_1")
    assert np.isnan(m1[0, 3]) and c1[0, 3] == 0 and m1[0, 0] == 1.0


def test_plot_sweep_heatmap_and_lines(tmp_path):
    from netalt.plots import plot_sweep

    _synthetic_sweep(tmp_path)
    kw = dict(x="agents.weights.1", y="agents.initial.1.1,agents.goals.1.1", metric="detour_0")
    fig = plot_sweep(str(tmp_path), kind="heatmap", **kw)
    ax = fig.axes[0]
    cells = [t.get_text() for t in ax.texts if t.get_gid() == "cell"]
    assert len(cells) == 8 and cells[0] == f"{np.log10(0.1) + 1:.3g}"
    assert [t.get_text() for t in ax.get_xticklabels()] == ["0.1", "1", "10", "100"]
    _close(fig)
    fig = plot_sweep(str(tmp_path), kind="lines", **kw)
    ax = fig.axes[0]
    assert ax.get_xscale() == "log"
    assert len(ax.get_legend().get_texts()) == 2
    _close(fig)
    with pytest.raises(KeyError, match="nope"):
        plot_sweep(str(tmp_path), x="nope", y=None, metric="detour_0", kind="lines")
    with pytest.raises(ValueError, match="two parameters"):
        plot_sweep(str(tmp_path), x="agents.weights.1", metric="detour_0")


def test_plot_cli_on_a_sweep_and_a_run(tmp_path, s8):
    _synthetic_sweep(tmp_path)
    res = subprocess.run([sys.executable, "-m", "netalt.cli", "plot", str(tmp_path), "--metric", "detour_0"],
                         capture_output=True, text=True, timeout=120, env=dict(os.environ, MPLBACKEND="Agg"))
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["x"] == "agents.initial.1.1,agents.goals.1.1" and out["y"] == "agents.weights.1"
    assert sorted(os.path.basename(p) for p in out["plots"]) == ["detour_0_heatmap.png", "detour_0_lines.png"]
    assert all(os.path.getsize(p) > 5000 for p in out["plots"])
    res = subprocess.run([sys.executable, "-m", "netalt.cli", "plot", str(tmp_path), "--metric", "nope"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "'nope'" in res.stderr
    redraw = tmp_path / "redraw"
    res = subprocess.run([sys.executable, "-m", "netalt.cli", "plot", s8["dir"], "--output", str(redraw)],
                         capture_output=True, text=True, timeout=120, env=dict(os.environ, MPLBACKEND="Agg"))
    assert res.returncode == 0, res.stderr
    assert sorted(os.listdir(redraw)) == ["graph.png", "phi2.png", "trajectories.png"]
    res = subprocess.run([sys.executable, "-m", "netalt.cli", "plot", str(tmp_path / "empty")],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "neither" in res.stderr


def test_sweep_parameters_from_the_sweep_manifest(tmp_path):
    """With sweep.json (written by `netalt sweep`) the grid keys are the parameters, in grid order,
    even a plain key such as `dt` that the column heuristic cannot tell from a metric."""
    from netalt.plots import read_results, sweep_parameters

    rows = _synthetic_sweep(tmp_path)
    assert sweep_parameters(read_results(str(tmp_path))) == ["agents.initial.1.1,agents.goals.1.1",
                                                             "agents.weights.1"]
    (tmp_path / "sweep.json").write_text(json.dumps(
        {"base": {}, "seeds": [0, 1, 2], "grid": {"agents.weights.1": [], "agents.initial.1.1,agents.goals.1.1": []}}))
    assert sweep_parameters(read_results(str(tmp_path)), str(tmp_path)) == [
        "agents.weights.1", "agents.initial.1.1,agents.goals.1.1"]
    assert sweep_parameters(rows, rows) == sweep_parameters(rows)  # rows, not a folder: the heuristic


def test_netalt_sweep_then_plot(tmp_path):
    """End to end: a tiny `netalt sweep`, then `netalt plot` on its folder (axes from sweep.json)."""
    (tmp_path / "s.toml").write_text('base = "swap2-weighted"\nseeds = [0]\n[set]\nsteps = 20\n'
                                     '[grid]\n"dt" = [0.01, 0.02]\n"agents.weights.1" = [1.0, 10.0]\n')
    env = dict(os.environ, MPLBACKEND="Agg")
    res = subprocess.run([sys.executable, "-m", "netalt.cli", "sweep", str(tmp_path / "s.toml"), "--out",
                          str(tmp_path / "sw"), "--quiet"], capture_output=True, text=True, timeout=300, env=env)
    assert res.returncode == 0, res.stderr
    res = subprocess.run([sys.executable, "-m", "netalt.cli", "plot", str(tmp_path / "sw"), "--metric", "detour_1",
                          "--kind", "heatmap"], capture_output=True, text=True, timeout=300, env=env)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert (out["x"], out["y"]) == ("dt", "agents.weights.1")
    assert [os.path.basename(p) for p in out["plots"]] == ["detour_1_heatmap.png"]
