"""The Theorem 1 monitor: what the theorem claims, checked where it can fail.

With exact accounting (second-order rule, quadratic term kept, ``accounting="out"``) the team
sum is an identity in the rule rows: ``sum_i w_i phi2_i = sum_i w_i l_i(u_i)`` at the applied
inputs, on any graph (docs/theory.md).  Comparing ``sum_i w_i phi2_i`` with
``sum_i w_i max(l_i, 0)`` therefore only checks that the terms were computed consistently (the
*consistency check*, kept as ``consistency_checked`` / ``consistency_violation``).  What can
fail, and what this monitor records on every step, directed steps included:

* ``rule_residual (B, n)``: ``max(0, l_i(u_i))`` on every agent the solver reported feasible
  (0 elsewhere).  It must be ``<= tol * scale_i``; ``residual_alarm (B,)`` fires where it is not:
  a solver (or a user's filter) that claims a rule holds when it does not.
* ``sum_w_phi2 (B,)`` and ``sum_w_phi2_positive (B,)``: it exceeds its round-off
  (``tol * theorem1_scale``), i.e. Theorem 1's conclusion fails on this step.
* ``team_bound (B,)``: ``max(0, sum_i w_i m_i)`` with ``m_i = min_{u in U_i} l_i(u)``, the least
  value any input can guarantee for ``sum_i w_i phi2_i``; ``bound_holds (B,)``: the step met it.
  The paper's filter meets it whenever every rule is feasible (then it is Theorem 1), the team
  rule (:mod:`netalt.team`) on every step.
* ``sigma2 (B, n)``: the ``sigma2_i`` of this step's ``phi2_i`` (the certificate's, or the
  adapted one of ``RuleOptions(sigma2_range=...)``, :mod:`netalt.sigma2`).
* ``deficit_agents (B,)``: how many rules were infeasible (``m_i > tol``); ``total_deficit (B,)``:
  their ``sum_{i in D} w_i m_i``; ``budget_feasible (B,)``: ``sum_i w_i m_i <= 0``, i.e. a team
  input meeting ``sum_i w_i phi2_i <= 0`` exists.
"""
from __future__ import annotations

import torch

from .cclf import q_c
from .edges import scatter_nodes
from .qp.types import FALLBACK_NONE
from .capability import capability, least_values, rule_problem, shifted_rows

__all__ = ["MONITOR_FIELDS", "Theorem1Monitor", "monitor_step", "step_capability", "theorem1_scale", "rule_scale", "exact_accounting",
           "undirected"]

#: Per-step fields of the monitor, ``(B,)`` except ``rule_residual`` and ``sigma2`` ``(B, n)``.
MONITOR_FIELDS = ("sum_w_phi2", "sum_w_phi2_positive", "team_bound", "bound_holds", "deficit_agents", "total_deficit",
                  "budget_feasible", "rule_residual", "residual_alarm", "consistency_checked",
                  "consistency_violation", "undirected", "sigma2")


def exact_accounting(rule) -> bool:
    """True for the rule whose rows add up to ``sum_i w_i phi2_i`` (second order, quadratic, out)."""
    return rule.enabled and rule.order == "second" and rule.quadratic and rule.accounting == "out"


def theorem1_scale(out, parts, sigma1: torch.Tensor, sigma2: torch.Tensor) -> torch.Tensor:
    """``1 + sum_i w_i (sum of |each term of b_i| + sum_j |a_ij|)`` per scenario, ``(B,)``.

    ``sum_i w_i phi2_i`` is a cancellation of these terms, so its round-off scales with their
    size, not with ``|b_i|`` (which is 0 for an active rule).  ``sigma1, sigma2: (B, n)``.
    """
    B, n = out.weights.shape
    t, u, udot = out.terms, out.u, out.udot
    q, c = q_c(t, sigma1, sigma2)
    size = (
        torch.einsum("bnk,bnkl,bnl->bn", u.abs(), t.Lg2V.abs(), u.abs())
        + (q.abs() * u.abs()).sum(-1) + (t.LgV.abs() * udot.abs()).sum(-1) + c.abs()
        + t.Lf2V.abs() + (sigma1 + sigma2) * t.LfV.abs() + sigma1 * sigma2 * t.V.abs()
    )
    e = t.edges
    a_size = t.cross_f.abs() + (t.cross_g.abs() * u[e.batch, e.src].abs()).sum(-1)
    size = size + scatter_nodes(a_size, e.dst_flat, B, n)
    return 1.0 + (out.weights * size).sum(-1)


def rule_scale(rows, u: torch.Tensor) -> torch.Tensor:
    """``1 + |u|^T |H| |u| + |p| |u| + |s|`` per agent, ``(B, n)``: the size of the terms of
    ``l_i(u)``, to which the solver's tolerance is relative."""
    return (1.0 + torch.einsum("bnk,bnkl,bnl->bn", u.abs(), rows.H.abs(), u.abs())
            + rows.p.norm(dim=-1) * u.norm(dim=-1) + rows.s.abs())


