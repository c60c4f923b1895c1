"""Rerun recordings of netalt runs (``netalt run ... --rerun FILE``).

The main entry point is :func:`log_run`, which logs a finished run (an in-memory
:class:`~netalt.trajectory.Trajectory` or the dict from
:func:`~netalt.trajectory.load_trajectory`) to a ``.rrd`` file, a spawned desktop viewer,
or a web viewer served on localhost.  :class:`RerunLogger` logs step by step (live runs,
or partial trajectories passed to a ``checkpoint`` callback).

Entities (timelines ``step`` (sequence, ``0..T-1``) and ``sim_time`` (duration, seconds)):

``world/agents``            Points2D, the agents' positions at each step (coloured, labelled
                            ``agent i (w=...)``).
``world/goals``             Points2D, static, the goals; ``world/goals/stars`` star outlines.
``world/trails/agent_i``    LineStrips2D, the path so far (updated every ``trail_every`` steps).
``world/paths/agent_i``     LineStrips2D, static, the full path (faint).
``world/graph``             Arrows2D, one-way interaction edges ``src -> dst`` (src affects dst),
                            coloured by the source; ``world/graph/mutual`` LineStrips2D, grey,
                            pairs that affect each other (both directions present).
``metrics/agent_i/*``       Scalars: ``V`` (phi0), ``phi1``, ``phi2``, ``rule_lhs``, ``slack``
                            (``-rule_lhs``), ``w``, ``active``, ``feasible``, ``solver``,
                            ``fallback``, ``speed`` (|u|), ``nominal_speed`` (|u_nom|),
                            ``deviation`` (|u - u_nom|), ``r_max`` (max ``w_j / w_i`` over the
                            current out-edges ``i -> j``, only on steps with out-edges).
``metrics/team/*``          Scalars: ``sum_w_phi2``, ``consistency_violation``, ``consistency_checked``,
                            ``min_separation``, ``num_edges``, ``undirected``.

Only this module imports ``rerun`` and only inside functions, so ``import netalt`` works
without it.
"""
from __future__ import annotations

import math
import os
import sys
import uuid

import numpy as np

__all__ = ["log_run", "RerunLogger", "build_blueprint", "agent_colors", "AGENT_METRICS", "TEAM_METRICS"]

#: Per-agent scalar series, ``name -> trajectory field`` (derived ones computed in :func:`_agent_series`).
AGENT_METRICS = ("V", "phi1", "phi2", "rule_lhs", "slack", "w", "active", "feasible", "solver", "fallback",
                 "speed", "nominal_speed", "deviation")
#: Team scalar series (trajectory fields of shape (T,)).
TEAM_METRICS = ("sum_w_phi2", "consistency_violation", "consistency_checked", "min_separation", "num_edges", "undirected")

_FIELD_OF = {"V": "phi0", "phi1": "phi1", "phi2": "phi2", "rule_lhs": "rule_lhs", "w": "weights",
             "active": "active", "feasible": "feasible", "solver": "solver", "fallback": "fallback"}

_TAB10 = {
    "blue": "#1f77b4", "orange": "#ff7f0e", "green": "#2ca02c", "red": "#d62728", "purple": "#9467bd",
    "brown": "#8c564b", "pink": "#e377c2", "gray": "#7f7f7f", "olive": "#bcbd22", "cyan": "#17becf",
}
_TAB10_LIST = list(_TAB10.values())
_BASIC = {"black": "#000000", "white": "#ffffff", "grey": "#7f7f7f", "yellow": "#ffff00", "magenta": "#ff00ff",
          "k": "#000000", "w": "#ffffff", "r": "#ff0000", "g": "#008000", "b": "#0000ff", "c": "#00bfbf",
          "m": "#bf00bf", "y": "#bfbf00"}
_MUTUAL_COLOR = (150, 150, 150, 255)


def _rerun():
    try:
        import rerun as rr
        import rerun.blueprint  # noqa: F401
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "netalt.rerun_log needs the Rerun SDK: install it with `pip install rerun-sdk` "
            "(tested with rerun-sdk 0.41)") from exc
    return rr


