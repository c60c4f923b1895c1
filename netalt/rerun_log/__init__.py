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
``metrics/team/*``          Scalars: ``sum_w_phi2`` and the monitor's ``team_bound``,
                            ``bound_holds``, ``sum_w_phi2_positive``, ``residual_alarm``,
                            ``deficit_agents``, ``total_deficit``, ``budget_feasible``,
                            ``consistency_violation``, ``consistency_checked``; ``min_separation``,
                            ``num_edges``, ``undirected`` (each when the run recorded it).

Modules: :mod:`~netalt.rerun_log.layout` (the entity tree, static entities, derived series,
blueprint), :mod:`~netalt.rerun_log.sinks` (file, desktop viewer, web viewer),
:mod:`~netalt.rerun_log.record` (:func:`log_run`, whole columns) and
:mod:`~netalt.rerun_log.live` (:class:`RerunLogger`, step by step).  All read a run through
:class:`netalt.runview.RunView`, with matplotlib's colours.  ``rerun`` is imported only inside
functions, so ``import netalt`` works without it.
"""
from __future__ import annotations

from .layout import AGENT_METRICS, TEAM_METRICS, build_blueprint
from .live import RerunLogger
from .record import log_run

__all__ = ["log_run", "RerunLogger", "build_blueprint", "AGENT_METRICS", "TEAM_METRICS"]
