"""The one class a user needs: :class:`HamiltonFilter` turns states into filtered inputs.

One call is the pipeline ``states -> edges -> fbar, g -> Lie terms -> rule rows -> QP -> u``.
"""
from __future__ import annotations

import difflib
from dataclasses import dataclass

import torch

from .barriers import Barrier, BarrierOutput, barrier_rows, barrier_terms, enforce
from .edges import EdgeIndex
from .importance import Importance
from .network import Network
from .nominal import MinNormCLF, NominalController
from .qp import SOLVERS, InputBounds, QPResult, solve
from .qp._common import _as_tensor, _check_finite
from .rule import RuleOptions, RuleRows, input_rate, rule_rows
from .team import TeamResult, team_inputs
from .terms import LieTerms, lie_terms

__all__ = ["HamiltonFilter", "FilterOutput"]


@dataclass
class FilterOutput:
    """What one filter call computed (all batch first).

    Attributes
    ----------
    u : (B, n, m) the filtered inputs
    u_nom : (B, n, m) the nominal inputs
    udot : (B, n, m) the rule's estimate of the input rate at ``u``
    terms : LieTerms at the state
    rows : RuleRows (built for the baseline too: what the rule would have said)
    qp : QPResult over the ``B * n`` agents, or None for the baseline
    weights : (B, n)
    edges : list of EdgeIndex, one per coupling
    team : TeamResult or None
        What the team rule did (``RuleOptions(team=...)``); None with the paper's filter.
    barrier : BarrierOutput or None (no barriers): values, rows, re-solved / relaxed agents
    """

    u: torch.Tensor
    u_nom: torch.Tensor
    udot: torch.Tensor
    terms: LieTerms
    rows: RuleRows | None
    qp: QPResult | None
    weights: torch.Tensor
    edges: list[EdgeIndex]
    team: TeamResult | None = None
    barrier: BarrierOutput | None = None


class HamiltonFilter:
    """Filter nominal inputs through Hamilton's rule, for a batch of scenarios at once.

    Parameters
    ----------
    net : Network
    weights : Importance, array or callable
        Task importance ``w_i(t) > 0``.
    dt : float
        Control period; the input-rate estimate divides by it.
    rule : RuleOptions
    nominal : NominalController
        Default :class:`~netalt.nominal.MinNormCLF`.
    bounds : InputBounds
        The input set ``U`` (default none).
    solver : {"auto", "exact", "qpth"}
        A name in :data:`netalt.qp.SOLVERS`; checked here (``ValueError`` with a suggestion).
    objective : {"track", "min_norm"}
        ``min |u - u_nom|^2`` (default) or the problem statement's ``min |u|^2``.
    barriers : sequence of Barrier
        Safety constraints (:mod:`netalt.barriers`), hard rows ``A u <= b`` of every QP, the
        baseline's too; where a barrier and the rule cannot both hold the rule is relaxed
        (reported in ``FilterOutput.barrier``). Default none.
    """

    def __init__(
        self,
        net: Network,
        *,
        weights,
        dt: float,
        rule: RuleOptions = RuleOptions(),
        nominal: NominalController | None = None,
        bounds: InputBounds = InputBounds(),
        solver: str = "auto",
        objective: str = "track",
        barriers=(),
    ):
        if not (isinstance(dt, (int, float)) and dt > 0 and dt < float("inf")):
            raise ValueError(f"dt must be a finite number > 0, got {dt!r}")
        if objective not in ("track", "min_norm"):
            raise ValueError(f"objective must be 'track' or 'min_norm', got {objective!r}")
        _check_solver(solver)
        _check_zero_admissible(bounds, net.m)
        self.net = net
        self.weights = weights if isinstance(weights, Importance) else Importance(weights)
        self.weights.check_agents(net.n)
        self.dt = float(dt)
        self.rule = rule
        self.nominal = nominal if nominal is not None else MinNormCLF()
        self.bounds = bounds
        self.solver = solver
        self.objective = objective
        self.barriers = _check_barriers(barriers, net)

    def __call__(self, x: torch.Tensor, u_prev: torch.Tensor, t: float = 0.0, *, create_graph: bool = False) -> FilterOutput:
        """Filtered inputs at state ``x: (B, n, d)`` given the previous inputs ``u_prev: (B, n, m)``."""
        net = self.net
        B, n, _ = x.shape
        edges = net.edges(x)
        terms = lie_terms(net, x, edges=edges, create_graph=create_graph)
        u_nom = self.nominal(net, x, terms, t)
        mask = net.input_mask().to(u_nom.dtype)
        u_nom = u_nom * mask
        w = self.weights(t, B, n, dtype=x.dtype, device=x.device)
        s1, s2 = net.certificate.gains(B, n, dtype=x.dtype, device=x.device)
        m = net.m
        # The rows are built for the baseline too, to record what the rule would have said.
        rows = rule_rows(terms, w, s1, s2, u_prev=u_prev, u_nom=u_nom, dt=self.dt, options=self.rule)
        if not self.rule.enabled:
            u = _project_bounds(u_nom, self.bounds)
            u, bout = self._barriers(x, edges, terms, w, u, u_nom, u_nom, None, mask)
            udot = input_rate(u, u_prev=u_prev, u_nom=u_nom, dt=self.dt, options=self.rule)
            return FilterOutput(u, u_nom, udot, terms, rows, None, w, edges, None, bout)
        target = u_nom if self.objective == "track" else torch.zeros_like(u_nom)
        res = solve(
            rows.H.reshape(B * n, m, m),
            rows.p.reshape(B * n, m),
            rows.s.reshape(B * n),
            target.reshape(B * n, m),
            bounds=self.bounds,
            solver=self.solver,
        )
        u = res.u.reshape(B, n, m)
        team = None
        if self.rule.team != "off":
            team = team_inputs(rows, w, target, u, bounds=self.bounds, mode=self.rule.team, edges=terms.edges)
            u = team.u
        u = u * mask
        u, bout = self._barriers(x, edges, terms, w, u, u_nom, target, (rows.H, rows.p, rows.s), mask)
        if bout is not None and bout.qp is not None:
            res = _merge(res, bout.qp, bout.resolved.reshape(-1))
        udot = input_rate(u, u_prev=u_prev, u_nom=u_nom, dt=self.dt, options=self.rule)
        return FilterOutput(u, u_nom, udot, terms, rows, res, w, edges, team, bout)

    def _barriers(self, x, edges, terms, w, u, u_nom, target, rule, mask):
        """The barrier rows at ``x`` applied to the inputs ``u`` chosen without them."""
        if not self.barriers:
            return u, None
        bt = [barrier_terms(self.net, b, x, edges=edges, fbar=terms.fbar, g=terms.g) for b in self.barriers]
        brows = barrier_rows(bt, self.barriers, w, self.net.input_mask(), u_nom)
        return enforce(bt, brows, u, target, rule, bounds=self.bounds, solver=self.solver, mask=mask.bool())


