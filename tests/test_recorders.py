"""Recorders: the trajectory's fields come from them, a user's recorder is saved, resumed and may
cut the run, and simulate and diff.rollout take the same steps."""
import numpy as np
import pytest
import torch

from netalt import SimulationError, Trajectory, simulate
from netalt.diff import rollout
from netalt.recorders import STEP_FIELDS, Recorder, default_recorders
from netalt.scenarios import apply_overrides, build, get_builtin


class Speed(Recorder):
    fields = ("speed",)

    def step(self, k, s):
        return {"speed": s.out.u.norm(dim=-1)}


def _swap2(steps=30):
    return build(apply_overrides(get_builtin("swap2"), [f"steps={steps}"]))


def test_fields_are_the_union_of_the_recorders():
    b = _swap2(5)
    traj = simulate(b.filter, b.x0, steps=5, record_edges=False, recorders=[Speed()])
    assert set(traj.steps) == set(STEP_FIELDS) | {"speed"}
    assert set(STEP_FIELDS) == {f for r in default_recorders() for f in r.fields} - {"edges"}
    assert traj.edges == []
    np.testing.assert_allclose(traj.speed, np.linalg.norm(traj.u, axis=-1))


def test_user_field_saved_loaded_and_resumed(tmp_path):
    b = _swap2(30)
    full = simulate(b.filter, b.x0, steps=30, recorders=[Speed()])
    part = simulate(b.filter, b.x0, steps=12, recorders=[Speed()])
    path = tmp_path / "trajectory.npz"
    part.save(path)
    again = simulate(b.filter, b.x0, steps=30, recorders=[Speed()], resume=Trajectory.load(path))
    assert again.T == 30 and again.speed.shape == full.speed.shape
    np.testing.assert_array_equal(again.speed, full.speed)
    np.testing.assert_array_equal(again.x, full.x)
    # Resuming with a recorder whose field the saved run lacks is refused, naming the field.
    class Other(Speed):
        fields = ("other",)
    with pytest.raises(ValueError, match="no field 'other'"):
        simulate(b.filter, b.x0, steps=30, recorders=[Other()], resume=Trajectory.load(path))


def test_recorder_cuts_the_run_and_checkpoint_sees_it():
    class CutAt(Recorder):
        def start(self, run):
            self.run = run

        def step(self, k, s):
            if k == 6:
                self.run.cut("enough")

    b = _swap2(30)
    saved = []
    traj = simulate(b.filter, b.x0, steps=30, recorders=[CutAt(), Speed()], checkpoint=saved.append)
    assert traj.cut and traj.cut_reason == "enough" and traj.T == 7
    assert len(saved) == 1 and saved[0].T == 7 and saved[0].speed.shape[0] == 7


def test_undeclared_field_is_an_error_with_partial_data():
    class Sloppy(Recorder):
        def step(self, k, s):
            return {"nope": s.out.u}

    b = _swap2(5)
    with pytest.raises(SimulationError, match="does not declare") as info:
        simulate(b.filter, b.x0, steps=5, recorders=[Sloppy()])
    assert info.value.trajectory.cut and info.value.trajectory.T == 0


def test_duplicate_field_is_refused():
    b = _swap2(5)
    with pytest.raises(ValueError, match="declared by two recorders"):
        simulate(b.filter, b.x0, steps=5, recorders=[Speed(), Speed()])


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
def test_simulate_and_rollout_take_the_same_steps(integrator):
    b = build(apply_overrides(get_builtin("swap2"), ["steps=25", "solver=\"exact\""]))
    traj = simulate(b.filter, b.x0, steps=25, integrator=integrator)
    run = rollout(b.filter, b.x0, steps=25, integrator=integrator)
    np.testing.assert_allclose(run["x"].detach().numpy(), traj.x, rtol=1e-12, atol=1e-12)
    for k in ("u", "phi2", "rule_lhs"):
        np.testing.assert_allclose(run[k].detach().numpy(), traj.steps[k], rtol=1e-12, atol=1e-12)
