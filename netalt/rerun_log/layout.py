"""What a recording contains: the entity tree, the static entities, the derived series, the blueprint."""
from __future__ import annotations

import numpy as np

from ..runview import RunView

__all__ = ["AGENT_METRICS", "TEAM_METRICS", "build_blueprint", "log_static", "agent_series", "arrow_geometry",
           "radius_of", "star", "log_barriers", "distance_circles"]

#: Per-agent scalar series, ``name -> trajectory field`` (derived ones computed in :func:`agent_series`).
AGENT_METRICS = ("V", "phi1", "phi2", "rule_lhs", "slack", "w", "active", "feasible", "solver", "fallback",
                 "speed", "nominal_speed", "deviation")
#: Team scalar series (trajectory fields of shape (T,); each logged when the run recorded it).
TEAM_METRICS = ("sum_w_phi2", "team_bound", "bound_holds", "sum_w_phi2_positive", "residual_alarm", "deficit_agents",
                "total_deficit", "budget_feasible", "consistency_violation", "consistency_checked", "min_separation",
                "num_edges", "undirected")

_FIELD_OF = {"V": "phi0", "phi1": "phi1", "phi2": "phi2", "rule_lhs": "rule_lhs", "w": "weights",
             "active": "active", "feasible": "feasible", "solver": "solver", "fallback": "fallback"}
_MUTUAL_COLOR = (150, 150, 150, 255)


def radius_of(view: RunView) -> float:
    """The drawn agent radius: 2 % of the largest side of the box around the run (a fifth of
    the lane spacing for 1-D outputs, whose box is as long as the road)."""
    return 0.02 * view.extent() if view.p >= 2 else 0.2


def star(center, r: float, k: int = 5) -> np.ndarray:
    """A closed ``k``-pointed star outline ``(2k+1, 2)`` of outer radius ``r``."""
    ang = np.pi / 2 + np.arange(2 * k + 1) * np.pi / k
    rad = np.where(np.arange(2 * k + 1) % 2 == 0, r, 0.45 * r)
    return np.stack([center[0] + rad * np.cos(ang), center[1] + rad * np.sin(ang)], axis=-1)


def build_blueprint(n: int, *, name: str | None = None):
    """The default layout: the world (2-D) beside phi2 per agent, sum_i w_i phi2_i, and the
    rule's slack and weights per agent (tabs)."""
    from .sinks import rerun_sdk

    rrb = rerun_sdk().blueprint
    per_agent = lambda s: [f"/metrics/agent_{i}/{s}" for i in range(n)]  # noqa: E731
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(origin="/world", name=name or "world"),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/metrics", contents=per_agent("phi2"), name="phi2 per agent"),
                rrb.TimeSeriesView(origin="/metrics/team",
                                   contents=["/metrics/team/sum_w_phi2", "/metrics/team/team_bound"],
                                   name="sum_i w_i phi2_i and the team bound"),
                rrb.Tabs(
                    rrb.TimeSeriesView(origin="/metrics", contents=per_agent("slack"), name="slack = -rule_lhs"),
                    rrb.TimeSeriesView(origin="/metrics", contents=per_agent("active"), name="rule active"),
                    rrb.TimeSeriesView(origin="/metrics", contents=per_agent("w"), name="weights"),
                    rrb.TimeSeriesView(origin="/metrics", contents=per_agent("V"), name="V (phi0)"),
                    rrb.TimeSeriesView(origin="/metrics/team",
                                       contents=["/metrics/team/min_separation", "/metrics/team/residual_alarm",
                                                 "/metrics/team/deficit_agents"],
                                       name="team"),
                ),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=False,
    )


def log_static(rr, rec, view: RunView, colors: np.ndarray, radius: float) -> None:
    """The entities that do not change: styles, goals and stars, full paths, series names."""
    n = view.n
    rec.log("world/agents", rr.Points2D.from_fields(radii=[radius], colors=colors, show_labels=True), static=True)
    if view.goals is not None:
        g = view.plane(view.goals)
        rec.log("world/goals", rr.Points2D(g, colors=colors, radii=[0.4 * radius],
                                           labels=[f"goal {i}" for i in range(n)], show_labels=False), static=True)
        rec.log("world/goals/stars", rr.LineStrips2D([star(c, 2.0 * radius) for c in g], colors=colors,
                                                     radii=[0.15 * radius]), static=True)
    pos = view.plane()
    for i in range(n):
        ok = np.isfinite(pos[:, i]).all(axis=1)
        faint = colors[i].copy()
        faint[3] = 70
        rec.log(f"world/paths/agent_{i}", rr.LineStrips2D([pos[ok, i]], colors=[faint], radii=[0.12 * radius]),
                static=True)
        rec.log(f"world/trails/agent_{i}", rr.LineStrips2D.from_fields(colors=[colors[i]], radii=[0.2 * radius]),
                static=True)
        for s in AGENT_METRICS + ("r_max",):
            rec.log(f"metrics/agent_{i}/{s}", rr.SeriesLines(colors=[colors[i]], names=[f"agent {i} {s}"]),
                    static=True)
    rec.log("world/graph/mutual", rr.LineStrips2D.from_fields(colors=[_MUTUAL_COLOR], radii=[0.12 * radius]),
            static=True)
    rec.log("world/graph", rr.Arrows2D.from_fields(radii=[0.1 * radius]), static=True)
    log_barriers(rr, rec, view, colors, radius)
    for s in TEAM_METRICS:
        rec.log(f"metrics/team/{s}", rr.SeriesLines(names=[s]), static=True)
    desc = view.spec.get("description")
    if desc:
        rec.log("description", rr.TextDocument(f"# {view.spec.get('name', '')}\n\n{desc}", media_type="text/markdown"),
                static=True)


