"""The commands that look at results: ``netalt animate RUN_DIR`` and ``netalt plot DIR``."""
from __future__ import annotations

import json
import os
import sys

__all__ = ["add_view_commands"]


def _cmd_animate(args) -> int:
    from .plots import animate_run

    path = args.output or os.path.join(args.run_dir, "animation.gif")
    try:
        animate_run(args.run_dir, path, fps=args.fps, max_frames=args.frames, dpi=args.dpi)
    except FileNotFoundError as exc:
        print(f"netalt: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"animation": path}))
    return 0


def _cmd_plot(args) -> int:
    from .plots import plot_sweep, read_results, sweep_parameters, write_figures

    d = args.dir
    if os.path.exists(os.path.join(d, "trajectory.npz")):  # a run folder: redraw its figures
        print(json.dumps({"figures": write_figures(d, args.output or d)}))
        return 0
    try:
        rows = read_results(d)
    except FileNotFoundError:
        print(f"netalt: error: {d!r} holds neither a trajectory.npz (a run) nor a results.csv (a sweep)",
              file=sys.stderr)
        return 2
    params = sweep_parameters(rows, d)
    x = args.x or (params[0] if params else None)
    y = args.y or (params[1] if len(params) > 1 and params[1] != x else None)
    if x is None:
        print("netalt: error: no parameter column found in the sweep table; name one with --x", file=sys.stderr)
        return 2
    kinds = ["heatmap", "lines"] if args.kind == "both" else [args.kind]
    if y is None:
        kinds = ["lines"]
    out = args.output or os.path.join(d, "plots")
    os.makedirs(out, exist_ok=True)
    written = []
    try:
        for metric in args.metric or ["detour_mean", "arrival_max", "infeasible_steps"]:
            for kind in kinds:
                path = os.path.join(out, f"{metric}_{kind}.png")
                plot_sweep(rows, x=x, y=y, metric=metric, kind=kind, path=path)
                written.append(path)
    except KeyError as exc:
        print(f"netalt: error: {exc.args[0]}", file=sys.stderr)
        return 2
    print(json.dumps({"x": x, "y": y, "plots": written}))
    return 0


def add_view_commands(sub) -> None:
    """Add ``animate`` and ``plot`` to the ``netalt`` subcommand parsers ``sub``."""
    p_an = sub.add_parser("animate", help="write OUT/animation.gif of a finished run folder")
    p_an.add_argument("run_dir", help="a folder written by `netalt run` (holds trajectory.npz)")
    p_an.add_argument("--output", default=None, help="file to write (.gif, or .mp4 if ffmpeg is installed); "
                                                     "default RUN_DIR/animation.gif")
    p_an.add_argument("--fps", type=int, default=15, help="frames per second (default 15)")
    p_an.add_argument("--frames", type=int, default=120, help="at most this many frames (default 120)")
    p_an.add_argument("--dpi", type=int, default=80, help="resolution (default 80)")
    p_an.set_defaults(fn=_cmd_animate)
    p_pl = sub.add_parser("plot", help="plot a sweep's results.csv (or redraw a run folder's figures)")
    p_pl.add_argument("dir", help="a sweep folder (holds results.csv) or a run folder (holds trajectory.npz)")
    p_pl.add_argument("--x", default=None, help="parameter column on the x axis (default: the first grid column)")
    p_pl.add_argument("--y", default=None, help="second parameter (default: the second grid column)")
    p_pl.add_argument("--metric", action="append", default=None,
                      help="metric column, repeatable (default: detour_mean, arrival_max, infeasible_steps)")
    p_pl.add_argument("--kind", choices=["heatmap", "lines", "both"], default="both",
                      help="heat map over x and y, lines against x (one per y), or both (default)")
    p_pl.add_argument("--output", default=None, help="folder for the PNGs (default DIR/plots, or DIR for a run)")
    p_pl.set_defaults(fn=_cmd_plot)
