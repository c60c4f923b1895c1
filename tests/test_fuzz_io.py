"""The second campaign's resume / filesystem / sweep fuzz (scripts/fuzz_io.py): its findings,
a bounded replay, and checks that its invariants can fail."""
from __future__ import annotations

import importlib.util
import json
import math
import os
import pathlib
import sys

import numpy as np
import pytest

_ROOT = pathlib.Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("netalt_fuzz_io", _ROOT / "scripts" / "fuzz_io.py")
fio = importlib.util.module_from_spec(_spec)
sys.modules["netalt_fuzz_io"] = fio
_spec.loader.exec_module(fio)


def _saved(tmp_path, name="swap2", steps=4):
    out = str(tmp_path / "out")
    r = fio.cli(fio.run_args(name, out, {"steps": steps}))
    assert r["rc"] == 0, r
    return out, os.path.join(out, "trajectory.npz")


def _refused(r, *words):
    assert fio.well_formed(r, allow=(2,)) == [], r
    assert all(w in r["err"][0] for w in words), r["err"]


def test_resume_from_a_non_finite_state_is_refused(tmp_path):
    """A readable trajectory.npz whose last state is NaN: `--resume` raised a bare ValueError
    from simulate (`x0 must be finite`), a traceback; now exit 2 naming --resume and the file
    (fuzz_io seed 41)."""
    out, path = _saved(tmp_path)
    z = fio.npz(path)
    z["x"] = z["x"].copy()
    z["x"][-1, 1, 0] = math.nan
    np.savez_compressed(path, **z)
    _refused(fio.cli(fio.run_args("swap2", out, {"steps": 8}, resume=True)), "--resume", "trajectory.npz", "finite")


def test_resume_from_a_file_missing_a_recorded_field_is_refused(tmp_path):
    """A trajectory.npz without one per-step field: `cannot resume: ... no field 'rule_lhs'`
    was a traceback (fuzz_io seed 1159); now exit 2."""
    out, path = _saved(tmp_path)
    z = fio.npz(path)
    del z["rule_lhs"]
    np.savez_compressed(path, **z)
    _refused(fio.cli(fio.run_args("swap2", out, {"steps": 8}, resume=True)), "--resume", "rule_lhs")


@pytest.mark.parametrize("other", ["swap2-weighted", "swap8"])
def test_resume_from_a_file_without_a_spec_is_refused(tmp_path, other):
    """A trajectory saved without its spec (as Trajectory.save from the Python API writes it)
    was continued with whatever was asked: another scenario of the same size ran on from its
    state with exit 0 (fuzz_io seed 1238), one of another size was a traceback (seed 1005)."""
    out, path = _saved(tmp_path, other)
    z = fio.npz(path)
    meta = json.loads(str(z["meta"]))
    meta.pop("spec")
    z["meta"] = np.array(json.dumps(meta))
    np.savez_compressed(path, **z)
    _refused(fio.cli(fio.run_args("swap2", out, {"steps": 8}, resume=True)), "--resume", "no scenario spec")


def test_sweep_resume_with_a_sweep_json_that_is_not_a_table(tmp_path):
    """`netalt sweep --resume` where sweep.json holds a JSON list: AttributeError
    ('list' object has no attribute 'get'); now exit 2 (fuzz_io seed 1008)."""
    f = tmp_path / "sweep.toml"
    f.write_text('base = "swap2"\nseeds = [0]\n[set]\nsteps = 2\n')
    out = str(tmp_path / "out")
    assert fio.cli(["sweep", str(f), "--out", out, "--quiet"])["rc"] == 0
    (tmp_path / "out" / "sweep.json").write_text("[1, 2]")
    _refused(fio.cli(["sweep", str(f), "--out", out, "--quiet", "--resume"]), "--resume", "sweep.json")


def test_bounded_campaign_passes_and_covers_every_category():
    """Seeds of every category and resume mode, as the campaign runs them."""
    seeds, seen = [], set()
    for s in range(400):
        c = fio.draw(s)
        key = (c["category"], c["mode"] if c["category"] == "resume" else "")
        if key not in seen:
            seen.add(key)
            seeds.append(s)
    assert {k[0] for k in seen} == set(fio.CATEGORIES) and {m for c, m in seen if c == "resume"} == set(fio.RESUME_MODES)
    bad = {s: e for s in seeds if (e := fio.run_case(fio.draw(s)))}
    assert not bad, bad


def test_invariants_can_fail(tmp_path):
    """A traceback, a message of two lines, a junk temp file, a changed array or metric, a
    differing sweep row are each reported."""
    assert fio.well_formed(dict(rc=None, err=[], out="", tb="Traceback ...\nKeyError: 'x'"))
    assert fio.well_formed(dict(rc=2, err=["netalt: error: a", "b"], out="", tb=None))
    assert fio.well_formed(dict(rc=1, err=["boom"], out="", tb=None))
    assert fio.well_formed(dict(rc=0, err=[], out="", tb=None), allow=(2,))
    (tmp_path / "trajectory.npz.tmp.npz").write_bytes(b"")
    assert fio.junk(str(tmp_path))
    a = {"x": np.zeros(3)}
    assert fio.same_arrays(a, {"x": np.array([0.0, 0.0, 1e-300])}) and not fio.same_arrays(a, {"x": np.zeros(3)})
    assert fio.same_metrics({"d": [1.0, 2.0]}, {"d": [1.0, 2.0 + 1e-6]})
    row = {"index": "0", "detour_0": "1.0"}
    assert fio.same_rows([row], [{**row, "detour_0": "1.001"}], "t") and not fio.same_rows([row], [dict(row)], "t")