# --------------------------------------------------------------------------------------------
# colours


def _hex(h: str):
    h = h.lstrip("#")
    if len(h) == 3:
        h = "".join(c * 2 for c in h)
    if len(h) not in (6, 8):
        raise ValueError(h)
    vals = [int(h[i:i + 2], 16) for i in range(0, len(h), 2)]
    return tuple(vals[:3]) + (vals[3] if len(vals) == 4 else 255,)


def _to_rgba(c, i: int):
    """A colour spec (matplotlib-style name, ``C3``, hex, or RGB(A) tuple) as 0-255 RGBA."""
    try:
        if isinstance(c, str):
            s = c.strip().lower()
            if s.startswith("tab:") and s[4:] in _TAB10:
                return _hex(_TAB10[s[4:]])
            if s.startswith("#"):
                return _hex(s)
            if len(s) >= 2 and s[0] == "c" and s[1:].isdigit():
                return _hex(_TAB10_LIST[int(s[1:]) % 10])
            if s in _BASIC:
                return _hex(_BASIC[s])
            if s in _TAB10:
                return _hex(_TAB10[s])
            try:  # any other matplotlib colour name
                from matplotlib.colors import to_rgba

                return tuple(int(round(255 * v)) for v in to_rgba(s))
            except Exception:
                pass
        else:
            v = [float(a) for a in c]
            if len(v) in (3, 4):
                if max(v) <= 1.0:
                    v = [255 * a for a in v]
                v = [int(round(min(max(a, 0), 255))) for a in v]
                return tuple(v[:3]) + (v[3] if len(v) == 4 else 255,)
    except Exception:
        pass
    return _hex(_TAB10_LIST[i % 10])


def agent_colors(n: int, colors=None) -> np.ndarray:
    """``(n, 4)`` uint8 RGBA colours: ``colors[i]`` where given, else the tab10 palette."""
    colors = list(colors or [])
    return np.array([_to_rgba(colors[i], i) if i < len(colors) else _hex(_TAB10_LIST[i % 10]) for i in range(n)],
                    dtype=np.uint8)


# --------------------------------------------------------------------------------------------
# trajectory normalisation


def _as_run(traj, scenario: int = 0) -> dict:
    """One scenario of a run as plain arrays: t (T+1,), x (T+1, n, d), fields (T, n[, m]) / (T,),
    goals (n, p), edges (list of T (src, dst) int arrays), meta."""
    from .trajectory import Trajectory

    if isinstance(traj, Trajectory):
        run = {k: np.asarray(v) for k, v in traj.scenario(scenario).items()}
        T = traj.T
        edges = []
        for k in range(T):
            if k < len(traj.edges):
                b, s, d = (np.asarray(a) for a in traj.edges[k])
                sel = b == scenario
                edges.append((s[sel].astype(np.int64), d[sel].astype(np.int64)))
            else:
                edges.append(None)
        run["meta"] = dict(traj.meta)
        run["cut"] = bool(traj.cut)
    elif isinstance(traj, dict):
        run = {k: (np.asarray(v) if k not in ("meta", "cut") else v) for k, v in traj.items()}
        if run["x"].ndim == 4:  # a batched dict: pick the scenario
            run["x"] = run["x"][:, scenario]
            for k, v in list(run.items()):
                if k not in ("t", "x", "meta", "cut", "edges_t", "edges_src", "edges_dst") and isinstance(v, np.ndarray) \
                        and v.ndim >= 2 and v.shape[0] == run["x"].shape[0] - 1:
                    run[k] = v[:, scenario]
        T = int(run["x"].shape[0] - 1)
        if "edges_t" in run:
            et, es, ed = (np.asarray(run[k], dtype=np.int64) for k in ("edges_t", "edges_src", "edges_dst"))
            order = np.argsort(et, kind="stable")
            et, es, ed = et[order], es[order], ed[order]
            bounds = np.searchsorted(et, np.arange(T + 1))
            edges = [(es[bounds[k]:bounds[k + 1]], ed[bounds[k]:bounds[k + 1]]) for k in range(T)]
        else:
            edges = [None] * T
        run["meta"] = dict(run.get("meta") or {})
    else:
        raise TypeError(f"log_run needs a Trajectory or the dict from load_trajectory, got {type(traj).__name__}")
    run["edges"] = edges
    run["T"] = T
    return run


