"""One path from a scenario spec to objects (issue 11 item 2): batched or not, registries,
user classes named in TOML."""
from __future__ import annotations

import copy
import json
import textwrap

import numpy as np
import pytest
import torch

from netalt.cli import main as cli_main
from netalt.scenarios import BUILTIN, ScenarioError, build, get_builtin, register, validate_spec
from netalt.scenarios.registry import REGISTRIES, resolve
from netalt.simulate import simulate

STEPS = 3


def _variant(name: str) -> dict:
    """A second scenario of the same structure: other weights, certificate gains, jittered starts."""
    spec = copy.deepcopy(BUILTIN[name])
    n = len(spec["agents"]["initial"])
    spec["agents"]["weights"] = [float(2 + k) for k in range(n)]
    spec["agents"]["jitter"] = 0.003
    spec["seed"] = 7
    cert = spec.setdefault("certificate", {})
    cert["sigma1"], cert["sigma2"] = 1.5 * cert.get("sigma1", 1.0), 0.8 * cert.get("sigma2", 1.0)
    return spec


def _params(obj) -> dict:
    return {k: (v.tolist() if isinstance(v, torch.Tensor) else v) for k, v in vars(obj).items()
            if not k.startswith("_") and isinstance(v, (int, float, str, bool, torch.Tensor))}


def _same_objects(one, batch):
    """The same kinds of objects with the same parameters (per-scenario tensors excepted)."""
    full = validate_spec(one.spec)
    cert_cls = resolve("certificate", full["certificate"]["type"], "certificate.type")
    # the class the spec names (the platoon's CruiseGoal), in both builds
    assert type(one.net.certificate) is cert_cls and type(batch.net.certificate) is cert_cls
    assert [type(c) for c in one.net.couplings] == [type(c) for c in batch.net.couplings]
    for c1, cb in zip(one.net.couplings, batch.net.couplings):
        assert _params(c1) == _params(cb)
    assert [type(a) for a in one.net.agent_types] == [type(a) for a in batch.net.agent_types]
    for a1, ab in zip(one.net.agent_types, batch.net.agent_types):
        assert _params(a1) == _params(ab)
    assert type(one.filter.nominal) is type(batch.filter.nominal)
    assert _params(one.filter.nominal) == _params(batch.filter.nominal)
    assert (one.integrator, one.steps, one.filter.dt) == (batch.integrator, batch.steps, batch.filter.dt)
    assert one.filter.rule.to_dict() == batch.filter.rule.to_dict()
    assert (one.filter.solver, one.filter.objective, one.filter.bounds_on) == \
        (batch.filter.solver, batch.filter.objective, batch.filter.bounds_on)
    assert one.filter.bounds.kind == batch.filter.bounds.kind
    assert [type(c) for c in one.filter.barriers] == [type(c) for c in batch.filter.barriers]


