"""Write docs/api.md from the docstrings of netalt's public API.

    .venv/bin/python scripts/gen_api.py          # rewrite docs/api.md
    .venv/bin/python scripts/gen_api.py --check  # exit 1 if docs/api.md is out of date
"""
from __future__ import annotations

import argparse
import importlib
import inspect
import pathlib
import sys

MODULES = [
    ("netalt", None),
    ("netalt.sweep", ["sweep", "plan", "expand_grid", "build_batch", "run_batch", "load_sweep"]),
    ("netalt.scenarios", ["load_scenario", "build", "Built", "validate_spec", "apply_overrides", "register", "get_builtin"]),
    ("netalt.rule", ["rule_rows", "input_rate", "RuleRows"]),
    ("netalt.monitor", ["Theorem1Monitor", "monitor_step", "step_capability", "theorem1_scale", "rule_scale", "MONITOR_FIELDS"]),
    ("netalt.team", ["team_inputs", "connected_components", "TeamResult"]),
    ("netalt.capability", ["capability", "shifted_rows"]),
    ("netalt.sigma2", ["adapt_sigma2"]),
    ("netalt.lagrangian", ["Lagrangian"]),
    ("netalt.cclf", ["q_c", "a_edges", "b_nodes", "phi"]),
    ("netalt.qp", ["solve", "InputBounds", "QPResult", "Problem", "validate", "violation_minimiser", "as_float64",
                   "check_finite"]),
    ("netalt.recorders", ["Recorder", "Run", "default_recorders", "StepFields", "Theorem1Monitor", "EventCounts", "EdgeLog", "Checkpoint", "Progress"]),
    ("netalt.step", ["Step", "take_step", "initial_input"]),
    ("netalt.trajectory", ["RunRecord"]),
    ("netalt.barriers", ["Barrier", "BarrierIndex", "PairwiseDistance", "CircularObstacles", "ArenaWalls",
                         "BarrierOutput", "BarrierTerms", "BarrierRows", "shares", "barrier_terms", "barrier_rows"]),
    ("netalt.health", ["RunHealth"]),
    ("netalt.diff", ["rollout", "weighted_goal_cost", "weighted_arrival_cost", "soft_time_to_goal"]),
    ("netalt.metrics", ["compute_metrics"]),
    ("netalt.threads", ["pick_threads", "use_threads", "available_cores", "idle_cores"]),
    ("netalt.neighbors", ["radius_edges"]),
    ("netalt.edges", ["fixed_edges_from_digraph"]),
    ("netalt.runview", ["as_view", "RunView", "agent_colors"]),
    ("netalt.plots", ["plot_trajectories", "plot_graph", "plot_phi2", "plot_road", "plot_comparison", "write_figures",
                      "animate_run", "plot_sweep", "read_results", "sweep_parameters", "draw_barriers", "pyplot"]),
]


def _sig(obj) -> str:
    try:
        return str(inspect.signature(obj))
    except (TypeError, ValueError):
        return "(...)"


def render() -> str:
    out = ["# API reference", "", "Generated from the docstrings by `scripts/gen_api.py`; do not edit by hand.", ""]
    for modname, names in MODULES:
        mod = importlib.import_module(modname)
        names = names or list(getattr(mod, "__all__", []))
        out += [f"## `{modname}`", ""]
        for name in names:
            obj = getattr(mod, name)
            kind = "class" if inspect.isclass(obj) else "function"
            out += [f"### `{modname}.{name}{_sig(obj)}`" if kind == "function" else f"### class `{modname}.{name}{_sig(obj)}`", ""]
            doc = inspect.getdoc(obj) or "(no docstring)"
            out += ["```text", doc, "```", ""]
            if kind == "class":
                for mname, member in inspect.getmembers(obj):
                    if mname.startswith("_") and mname != "__call__":
                        continue
                    if not (inspect.isfunction(member) or isinstance(inspect.getattr_static(obj, mname), property)):
                        continue
                    if mname not in vars(obj):
                        continue
                    mdoc = inspect.getdoc(member)
                    if not mdoc:
                        continue
                    sig = "" if isinstance(inspect.getattr_static(obj, mname), property) else _sig(member)
                    out += [f"- `{name}.{mname}{sig}`: " + mdoc.splitlines()[0]]
                out.append("")
    return "\n".join(out).rstrip() + "\n"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--check", action="store_true")
    args = ap.parse_args()
    path = pathlib.Path(__file__).resolve().parents[1] / "docs" / "api.md"
    text = render()
    if args.check:
        if not path.exists() or path.read_text() != text:
            print("docs/api.md is out of date: run .venv/bin/python scripts/gen_api.py", file=sys.stderr)
            return 1
        return 0
    path.write_text(text)
    print(f"wrote {path} ({len(text)} chars)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