def _positions(x: np.ndarray, p: int) -> np.ndarray:
    """The 2-D drawing coordinates of states ``x (..., d)``: the first ``min(p, 2)`` entries, zero-padded."""
    q = min(p, 2, x.shape[-1])
    out = np.zeros(x.shape[:-1] + (2,), dtype=np.float64)
    out[..., :q] = x[..., :q]
    return out


def _star(center, r: float, k: int = 5) -> np.ndarray:
    ang = np.pi / 2 + np.arange(2 * k + 1) * np.pi / k
    rad = np.where(np.arange(2 * k + 1) % 2 == 0, r, 0.45 * r)
    return np.stack([center[0] + rad * np.cos(ang), center[1] + rad * np.sin(ang)], axis=-1)


def _spec_of(run: dict, spec):
    if spec is not None:
        return spec
    return run["meta"].get("spec") or {}


def _fmt_w(w: float) -> str:
    return f"{w:.3g}"


# --------------------------------------------------------------------------------------------
# blueprint


def build_blueprint(n: int, *, name: str | None = None):
    """The default layout: the world (2-D) beside phi2 per agent, sum_i w_i phi2_i, and the
    rule's slack and weights per agent (tabs)."""
    rr = _rerun()
    rrb = rr.blueprint
    per_agent = lambda s: [f"/metrics/agent_{i}/{s}" for i in range(n)]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(origin="/world", name=name or "world"),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/metrics", contents=per_agent("phi2"), name="phi2 per agent"),
                rrb.TimeSeriesView(origin="/metrics/team", contents=["/metrics/team/sum_w_phi2"],
                                   name="sum_i w_i phi2_i"),
                rrb.Tabs(
                    rrb.TimeSeriesView(origin="/metrics", contents=per_agent("slack"), name="slack = -rule_lhs"),
                    rrb.TimeSeriesView(origin="/metrics", contents=per_agent("active"), name="rule active"),
                    rrb.TimeSeriesView(origin="/metrics", contents=per_agent("w"), name="weights"),
                    rrb.TimeSeriesView(origin="/metrics", contents=per_agent("V"), name="V (phi0)"),
                    rrb.TimeSeriesView(origin="/metrics/team",
                                       contents=["/metrics/team/min_separation", "/metrics/team/consistency_violation"],
                                       name="team"),
                ),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=False,
    )


# --------------------------------------------------------------------------------------------
# sinks


def _open(rr, *, application_id, recording_id, path, spawn, web, blueprint, grpc_port, spawn_port, name):
    rec = rr.RecordingStream(application_id, recording_id=recording_id or uuid.uuid4())
    sinks, uri = [], None
    if not (path or spawn or web):
        path = f"{name or 'netalt'}.rrd"
    if path:
        path = os.fspath(path)
        parent = os.path.dirname(os.path.abspath(path))
        os.makedirs(parent, exist_ok=True)
        sinks.append(rr.FileSink(path))
    if spawn:
        rr.spawn(port=spawn_port, connect=False, recording=rec)
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{spawn_port}/proxy"))
    if web:
        port = grpc_port if grpc_port is not None else (spawn_port + 1 if spawn else 9876)
        server = rr.GrpcServerSink("127.0.0.1", port)
        uri = server.uri
        sinks.append(server)
    rec.set_sinks(*sinks, default_blueprint=blueprint)
    return rec, path, uri


def _block(rec):
    print("netalt: serving the recording; press Ctrl-C to stop", file=sys.stderr)
    import time

    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    rec.disconnect()


def _viewer_command() -> str:
    """The ``rerun`` executable of this environment (a venv's ``bin/rerun`` is often not on PATH)."""
    import shutil

    local = os.path.join(os.path.dirname(sys.executable), "rerun")
    if os.access(local, os.X_OK) and shutil.which("rerun") != local:
        return local
    return "rerun"


