"""The team rule: a shared budget that keeps a guarantee when some agents cannot meet their own rule.

Agent ``i``'s rule row is ``l_i(u) = u^T H_i u + p_i.u + s_i <= 0`` (:mod:`netalt.rule`); with
exact accounting ``sum_i w_i phi2_i = sum_i w_i l_i(u_i)`` at the applied inputs (the algebra of
Theorem 1, docs/theory.md).  An agent's *capability* is ``m_i = min_{u in U_i} l_i(u)``; the
*deficit set* is ``D = {i : m_i > tol}``, the agents whose own rule is infeasible.  Where ``D`` is
empty the paper's filter already gives ``sum_i w_i phi2_i <= 0``.  Where it is not, the team
rule lets the others pay for the deficit::

    i in D:      u_i = argmin_{U_i} l_i                        (as the paper's filter does)
    i not in D:  min sum_i |u_i - u_nom_i|^2
                 s.t. l_i(u_i) <= 0, u_i in U_i,
                      sum_{i not in D} w_i l_i(u_i) <= - sum_{i in D} w_i m_i     (the budget)

so that ``sum_i w_i phi2_i <= max(0, sum_i w_i m_i)`` on every step.  That bound is the best any
input can guarantee: every input has ``sum_i w_i l_i(u_i) >= sum_i w_i m_i``.  Where
``sum_i w_i m_i > 0`` the budget is infeasible too; then every agent applies ``argmin_U l_i``
(which meets the bound with equality) and the step is reported (``budget_feasible``).

An agent whose rule is feasible but whose paper-filter input violates it (a solver fallback:
measured on directed formations, where an agent resting at its goal has a feasible set of
radius ~1e-6 and the solver returned ``Proj_U(u_t)``, violating the rule by up to 4) is
*repaired*: it applies ``argmin_U l_i`` (value ``m_i <= tol``) and is accounted like ``D``.

One price ``mu >= 0`` on the budget makes the problem separable: agent ``i``'s answer is the
one-row answer with multiplier ``max(mu w_i, lambda_i)`` (``lambda_i`` its own rule's), i.e.
``u_i(mu) = u(mu w_i)`` where that meets the own rule and the paper filter's answer otherwise,
with ``u(lam) = argmin_U |u - u_nom|^2 + lam l(u)`` (:mod:`netalt.lagrangian`: closed form
for ``H = h I``, the eigenbasis otherwise, e.g. unicycles).  A non-scalar ``H`` is replaced
by its PSD part, as the solver does; since that part is ``>= H``, the bound computed with it
holds for the true rows too, but it may be larger than the true least value.  The budget is
nonincreasing in ``mu``, so the smallest ``mu`` meeting it is found by bisection, batched over
all budget groups at once.  Groups whose deficit is already covered by the paper filter's
inputs, and groups without deficit (and without a repaired agent), keep those inputs bit for bit.

Modes (``RuleOptions(team=...)``): ``"global"``, one budget per scenario (needs every agent's
``l_i``: a centralised team); ``"connected"``, one budget per connected component of the step's
interaction graph (budget moves only along edges, what a distributed team could agree on); its
guarantee is ``sum_C max(0, sum_{i in C} w_i m_i) >= max(0, sum_i w_i m_i)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .edges import EdgeIndex
from .capability import capability, least_values, rule_problem, shifted_rows
from .lagrangian import Lagrangian
from .qp import InputBounds
from .qp import Problem
from .rule import RuleRows

__all__ = ["TEAM_MODES", "TeamResult", "team_inputs", "capability", "connected_components", "shifted_rows"]

#: ``RuleOptions.team`` values: the paper's filter, one budget per scenario, one per component.
TEAM_MODES = ("off", "global", "connected")

_BISECTION_ITERS = 300
_MU_MAX = 1e300


@dataclass
class TeamResult:
    """What the team rule did on one step (batch first).

    Attributes
    ----------
    u : (B, n, m) the team's inputs
    capability : (B, n) ``m_i = min_{u in U_i} l_i(u)`` (``-inf`` for an unbounded half-space)
    deficit : (B, n) bool, ``i in D`` (``m_i > tol``)
    bound : (B,) ``max(0, sum_i w_i m_i)``, the best guarantee any input gives
    guarantee : (B,) what this mode guarantees (``bound`` for ``"global"``; the sum over
        components of their bounds for ``"connected"``)
    price : (B, n) the budget price ``mu`` of agent ``i``'s group (0 where not binding)
    budget_feasible : (B,) bool, every group's budget could be met (``sum_C w m <= 0``)
    group : (B, n) int64 budget group of each agent (flat ids)
    moved : (B, n) bool, the team changed agent ``i``'s input from the paper filter's
    repaired : (B, n) bool, agent ``i``'s rule is feasible but the paper filter's input violated it
        (a solver fallback); the team applied ``argmin_U l_i`` instead and counted it like ``D``
    iterations : int, bisection iterations run (0 when no budget was binding)
    indefinite : (B, n) bool, agent ``i``'s ``H`` had a negative eigenvalue, so ``capability`` is
        that of its PSD part (higher than the rule's own least value); elsewhere it is the rule's
        own (the monitor reuses it there)
    """

    u: torch.Tensor
    capability: torch.Tensor
    deficit: torch.Tensor
    bound: torch.Tensor
    guarantee: torch.Tensor
    price: torch.Tensor
    budget_feasible: torch.Tensor
    group: torch.Tensor
    moved: torch.Tensor
    repaired: torch.Tensor | None = None
    iterations: int = 0
    indefinite: torch.Tensor | None = None


def connected_components(edges: EdgeIndex) -> torch.Tensor:
    """Component label of every agent in the undirected version of the graph, ``(B, n)`` int64.

    Labels are flat node ids (the smallest id in the component): agents of different
    scenarios never share one.
    """
    B, n = edges.num_batch, edges.num_agents
    lab = torch.arange(B * n, dtype=torch.int64)
    if edges.num_edges == 0:
        return lab.reshape(B, n)
    s, d = edges.src_flat, edges.dst_flat
    for _ in range(B * n):
        new = lab.scatter_reduce(0, d, lab[s], reduce="amin").scatter_reduce(0, s, lab[d], reduce="amin")
        new = new[new]  # pointer jumping: label of the label
        if torch.equal(new, lab):
            break
        lab = new
    return lab.reshape(B, n)


def _group_sum(v: torch.Tensor, gid: torch.Tensor, G: int) -> torch.Tensor:
    return v.new_zeros(G).index_add(0, gid, v)


def _price_bisection(L: Lagrangian, w: torch.Tensor, u_own: torch.Tensor, gid: torch.Tensor, G: int,
                     beta: torch.Tensor, todo: torch.Tensor):
    """Smallest price per group meeting its budget, for the groups in ``todo`` (G,) bool.

    ``L`` (the agents' Lagrangian minimisers), ``w``, ``u_own``, ``gid`` are restricted to the
    non-deficit agents of those groups.  Returns ``(u, mu_agent, met, iterations)``: ``met`` (G,)
    is False where even ``mu = 1e300`` does not meet the budget (the limit ``argmin l`` is then
    used by the caller).
    """
    def inputs(mu_g):
        u = L(mu_g[gid] * w)
        return torch.where((L.rule(u) <= 0).unsqueeze(-1), u, u_own)

    def meets(mu_g):
        return _group_sum(w * L.rule(inputs(mu_g)), gid, G) <= beta

    lo = torch.zeros(G, dtype=w.dtype)
    hi = torch.ones(G, dtype=w.dtype)
    ok = meets(hi) | ~todo
    while not bool(ok.all()):
        lo = torch.where(ok, lo, hi)
        hi = torch.where(ok, hi, hi * 4)
        ok = ok | meets(hi) | (hi >= _MU_MAX)
    met = meets(hi) | ~todo
    # A group whose bracket has closed stops there: bisecting it on while other groups close
    # theirs moved its price (and inputs) in the last bits with its batch mates.
    live = todo & met & ~((hi - lo) <= 1e-15 * hi)
    it = 0
    for it in range(1, _BISECTION_ITERS + 1):
        if not bool(live.any()):
            break
        mid = 0.5 * (lo + hi)
        okm = meets(mid)
        hi = torch.where(live & okm, mid, hi)
        lo = torch.where(live & ~okm, mid, lo)
        live = live & ~((hi - lo) <= 1e-15 * hi)
    return inputs(hi), hi[gid], met, it


def team_inputs(
    rows: RuleRows,
    weights: torch.Tensor,
    target: torch.Tensor,
    u_own: torch.Tensor,
    *,
    bounds: InputBounds,
    mode: str = "global",
    edges: EdgeIndex | None = None,
    tol: float = 1e-9,
) -> TeamResult:
    """Apply the team rule on one step.

    Parameters
    ----------
    rows : RuleRows, every agent's rule (``H: (B, n, m, m)``)
    weights : (B, n) importance ``w_i > 0``
    target : (B, n, m) the input each agent tracks (``u_nom``, or 0 for ``objective="min_norm"``)
    u_own : (B, n, m) the paper filter's answer (each agent's one-row problem, exact solver)
    bounds : InputBounds, keyword-only
    mode : {"global", "connected"}, keyword-only
    edges : EdgeIndex, needed for ``"connected"``
    tol : float, the solver's feasibility tolerance

    Returns
    -------
    TeamResult
    """
    if mode not in TEAM_MODES[1:]:
        raise ValueError(f"Invalid value for mode: got {mode!r}, expected one of {TEAM_MODES[1:]}")
    with torch.no_grad():
        res = _team(rows, weights, target, u_own, bounds=bounds, mode=mode, edges=edges, tol=tol)
    # Unmoved agents keep the paper filter's tensor itself (bit for bit, and its graph if any).
    res.u = torch.where(res.moved.unsqueeze(-1), res.u.to(u_own.dtype), u_own)
    return res


def _groups(mode: str, edges, B: int, n: int):
    """Budget group of every agent, flat ``(B n,)`` ids ``0..G-1``, and ``G``."""
    if mode == "global":
        gid = torch.arange(B, dtype=torch.int64).repeat_interleave(n)
    else:
        if edges is None:
            raise ValueError("rule.team='connected' needs the step's edges")
        gid = connected_components(edges).reshape(-1)
    _, gid = torch.unique(gid, return_inverse=True)
    return gid, (int(gid.max()) + 1 if gid.numel() else 0)


def _own_violated(L: Lagrangian, u0: torch.Tensor, deficit: torch.Tensor, tol: float) -> torch.Tensor:
    """(N,) bool: agents whose rule is feasible (``m_i <= tol``) but whose paper-filter input
    violates it beyond the solver's tolerance (relative to the size of the rule's terms, as the
    monitor's residual): a solver fallback, e.g. ``Proj_U(u_t)`` where the feasible set is a
    ball of radius ~1e-6 that no iterate could certify."""
    P = L.P
    size = 1 + torch.einsum("ni,nij,nj->n", u0.abs(), P.Hc.abs(), u0.abs()) + P.p.norm(dim=-1) * u0.norm(dim=-1) + P.s.abs()
    return ~deficit & (L.rule(u0) > tol * size)


def _check_box_size(P: Problem, mode: str) -> None:
    """Non-scalar ``H`` in a box: the minimisers try every face (``3^m`` of them)."""
    if P.kind == "box" and P.m > 6 and not bool(P.is_scalar.all()):
        raise ValueError(f"rule.team={mode!r} with a non-scalar L_g^2 V and box bounds needs m <= 6 inputs per agent "
                         f"(every face of the box is tried: 3^m), got m = {P.m}; use norm bounds or rule.team='off'")


def _team(rows, weights, target, u_own, *, bounds, mode, edges, tol) -> TeamResult:
    B, n, m = target.shape
    P = rule_problem(rows, target.detach(), bounds, tol)
    _check_box_size(P, mode)
    L = Lagrangian(P)
    w = weights.detach().reshape(-1).to(P.p.dtype)
    u_min, mcap = least_values(P)
    deficit = mcap > tol
    gid, G = _groups(mode, edges, B, n)
    wm = w * mcap
    total = _group_sum(wm, gid, G)  # -inf where some agent is unbounded below
    feasible_g = total <= 0
    u_paper = u_own.detach().reshape(B * n, m).to(P.p.dtype)
    # Agents whose feasible rule the paper filter's answer violates apply argmin l (value m_i
    # <= tol) and are accounted like the deficit agents: the others' budget is what is left.
    repaired = _own_violated(L, u_paper, deficit, tol)
    fixed = deficit | repaired
    u0 = torch.where(repaired.unsqueeze(-1), u_min, u_paper)
    beta = -_group_sum(torch.where(fixed, wm, torch.zeros_like(wm)), gid, G)
    has_def = _group_sum(deficit.to(w.dtype), gid, G) > 0
    # A group whose (repaired) paper-filter inputs already give sum w l <= 0 keeps them.  Elsewhere
    # the deficit agents apply this module's argmin l (value m_i exactly, whatever minimiser the
    # solver chose) and the others meet the budget.
    todo = (_group_sum(fixed.to(w.dtype), gid, G) > 0) & feasible_g & (_group_sum(w * L.rule(u0), gid, G) > 0)
    u = torch.where((fixed & todo[gid]).unsqueeze(-1), u_min, u0)
    price = torch.zeros(B * n, dtype=w.dtype)
    iters = 0
    give_up = has_def & ~feasible_g
    if bool(todo.any()):
        sel = (~fixed & todo[gid]).nonzero().squeeze(-1)
        us, mu, met, iters = _price_bisection(Lagrangian(P.subset(sel)), w[sel], u0[sel], gid[sel], G, beta, todo)
        u[sel] = us
        price[sel] = mu
        give_up = give_up | (todo & ~met)
    # Budget infeasible (or met only in the limit mu -> inf): everyone applies argmin_U l_i.
    lim = give_up[gid]
    u = torch.where(lim.unsqueeze(-1), u_min, u)
    price = torch.where(lim, torch.full_like(price, float("inf")), price)
    res = _result(u, u_paper, mcap, deficit, repaired, wm, total, feasible_g, price, gid, G, B, n, iters)
    res.indefinite = P.convexified.reshape(B, n)
    return res


def _result(u, u_paper, mcap, deficit, repaired, wm, total, feasible_g, price, gid, G, B, n, iters) -> TeamResult:
    # Every agent of a group is in the same scenario: writing each agent's scenario is exact.
    agent_scen = torch.arange(B, dtype=torch.int64).repeat_interleave(n)
    scen = torch.zeros(G, dtype=torch.int64).index_put((gid,), agent_scen)
    guarantee = wm.new_zeros(B).index_add(0, scen, total.clamp(min=0))
    bound = wm.new_zeros(B).index_add(0, agent_scen, wm).clamp(min=0)
    bfeas = torch.ones(B, dtype=torch.bool).index_put((scen[~feasible_g],), torch.tensor(False))
    moved = (u != u_paper).any(-1)
    return TeamResult(
        u=u.reshape(B, n, -1), capability=mcap.reshape(B, n), deficit=deficit.reshape(B, n), bound=bound,
        guarantee=guarantee, price=price.reshape(B, n), budget_feasible=bfeas, group=gid.reshape(B, n),
        moved=moved.reshape(B, n), repaired=repaired.reshape(B, n), iterations=iters,
    )
