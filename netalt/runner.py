"""Run a scenario end to end: build, simulate, save trajectory, metrics and figures.

Output folders are checked before anything runs (a file, an unwritable or unreachable folder
is a :class:`~netalt.scenarios.ScenarioError` naming it); every file is written atomically
(a temporary file in the same folder, then a rename; no temporary file is left behind on
failure); JSON outputs are strict JSON (non-finite numbers become ``null``).
"""
from __future__ import annotations

import copy
import json
import math
import os
import tempfile

import numpy as np

from .metrics import compute_metrics
from .scenarios import ScenarioError, build, validate_spec
from .simulate import SimulationError, simulate
from .trajectory import Trajectory

__all__ = ["run_scenario", "write_outputs", "check_out_dir", "json_safe", "write_json"]


def json_safe(obj):
    """``obj`` with every non-finite float replaced by ``None`` and NumPy scalars/arrays as Python."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def write_json(obj, path: str) -> None:
    """Write ``obj`` as strict JSON to ``path`` atomically (temp file in the folder, then rename)."""
    text = json.dumps(json_safe(obj), indent=2, allow_nan=False, default=str)
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".json", dir=folder)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def check_out_dir(out_dir: str, *, what: str = "--out") -> None:
    """Create ``out_dir`` if needed and check that files can be written there.

    Raises :class:`ScenarioError` naming the folder: it is a file, cannot be created, or is not writable.
    """
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise ScenarioError(f"{what} {out_dir!r} is a file, expected a folder (it is created if missing)")
    try:
        os.makedirs(out_dir, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".probe-", dir=out_dir)
        os.close(fd)
        os.remove(probe)
    except OSError as exc:
        raise ScenarioError(f"{what} {out_dir!r} is not a writable folder: {exc.strerror or exc}") from None


def write_outputs(traj: Trajectory, spec: dict, out_dir: str, *, figures: bool = True, label: str = "") -> dict:
    """Write ``trajectory.npz``, ``metrics.json`` and (optionally) PNG figures to ``out_dir``."""
    os.makedirs(out_dir, exist_ok=True)
    traj.meta.setdefault("scenario", spec.get("name", "custom"))
    traj.meta["spec"] = spec
    traj.save(os.path.join(out_dir, "trajectory.npz"))
    metrics = compute_metrics(traj, arrive_tol=spec.get("arrive_tol", 0.05))
    metrics["scenario"] = spec.get("name", "custom")
    write_json(metrics, os.path.join(out_dir, "metrics.json"))
    if figures and traj.T > 0:
        from .plots import write_figures

        write_figures(traj, out_dir, title=f"{spec.get('name', '')}{' ' + label if label else ''}")
    return metrics


def _normal(full: dict) -> dict:
    return json.loads(json.dumps(json_safe(full), sort_keys=True, default=str))


def _short(v, width: int = 60) -> str:
    r = repr(v)
    return r if len(r) <= width else r[: width - 3] + "..."


def _differences(saved: dict, asked: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(saved) | set(asked)):
        a, b = saved.get(k, "<missing>"), asked.get(k, "<missing>")
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}: saved {_short(a)}, requested {_short(b)}")
    return out


def _resume_from(d: str, asked: dict):
    """The saved trajectory in ``d`` if it may be continued with the full spec ``asked``, else None.

    Same spec: continue. Only ``steps`` larger than what is saved: extend the run. Anything
    else is refused (a ScenarioError saying what differs).
    """
    path = os.path.join(d, "trajectory.npz")
    if not os.path.exists(path):
        return None
    try:
        prev = Trajectory.load(path)
    except Exception as exc:  # a damaged file: any reader error
        raise ScenarioError(f"--resume: {path!r} is not a readable trajectory ({type(exc).__name__}: {exc}); "
                            "remove it or run without --resume") from None
    saved = prev.meta.get("spec")
    if not isinstance(saved, dict):  # e.g. Trajectory.save from the Python API: nothing to compare
        raise ScenarioError(f"--resume: {path!r} holds no scenario spec (it was not written by netalt run), so it "
                            "cannot be checked against this request; use another --out or drop --resume")
    try:
        saved_full = _normal(validate_spec(saved))
    except ScenarioError as exc:
        raise ScenarioError(f"--resume: the spec saved in {path!r} is not valid today ({exc}); run without --resume") from None
    want = _normal(asked)
    diff = [x for x in _differences(saved_full, want) if not x.startswith("steps:")]
    if diff:
        raise ScenarioError(f"--resume: the run saved in {d!r} was made with another scenario ({'; '.join(diff[:6])}"
                            f"{'; ...' if len(diff) > 6 else ''}); use another --out or drop --resume")
    if prev.T > asked["steps"]:
        raise ScenarioError(f"--resume: the run saved in {d!r} has {prev.T} steps, more than the requested steps = "
                            f"{asked['steps']}; ask for steps >= {prev.T} or drop --resume")
    return prev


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
        Continue the run saved in ``out_dir``: the request must be the saved scenario (a
        ``ScenarioError`` names what differs), except ``steps``, which may be larger (the run
        is extended). A finished run of the same length is returned as it is.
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
            check_out_dir(d)
            path = os.path.join(d, "trajectory.npz")
            ck = lambda tr, path=path: tr.save(path)
        prev = _resume_from(d, b.spec) if resume and d is not None else None
        try:
            traj = simulate(b.filter, b.x0, steps=b.steps, integrator=b.integrator, progress=progress,
                            meta={"scenario": b.spec["name"]}, checkpoint=ck, checkpoint_every=checkpoint_every,
                            resume=prev)
        except SimulationError as exc:
            if d is not None:
                write_outputs(exc.trajectory, b.spec, d, figures=False)
            raise
        except ValueError as exc:  # the spec was built: only the saved run can be at fault
            if prev is None:
                raise
            raise ScenarioError(f"--resume: {os.path.join(d, 'trajectory.npz')!r} cannot be continued ({exc}); "
                                "remove it or run without --resume") from None
        metrics = write_outputs(traj, b.spec, d, figures=figures, label="" if label == "rule" else "(no rule)") if d else compute_metrics(traj, arrive_tol=b.spec["arrive_tol"])
        result[label] = {"trajectory": traj, "metrics": metrics, "spec": b.spec, "built": b}
    if baseline and out_dir is not None and figures:
        from .plots import plot_comparison

        r, bl = result["rule"]["trajectory"], result["baseline"]["trajectory"]
        plot_comparison({"Hamilton's rule": r, "no rule (baseline)": bl}, path=os.path.join(out_dir, "comparison.png"))
    return result