def _finish(rr, rec, *, path, spawn, web, uri, web_port, open_browser, wait, quiet=False):
    rec.flush()
    if web:
        rr.serve_web_viewer(web_port=web_port, open_browser=open_browser, connect_to=uri)
        if not quiet:
            print(f"netalt: Rerun web viewer on http://localhost:{web_port or 9090}/?url={uri}", file=sys.stderr)
    if path and not quiet:
        print(f"netalt: Rerun recording in {path} (open it with `{_viewer_command()} {path}`, "
              f"or `{_viewer_command()} --serve-web {path}` without a display)", file=sys.stderr)
    if web and wait:
        _block(rec)
    elif not (web or spawn):
        rec.disconnect()  # only a file: write its footer now, so it is complete when we return


# --------------------------------------------------------------------------------------------
# log_run


def log_run(traj, spec=None, *, path=None, spawn=False, web=False, recording_id=None, scenario: int = 0,
            trail_every: int | None = None, application_id: str = "netalt", grpc_port: int | None = None,
            spawn_port: int = 9876, web_port: int | None = None, open_browser: bool = True,
            wait: bool | None = None, quiet: bool = False):
    """Log a finished run to Rerun and return its ``rr.RecordingStream``.

    Parameters
    ----------
    traj : Trajectory or dict
        An in-memory :class:`~netalt.trajectory.Trajectory` (scenario ``scenario`` of the batch)
        or the dict from :func:`~netalt.trajectory.load_trajectory`.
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
    rr = _rerun()
    run = _as_run(traj, scenario)
    spec = _spec_of(run, spec)
    T, x = run["T"], run["x"]
    n = x.shape[1]
    goals = run.get("goals")
    p = goals.shape[-1] if goals is not None else min(2, x.shape[-1])
    name = spec.get("name") or run["meta"].get("scenario") or "netalt"
    colors = agent_colors(n, spec.get("colors"))
    if wait is None:
        wait = bool(web)
    blueprint = build_blueprint(n, name=name)
    rec, path, uri = _open(rr, application_id=application_id, recording_id=recording_id, path=path, spawn=spawn,
                           web=web, blueprint=blueprint, grpc_port=grpc_port, spawn_port=spawn_port, name=name)
    rec.send_recording_name(str(name))
    _log_static(rr, rec, run, n, p, colors, spec)
    if T > 0:
        _log_columns(rr, rec, run, n, p, colors, trail_every)
    _finish(rr, rec, path=path, spawn=spawn, web=web, uri=uri, web_port=web_port, open_browser=open_browser,
            wait=wait, quiet=quiet)
    return rec


def _scale(run, p):
    pts = _positions(run["x"], p).reshape(-1, 2)
    if run.get("goals") is not None:
        pts = np.concatenate([pts, _positions(run["goals"], p)])
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0:
        return 1.0
    ext = float(np.max(pts.max(axis=0) - pts.min(axis=0)))
    return ext if ext > 0 else 1.0


def _log_static(rr, rec, run, n, p, colors, spec):
    scale = _scale(run, p)
    radius = 0.02 * scale
    run["_radius"] = radius
    rec.log("world/agents", rr.Points2D.from_fields(radii=[radius], colors=colors, show_labels=True), static=True)
    goals = run.get("goals")
    if goals is not None:
        g = _positions(np.asarray(goals, dtype=np.float64), p)
        rec.log("world/goals", rr.Points2D(g, colors=colors, radii=[0.4 * radius],
                                           labels=[f"goal {i}" for i in range(n)], show_labels=False), static=True)
        rec.log("world/goals/stars", rr.LineStrips2D([_star(c, 2.0 * radius) for c in g], colors=colors,
                                                     radii=[0.15 * radius]), static=True)
    pos = _positions(run["x"], p)
    for i in range(n):
        ok = np.isfinite(pos[:, i]).all(axis=1)
        faint = colors[i].copy()
        faint[3] = 70
        rec.log(f"world/paths/agent_{i}", rr.LineStrips2D([pos[ok, i]], colors=[faint], radii=[0.12 * radius]),
                static=True)
        rec.log(f"world/trails/agent_{i}", rr.LineStrips2D.from_fields(colors=[colors[i]], radii=[0.2 * radius]),
                static=True)
        base = f"metrics/agent_{i}"
        for s in AGENT_METRICS + ("r_max",):
            rec.log(f"{base}/{s}", rr.SeriesLines(colors=[colors[i]], names=[f"agent {i} {s}"]), static=True)
    rec.log("world/graph/mutual", rr.LineStrips2D.from_fields(colors=[_MUTUAL_COLOR], radii=[0.12 * radius]),
            static=True)
    rec.log("world/graph", rr.Arrows2D.from_fields(radii=[0.1 * radius]), static=True)
    for s in TEAM_METRICS:
        rec.log(f"metrics/team/{s}", rr.SeriesLines(names=[s]), static=True)
    desc = spec.get("description")
    if desc:
        rec.log("description", rr.TextDocument(f"# {spec.get('name', '')}\n\n{desc}", media_type="text/markdown"),
                static=True)


def _agent_series(run, i):
    """``name -> (T,) float array`` of agent ``i``'s series."""
    out = {}
    T = run["T"]
    for s, f in _FIELD_OF.items():
        if f in run:
            out[s] = np.asarray(run[f][:T, i], dtype=np.float64)
    if "rule_lhs" in run:
        out["slack"] = -np.asarray(run["rule_lhs"][:T, i], dtype=np.float64)
    if "u" in run:
        out["speed"] = np.linalg.norm(run["u"][:T, i], axis=-1)
    if "u_nom" in run:
        out["nominal_speed"] = np.linalg.norm(run["u_nom"][:T, i], axis=-1)
    if "u" in run and "u_nom" in run:
        out["deviation"] = np.linalg.norm(run["u"][:T, i] - run["u_nom"][:T, i], axis=-1)
    return out