@pytest.mark.parametrize("name", sorted(BUILTIN))
def test_batched_build_equals_single_build(name):
    specs = [get_builtin(name), _variant(name)]
    for s in specs:
        s["steps"] = STEPS
    batch = build(specs, batched=True)
    tb = simulate(batch.filter, batch.x0, steps=STEPS, integrator=batch.integrator, record_edges=False, progress=False)
    assert batch.x0.shape[0] == 2
    n = batch.net.n
    gains_b = batch.net.certificate.gains(2, n, dtype=torch.float64)
    for b, spec in enumerate(specs):
        one = build(spec)
        _same_objects(one, batch)
        assert batch.specs[b] == one.spec
        np.testing.assert_array_equal(batch.x0[b], one.x0[0])
        for gb, g1 in zip(gains_b, one.net.certificate.gains(1, n, dtype=torch.float64)):
            np.testing.assert_array_equal(gb[b], g1[0])
        # ... and the same run, scenario by scenario: states, outputs and every recorded field
        ts = simulate(one.filter, one.x0, steps=STEPS, integrator=one.integrator, record_edges=False, progress=False)
        np.testing.assert_allclose(tb.x[:, b], ts.x[:, 0], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(tb.y[:, b], ts.y[:, 0], rtol=1e-12, atol=1e-12)
        assert set(tb.steps) == set(ts.steps)
        for key, v in ts.steps.items():
            np.testing.assert_allclose(tb.steps[key][:, b], v[:, 0], rtol=1e-12, atol=1e-12, err_msg=key)
    # the variant really differs (else the comparison above could not tell the scenarios apart)
    assert not np.allclose(tb.steps["weights"][:, 0], tb.steps["weights"][:, 1])
    assert not np.array_equal(gains_b[0][0], gains_b[0][1])


def test_platoon_batch_keeps_the_cruise_certificate_and_per_agent_bounds():
    """The sweep path used to build LookaheadGoal for the platoon and fail to broadcast its
    per-rider power limits; now it is the single build's CruiseGoal with the bounds tiled."""
    from netalt.agents.rider import CruiseGoal
    from netalt.sweep import sweep

    batch = build([get_builtin("platoon"), get_builtin("platoon-equal")], batched=True)
    assert isinstance(batch.net.certificate, CruiseGoal)
    assert np.asarray(batch.filter.bounds.upper).shape == (8, 1)
    base = get_builtin("platoon")
    base["steps"] = 4
    rows = sweep(base, {"agents.weights.0": [1.0, 1e3]}, progress=False)
    assert len(rows) == 2 and all(np.isfinite(r["detour_mean"]) for r in rows)


def test_batch_of_different_structures_rejected():
    a, b = get_builtin("swap2"), get_builtin("swap2")
    b["dt"] = 0.02
    with pytest.raises(ScenarioError, match="differ only in batchable fields"):
        build([a, b], batched=True)


# ----------------------------------------------------------------------------- user classes
USER_MODULE = '''
import torch
from netalt import Agent, Coupling, QuadraticGoal
from netalt.nominal import NominalController


class Skater(Agent):
    """A single integrator with drag: x' = -c x + u (2-D)."""
    state_dim = input_dim = output_dim = 2

    def __init__(self, *, drag: float = 0.5):
        if not drag >= 0:
            raise ValueError(f"Skater: drag must be >= 0, got {drag!r}")
        self.drag = float(drag)

    def f(self, x):
        return -self.drag * x

    def g(self, x):
        return torch.eye(2, dtype=x.dtype).expand(x.shape[0], 2, 2)


class HalfGoal(QuadraticGoal):
    """0.5 |y* - y|^2 scaled by a user factor."""

    def __init__(self, goals, *, scale: float = 1.0, sigma1=1.0, sigma2=1.0):
        super().__init__(goals, sigma1=sigma1, sigma2=sigma2)
        self.scale = float(scale)

    def V(self, x, y):
        return self.scale * super().V(x, y)


class Zero(NominalController):
    def __call__(self, net, x, terms, t):
        return torch.zeros(x.shape[0], net.n, net.m, dtype=x.dtype)
'''


@pytest.fixture()
def user_pkg(tmp_path, monkeypatch):
    pkg = tmp_path / "netalt_user_pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "mod.py").write_text(USER_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    return "netalt_user_pkg.mod"


def _user_toml(mod, **extra):
    return textwrap.dedent(f'''
        steps = 20
        [agents]
        type = "{mod}:Skater"
        params = {{drag = {extra.get("drag", 0.3)}}}
        initial = [[-1.0, 0.0], [1.0, 0.02]]
        goals = [[1.0, 0.0], [-1.0, 0.02]]
        [certificate]
        type = "{mod}:HalfGoal"
        scale = 2.0
        [[couplings]]
        type = "repulsion"
        gamma = 0.1
        delta = 0.5
        [bounds]
        kind = "norm"
        radius = 1.0
    ''')


def test_user_classes_named_in_toml_run(tmp_path, user_pkg, capsys):
    f = tmp_path / "user.toml"
    f.write_text(_user_toml(user_pkg))
    out = tmp_path / "out"
    assert cli_main(["run", str(f), "--out", str(out), "--quiet", "--no-figures"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["steps"] == 20
    b = build(validate_spec(__import__("tomllib").loads(_user_toml(user_pkg))))
    assert type(b.net.agent_types[0]).__name__ == "Skater" and b.net.agent_types[0].drag == 0.3
    assert type(b.net.certificate).__name__ == "HalfGoal" and b.net.certificate.scale == 2.0
    # the drag is in the dynamics: with u = 0 the state decays as exp(-c t)
    x = b.x0
    np.testing.assert_allclose(b.net.xdot(x, torch.zeros(1, 2, 2, dtype=x.dtype)), -0.3 * x, rtol=0, atol=1e-15)


@pytest.mark.parametrize("edit, match", [
    (lambda s, m: s.replace("drag = 0.3", "drgg = 0.3"), r"unknown key agents.params.'drgg'; did you mean 'drag'\?"),
    (lambda s, m: s.replace("drag = 0.3", "drag = -1.0"), r"agents: Skater: drag must be >= 0, got -1.0"),
    (lambda s, m: s.replace("drag = 0.3", 'drag = "x"'), r"agents.params.drag must be a number, got 'x'"),
    (lambda s, m: s.replace("scale = 2.0", "scael = 2.0"), r"unknown key certificate.'scael'; did you mean 'scale'\?"),
    (lambda s, m: s.replace(f"{m}:Skater", f"{m}:Skaterr"), r"agents.type = '.*:Skaterr': module .* has no attribute 'Skaterr'"),
    (lambda s, m: s.replace(f"{m}:Skater", "no_such_pkg_xyz:Skater"), r"cannot import module 'no_such_pkg_xyz'"),
    (lambda s, m: s.replace(f"{m}:Skater", f"{m}:HalfGoal"), r"agents.type = .*: expected a subclass of netalt's Agent"),
])
def test_user_classes_get_the_same_validation(tmp_path, user_pkg, edit, match):
    import tomllib

    spec = tomllib.loads(edit(_user_toml(user_pkg), user_pkg))
    with pytest.raises(ScenarioError, match=match):
        build(spec)
    with pytest.raises(ScenarioError, match=match):  # the batched path checks the same
        build([spec, copy.deepcopy(spec)], batched=True)


def test_user_classes_batched_equal_single_and_sweep(user_pkg):
    """A user's classes go through the one builder: a batch of them is the single builds."""
    import tomllib

    from netalt.sweep import sweep

    specs = [tomllib.loads(_user_toml(user_pkg)) for _ in range(2)]
    specs[1]["agents"]["weights"] = [1.0, 4.0]
    specs[1]["certificate"]["sigma1"] = 0.7
    batch = build(specs, batched=True)
    tb = simulate(batch.filter, batch.x0, steps=STEPS, record_edges=False, progress=False)
    for b, spec in enumerate(specs):
        one = build(spec)
        _same_objects(one, batch)
        ts = simulate(one.filter, one.x0, steps=STEPS, record_edges=False, progress=False)
        for key, v in ts.steps.items():
            np.testing.assert_allclose(tb.steps[key][:, b], v[:, 0], rtol=1e-12, atol=1e-12, err_msg=key)
        np.testing.assert_allclose(tb.x[:, b], ts.x[:, 0], rtol=1e-12, atol=1e-12)
    assert type(batch.net.agent_types[0]).__name__ == "Skater" and batch.net.certificate.scale == 2.0
    assert not np.allclose(tb.steps["u"][:, 0], tb.steps["u"][:, 1])  # the two scenarios differ
    specs[0]["steps"] = 3
    rows = sweep(specs[0], {"agents.params.drag": [0.0, 0.6]}, progress=False)
    assert len(rows) == 2 and all(np.isfinite(r["detour_mean"]) for r in rows)
    assert rows[0]["min_separation"] < rows[1]["min_separation"]  # drag slows the approach: it reached the dynamics


def test_register_makes_a_class_reachable_by_name(user_pkg):
    import importlib

    mod = importlib.import_module(user_pkg)
    register("agent", "skater", mod.Skater)
    register("nominal", "zero", mod.Zero)
    try:
        spec = dict(steps=2, agents=dict(type="skater", initial=[[0.0, 0.0]], goals=[[1.0, 0.0]]), nominal=dict(type="zero"))
        b = build(spec)
        tr = simulate(b.filter, b.x0, steps=2, progress=False)
        assert type(b.net.agent_types[0]).__name__ == "Skater" and np.all(tr.steps["u_nom"] == 0)
        with pytest.raises(TypeError, match="expected a subclass of Agent"):
            register("agent", "bad", mod.Zero)
    finally:
        REGISTRIES["agent"][0].pop("skater", None)
        REGISTRIES["nominal"][0].pop("zero", None)
