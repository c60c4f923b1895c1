"""Run metrics: arrival, path length and detour, separation, feasibility, Theorem 1."""
from __future__ import annotations

import math

import numpy as np

from .qp.types import FALLBACK_NAMES, SOLVER_NAMES
from .runview import as_view
from .trajectory import Trajectory

__all__ = ["compute_metrics"]


def _nan_to_none(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _health(traj: Trajectory, scenario: int) -> dict:
    """The run-health flag of one scenario from the ``health`` field (first flagged step)."""
    from .health import HEALTH_FLAGS

    h = traj.steps.get("health")
    flagged = np.nonzero(h[:, scenario])[0] if h is not None and len(h) else []
    if len(flagged) == 0:
        return {"ok": True, "flag": None, "step": None, "t": None, "reason": ""}
    k = int(flagged[0])
    cuts = traj.meta.get("scenario_cuts", {})
    reason = cuts.get(str(traj.meta.get("scenario_index", scenario)), "") or traj.cut_reason
    return {"ok": False, "flag": HEALTH_FLAGS[int(h[k, scenario])], "step": k, "t": float(traj.t[k]), "reason": reason}


def _upto(traj: Trajectory, k: int) -> Trajectory:
    """Steps ``0 .. k-1`` and states ``0 .. k`` of a trajectory."""
    return Trajectory(t=traj.t[: k + 1], x=traj.x[: k + 1], steps={n: v[:k] for n, v in traj.steps.items()},
                      goals=traj.goals, meta=traj.meta, edges=traj.edges[:k], cut=True, cut_reason=traj.cut_reason)


def compute_metrics(traj: Trajectory, *, scenario: int = 0, arrive_tol: float = 0.05, outputs: np.ndarray | None = None) -> dict:
    """Metrics of scenario ``scenario`` of a trajectory, as a JSON-ready dict.

    Parameters
    ----------
    traj : Trajectory, RunView, dict or path
        Read through :func:`netalt.runview.as_view`, like the figures and Rerun.
    scenario : int
    arrive_tol : float
        An agent has arrived once its output is within this distance of its goal.
    outputs : (T+1, n, p) array, optional
        Agent outputs over time; default the recorded ``y`` (``Agent.output`` of every state: a
        unicycle's look-ahead point, a double integrator's position); files without ``y`` fall
        back to the first ``p`` state coordinates.

    Returns
    -------
    dict with per-agent lists ``arrival_time`` (None if never), ``path_length``,
    ``straight_distance`` (start to end), ``detour`` (path minus that straight line, >= 0), ``final_distance``, and
    totals ``min_separation``, ``infeasible_agent_steps``, ``infeasible_steps``,
    ``fallback`` and ``solver`` counts, ``consistency_checked_steps``,
    ``consistency_violations``, ``consistency_violation_steps``, ``max_sum_w_phi2``, ``deadlocked``, and
    the Theorem 1 monitor's counts (:mod:`netalt.monitor`): ``positive_sum_steps``,
    ``bound_holds_steps``, ``residual_alarm_steps``, ``deficit_steps``, ``budget_infeasible_steps``,
    ``max_team_bound``.

    ``health`` (:mod:`netalt.health`): ``{"ok", "flag", "step", "t", "reason"}``. A scenario the
    run-health monitor flagged at step ``k`` is reported ``cut`` with that reason, its metrics
    are those of steps ``0 .. k-1`` (the states up to ``x_k``), and ``all_arrived`` is False:
    a run that left its scales is not a success, whatever it reached before.
    """
    health = _health(traj, scenario)
    flagged = health["step"] is not None
    if flagged:  # metrics of the part before the run left its scales
        traj = _upto(traj, health["step"])
        outputs = None if outputs is None else outputs[: health["step"] + 1]
    v = as_view(traj, scenario=scenario, outputs=outputs, with_edges=False)
    path, motion = _path_metrics(v, arrive_tol=arrive_tol)
    out = {"steps": v.T, "duration": float(v.t[-1] - v.t[0]), "cut": bool(v.cut) or flagged,
           "cut_reason": health["reason"] or v.cut_reason, "health": health, "arrive_tol": arrive_tol, **path}
    if out["all_arrived"] is not None:
        out["all_arrived"] = out["all_arrived"] and not flagged
    if v.T > 0:
        out.update(_step_metrics(v.fields))
        out["deadlocked"] = _deadlocked(v, *motion)
    return out


def _path_metrics(v, *, arrive_tol: float) -> tuple[dict, tuple]:
    """Arrival, path length, detour and distances of one scenario's outputs ``y: (T+1, n, p)``;
    also ``(arrival, seg)`` (per-agent arrival times, ``(T, n)`` segment lengths) for the deadlock test."""
    goals, y, t = v.goals, v.y, v.t
    if goals is None:  # a goal-free certificate: nothing to arrive at, no goal distances
        return _goal_free_path(y)
    dist = np.linalg.norm(y - goals[None], axis=-1)  # (T+1, n)
    arrived = dist <= arrive_tol
    first = np.where(arrived.any(0), arrived.argmax(0), -1)
    arrival = [float(t[k]) if k >= 0 else None for k in first]
    seg = np.linalg.norm(np.diff(y, axis=0), axis=-1)
    path = seg.sum(0)
    # Detour: path length beyond the straight line from start to where the agent ended.
    straight = np.linalg.norm(y[0] - y[-1], axis=-1)
    out = {
        "arrival_time": arrival,
        "all_arrived": bool(all(a is not None for a in arrival)),
        "path_length": path.tolist(),
        "straight_distance": straight.tolist(),
        "goal_distance_start": np.linalg.norm(y[0] - goals, axis=-1).tolist(),
        "detour": (path - straight).tolist(),
        "final_distance": dist[-1].tolist(),
    }
    return out, (arrival, seg)


def _goal_free_path(y: np.ndarray) -> tuple[dict, tuple]:
    """Path metrics without goals: lengths and detours; arrival, goal distances and
    ``all_arrived`` are None (undefined, not False)."""
    n = y.shape[1]
    seg = np.linalg.norm(np.diff(y, axis=0), axis=-1)
    path, straight = seg.sum(0), np.linalg.norm(y[0] - y[-1], axis=-1)
    none = [None] * n
    out = {"arrival_time": none, "all_arrived": None, "path_length": path.tolist(), "straight_distance": straight.tolist(),
           "goal_distance_start": none, "detour": (path - straight).tolist(), "final_distance": none}
    return out, (None, seg)


def _deadlocked(v, arrival: list | None, seg: np.ndarray) -> list:
    """Per agent: not arrived at the end and (nearly) still over the last 10% of the run
    (None for every agent without goals)."""
    if arrival is None:
        return [None] * seg.shape[1]
    T, t = v.T, v.t
    tail = max(1, T // 10)
    speed_tail = seg[-tail:].mean(0) / (t[1] - t[0]) if T > 1 else np.zeros(seg.shape[1])
    return [bool(a is None and sp < 1e-3) for a, sp in zip(arrival, speed_tail)]


def _step_metrics(s: dict) -> dict:
    """Totals of the per-step fields ``(T, n)`` / ``(T,)``: feasibility, solver and fallback
    counts, Theorem 1 consistency, the monitor's counts and the event counts."""
    feas = s["feasible"].astype(bool)
    return {
        "min_separation": _nan_to_none(float(s["min_separation"].min())),
        "infeasible_agent_steps": int((~feas).sum()),
        "infeasible_steps": int((~feas).any(-1).sum()),
        "infeasible_per_agent": (~feas).sum(0).tolist(),
        "rule_active_agent_steps": int(s["active"].sum()),
        "fallback": {name: int((s["fallback"] == code).sum()) for code, name in FALLBACK_NAMES.items()},
        "solver": {name: int((s["solver"] == code).sum()) for code, name in SOLVER_NAMES.items()} | {"none": int((s["solver"] < 0).sum())},
        "consistency_checked_steps": int(s["consistency_checked"].sum()),
        "consistency_violations": int(s["consistency_violation"].sum()),
        "consistency_violation_steps": np.nonzero(s["consistency_violation"])[0].tolist()[:100],
        "max_sum_w_phi2": float(s["sum_w_phi2"].max()),
        "max_sum_w_phi2_checked": _nan_to_none(float(np.where(s["consistency_checked"], s["sum_w_phi2"], -np.inf).max())),
        "undirected_steps": int(s["undirected"].sum()),
        **_monitor_metrics(s),
        "events": {
            "coincident_pair_steps": int((s["coincident_pairs"] > 0).sum()) if "coincident_pairs" in s else 0,
            "vanishing_normal_agent_steps": int(s["vanishing_normal"].sum()) if "vanishing_normal" in s else 0,
            "at_goal_agent_steps": int(s["at_goal"].sum()) if "at_goal" in s else 0,
            "weight_ratio_max": float((s["weights"].max(-1) / s["weights"].min(-1)).max()),
        },
    }


def _monitor_metrics(s: dict) -> dict:
    """Counts of the Theorem 1 monitor's fields (absent in files written before it existed)."""
    if "team_bound" not in s:
        return {}
    return {
        "positive_sum_steps": int(s["sum_w_phi2_positive"].sum()),
        "bound_holds_steps": int(s["bound_holds"].sum()),
        "residual_alarm_steps": int(s["residual_alarm"].sum()),
        "deficit_steps": int((s["deficit_agents"] > 0).sum()),
        "budget_infeasible_steps": int((~s["budget_feasible"].astype(bool)).sum()),
        "max_team_bound": float(s["team_bound"].max()),
    }
