"""Batched sweeps: batch == separate runs, Dask == local, resume, CLI."""
import math

import numpy as np
import pytest

from netalt.cli import main as cli_main
from netalt.scenarios import apply_overrides, get_builtin
from netalt.simulate import simulate
from netalt.sweep import build_batch, expand_grid, read_done, sweep


def _base(steps=80):
    return apply_overrides(get_builtin("swap8"), [f"steps={steps}", "agents.jitter=0.01"])


GRID = {"agents.weights.0": [1.0, 1e3], "certificate.sigma1": [0.5, 1.0]}


def test_batched_run_equals_separate_runs():
    items = expand_grid(_base(), GRID, seeds=[1, 2])
    specs = [s for s, _ in items]
    built, _ = build_batch(specs)
    assert built.x0.shape == (8, 8, 2)
    batched = simulate(built.filter, built.x0, steps=built.steps, record_edges=False)
    for b, spec in enumerate(specs):
        one, _ = build_batch([spec])
        single = simulate(one.filter, one.x0, steps=one.steps, record_edges=False)
        np.testing.assert_allclose(batched.x[:, b], single.x[:, 0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(batched.steps["phi2"][:, b], single.steps["phi2"][:, 0], rtol=1e-12, atol=1e-12)


def test_structure_change_splits_groups():
    rows = sweep(_base(120), {"couplings.0.gamma": [0.05, 0.1]}, seeds=[0], progress=False)
    assert [r["couplings.0.gamma"] for r in rows] == [0.05, 0.1]
    assert rows[0]["min_separation"] != rows[1]["min_separation"]


def _same(a, b):
    assert len(a) == len(b)
    for ra, rb in zip(a, b):
        for k, v in ra.items():
            if isinstance(v, float) and math.isnan(v):
                assert math.isnan(rb[k])
            else:
                assert rb[k] == v, k


def test_dask_local_cluster_equals_local_sweep():
    pytest.importorskip("dask.distributed")
    base = _base(40)
    local = sweep(base, GRID, seeds=[1], chunk=2, progress=False)
    dask = sweep(base, GRID, seeds=[1], chunk=2, scheduler="local", progress=False)
    _same(local, dask)


def test_sweep_cli_resume(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text('base = "swap2"\nseeds = [0, 1]\n[set]\nsteps = 30\n"agents.jitter" = 0.01\n[grid]\n"agents.weights.1" = [1.0, 10.0]\n')
    out = tmp_path / "o"
    assert cli_main(["sweep", str(f), "--out", str(out), "--quiet"]) == 0
    assert read_done(str(out / "results.csv")) == {0, 1, 2, 3}
    # drop the last two rows, resume: only they are run again
    lines = (out / "results.csv").read_text().splitlines()
    (out / "results.csv").write_text("\n".join(lines[:3]) + "\n")
    assert cli_main(["sweep", str(f), "--out", str(out), "--quiet", "--resume"]) == 0
    assert read_done(str(out / "results.csv")) == {0, 1, 2, 3}
    assert cli_main(["sweep", str(tmp_path / "missing.toml"), "--out", str(out)]) == 2


def test_grid_key_errors():
    from netalt.scenarios import ScenarioError

    with pytest.raises(ScenarioError, match="non-empty list"):
        expand_grid(_base(), {"dt": []})
