"""Log a finished run as whole columns (``send_columns``): fast, one call per entity."""
from __future__ import annotations

import math

import numpy as np

from ..runview import RunView, as_view, rgba8
from .layout import (TEAM_METRICS, agent_series, arrow_geometry, build_blueprint, distance_circles, log_static, r_max_of,
                     radius_of)
from .sinks import finish, open_stream, rerun_sdk

__all__ = ["log_run"]


def log_run(traj, spec=None, *, path=None, spawn=False, web=False, recording_id=None, scenario: int = 0,
            trail_every: int | None = None, application_id: str = "netalt", grpc_port: int | None = None,
            spawn_port: int = 9876, web_port: int | None = None, open_browser: bool = True,
            wait: bool | None = None, quiet: bool = False):
    """Log a finished run to Rerun and return its ``rr.RecordingStream``.

    Parameters
    ----------
    traj : Trajectory, dict, RunView or path
        An in-memory :class:`~netalt.trajectory.Trajectory` (scenario ``scenario`` of the batch),
        the dict from :func:`~netalt.trajectory.load_trajectory`, a view, or a run folder.
    spec : dict, optional
        The scenario spec (for ``colors`` and the name); default ``meta['spec']``.
    path : str, optional
        Write a ``.rrd`` file.  When no output at all is given, ``<scenario name>.rrd`` in the
        current folder.
    spawn : bool
        Start the Rerun desktop viewer (listening on ``spawn_port``) and stream to it.
    web : bool
        Host the recording over gRPC on localhost (``grpc_port``, default 9876, or
        ``spawn_port + 1`` with ``spawn``) and serve the web viewer (``web_port``, default 9090).
        With ``wait`` (the default for ``web``) blocks until Ctrl-C so the viewer can load it.
    recording_id : str, optional
        Default: a fresh UUID, so logging twice in one process gives two recordings.
    trail_every : int, optional
        Update the ``world/trails`` strips every this many steps (default ``ceil(T / 250)``),
        with the path sampled at the same stride plus the current point; keeps the file small.

    The file-only case disconnects the stream before returning, so the file is complete; with
    ``spawn`` or ``web`` the stream stays connected (data is flushed).
    """
    rr = rerun_sdk()
    view = as_view(traj, scenario=scenario, spec=spec)
    colors = rgba8(view.colors())
    radius = radius_of(view)
    if wait is None:
        wait = bool(web)
    rec, path, uri = open_stream(rr, application_id=application_id, recording_id=recording_id, path=path,
                                 spawn=spawn, web=web, blueprint=build_blueprint(view.n, name=view.name),
                                 grpc_port=grpc_port, spawn_port=spawn_port, name=view.name)
    rec.send_recording_name(view.name)
    log_static(rr, rec, view, colors, radius)
    if view.T > 0:
        cols = _Columns(rr, rec, view)
        cols.agents()
        cols.trails(trail_every)
        cols.graph(colors, radius)
        cols.distance()
        cols.scalars()
    finish(rr, rec, path=path, spawn=spawn, web=web, uri=uri, web_port=web_port, open_browser=open_browser,
           wait=wait, quiet=quiet)
    return rec


