"""Command line: ``netalt list``, ``run``, ``sweep``, ``animate``, ``plot`` (docs/scenarios.md)."""
from __future__ import annotations

import argparse
import json
import os
import sys

from .cli_view import add_view_commands

__all__ = ["main"]


def _cmd_list(args) -> int:
    from .scenarios import BUILTIN

    for name, spec in BUILTIN.items():
        print(f"{name:16s} {spec['description']}")
    return 0


def _cmd_run(args) -> int:
    from .runner import json_safe, run_scenario
    from .scenarios import ScenarioError, apply_overrides, load_scenario, validate_spec
    from .simulate import SimulationError

    try:
        spec = apply_overrides(load_scenario(args.scenario), args.set)
        full = validate_spec(spec)
        if args.check:  # everything a run checks before its first step, and nothing else
            from .scenarios import build

            b = build(spec)
            print(json.dumps({"scenario": b.spec["name"], "valid": True, "n": b.net.n, "steps": b.steps}))
            return 0
        if args.out is None:
            raise ScenarioError("--out DIR is required (except with --check)")
        _threads(args, len(full["agents"]["initial"]))
    except ValueError as exc:
        return _failed(exc, out=args.out, what="the outputs")
    try:
        res = run_scenario(spec, args.out, baseline=args.baseline, figures=not args.no_figures,
                           progress=not args.quiet, resume=args.resume)
    except (ScenarioError, SimulationError, OSError) as exc:
        return _failed(exc, out=args.out, what="the outputs")
    traj = res["rule"]["trajectory"]
    if args.rerun or args.rerun_spawn or args.rerun_web:
        from .rerun_log import log_run

        log_run(traj, res["rule"]["spec"], path=args.rerun, spawn=args.rerun_spawn, web=args.rerun_web)
    if args.animate and traj.T > 0:
        from .plots import animate_run

        print(f"netalt: animation in {animate_run(traj, os.path.join(args.out, 'animation.gif'))}", file=sys.stderr)
    m = res["rule"]["metrics"]
    summary = {k: m.get(k) for k in ("scenario", "steps", "all_arrived", "arrival_time", "detour", "min_separation",
                                      "infeasible_steps", "consistency_violations", "cut")}
    print(json.dumps(json_safe(summary), default=str, allow_nan=False))
    if traj.cut:
        print(f"netalt: run cut short: {traj.cut_reason}; the completed steps are saved", file=sys.stderr)
        return 130 if "interrupted" in traj.cut_reason else 1
    return 0


def _cmd_sweep(args) -> int:
    import os

    from .runner import check_out_dir, write_json
    from .scenarios import ScenarioError
    from .sweep import load_sweep, plan, read_done, sweep, write_rows

    table = os.path.join(args.out, "results.csv")
    try:
        cfg = load_sweep(args.file)
        chunk = cfg["chunk"] if args.chunk is None else args.chunk
        plan(cfg["base"], cfg["grid"], seeds=cfg["seeds"], chunk=chunk)  # every point checked before any run
        _threads(args, chunk * len((cfg["base"].get("agents") or {}).get("initial") or [0]))
        check_out_dir(args.out)
        _check_sweep_resume(args, cfg)
        done = read_done(table) if args.resume else set()
    except ValueError as exc:
        return _failed(exc, out=args.out, what="the results")
    try:
        if not args.resume and os.path.exists(table):
            os.remove(table)
        write_json({k: cfg[k] for k in ("base", "grid", "seeds")}, os.path.join(args.out, "sweep.json"))
        rows = sweep(cfg["base"], cfg["grid"], seeds=cfg["seeds"], chunk=chunk,
                     scheduler=args.scheduler, traj_dir=os.path.join(args.out, "trajectories") if args.trajectories else None,
                     progress=not args.quiet, done=done, on_rows=lambda r: write_rows(r, table, append=True))
    except (ScenarioError, OSError) as exc:
        return _failed(exc, out=args.out, what="the results")
    print(json.dumps({"scenarios_run": len(rows), "skipped": len(done), "table": table}))
    return 0


def _failed(exc: Exception, *, out: str, what: str) -> int:
    """Say why a command stopped; its exit code: 2 for bad input (a ValueError, e.g.
    ScenarioError), 1 for a run that failed (SimulationError) or outputs that cannot be written."""
    from .simulate import SimulationError

    if isinstance(exc, ValueError):
        print(f"netalt: error: {exc}", file=sys.stderr)
        return 2
    if isinstance(exc, SimulationError):
        print(f"netalt: run failed, partial trajectory saved in {out}: {exc}", file=sys.stderr)
        return 1
    # OSError: the folder was checked before the run; a disk that fills up mid-run ends here.
    print(f"netalt: error: cannot write {what} in {out!r}: {exc.strerror or exc}", file=sys.stderr)
    return 1


