"""Rerun recordings: log a short run, read the .rrd back, compare with the trajectory."""
import os
import subprocess
import sys

import numpy as np
import pytest

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from netalt.rerun_log import AGENT_METRICS, RerunLogger, log_run  # noqa: E402
from netalt.runner import run_scenario  # noqa: E402
from netalt.runview import agent_colors, rgba8  # noqa: E402
from netalt.scenarios import get_builtin  # noqa: E402
from netalt.trajectory import load_trajectory  # noqa: E402

STEPS = 60  # the first interaction edges appear at step 38


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("s8")
    spec = get_builtin("swap8-weighted")
    spec["steps"] = STEPS
    res = run_scenario(spec, str(out), figures=False, progress=False)
    return {"dir": out, "traj": res["rule"]["trajectory"], "spec": res["rule"]["spec"],
            "file": load_trajectory(os.path.join(out, "trajectory.npz"))}


def _read(path):
    """entity -> list of (static, {column: pylist}) from an .rrd."""
    out = {}
    for c in RrdReader(path).stream().to_chunks():
        rb = c.to_record_batch()
        out.setdefault(c.entity_path, []).append((c.is_static, {n: rb.column(n).to_pylist() for n in rb.schema.names
                                                            if n == "step" or ":" in n}))
    return out


def _series(data, entity, component):
    """(steps, values) of a temporal component, sorted by step."""
    steps, vals = [], []
    for static, cols in data[entity]:
        if static or component not in cols:
            continue
        steps += cols["step"]
        vals += cols[component]
    order = np.argsort(steps, kind="stable")
    return np.asarray(steps)[order], [vals[i] for i in order]


def _scalars(data, entity):
    s, v = _series(data, entity, "Scalars:scalars")
    return s, np.array([a[0] for a in v], dtype=np.float64)