class _Columns:
    """The temporal entities of one view, each sent as columns over the ``step``/``sim_time`` timelines."""

    def __init__(self, rr, rec, view: RunView):
        self.rr, self.rec, self.v = rr, rec, view
        self.T = view.T
        self.pos = view.plane()  # (T+1, n, 2)
        self.w = view.weights()
        self.r_max = np.full((self.T, view.n), np.nan)

    def idx(self, sel=None):
        steps = np.arange(self.T, dtype=np.int64)
        st = steps if sel is None else steps[sel]
        return [self.rr.TimeColumn("step", sequence=st), self.rr.TimeColumn("sim_time", duration=self.v.t[st])]

    def agents(self):
        """Positions every step; labels per step only if the weights change."""
        rr, v, T, n = self.rr, self.v, self.T, self.v.n
        w = self.w
        pts = self.pos[:T].reshape(-1, 2)
        if w is None or bool(np.all(w[:T] == w[:1])):
            self.rec.log("world/agents", rr.Points2D.from_fields(labels=v.labels(0)), static=True)
            cols = rr.Points2D.columns(positions=pts)
        else:
            labels = [lab for k in range(T) for lab in v.labels(k)]
            cols = rr.Points2D.columns(positions=pts, labels=labels)
        self.rec.send_columns("world/agents", indexes=self.idx(), columns=cols.partition([n] * T))

    def trails(self, trail_every):
        """The path sampled every ``every`` steps plus the current point."""
        T = self.T
        every = max(1, int(trail_every) if trail_every else math.ceil(T / 250))
        upd = np.unique(np.concatenate([np.arange(0, T, every), [T - 1]]))
        sel = np.zeros(T, dtype=bool)
        sel[upd] = True
        for i in range(self.v.n):
            p = self.pos[:, i]
            strips = []
            for k in upd:
                pts = np.concatenate([p[0:k + 1:every], p[k:k + 1]]) if k % every else p[0:k + 1:every]
                strips.append(pts[np.isfinite(pts).all(axis=1)])
            self.rec.send_columns(f"world/trails/agent_{i}", indexes=self.idx(sel),
                                  columns=self.rr.LineStrips2D.columns(strips=strips).partition([1] * len(strips)))

    def graph(self, colors, radius):
        """One-way edges as arrows in the source's colour, mutual pairs as grey lines; ``r_max``."""
        rr, v = self.rr, self.v
        origins, vectors, acol, a_len, segs, s_len = [], [], [], [], [], []
        for k in range(self.T):
            src, dst, mutual = v.graph(k)
            o, vec = arrow_geometry(self.pos[k], src, dst, radius)
            origins.append(o)
            vectors.append(vec)
            acol.append(colors[src])
            a_len.append(len(o))
            segs.extend(self.pos[k][list(m)] for m in mutual)
            s_len.append(len(mutual))
            if self.w is not None:
                self.r_max[k] = r_max_of(self.w[k], *v.edges[k], v.n)

        def cat(a, shape, dt):
            return np.concatenate(a).astype(dt) if sum(map(len, a)) else np.zeros(shape, dtype=dt)

        self.rec.send_columns("world/graph", indexes=self.idx(), columns=rr.Arrows2D.columns(
            origins=cat(origins, (0, 2), np.float64), vectors=cat(vectors, (0, 2), np.float64),
            colors=cat(acol, (0, 4), np.uint8)).partition(a_len))
        self.rec.send_columns("world/graph/mutual", indexes=self.idx(),
                              columns=rr.LineStrips2D.columns(strips=segs).partition(s_len))

    def distance(self):
        """The pairwise barrier's distance circles about every agent, every step (if it has one)."""
        from ..barriers.shapes import shapes_of

        D = shapes_of(self.v).distance
        if not D:
            return
        strips = [distance_circles(self.pos[k], D) for k in range(self.T)]
        flat = [c for s in strips for c in s]
        self.rec.send_columns("world/barriers/distance", indexes=self.idx(),
                              columns=self.rr.LineStrips2D.columns(strips=flat).partition([len(s) for s in strips]))

    def scalars(self):
        """Per-agent and team series."""
        rr, v, T = self.rr, self.v, self.T
        for i in range(v.n):
            for s, vals in agent_series(v.fields, i, T).items():
                self.rec.send_columns(f"metrics/agent_{i}/{s}", indexes=self.idx(),
                                      columns=rr.Scalars.columns(scalars=vals))
            sel = np.isfinite(self.r_max[:, i])
            if sel.any():
                self.rec.send_columns(f"metrics/agent_{i}/r_max", indexes=self.idx(sel),
                                      columns=rr.Scalars.columns(scalars=self.r_max[sel, i]))
        for s in TEAM_METRICS:
            if s in v.fields:
                vals = np.asarray(v.fields[s][:T], dtype=np.float64)
                self.rec.send_columns(f"metrics/team/{s}", indexes=self.idx(), columns=rr.Scalars.columns(scalars=vals))
