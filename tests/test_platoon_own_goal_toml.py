"""``[nominal] type = "own_goal"``: OwnGoalCLF from a scenario file builds the Python object's nominal."""
from __future__ import annotations

import re

import pytest
import torch

from netalt import CruiseGoal
from netalt.nominal import OwnGoalCLF
from netalt.scenarios import ScenarioError, apply_overrides, build, get_builtin, load_scenario
from netalt.simulate import simulate
from support import cli_run_rejected

PACE = [14.0, 11.16, 11.16, 11.16]  # the leader's own speed, the domestiques pace it (docs/platoon.md)
TOML = """
[nominal]
type = "own_goal"
certificate = {{type = "cruise", speeds = {speeds}, sigma1 = 0.5, sigma2 = 0.5}}
"""


def _spec_from_toml(tmp_path, steps=40):
    base = get_builtin("platoon")
    path = tmp_path / "own.toml"
    path.write_text(TOML.format(speeds=PACE))
    spec = dict(base, steps=steps, nominal=load_scenario(str(path))["nominal"])
    return spec


def test_toml_own_goal_builds_the_python_nominal(tmp_path):
    spec = _spec_from_toml(tmp_path)
    b = build(spec)
    nom = b.filter.nominal
    assert type(nom) is OwnGoalCLF and isinstance(nom.certificate, CruiseGoal)
    ref_cert = b.net.certificate
    py = OwnGoalCLF(CruiseGoal(torch.tensor(PACE, dtype=torch.float64), finish=ref_cert.finish,
                               sigma1=ref_cert.sigma1, sigma2=ref_cert.sigma2))
    assert torch.equal(nom.certificate.speeds, py.certificate.speeds)
    assert torch.equal(nom.certificate.finish, py.certificate.finish)

    # the same run as the Python object set on the filter (the example's way), bit for bit
    tr = simulate(b.filter, b.x0, steps=b.steps, integrator=b.integrator)
    b2 = build(get_builtin("platoon") | {"steps": spec["steps"]})
    b2.filter.nominal = py
    tr2 = simulate(b2.filter, b2.x0, steps=b2.steps, integrator=b2.integrator)
    assert torch.equal(torch.as_tensor(tr.x), torch.as_tensor(tr2.x))
    assert torch.equal(torch.as_tensor(tr.steps["u_nom"]), torch.as_tensor(tr2.steps["u_nom"]))
    # and not the network's own min-norm CLF nominal: the domestiques' nominal pulls harder
    tr0 = simulate(build(get_builtin("platoon") | {"steps": spec["steps"]}).filter, b.x0, steps=b.steps, integrator=b.integrator)
    d = torch.as_tensor(tr.steps["u_nom"])[:, 0, 1:, 0] - torch.as_tensor(tr0.steps["u_nom"])[:, 0, 1:, 0]
    assert d.max() > 0.1
    # the leader's nominal: the same speed in both certificates, so the same formula on the same state
    assert torch.allclose(torch.as_tensor(tr.steps["u_nom"])[0, 0, 0], torch.as_tensor(tr0.steps["u_nom"])[0, 0, 0])


def test_toml_own_goal_batched_equals_single(tmp_path):
    spec = _spec_from_toml(tmp_path, steps=5)
    one = build(spec)
    batch = build([spec, dict(spec, seed=1)], batched=True)
    assert type(batch.filter.nominal) is OwnGoalCLF
    assert torch.equal(batch.filter.nominal.certificate.speeds, one.filter.nominal.certificate.speeds)


_BAD = [
    (['nominal={"type": "own_goal"}'], r"nominal.certificate is required for nominal.type = 'own_goal'"),
    (['nominal={"type": "own_goal", "certificate": "cruise"}'], r"nominal.certificate must be a certificate table .*got 'cruise'"),
    (['nominal={"type": "own_goal", "certificate": {"type": "fast"}}'], r"nominal.certificate.type must be one of .*got 'fast'"),
    (['nominal={"type": "own_goal", "certificate": {"type": "cruise", "speeds": [1, 2]}}'],
     r"nominal.certificate.speeds must have one entry per agent \(n = 4\), got 2 entries"),
    (['nominal={"type": "own_goal", "certificate": {"type": "cruise", "speeds": [14, 11, 11, 11], "sigma1": -1}}'],
     r"nominal.certificate.sigma1 .*-1"),
    (['nominal={"type": "own_goal", "certificate": {"type": "cruise", "speeds": [14, 11, 11, 11], "spedes": 1}}'],
     r"unknown key nominal.certificate.'spedes'"),
    (['nominal={"type": "own_goal", "certificate": {"type": "lookahead"}}'],
     r"nominal.certificate.type = 'lookahead' needs agents whose state is \(position, velocity\).*SingleIntegrator", "swap2"),
    (['nominal={"type": "own_goal", "eps": "x", "certificate": {"type": "cruise", "speeds": [14, 11, 11, 11]}}'],
     r"nominal.eps must be a number, got 'x'"),
    (['nominal={"type": "own_goal", "eps": -1, "certificate": {"type": "cruise", "speeds": [14, 11, 11, 11]}}'],
     r"nominal: OwnGoalCLF: eps must be >= 0, got -1"),
    (['nominal={"type": "clf", "eps": -1}'], r"nominal: MinNormCLF: eps must be >= 0, got -1"),
]


@pytest.mark.parametrize("sets, match, scenario", [c + ("platoon",) * (3 - len(c)) for c in _BAD], ids=[c[0][0] for c in _BAD])
def test_bad_own_goal_is_exit_2_naming_the_field(sets, match, scenario, tmp_path, capsys):
    """Found at build time or when the spec is read: one line, exit 2, the field and the value."""
    line = cli_run_rejected(scenario, sets, tmp_path / "o", capsys)
    assert re.search(match, line), line
    with pytest.raises(ScenarioError, match=match):
        build(apply_overrides(get_builtin(scenario), sets))