def _verify(path):
    rerun_bin = os.path.join(os.path.dirname(sys.executable), "rerun")
    cmd = [rerun_bin] if os.path.exists(rerun_bin) else [sys.executable, "-m", "rerun"]
    res = subprocess.run(cmd + ["rrd", "verify", str(path)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr


def _check(path, arrays, edges):
    data = _read(path)
    T = arrays["x"].shape[0] - 1
    n = arrays["x"].shape[1]
    for e in ["/world/agents", "/world/goals", "/world/goals/stars", "/world/graph", "/world/graph/mutual",
              "/metrics/agent_0/phi2", "/metrics/team/sum_w_phi2", "/metrics/team/consistency_violation",
              "/metrics/team/min_separation"] + [f"/world/trails/agent_{i}" for i in range(n)] + \
             [f"/metrics/agent_{i}/{s}" for i in range(n) for s in AGENT_METRICS]:
        assert e in data, e
    # the step timeline has exactly T values
    all_steps = set()
    for chunks in data.values():
        for static, cols in chunks:
            if not static:
                all_steps.update(cols.get("step", []))
    assert sorted(all_steps) == list(range(T))
    # team and agent scalars are exact (float64)
    s, v = _scalars(data, "/metrics/team/sum_w_phi2")
    np.testing.assert_array_equal(s, np.arange(T))
    np.testing.assert_allclose(v, arrays["sum_w_phi2"], rtol=0, atol=1e-9)
    for i in range(n):
        np.testing.assert_allclose(_scalars(data, f"/metrics/agent_{i}/phi2")[1], arrays["phi2"][:, i], atol=1e-9, rtol=0)
        np.testing.assert_allclose(_scalars(data, f"/metrics/agent_{i}/slack")[1], -arrays["rule_lhs"][:, i], atol=1e-9, rtol=0)
        np.testing.assert_allclose(_scalars(data, f"/metrics/agent_{i}/w")[1], arrays["weights"][:, i], atol=1e-9, rtol=0)
        np.testing.assert_array_equal(_scalars(data, f"/metrics/agent_{i}/active")[1], arrays["active"][:, i])
        np.testing.assert_array_equal(_scalars(data, f"/metrics/agent_{i}/solver")[1], arrays["solver"][:, i])
    np.testing.assert_allclose(_scalars(data, "/metrics/team/min_separation")[1], arrays["min_separation"], atol=1e-9, rtol=0)
    # the Theorem 1 monitor's team series, as recorded (and saved in trajectory.npz)
    for f in ("team_bound", "bound_holds", "residual_alarm", "deficit_agents", "total_deficit", "budget_feasible"):
        np.testing.assert_allclose(_scalars(data, f"/metrics/team/{f}")[1], np.asarray(arrays[f], dtype=np.float64),
                                   atol=1e-9, rtol=0)
    # positions: Rerun stores 2-D points as float32
    s, pos = _series(data, "/world/agents", "Points2D:positions")
    np.testing.assert_array_equal(s, np.arange(T))
    for k in (0, T // 2, T - 1):
        np.testing.assert_array_equal(np.array(pos[k], dtype=np.float32), arrays["x"][k, :, :2].astype(np.float32))
    # goals, static, in the agents' colours
    (static, g), = [c for c in data["/world/goals"] if "Points2D:positions" in c[1]]
    assert static
    np.testing.assert_array_equal(np.array(g["Points2D:positions"][0], dtype=np.float32),
                                  arrays["goals"][:, :2].astype(np.float32))
    # graph: one arrow per one-way edge plus one line per mutual pair, every step
    _, arrows = _series(data, "/world/graph", "Arrows2D:origins")
    _, mutual = _series(data, "/world/graph/mutual", "LineStrips2D:strips")
    assert len(arrows) == len(mutual) == T
    for k in range(T):
        src, dst = edges[k]
        pairs = set(zip(src.tolist(), dst.tolist()))
        n_mut = sum(1 for a, b in pairs if (b, a) in pairs and a < b)
        n_one = sum(1 for a, b in pairs if (b, a) not in pairs)
        assert len(mutual[k]) == n_mut and len(arrows[k]) == n_one
    # the trail ends at the current position
    s, strips = _series(data, "/world/trails/agent_0", "LineStrips2D:strips")
    assert s[-1] == T - 1
    np.testing.assert_allclose(strips[-1][0][-1], arrays["x"][T - 1, 0, :2], atol=1e-6)
    return data


def _file_edges(d):
    T = d["x"].shape[0] - 1
    return [(d["edges_src"][d["edges_t"] == k], d["edges_dst"][d["edges_t"] == k]) for k in range(T)]


def test_log_run_trajectory(run, tmp_path):
    path = tmp_path / "run.rrd"
    rec = log_run(run["traj"], run["spec"], path=str(path), quiet=True)
    assert isinstance(rec, rr.RecordingStream)
    assert path.stat().st_size > 0
    arrays = run["traj"].scenario(0)
    edges = [(s[b == 0], d[b == 0]) for b, s, d in run["traj"].edges]
    assert sum(len(e[0]) for e in edges) > 0, "the test run should have interaction edges"
    _check(str(path), arrays, edges)
    _verify(path)
    reader = RrdReader(str(path))
    assert len(reader.recordings()) == 1
    assert len(reader.blueprints()) == 1, "the default blueprint is stored in the file"


def test_log_run_loaded_dict(run, tmp_path):
    path = tmp_path / "file.rrd"
    log_run(run["file"], path=str(path), quiet=True)  # spec from meta['spec']
    from netalt.monitor import MONITOR_FIELDS

    missing = [f for f in MONITOR_FIELDS if f not in run["file"]]
    assert not missing, f"monitor fields missing from trajectory.npz: {missing}"
    _check(str(path), run["file"], _file_edges(run["file"]))
    _verify(path)


def test_two_recordings_in_one_process(run, tmp_path):
    a = log_run(run["file"], path=str(tmp_path / "a.rrd"), quiet=True)
    b = log_run(run["file"], path=str(tmp_path / "b.rrd"), quiet=True)
    assert a.get_recording_id() != b.get_recording_id()
    ids = {RrdReader(str(tmp_path / f)).recordings()[0].recording_id for f in ("a.rrd", "b.rrd")}
    assert len(ids) == 2
    c = log_run(run["file"], path=str(tmp_path / "c.rrd"), recording_id="fixed-id", quiet=True)
    assert c.get_recording_id() == "fixed-id"


def test_default_output_is_a_file(run, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    log_run(run["file"], quiet=True)
    assert (tmp_path / "swap8-weighted.rrd").stat().st_size > 0


def test_rerun_logger_steps(run, tmp_path):
    path = tmp_path / "live.rrd"
    d = run["file"]
    with RerunLogger(d["x"].shape[1], goals=d["goals"], spec=d["meta"]["spec"], path=str(path)) as lg:
        lg.update(d)
    data = _read(str(path))
    T = d["x"].shape[0] - 1
    s, v = _scalars(data, "/metrics/team/sum_w_phi2")
    np.testing.assert_array_equal(s, np.arange(T))
    np.testing.assert_allclose(v, d["sum_w_phi2"], atol=1e-9, rtol=0)
    np.testing.assert_allclose(_scalars(data, "/metrics/agent_3/slack")[1], -d["rule_lhs"][:, 3], atol=1e-9, rtol=0)
    s, pos = _series(data, "/world/agents", "Points2D:positions")
    np.testing.assert_array_equal(np.array(pos[5], dtype=np.float32), d["x"][5, :, :2].astype(np.float32))
    _verify(path)


def test_colors():
    """One colour parser (matplotlib's) for figures and Rerun; a bad colour names its agent."""
    c = rgba8(agent_colors(4, ["tab:blue", "#ff0000", (0.0, 1.0, 0.0), "C3"]))
    assert c.tolist() == [[31, 119, 180, 255], [255, 0, 0, 255], [0, 255, 0, 255], [214, 39, 40, 255]]
    assert agent_colors(12).shape == (12, 4)
    np.testing.assert_array_equal(agent_colors(11)[10], agent_colors(1)[0])  # the tab10 cycle
    with pytest.raises(ValueError, match=r"colors\[1\] = 'not-a-colour'"):
        agent_colors(2, ["tab:red", "not-a-colour"])


def test_log_run_colours_from_spec(run, tmp_path):
    path = tmp_path / "col.rrd"
    spec = dict(run["spec"], colors=["k", "tab:orange"])
    log_run(run["file"], spec, path=str(path), quiet=True)
    (static, g), = [c for c in _read(str(path))["/world/goals"] if "Points2D:colors" in c[1]]
    want = rgba8(agent_colors(8, ["k", "tab:orange"]))
    got = [[(v >> s) & 255 for s in (24, 16, 8, 0)] for v in g["Points2D:colors"][0]]
    assert got == want.tolist()


def test_cli_rerun(tmp_path):
    out = tmp_path / "cli"
    rrd = tmp_path / "cli.rrd"
    res = subprocess.run([sys.executable, "-m", "netalt.cli", "run", "swap2", "--out", str(out), "--quiet",
                          "--no-figures", "--set", "steps=20", "--rerun", str(rrd)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    data = _read(str(rrd))
    assert "/world/agents" in data and "/metrics/agent_1/phi2" in data
    _verify(rrd)


def _free_port():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_web_viewer_serves(run):
    import urllib.request

    grpc_port, web_port = _free_port(), _free_port()
    rec = log_run(run["file"], web=True, wait=False, open_browser=False, grpc_port=grpc_port, web_port=web_port,
                  quiet=True)
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=10) as r:
            assert r.status == 200
    finally:
        rec.disconnect()


def test_log_run_one_dimensional_outputs_on_lanes(tmp_path):
    """A platoon (1-D outputs) is drawn along the road, one lane per rider."""
    out = tmp_path / "pl"
    spec = get_builtin("platoon")
    spec["steps"] = 10
    run_scenario(spec, str(out), figures=False, progress=False)
    d = load_trajectory(os.path.join(out, "trajectory.npz"))
    path = tmp_path / "pl.rrd"
    log_run(d, path=str(path), quiet=True)
    s, pos = _series(_read(str(path)), "/world/agents", "Points2D:positions")
    np.testing.assert_array_equal(s, np.arange(10))
    for k in (0, 9):
        p = np.array(pos[k], dtype=np.float32)
        np.testing.assert_array_equal(p[:, 0], d["x"][k, :, 0].astype(np.float32))
        np.testing.assert_array_equal(p[:, 1], -np.arange(4, dtype=np.float32))
    _verify(path)
