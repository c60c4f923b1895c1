"""The one class a user needs: :class:`HamiltonFilter` turns states into filtered inputs.

One call is the pipeline ``states -> edges -> fbar, g -> Lie terms -> rule rows -> QP -> u``.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from .barriers import Barrier, BarrierOutput
from .barriers.apply import apply_barriers
from .capability import batch_bounds
from .checks import is_choice
from .edges import EdgeIndex
from .lookahead import horizon_cross_g, with_horizon
from .importance import Importance
from .inclusive import inclusive_inputs
from .network import Network
from .nominal import MinNormCLF, NominalController
from .qp import SOLVERS, InputBounds, QPResult, solve
from .qp import as_float64, check_finite
from .rule import RuleOptions, RuleRows, input_rate, rule_rows
from .sigma2 import adapt_sigma2
from .team import TeamResult, team_inputs
from .terms import LieTerms, lie_terms
from .suggest import suggest

#: ``HamiltonFilter(objective=...)``: track the nominal input, least norm, or the rule's minimiser.
OBJECTIVES = ("track", "min_norm", "inclusive")

__all__ = ["HamiltonFilter", "FilterOutput", "BOUNDS_ON"]

#: What ``HamiltonFilter(bounds=...)`` limits: the total command ``u + u_N`` or the filtered ``u``.
BOUNDS_ON = ("command", "input")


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
        (with ``bounds_on="command"`` and an induced coupling its rows are in the command ``u + u_N``)
    command : (B, n, m)
        What each robot receives: ``u + u_N``, the filtered input plus the input command of the
        induced couplings (``u`` itself when no coupling is induced).
    sigma2 : (B, n) or None
        The ``sigma2`` the rule used when ``RuleOptions(sigma2_range=...)`` adapts it; None: the
        certificate's gains.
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
    command: torch.Tensor | None = None
    sigma2: torch.Tensor | None = None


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
    objective : {"track", "min_norm", "inclusive"}
        ``min |u - u_nom|^2`` (default) or the problem statement's ``min |u|^2``, both subject to
        the rule; ``"inclusive"`` (beyond the paper): every agent applies ``argmin_{u in U_i} l_i(u)``,
        the input that makes its rule's left side (its own ``b_i`` plus its weighted effect on
        the others) least, closest to ``u_nom`` where that is not unique; the paper's filter
        applies it only where the rule is infeasible.  With exact accounting this minimises
        ``sum_i w_i phi2_i`` over ``U`` (docs/platoon.md, "Inclusive-fitness inputs"). Solved
        once, no QP (:func:`netalt.inclusive.inclusive_inputs`: ``FilterOutput.qp`` is its verdict at
        the applied input); differentiable (``create_graph``) by implicit differentiation.
    barriers : sequence of Barrier
        Safety constraints (:mod:`netalt.barriers`), hard rows ``A u <= b`` of every QP, the
        baseline's too; where a barrier and the rule cannot both hold the rule is relaxed
        (reported in ``FilterOutput.barrier``). Default none.
    bounds_on : {"command", "input"}
        What ``bounds`` limit when a coupling is induced (its velocity is turned into an input
        command ``u_N`` by :meth:`~netalt.agents.Agent.velocity_to_input`, so the robot receives
        ``u + u_N``). ``"command"`` (default): the total ``u + u_N``, an actuator limit.
        ``"input"``: the filtered ``u`` alone, the paper's ``u_i in U_i``. The same when no
        coupling is induced. See docs/rule.md, "Actuator limits".
    horizon : float, optional
        Look-ahead benefit terms (:mod:`netalt.lookahead`): the rule weighs a neighbour's input
        by its effect on the neighbour's ``V`` after ``horizon`` seconds of an open-loop rollout
        instead of its effect on ``V''`` now. Default None: the paper's one-step terms.
    horizon_policy : callable, optional
        The others' inputs in that rollout: None holds every input at its previous value;
        a policy ``policy(net, z, x, u_hold) -> (B, n, m)`` gives the inputs with feedback, e.g.
        :class:`~netalt.lookahead.LineFollowing` (docs/platoon.md).
    horizon_substeps : int >= 1
        RK4 steps of the rollout (default 4).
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
        bounds_on: str = "command",
        horizon: float | None = None,
        horizon_policy=None,
        horizon_substeps: int = 4,
    ):
        if not (isinstance(dt, (int, float)) and dt > 0 and dt < float("inf")):
            raise ValueError(f"dt must be a finite number > 0, got {dt!r}")
        if not is_choice(objective, OBJECTIVES):
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}{suggest(objective, OBJECTIVES)}")
        if not is_choice(bounds_on, BOUNDS_ON):
            raise ValueError(f"Invalid value for bounds_on: got {bounds_on!r}, expected one of {BOUNDS_ON}")
        _check_solver(solver)
        _check_zero_admissible(bounds, net.m)
        self.net = net
        self.weights = weights if isinstance(weights, Importance) else Importance(weights)
        self.weights.check_agents(net.n)
        self.dt = float(dt)
        self.rule = rule
        self.nominal = nominal if nominal is not None else MinNormCLF()
        _check_input_reaches_certificate(net, self.nominal, rule)
        self.bounds = bounds
        self.solver = solver
        self.objective = objective
        self.bounds_on = bounds_on
        self.barriers = _check_barriers(barriers, net)
        # the benefit terms scale by 2 / horizon^2: its square must be a normal float
        if horizon is not None and not (isinstance(horizon, (int, float)) and not isinstance(horizon, bool)
                                        and 1.5e-154 <= horizon < 1.3e154):
            raise ValueError(f"horizon must be a finite number in [1.5e-154, 1.3e154] (2 / horizon^2 is "
                             f"taken) or None, got {horizon!r}")
        self.horizon = None if horizon is None else float(horizon)
        if horizon_policy is not None and not callable(horizon_policy):
            raise ValueError(f"horizon_policy must be callable or None, got {horizon_policy!r}")
        if isinstance(horizon_substeps, bool) or not isinstance(horizon_substeps, int) or horizon_substeps < 1:
            raise ValueError(f"horizon_substeps must be an integer >= 1, got {horizon_substeps!r}")
        self.horizon_policy, self.horizon_substeps = horizon_policy, horizon_substeps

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
        rterms = terms
        if self.horizon is not None:  # look-ahead benefit terms (the recorded phi keep the true ones)
            rterms = with_horizon(terms, horizon_cross_g(net, x, u_prev, edges, terms, horizon=self.horizon,
                                                        substeps=self.horizon_substeps, policy=self.horizon_policy))
        rows = rule_rows(rterms, w, s1, s2, u_prev=u_prev, u_nom=u_nom, dt=self.dt, options=self.rule)
        u_n = terms.induced  # net.induced_input(x, edges), evaluated with the drift in lie_terms
        u_n = None if u_n is None else u_n * mask
        # In "command" mode every QP is posed in the command v = u + u_N, whose set is U itself.
        c = u_n if self.bounds_on == "command" and self.bounds.kind != "none" else None
        s2_used = None
        if self.rule.sigma2_range is not None:  # adaptive sigma2 (netalt.sigma2), then the rows at it
            lo, hi = self.rule.sigma2_range
            s2_used = adapt_sigma2(rows, rterms, s1, s2, lo=lo, hi=hi, target=_shift(u_nom, c), bounds=self.bounds, shift=c)
            rows = rule_rows(rterms, w, s1, s2_used, u_prev=u_prev, u_nom=u_nom, dt=self.dt, options=self.rule)
        if not self.rule.enabled:
            v = _project_bounds(_shift(u_nom, c), self.bounds)
            v, bout = self._barriers(x, edges, terms, w, v, u_nom, _shift(u_nom, c), None, mask, c)
            u = _shift(v, c, -1.0)
            udot = input_rate(u, u_prev=u_prev, u_nom=u_nom, dt=self.dt, options=self.rule)
            # In command mode v is the command (u + u_N adds back the round-off of v - c: 2e-6 out of U at |u_N| = 6e10).
            return FilterOutput(u, u_nom, udot, terms, rows, None, w, edges, None, bout, _shift(u, u_n) if c is None else v)
        target = _shift(u_nom if self.objective != "min_norm" else torch.zeros_like(u_nom), c)
        if self.rule.damping:
            # |v - target|^2 + d |u - u_prev|^2 = (1 + d) |v - (target + d (u_prev + c)) / (1 + d)|^2 + const
            target = (target + self.rule.damping * _shift(u_prev, c)) / (1 + self.rule.damping)
        qrows = rows if c is None else _in_command(rows, c)
        if self.objective == "inclusive":  # the rule's minimiser over U, solved once (netalt.inclusive)
            v, res = inclusive_inputs(qrows, target, bounds=self.bounds)
        else:
            res = solve(qrows.H.reshape(B * n, m, m), qrows.p.reshape(B * n, m), qrows.s.reshape(B * n),
                        target.reshape(B * n, m), bounds=batch_bounds(self.bounds, B, n), solver=self.solver)
            v = res.u.reshape(B, n, m)
        team = None
        if self.rule.team != "off":
            team = team_inputs(qrows, w, target, v, bounds=self.bounds, mode=self.rule.team, edges=terms.edges)
            v = team.u
        # Agents without an input keep u = 0, i.e. v = c; selecting instead of (v - c) * mask + c
        # avoids the round-off of a large induced command (|c| ~ 1e12 moved v by 1e-5 out of U).
        v = v * mask if c is None else torch.where(mask.bool(), v, c)
        v, bout = self._barriers(x, edges, terms, w, v, u_nom, target, (qrows.H, qrows.p, qrows.s), mask, c)
        if bout is not None and bout.qp is not None:
            res = _merge(res, bout.qp, bout.resolved.reshape(-1))
        u = _shift(v, c, -1.0)
        udot = input_rate(u, u_prev=u_prev, u_nom=u_nom, dt=self.dt, options=self.rule)
        # In command mode v is the command itself; u + u_N would add back the round-off of v - c.
        command = _shift(u, u_n) if c is None else v
        return FilterOutput(u, u_nom, udot, terms, rows, res, w, edges, team, bout, command, s2_used)

    def _barriers(self, x, edges, terms, w, v, u_nom, target, rule, mask, c):
        """The barrier rows at ``x`` applied to the inputs chosen without them; ``v``, ``target``
        and ``rule`` in the command ``u + c`` when ``c`` is given (``A u <= b`` is ``A v <= b + A c``)."""
        if not self.barriers:
            return v, None
        return apply_barriers(self.net, self.barriers, x, edges, terms, w, v, target, rule, mask, c,
                              bounds=self.bounds, solver=self.solver, dt=self.dt)


def _shift(u: torch.Tensor, c: torch.Tensor | None, sign: float = 1.0) -> torch.Tensor:
    """``u + sign c`` (``u`` itself when there is no shift ``c``)."""
    return u if c is None else u + sign * c


def _in_command(rows: RuleRows, c: torch.Tensor) -> RuleRows:
    """The rule in the command ``v = u + c``: ``u^T H u + p.u + s`` at ``u = v - c`` is
    ``v^T H v + (p - 2 H c).v + (s + c^T H c - p.c)``. ``c: (B, n, m)``."""
    Hc = (rows.H @ c.unsqueeze(-1)).squeeze(-1)
    return dataclasses.replace(rows, p=rows.p - 2.0 * Hc, s=rows.s + (c * Hc).sum(-1) - (rows.p * c).sum(-1))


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


def _check_input_reaches_certificate(net: Network, nominal: NominalController, rule: RuleOptions) -> None:
    """Reject a certificate whose ``L_g V_i`` is 0 at every probed state when the nominal or the
    rule needs it: the min-norm CLF nominal is then 0 (the agent never sets off) and the first-order
    rule has no input term (e.g. a double integrator with ``QuadraticGoal`` on its position:
    relative degree two).  Probed on three random states per scenario around the goals (a fixed
    generator: the global RNG is not touched); ``L_g V`` counts as 0 below ``1e-12 |dV/dx| |g|``."""
    needs = isinstance(nominal, MinNormCLF) or (rule.enabled and rule.order == "first")
    if not needs:
        return
    goals = net.certificate.goal_output()
    B = goals.shape[0] if goals is not None and goals.ndim == 3 else 1  # a batched certificate needs its B
    gen = torch.Generator(device="cpu").manual_seed(0)
    dead = torch.ones(net.n, dtype=torch.bool, device=net.device)
    for _ in range(3):
        x = torch.randn(B, net.n, net.d, generator=gen, dtype=net.dtype).to(net.device)
        if goals is not None:  # around the goals, at a distance of order one, whatever their scale
            x[..., : net.p] += goals.to(x).expand(B, net.n, net.p)
        with torch.enable_grad():
            xr = x.requires_grad_(True)
            (dV,) = torch.autograd.grad(net.V(xr).sum(), xr)
        G = net.g(x.detach())
        LgV = torch.einsum("bnd,bndm->bnm", dV, G).norm(dim=-1)
        scale = dV.norm(dim=-1) * G.flatten(2).norm(dim=-1)
        dead &= ((LgV <= 1e-12 * scale) & (scale > 0)).all(0)
    if not bool(dead.any()):
        return
    agents = dead.nonzero().flatten().tolist()
    kinds = sorted({net.agent_types[int(net.type_index[i])].name for i in agents})
    who = "the min-norm CLF nominal (MinNormCLF) would be 0 and these agents would never set off" \
        if isinstance(nominal, MinNormCLF) else "the first-order rule would have no input term"
    raise ValueError(
        f"Invalid certificate for {', '.join(kinds)}: L_g V = 0 at every probed state for agents {agents[:10]}"
        f"{' ...' if len(agents) > 10 else ''} ({type(net.certificate).__name__} does not see the input: relative "
        f"degree two or more), so {who}. Fix: a certificate that sees the input, e.g. LookaheadGoal(goals, tau=0.5) "
        "for double integrators (certificate.type = \"lookahead\" in a scenario), or a nominal controller of your "
        "own that does not divide by L_g V (with rule.order = \"second\" and input bounds: without bounds that rule "
        "asks for unbounded inputs where an agent passes its goal at speed)"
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
        raise ValueError(f"Invalid value for solver: got {solver!r}, expected one of {tuple(names)}{suggest(solver, names)}")


def _check_magnitude(name: str, t: torch.Tensor) -> None:
    """Bounds beyond 1e100 are not limits (their squares overflow in the QP: radius 1e308 broke
    torch.linalg.lstsq at step 0); ``inf``-like bounds are ``kind = 'none'``."""
    if bool((t.abs() > 1e100).any()):
        raise ValueError(f"Invalid value for {name}: entries must have magnitude <= 1e100 (use kind='none' for no "
                         f"bound), got {t.abs().max().item():.3g}")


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
        r = as_float64("bounds.radius", bounds.radius).reshape(-1)
        check_finite("bounds.radius", r)
        _check_magnitude("bounds.radius", r)
        bad = r <= 0
        if bool(bad.any()):
            i = int(bad.nonzero()[0])
            raise ValueError(
                f"Invalid value for bounds.radius: radius[{i}] = {r[i].item()}, expected > 0 (an empty ball "
                "excludes u = 0, which the rule needs to be admissible)"
            )
        return
    lo = as_float64("bounds.lower", bounds.lower)
    hi = as_float64("bounds.upper", bounds.upper)
    check_finite("bounds.lower", lo)
    check_finite("bounds.upper", hi)
    _check_magnitude("bounds.lower", lo)
    _check_magnitude("bounds.upper", hi)
    if (lo > 0).any() or (hi < 0).any():
        raise ValueError(
            f"bounds exclude u = 0 (lower={lo.tolist()}, upper={hi.tolist()}); the rule needs 0 to be an "
            "admissible input (an agent at rest on its goal), so choose lower <= 0 <= upper"
        )