def _check_sweep_resume(args, cfg) -> None:
    """--resume continues only the sweep that OUT holds (OUT/sweep.json), never another one."""
    import os

    from .runner import json_safe
    from .scenarios import ScenarioError

    saved_path = os.path.join(args.out, "sweep.json")
    if not args.resume or not os.path.exists(saved_path):
        return
    try:
        with open(saved_path) as fh:
            saved = json.load(fh)
    except (OSError, ValueError) as exc:
        raise ScenarioError(f"--resume: {saved_path!r} is not readable ({exc}); remove it or drop --resume") from None
    if not isinstance(saved, dict):
        raise ScenarioError(f"--resume: {saved_path!r} is not a sweep description (a JSON table); remove it or drop --resume")
    asked = json.loads(json.dumps(json_safe({k: cfg[k] for k in ("base", "grid", "seeds")}), default=str))
    bad = [k for k in ("base", "grid", "seeds") if saved.get(k) != asked[k]]
    if bad:
        raise ScenarioError(f"--resume: {args.out!r} holds another sweep (its {', '.join(bad)} differ from {args.file!r}); "
                            "use another --out or drop --resume")


def _threads(args, rows: int) -> None:
    """torch's thread count for this run: --threads, else $NETALT_THREADS, else by size (netalt.threads)."""
    from .threads import use_threads

    use_threads(rows, requested=args.threads)


_THREADS_HELP = ("torch threads (default: $NETALT_THREADS, else 1 below 16384 agent rows per step and the "
                 "idle cores above; docs/performance.md, Threads)")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="netalt", description="Hamilton's rule for altruism in multi-agent systems")
    sub = parser.add_subparsers(dest="cmd", required=True)
    p_list = sub.add_parser("list", help="list the built-in scenarios")
    p_list.set_defaults(fn=_cmd_list)
    p_run = sub.add_parser("run", help="run a built-in scenario or a TOML file")
    p_run.add_argument("scenario", help="built-in name (see `netalt list`) or path to a .toml file")
    p_run.add_argument("--out", help="output folder (required unless --check)")
    p_run.add_argument("--check", action="store_true", help="validate and build the scenario, run nothing (exit 0 or 2)")
    p_run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override a scenario field, dotted keys (e.g. rule.quadratic=false, couplings.0.gamma=0.2)")
    p_run.add_argument("--baseline", action="store_true", help="also run without the rule into OUT/baseline and draw comparison.png")
    p_run.add_argument("--resume", action="store_true", help="continue the cut run saved in OUT from its last step")
    p_run.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p_run.add_argument("--quiet", action="store_true", help="no progress bar")
    p_run.add_argument("--rerun", metavar="FILE", help="write a Rerun recording (.rrd)")
    p_run.add_argument("--rerun-spawn", action="store_true", help="open the Rerun desktop viewer")
    p_run.add_argument("--rerun-web", action="store_true", help="serve the Rerun web viewer on localhost")
    p_run.add_argument("--animate", action="store_true", help="also write OUT/animation.gif")
    p_run.add_argument("--threads", type=int, default=None, help=_THREADS_HELP)
    p_run.set_defaults(fn=_cmd_run)
    p_sw = sub.add_parser("sweep", help="run a grid of scenarios as batches, write OUT/results.csv")
    p_sw.add_argument("file", help="sweep TOML file (see docs/sweeps.md)")
    p_sw.add_argument("--out", required=True, help="output folder")
    p_sw.add_argument("--scheduler", default=None, help="'local' for a Dask LocalCluster, or a scheduler address tcp://HOST:PORT")
    p_sw.add_argument("--chunk", type=int, default=None, help="scenarios per batch (overrides the file)")
    p_sw.add_argument("--trajectories", action="store_true", help="also write every scenario's trajectory")
    p_sw.add_argument("--resume", action="store_true", help="skip scenarios already in OUT/results.csv")
    p_sw.add_argument("--quiet", action="store_true", help="no progress bar")
    p_sw.add_argument("--threads", type=int, default=None, help=_THREADS_HELP)
    p_sw.set_defaults(fn=_cmd_sweep)
    add_view_commands(sub)
    args = parser.parse_args(argv)
    return args.fn(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