def monitor_step(out, parts, lhs, feasible, fallback, sigma1, sigma2, undirected, *, bounds, exact: bool,
                 tol: float = 1e-9, on_command: bool = False, reuse_team: bool = True) -> dict:
    """The monitor's fields for one step (see the module docstring).

    Parameters
    ----------
    out : FilterOutput; parts : Phi at the applied inputs
    lhs : (B, n) the rule rows at the applied inputs; feasible : (B, n) bool, as the solver reported
    fallback : (B, n) int8; sigma1, sigma2 : (B, n); undirected : (B,) bool
    bounds : InputBounds, the input set ``U`` (for the capabilities ``m_i``)
    exact : bool, the rule has exact accounting (:func:`exact_accounting`)
    tol : float
    on_command : bool, ``U`` bounds the command ``u + u_N`` (``out.command``), not ``u``
    reuse_team : bool, take the team rule's capabilities where they are the rule's own
        (:func:`step_capability`)

    Returns
    -------
    dict of the :data:`MONITOR_FIELDS`, each a tensor with the scenario axis first
    """
    w = out.weights
    sum_w = (w * parts.phi2).sum(-1)
    mcap = step_capability(out, bounds=bounds, tol=tol, on_command=on_command, reuse_team=reuse_team)
    deficit = mcap > tol
    wm = w * mcap
    bound = wm.sum(-1).clamp(min=0)
    scale = theorem1_scale(out, parts, sigma1, sigma2)
    # Only a solver reports feasibility; the baseline (no QP) claims nothing.
    reported = feasible if out.qp is not None else torch.zeros_like(feasible)
    resid = torch.where(reported, lhs.clamp(min=0), torch.zeros_like(lhs))
    alarm = (resid > tol * rule_scale(out.rows, out.u)).any(-1)
    # The old check, an identity under exact accounting: it tests the bookkeeping.
    checked = undirected & feasible.all(-1) & (fallback == FALLBACK_NONE).all(-1) & exact
    slack = (w * lhs.clamp(min=0)).sum(-1)
    return dict(
        sum_w_phi2=sum_w, sum_w_phi2_positive=sum_w > tol * scale, team_bound=bound, bound_holds=sum_w <= bound + tol * scale,
        deficit_agents=deficit.sum(-1), total_deficit=torch.where(deficit, wm, torch.zeros_like(wm)).sum(-1),
        budget_feasible=wm.sum(-1) <= 0, rule_residual=resid, residual_alarm=alarm,
        consistency_checked=checked, consistency_violation=checked & (sum_w > slack + tol * scale),
        undirected=undirected, sigma2=sigma2.expand_as(w),
    )


def step_capability(out, *, bounds, tol: float = 1e-9, on_command: bool = False,
                    reuse_team: bool = True) -> torch.Tensor:
    """Every agent's capability ``m_i = min_{u in U_i} l_i(u)`` of the rule as given, ``(B, n)``.

    An indefinite ``H`` is taken as it is (the team rule's own capability is that of the
    convexified rule, which is higher: it called rules infeasible that the QP meets).  With the
    team rule on (``out.team`` set) and ``reuse_team``, its capability is taken for every agent
    whose ``H`` is PSD (there the convexified rule is the rule, bit for bit) and only the
    agents with an indefinite ``H`` are solved here: one capability solve per step saved where
    no row is indefinite.

    Parameters
    ----------
    out : FilterOutput with ``rows`` (``H: (B, n, m, m)``), ``u, command: (B, n, m)``, ``team``
    bounds : InputBounds, the input set ``U``
    tol : float
    on_command : bool, ``U`` bounds the command ``u + u_N``: the rows are shifted into it
    reuse_team : bool

    Returns
    -------
    m : (B, n), ``-inf`` where the rule is unbounded below on ``U``
    """
    rows, target = out.rows, out.u
    if on_command and out.command is not None:
        rows, target = shifted_rows(out.rows, out.command - out.u), out.command
    team = getattr(out, "team", None) if reuse_team else None
    indefinite = getattr(team, "indefinite", None)
    with torch.no_grad():
        if indefinite is None:
            return capability(rows, target, bounds=bounds, tol=tol)[0]
        mcap = team.capability.to(rows.s.dtype).clone()
        if bool(indefinite.any()):
            idx = indefinite.reshape(-1).nonzero().squeeze(-1)
            _, f = least_values(rule_problem(rows, target.detach(), bounds, tol).subset(idx), convex=False)
            mcap.view(-1)[idx] = f
    return mcap


def undirected(edges) -> torch.Tensor:
    """(B,) bool: every edge (j, i) of scenario b has its reverse (i, j)."""
    B = edges.num_batch
    if edges.num_edges == 0:
        return torch.ones(B, dtype=torch.bool)
    bad = torch.zeros(B, dtype=torch.bool).index_put((edges.batch[~edges.has_reverse()],), torch.tensor(True))
    return ~bad


class Theorem1Monitor:
    """The recorder of :func:`monitor_step`: the :data:`MONITOR_FIELDS` on every step.

    ``tol`` is the solver's feasibility tolerance, relative to the size of each rule's terms
    (:func:`rule_scale`) for the residuals and to :func:`theorem1_scale` for the team sums.
    """

    fields = MONITOR_FIELDS

    def __init__(self, tol: float = 1e-9):
        # NaN would compare False everywhere and switch the check off without a word
        # and 0 (or -0.0) failed at step 0 in the capability check, which needs a tolerance > 0
        if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not (0 < tol < float("inf")):
            raise ValueError(f"theorem_tol must be a finite number > 0, got {tol!r}")
        self.tol = tol
        self.exact = False
        self.bounds = None
        self.on_command = False

    def start(self, run) -> None:
        self.exact = exact_accounting(run.filt.rule)
        self.bounds = run.filt.bounds
        self.on_command = getattr(run.filt, "bounds_on", "input") == "command" and self.bounds.kind != "none"
        run.meta["theorem_tol"] = self.tol

    def step(self, k: int, s) -> dict:
        und = undirected(s.out.terms.edges)
        return monitor_step(s.out, s.parts, s.lhs, s.feasible, s.fallback, s.sigma1, s.sigma2, und,
                            bounds=self.bounds, exact=self.exact, tol=self.tol, on_command=self.on_command)

    def finish(self) -> None:
        return None