def agent_series(fields: dict, i: int, T: int) -> dict:
    """``name -> (T,) float array`` of agent ``i``'s series, from per-step ``fields``."""
    out = {}
    for s, f in _FIELD_OF.items():
        if f in fields:
            out[s] = np.asarray(fields[f][:T, i], dtype=np.float64)
    if "rule_lhs" in fields:
        out["slack"] = -np.asarray(fields["rule_lhs"][:T, i], dtype=np.float64)
    for name, key in (("speed", "u"), ("nominal_speed", "u_nom")):
        if key in fields:
            out[name] = np.linalg.norm(np.asarray(fields[key][:T, i], dtype=np.float64), axis=-1)
    if "u" in fields and "u_nom" in fields:
        out["deviation"] = np.linalg.norm(np.asarray(fields["u"][:T, i] - fields["u_nom"][:T, i], dtype=np.float64),
                                          axis=-1)
    return out


def arrow_geometry(pos_k: np.ndarray, src: np.ndarray, dst: np.ndarray, radius: float):
    """Origins and vectors ``(E, 2)`` of one-way arrows ``src -> dst`` at positions ``pos_k (n, 2)``,
    shortened at both ends so they do not hide the points."""
    a, b = pos_k[src], pos_k[dst]
    v = b - a
    L = np.linalg.norm(v, axis=-1, keepdims=True)
    unit = np.divide(v, L, out=np.zeros_like(v), where=L > 0)
    shrink = np.minimum(1.5 * radius, 0.3 * L)
    return a + unit * shrink, v - 2 * unit * shrink


def r_max_of(w_k: np.ndarray, src: np.ndarray, dst: np.ndarray, n: int) -> np.ndarray:
    """``(n,)`` largest relatedness ``w_dst / w_src`` over each agent's out-edges (NaN without)."""
    r = np.full(n, np.nan)
    if len(src):
        np.fmax.at(r, src, w_k[dst] / w_k[src])
    return r


_BARRIER_COLOR = (90, 90, 90, 255)


def log_barriers(rr, rec, view: RunView, colors: np.ndarray, radius: float) -> None:
    """The static barrier shapes (:mod:`netalt.barriers.shapes`): ``world/barriers/obstacles``
    (outlines at ``radius + margin``, where ``h = 0``), ``world/barriers/walls`` (the safe box
    inside the margin), and the style of the per-step ``world/barriers/distance`` circles."""
    from ..barriers.shapes import circle_outline, shapes_of

    sh = shapes_of(view)
    if sh.obstacles:
        rec.log("world/barriers/obstacles", rr.LineStrips2D([circle_outline(c, r + m) for c, r, m in sh.obstacles],
                                                            colors=[_BARRIER_COLOR], radii=[0.15 * radius]), static=True)
    if sh.walls:
        boxes = [np.array([[lo[0] + m, lo[1] + m], [hi[0] - m, lo[1] + m], [hi[0] - m, hi[1] - m],
                           [lo[0] + m, hi[1] - m], [lo[0] + m, lo[1] + m]]) for lo, hi, m in sh.walls]
        rec.log("world/barriers/walls", rr.LineStrips2D(boxes, colors=[_BARRIER_COLOR], radii=[0.2 * radius]), static=True)
    if sh.distance:
        rec.log("world/barriers/distance", rr.LineStrips2D.from_fields(colors=colors, radii=[0.08 * radius]), static=True)


def distance_circles(pos_k: np.ndarray, distance: float, k: int = 32) -> list:
    """One closed circle of radius ``distance / 2`` about each finite position of ``pos_k (n, 2)``:
    two agents' circles overlap exactly when they are closer than the barrier distance."""
    from ..barriers.shapes import circle_outline

    return [circle_outline(p, distance / 2, k) for p in pos_k if np.isfinite(p).all()]