def _check_barriers(barriers, net: Network) -> list:
    if isinstance(barriers, Barrier):
        barriers = [barriers]
    out = list(barriers)
    for k, b in enumerate(out):
        if not isinstance(b, Barrier):
            raise TypeError(f"barriers[{k}] must be a netalt Barrier, got {type(b).__name__}")
        b.check(net.n, net.p)
    return out


def _merge(res: QPResult, sub: QPResult, sel: torch.Tensor) -> QPResult:
    """``res`` with the agents ``sel`` (bool over the batch) replaced by the re-solve ``sub``."""
    idx = sel.nonzero().squeeze(-1)

    def put(full, part):
        out = full.clone()
        out[idx] = part.to(out.dtype)
        return out

    pr = put(res.primal_residual, sub.primal_residual)
    info = dict(res.info)
    info["barrier_resolved"] = int(idx.numel())
    return QPResult(
        u=put(res.u, sub.u), feasible=put(res.feasible, sub.feasible), rule_value=put(res.rule_value, sub.rule_value),
        solver=put(res.solver, sub.solver), fallback=put(res.fallback, sub.fallback),
        convexified=put(res.convexified, sub.convexified), primal_residual=pr,
        max_primal_residual=float(pr.detach().max()) if pr.numel() else 0.0,
        cutting_plane_iterations=res.cutting_plane_iterations + sub.cutting_plane_iterations,
        qpth_calls=res.qpth_calls + sub.qpth_calls, info=info,
    )


def _project_bounds(u: torch.Tensor, bounds: InputBounds) -> torch.Tensor:
    if bounds.kind == "none":
        return u
    if bounds.kind == "box":
        lo = torch.as_tensor(bounds.lower, dtype=u.dtype, device=u.device)
        hi = torch.as_tensor(bounds.upper, dtype=u.dtype, device=u.device)
        return torch.maximum(torch.minimum(u, hi), lo)
    r = torch.as_tensor(bounds.radius, dtype=u.dtype, device=u.device).reshape(-1)
    r = r.reshape(1, -1, 1) if r.numel() > 1 else r.reshape(1, 1, 1)
    norm = u.norm(dim=-1, keepdim=True)
    return u * torch.clamp(r / torch.clamp(norm, min=1e-300), max=1.0)


def _check_solver(solver) -> None:
    """``solver`` must name a registered QP solver (checked at construction, not at step 0)."""
    if not isinstance(solver, str) or solver not in SOLVERS:
        names = list(SOLVERS)
        close = difflib.get_close_matches(str(solver), names, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"Invalid value for solver: got {solver!r}, expected one of {tuple(names)}{hint}")


def _check_zero_admissible(bounds: InputBounds, m: int) -> None:
    """The rule needs ``u = 0`` in ``U``: an agent at its goal with no neighbours has
    ``b_i = L_g V u'`` terms that only ``u = 0`` makes zero, and the rate estimate is anchored
    at ``u^prev = 0`` before the first step. Reject bounds that exclude it: a box with
    ``lower > 0`` or ``upper < 0`` somewhere, an empty ball (``radius <= 0``), and bounds with
    NaN/inf entries (which admit nothing). Shapes are checked by the QP layer at the first step."""
    if not isinstance(bounds, InputBounds):
        raise TypeError(f"Invalid type for bounds: got {type(bounds).__name__}, expected InputBounds")
    if bounds.kind == "none":
        return
    if bounds.kind == "norm":
        r = _as_tensor("bounds.radius", bounds.radius).reshape(-1)
        _check_finite("bounds.radius", r)
        bad = r <= 0
        if bool(bad.any()):
            i = int(bad.nonzero()[0])
            raise ValueError(
                f"Invalid value for bounds.radius: radius[{i}] = {r[i].item()}, expected > 0 (an empty ball "
                "excludes u = 0, which the rule needs to be admissible)"
            )
        return
    lo = _as_tensor("bounds.lower", bounds.lower)
    hi = _as_tensor("bounds.upper", bounds.upper)
    _check_finite("bounds.lower", lo)
    _check_finite("bounds.upper", hi)
    if (lo > 0).any() or (hi < 0).any():
        raise ValueError(
            f"bounds exclude u = 0 (lower={lo.tolist()}, upper={hi.tolist()}); the rule needs 0 to be an "
            "admissible input (an agent at rest on its goal), so choose lower <= 0 <= upper"
        )