def _edge_geometry(pos_k, src, dst, radius):
    """Split the edges of one step into one-way arrows (origins, vectors, src) and mutual segments."""
    if src is None or len(src) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, dtype=np.int64), []
    pairs = set(zip(src.tolist(), dst.tolist()))
    oneway = np.array([(a, b) not in pairs or (b, a) not in pairs for a, b in zip(src.tolist(), dst.tolist())])
    mutual = sorted({(min(a, b), max(a, b)) for a, b in pairs if (b, a) in pairs and a != b})
    s, d = src[oneway], dst[oneway]
    a, b = pos_k[s], pos_k[d]
    v = b - a
    L = np.linalg.norm(v, axis=-1, keepdims=True)
    unit = np.divide(v, L, out=np.zeros_like(v), where=L > 0)
    shrink = np.minimum(1.5 * radius, 0.3 * L)
    origins = a + unit * shrink
    vectors = v - 2 * unit * shrink
    segs = [np.stack([pos_k[a_], pos_k[b_]]) for a_, b_ in mutual]
    return origins, vectors, s, segs


def _log_columns(rr, rec, run, n, p, colors, trail_every):
    T = run["T"]
    t = np.asarray(run["t"], dtype=np.float64)
    steps = np.arange(T, dtype=np.int64)

    def idx(sel=None):
        st = steps if sel is None else steps[sel]
        return [rr.TimeColumn("step", sequence=st), rr.TimeColumn("sim_time", duration=t[st])]

    pos = _positions(run["x"], p)  # (T+1, n, 2)
    radius = run["_radius"]

    # agents: positions every step; labels per step only if the weights change
    w = run.get("weights")
    w = np.asarray(w, dtype=np.float64)[:T] if w is not None else None
    const_w = w is None or bool(np.all(w == w[:1]))
    if w is None:
        labels = [f"agent {i}" for i in range(n)]
        rec.log("world/agents", rr.Points2D.from_fields(labels=labels), static=True)
        cols = rr.Points2D.columns(positions=pos[:T].reshape(-1, 2)).partition([n] * T)
    elif const_w:
        labels = [f"agent {i} (w={_fmt_w(w[0, i])})" for i in range(n)]
        rec.log("world/agents", rr.Points2D.from_fields(labels=labels), static=True)
        cols = rr.Points2D.columns(positions=pos[:T].reshape(-1, 2)).partition([n] * T)
    else:
        labels = [f"agent {i} (w={_fmt_w(w[k, i])})" for k in range(T) for i in range(n)]
        cols = rr.Points2D.columns(positions=pos[:T].reshape(-1, 2), labels=labels).partition([n] * T)
    rec.send_columns("world/agents", indexes=idx(), columns=cols)

    # trails: the path sampled every `every` steps plus the current point
    every = max(1, int(trail_every) if trail_every else math.ceil(T / 250))
    upd = np.unique(np.concatenate([np.arange(0, T, every), [T - 1]]))
    for i in range(n):
        strips = []
        for k in upd:
            pts = np.concatenate([pos[0:k + 1:every, i], pos[k:k + 1, i]]) if k % every else pos[0:k + 1:every, i]
            pts = pts[np.isfinite(pts).all(axis=1)]
            strips.append(pts)
        sel = np.zeros(T, dtype=bool)
        sel[upd] = True
        rec.send_columns(f"world/trails/agent_{i}", indexes=idx(sel),
                         columns=rr.LineStrips2D.columns(strips=strips).partition([1] * len(strips)))

    # interaction graph
    origins, vectors, acol, a_len, segs, s_len = [], [], [], [], [], []
    r_max = np.full((T, n), np.nan)
    for k in range(T):
        e = run["edges"][k]
        src, dst = (None, None) if e is None else e
        o, v, s, sg = _edge_geometry(pos[k], src, dst, radius)
        origins.append(o)
        vectors.append(v)
        acol.append(colors[s])
        a_len.append(len(o))
        segs.extend(sg)
        s_len.append(len(sg))
        if src is not None and len(src) and w is not None:
            r = w[k, dst] / w[k, src]
            np.fmax.at(r_max[k], src, r)
    if any(e is not None for e in run["edges"]):
        cat = lambda a, shape, dt: np.concatenate(a).astype(dt) if sum(map(len, a)) else np.zeros(shape, dtype=dt)
        rec.send_columns("world/graph", indexes=idx(), columns=rr.Arrows2D.columns(
            origins=cat(origins, (0, 2), np.float64), vectors=cat(vectors, (0, 2), np.float64),
            colors=cat(acol, (0, 4), np.uint8)).partition(a_len))
        rec.send_columns("world/graph/mutual", indexes=idx(),
                         columns=rr.LineStrips2D.columns(strips=segs).partition(s_len))

    # per-agent and team scalars
    for i in range(n):
        for s, vals in _agent_series(run, i).items():
            rec.send_columns(f"metrics/agent_{i}/{s}", indexes=idx(), columns=rr.Scalars.columns(scalars=vals))
        sel = np.isfinite(r_max[:, i])
        if sel.any():
            rec.send_columns(f"metrics/agent_{i}/r_max", indexes=idx(sel),
                             columns=rr.Scalars.columns(scalars=r_max[sel, i]))
    for s in TEAM_METRICS:
        if s in run:
            vals = np.asarray(run[s][:T], dtype=np.float64)
            rec.send_columns(f"metrics/team/{s}", indexes=idx(), columns=rr.Scalars.columns(scalars=vals))


