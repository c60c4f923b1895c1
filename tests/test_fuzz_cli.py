"""The CLI/TOML fuzz (scripts/fuzz_cli.py) on a bounded budget: exit 0, or exit 2 with one line
naming a field, or exit 1 with a one-line run message; never a traceback."""
import importlib.util
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _fuzz():
    spec = importlib.util.spec_from_file_location("fuzz_cli", ROOT / "scripts" / "fuzz_cli.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_cli_fuzz_bounded():
    fuzz = _fuzz()
    res = fuzz.campaign(range(400), run_share=0.05)
    assert not res["fails"], res["fails"][:3]
    by_outcome = {}
    for (cat, outcome), k in res["counts"].items():
        by_outcome[outcome] = by_outcome.get(outcome, 0) + k
    # the generator reaches both sides: valid specs that build (and some that run) and rejections
    assert by_outcome.get("ok", 0) >= 20 and by_outcome.get("rejected", 0) >= 200, by_outcome
    assert {c for c, _ in res["counts"]} >= {"set", "toml", "sweep"}


def test_cli_fuzz_invariant_catches_a_traceback(monkeypatch):
    """The check can fail: a build that raises a bare exception is reported as FAIL."""
    fuzz = _fuzz()
    import netalt.scenarios.builder as builder

    def boom(*a, **k):
        raise RuntimeError("boom")

    monkeypatch.setattr(builder, "build", boom)
    monkeypatch.setattr("netalt.scenarios.build", boom, raising=False)
    case = dict(seed=0, scenario="swap2", category="set", mutations=[("dt", 0.01)], full_run=False, text_value=False)
    assert fuzz.run_case(case)["outcome"] == "FAIL"


def test_campaign_finding_452407_goals_of_width_zero_exit_2(tmp_path, capsys):
    """`netalt run --check` on the platoon with `goals = [[], [], [], []]` (the campaign's TOML case
    452407: `agents.goals[3][0] = null`, which TOML drops) must exit 2 naming agents.goals."""
    from netalt.cli import main as cli_main
    from netalt.scenarios.builtin import get_builtin

    fuzz = _fuzz()
    spec = get_builtin("platoon-equal")
    spec["agents"] = dict(spec["agents"], goals=[[], [], [], []])
    path = tmp_path / "s.toml"
    path.write_text(fuzz.to_toml(spec))  # the fuzz's own TOML writer, as in the campaign
    rc = cli_main(["run", str(path), "--check"])
    err = capsys.readouterr().err
    assert rc == 2 and "agents.goals" in err, (rc, err)
