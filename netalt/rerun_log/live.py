"""Log a run step by step (row-oriented ``rec.log``), for live viewing while it runs."""
from __future__ import annotations

import numpy as np

from ..runview import RunView, agent_colors, as_view, rgba8
from .layout import (TEAM_METRICS, agent_series, arrow_geometry, build_blueprint, distance_circles, log_static, r_max_of,
                     radius_of)
from .sinks import block, open_stream, rerun_sdk

__all__ = ["RerunLogger"]

_STEP_INPUTS = ("u", "u_nom", "phi0", "phi1", "phi2", "rule_lhs", "weights", "feasible", "active", "solver",
                "fallback") + TEAM_METRICS


class RerunLogger:
    """Log a run step by step (row-oriented ``rec.log``; slower than :func:`log_run`).

    ``log_step(k, t, x, ...)`` logs step ``k`` (state ``x (n, d)`` at time ``t`` and any of the
    step fields, named as in :data:`netalt.recorders.STEP_FIELDS`, plus ``edges=(src, dst)``).
    ``update(traj)`` logs the steps of a (growing) trajectory not yet logged, so it can be
    passed as ``simulate(..., checkpoint=logger.update, checkpoint_every=10)`` for live viewing.
    Call :meth:`close` at the end (also a context manager).
    """

    def __init__(self, n: int, *, goals=None, spec=None, path=None, spawn=False, web=False, recording_id=None,
                 application_id: str = "netalt", grpc_port: int | None = None, spawn_port: int = 9876,
                 web_port: int | None = None, open_browser: bool = True, scenario: int = 0, radius: float | None = None,
                 trail_every: int = 5):
        rr = self._rr = rerun_sdk()
        self.n, self.spec, self.scenario = int(n), spec or {}, scenario
        self.colors = rgba8(agent_colors(self.n, self.spec.get("colors")))
        self.goals = None if goals is None else np.asarray(goals, dtype=np.float64)
        self.trail_every = max(1, int(trail_every))
        self._web, self._spawn = web, spawn
        # The static part (goals, styles) from a view of the goals alone: no step yet.
        x0 = self.goals[None] if self.goals is not None else np.zeros((1, self.n, 2))
        self._static = RunView(t=np.zeros(1), x=x0, y=x0, goals=self.goals, spec=self.spec)
        self.p = self._static.p
        name = self._static.name
        self.rec, self.path, uri = open_stream(rr, application_id=application_id, recording_id=recording_id,
                                               path=path, spawn=spawn, web=web,
                                               blueprint=build_blueprint(self.n, name=name), grpc_port=grpc_port,
                                               spawn_port=spawn_port, name=name)
        if web:
            rr.serve_web_viewer(web_port=web_port, open_browser=open_browser, connect_to=uri)
        self.radius = radius if radius is not None else radius_of(self._static)
        log_static(rr, self.rec, self._static, self.colors, self.radius)
        from ..barriers.shapes import shapes_of

        self._distance = shapes_of(self._static).distance  # the spec's pairwise barrier, drawn every step
        self._trail = [[] for _ in range(self.n)]
        self.steps_logged = 0

    def log_step(self, k: int, t: float, x, *, edges=None, **fields):
        """Log step ``k``: ``x (n, d)``; ``fields`` any of phi0, phi1, phi2, rule_lhs, weights,
        feasible, active, solver, fallback, u, u_nom ((n,) or (n, m)) and any of
        :data:`~netalt.rerun_log.layout.TEAM_METRICS` (scalars);
        ``edges`` a pair of int arrays ``(src, dst)``."""
        rr, rec = self._rr, self.rec
        rec.set_time("step", sequence=int(k))
        rec.set_time("sim_time", duration=float(t))
        x = np.asarray(x, dtype=np.float64)
        pos = self._static.plane(x[..., :self.p])
        w = fields.get("weights")
        labels = None
        if w is not None:
            w = np.asarray(w, dtype=np.float64)
            labels = [f"agent {i} (w={w[i]:.3g})" for i in range(self.n)]
        rec.log("world/agents", rr.Points2D(pos, labels=labels, colors=self.colors, radii=[self.radius]))
        self._log_trails(k, pos)
        if self._distance:
            rec.log("world/barriers/distance", rr.LineStrips2D(distance_circles(pos, self._distance)))
        if edges is not None:
            self._log_graph(pos, edges, w)
        one = {key: np.asarray(val, dtype=np.float64)[None] for key, val in fields.items()}
        for i in range(self.n):
            for s, vals in agent_series(one, i, 1).items():
                rec.log(f"metrics/agent_{i}/{s}", rr.Scalars(float(vals[0])))
        for s in TEAM_METRICS:
            if s in fields:
                rec.log(f"metrics/team/{s}", rr.Scalars(float(np.asarray(fields[s]))))
        self.steps_logged = max(self.steps_logged, int(k) + 1)

    def _log_trails(self, k, pos):
        for i in range(self.n):
            if k % self.trail_every == 0 or not self._trail[i]:
                self._trail[i].append(pos[i])
            self.rec.log(f"world/trails/agent_{i}", self._rr.LineStrips2D([np.array(self._trail[i] + [pos[i]])]))

    def _log_graph(self, pos, edges, w):
        rr = self._rr
        src, dst = (np.asarray(a, dtype=np.int64) for a in edges)
        one = RunView(t=np.zeros(2), x=pos[None], y=pos[None], goals=None, edges=[(src, dst)])
        s, d, mutual = one.graph(0)
        o, v = arrow_geometry(pos, s, d, self.radius)
        self.rec.log("world/graph", rr.Arrows2D(origins=o, vectors=v, colors=self.colors[s]))
        self.rec.log("world/graph/mutual", rr.LineStrips2D([pos[list(m)] for m in mutual]))
        if w is not None:
            r = r_max_of(w, src, dst, self.n)
            for i in np.flatnonzero(np.isfinite(r)):
                self.rec.log(f"metrics/agent_{i}/r_max", rr.Scalars(float(r[i])))

    def update(self, traj):
        """Log the steps of ``traj`` (Trajectory, dict or view) after the last one logged."""
        v = as_view(traj, scenario=self.scenario)
        for k in range(self.steps_logged, v.T):
            fields = {f: v.fields[f][k] for f in _STEP_INPUTS if f in v.fields}
            self.log_step(k, float(v.t[k]), v.x[k], edges=v.edges[k], **fields)

    __call__ = update

    def close(self, *, wait: bool = False):
        """Flush; disconnect unless a live viewer is attached (``wait`` blocks on a web viewer)."""
        self.rec.flush()
        if self._web and wait:
            block(self.rec)
        elif not (self._web or self._spawn):
            self.rec.disconnect()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