# --------------------------------------------------------------------------------------------
# step-by-step logging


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
        rr = self._rr = _rerun()
        self.n, self.spec, self.scenario = int(n), spec or {}, scenario
        self.colors = agent_colors(self.n, self.spec.get("colors"))
        self.goals = None if goals is None else np.asarray(goals, dtype=np.float64)
        self.p = self.goals.shape[-1] if self.goals is not None else 2
        self.trail_every = max(1, int(trail_every))
        self._web, self._spawn, self._web_port, self._open_browser = web, spawn, web_port, open_browser
        name = self.spec.get("name") or "netalt"
        self.rec, self.path, self._uri = _open(rr, application_id=application_id, recording_id=recording_id,
                                               path=path, spawn=spawn, web=web,
                                               blueprint=build_blueprint(self.n, name=name), grpc_port=grpc_port,
                                               spawn_port=spawn_port, name=name)
        if web:
            rr.serve_web_viewer(web_port=web_port, open_browser=open_browser, connect_to=self._uri)
        self.radius = radius if radius is not None else 0.02 * (
            _scale({"x": self.goals[None], "goals": self.goals}, self.p) if self.goals is not None else 1.0)
        fake = {"x": (self.goals[None] if self.goals is not None else np.zeros((1, self.n, 2))),
                "goals": self.goals, "meta": {}}
        _log_static(rr, self.rec, fake, self.n, self.p, self.colors, self.spec)
        self.radius = fake["_radius"] if radius is None else radius
        self._trail = [[] for _ in range(self.n)]
        self.steps_logged = 0

    def log_step(self, k: int, t: float, x, *, edges=None, **fields):
        """Log step ``k``: ``x (n, d)``; ``fields`` any of phi0, phi1, phi2, rule_lhs, weights,
        feasible, active, solver, fallback, u, u_nom ((n,) or (n, m)) and sum_w_phi2,
        consistency_violation, consistency_checked, min_separation, num_edges, undirected (scalars);
        ``edges`` a pair of int arrays ``(src, dst)``."""
        rr, rec = self._rr, self.rec
        rec.set_time("step", sequence=int(k))
        rec.set_time("sim_time", duration=float(t))
        pos = _positions(np.asarray(x, dtype=np.float64), self.p)
        w = fields.get("weights")
        labels = None
        if w is not None:
            w = np.asarray(w, dtype=np.float64)
            labels = [f"agent {i} (w={_fmt_w(w[i])})" for i in range(self.n)]
        rec.log("world/agents", rr.Points2D(pos, labels=labels, colors=self.colors, radii=[self.radius]))
        for i in range(self.n):
            if k % self.trail_every == 0 or not self._trail[i]:
                self._trail[i].append(pos[i])
            rec.log(f"world/trails/agent_{i}", rr.LineStrips2D([np.array(self._trail[i] + [pos[i]])]))
        if edges is not None:
            src, dst = (np.asarray(a, dtype=np.int64) for a in edges)
            o, v, s, segs = _edge_geometry(pos, src, dst, self.radius)
            rec.log("world/graph", rr.Arrows2D(origins=o, vectors=v, colors=self.colors[s]))
            rec.log("world/graph/mutual", rr.LineStrips2D(segs))
            if w is not None and len(src):
                r = np.full(self.n, np.nan)
                np.fmax.at(r, src, w[dst] / w[src])
                for i in np.flatnonzero(np.isfinite(r)):
                    rec.log(f"metrics/agent_{i}/r_max", rr.Scalars(float(r[i])))
        one = {key: np.asarray(val, dtype=np.float64)[None] for key, val in fields.items()}
        one["T"] = 1
        for i in range(self.n):
            for s, vals in _agent_series(one, i).items():
                rec.log(f"metrics/agent_{i}/{s}", rr.Scalars(float(vals[0])))
        for s in TEAM_METRICS:
            if s in fields:
                rec.log(f"metrics/team/{s}", rr.Scalars(float(np.asarray(fields[s]))))
        self.steps_logged = max(self.steps_logged, int(k) + 1)

    def update(self, traj):
        """Log the steps of ``traj`` (Trajectory or dict) after the last one logged."""
        run = _as_run(traj, self.scenario)
        for k in range(self.steps_logged, run["T"]):
            fields = {f: run[f][k] for f in ("u", "u_nom", "phi0", "phi1", "phi2", "rule_lhs", "weights", "feasible",
                                             "active", "solver", "fallback") + TEAM_METRICS if f in run}
            self.log_step(k, float(run["t"][k]), run["x"][k], edges=run["edges"][k], **fields)

    __call__ = update

    def close(self, *, wait: bool = False):
        """Flush; disconnect unless a live viewer is attached (``wait`` blocks on a web viewer)."""
        self.rec.flush()
        if self._web and wait:
            _block(self.rec)
        elif not (self._web or self._spawn):
            self.rec.disconnect()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
