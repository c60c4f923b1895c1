"""Run a scenario end to end: build, simulate, save trajectory, metrics and figures."""
from __future__ import annotations

import copy
import json
import os

import numpy as np

from .metrics import compute_metrics
from .scenarios import build
from .simulate import SimulationError, simulate
from .trajectory import Trajectory

__all__ = ["run_scenario", "write_outputs"]


def write_outputs(traj: Trajectory, spec: dict, out_dir: str, *, figures: bool = True, label: str = "") -> dict:
    """Write ``trajectory.npz``, ``metrics.json`` and (optionally) PNG figures to ``out_dir``."""
    os.makedirs(out_dir, exist_ok=True)
    traj.meta.setdefault("scenario", spec.get("name", "custom"))
    traj.meta["spec"] = spec
    traj.save(os.path.join(out_dir, "trajectory.npz"))
    metrics = compute_metrics(traj, arrive_tol=spec.get("arrive_tol", 0.05))
    metrics["scenario"] = spec.get("name", "custom")
    with open(os.path.join(out_dir, "metrics.json"), "w") as fh:
        json.dump(metrics, fh, indent=2)
    if figures and traj.T > 0:
        from .plots import write_figures

        write_figures(traj, out_dir, title=f"{spec.get('name', '')}{' ' + label if label else ''}")
    return metrics


def run_scenario(spec: dict, out_dir: str | None = None, *, baseline: bool = False, figures: bool = True,
                 progress: bool | None = None, checkpoint_every: int = 100, resume: bool = False) -> dict:
    """Build and run ``spec``; with ``out_dir`` write its outputs there.

    Parameters
    ----------
    spec : dict
        A scenario spec (see :mod:`netalt.scenarios.spec`).
    out_dir : str, optional
    baseline : bool
        Also run the same scenario with the rule disabled into ``out_dir/baseline`` and draw
        ``comparison.png``.
    resume : bool
        Continue the cut run saved in ``out_dir`` (its spec from the file is used) instead of
        starting over; a finished run is left as it is.
    checkpoint_every : int
        Save the partial trajectory this often, so an interrupted run loses nothing.

    Returns
    -------
    dict with ``trajectory`` (Trajectory), ``metrics`` (dict), and ``baseline`` when asked.
    """
    result = {}
    specs = [("rule", spec)]
    if baseline:
        base = copy.deepcopy(spec)
        base.setdefault("rule", {})["enabled"] = False
        specs.append(("baseline", base))
    for label, sp in specs:
        b = build(sp)
        d = None if out_dir is None else (out_dir if label == "rule" else os.path.join(out_dir, "baseline"))
        ck = None
        if d is not None:
            os.makedirs(d, exist_ok=True)
            path = os.path.join(d, "trajectory.npz")
            ck = lambda tr, path=path: tr.save(path)
        prev = None
        if resume and d is not None and os.path.exists(os.path.join(d, "trajectory.npz")):
            prev = Trajectory.load(os.path.join(d, "trajectory.npz"))
            saved = prev.meta.get("spec")
            if saved is not None:
                b = build(saved)
        try:
            traj = simulate(b.filter, b.x0, steps=b.steps, integrator=b.integrator, progress=progress,
                            meta={"scenario": b.spec["name"]}, checkpoint=ck, checkpoint_every=checkpoint_every,
                            resume=prev)
        except SimulationError as exc:
            if d is not None:
                write_outputs(exc.trajectory, b.spec, d, figures=False)
            raise
        metrics = write_outputs(traj, b.spec, d, figures=figures, label="" if label == "rule" else "(no rule)") if d else compute_metrics(traj, arrive_tol=b.spec["arrive_tol"])
        result[label] = {"trajectory": traj, "metrics": metrics, "spec": b.spec, "built": b}
    if baseline and out_dir is not None and figures:
        from .plots import plot_comparison

        r, bl = result["rule"]["trajectory"], result["baseline"]["trajectory"]
        plot_comparison({"Hamilton's rule": r, "no rule (baseline)": bl}, path=os.path.join(out_dir, "comparison.png"))
    return result
