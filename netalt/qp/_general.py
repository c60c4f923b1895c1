"""The exact solver for any agent: interior point, polish, certificate, lexicographic fallback
(internal).

Per agent (scaled, see ``_scale``):

1. main problem ``min |e|^2`` over rule ∩ U ∩ rows: interior point, then Newton on the KKT
   equations of the active set it found, then the KKT certificate;
2. where that is not certified: the violation problem ``f* = min rule`` over U ∩ rows (within
   the trust ball when U is unbounded), then ``min |e|^2`` over ``{rule <= max(f*, 0) + slack}``
   ∩ U ∩ rows: the violation minimiser closest to ``u_t`` (the answer itself if ``f* <= 0``);
3. where still nothing is certified: the safe input, ``Proj_U(u_t)``, labelled infeasible.
"""
from __future__ import annotations

import torch

from ._common import Problem
from ._minimisers import closest_answers
from ._certify import primal_ok, refine, restore, term_sizes
from ._rotate import ROTATABLE, eigenbasis, to_original, zeroed_rule
from ._row_faces import MAX_ROWS, solve_row_faces
from ._row_violation import violation_row_faces
from ._scale import TRUST_FACTOR, Scaled
from .types import Fallback
from ._violation import (CERT_TOL, certified_solve, constant_rules, shift_rule, snap, stage1, violation_minimiser,
                         violation_of)

__all__ = ["solve_general", "CERT_TOL"]

_SLACK = 1e-12  # relative loosening of the violation level in stage 2

#: trust balls tried, in units of the documented one, before an infeasible verdict without
#: bounds stands (where the documented ball is active at the violation minimiser)
_FAR_FACTORS = (1e4, 1e8)


def _boundary_point(P: Problem, a: torch.Tensor, b: torch.Tensor, halvings: int = 60) -> torch.Tensor:
    """``(N, m)``: the point of the segment from ``a`` (rule violated) to ``b`` (rule met) where
    the convexified rule is met first, by bisection (the rule is convex along the segment, so
    the met part is an interval ending at ``b``); the end of the last bracket that meets it."""
    lo = torch.zeros_like(a[:, 0])
    hi = torch.ones_like(lo)
    d = b - a
    for _ in range(halvings):
        mid = 0.5 * (lo + hi)
        met = P.rule(a + mid[:, None] * d, convex=True) <= 0
        hi = torch.where(met, mid, hi)
        lo = torch.where(met, lo, mid)
    return a + hi[:, None] * d


def _far_feasible(P: Problem, uv: torch.Tensor, R: torch.Tensor, tol: float, infeas: torch.Tensor):
    """``(u, ok, met, centre)``: the certified optimum of agents without bounds whose violation
    minimiser ``uv`` lies on the trust ball (radius ``R``) with the rule still violated, found
    from a point meeting the rule in a larger ball; ``met`` (N,) marks the agents where such a
    point was found (feasible, whether or not the optimum was certified) and ``centre`` holds
    it. Why: with a rank-deficient ``H+`` and ``|p| ~ 1e-4`` the feasible set lay 7e4 from u_t
    (2000 trust radii): the trust ball decided the verdict (false "infeasible", campaign seed
    12 agent 228). The main problem is then solved in coordinates centred on the point of the
    segment from ``uv`` to it where the rule is first met (its distance sets the scale: the
    larger ball's point itself lay 5e3 times farther than the optimum, and the solve centred
    there stopped uncertified, seed 1 agent 117). The larger ball's violation minimiser need
    not be certified: any point meeting the rule and the rows will do."""
    u = uv.clone()
    ok = torch.zeros(P.N, dtype=torch.bool, device=uv.device)
    met = torch.zeros_like(ok)
    centre = uv.clone()
    # only the agents judged infeasible (``infeas`` (N,)): an agent's search may not depend on
    # whether another agent of its batch is infeasible (it did: seed 1 agent 106)
    cand = infeas & ((uv - P.u_nom).norm(dim=-1) >= R * (1 - 1e-6))
    for factor in _FAR_FACTORS:
        idx = (cand & ~ok).nonzero().squeeze(-1)
        if idx.numel() == 0:
            break
        Pj = P.subset(idx)
        Sb = Scaled(Pj, trust=True, trust_factor=TRUST_FACTOR * factor)
        ub, _, _ = violation_minimiser(Pj, Sb)
        # met with the rounding-level eigenvalues of H+ at zero (``_rotate``): 1e8 trust radii
        # out, the matrix form's value is theirs
        found = (Pj.rule(ub, convex=True) <= 0) & (zeroed_rule(Pj, ub) <= 0) \
            & primal_ok(Pj, ub, CERT_TOL, skip_rule=True)
        jf = found.nonzero().squeeze(-1)
        if jf.numel() == 0:
            continue
        c = _boundary_point(Pj.subset(jf), uv[idx[jf]], ub[jf])
        c = torch.where(primal_ok(Pj.subset(jf), c, CERT_TOL, skip_rule=True)[:, None], c, ub[jf])
        keep = ~met[idx[jf]]
        centre[idx[jf]] = torch.where(keep[:, None], c, centre[idx[jf]])
        met[idx[jf]] = True
        _solve_centred(P, idx[jf], c, u, ok)
        ij = idx[jf]
        ok[ij] = ok[ij] & (zeroed_rule(P.subset(ij), u[ij]) <= tol)
    return u, ok, met, centre


def _solve_centred(P: Problem, idx: torch.Tensor, centre: torch.Tensor, u: torch.Tensor, ok: torch.Tensor) -> None:
    """Solve agents ``idx`` of ``P`` in coordinates centred on ``centre`` ``(len(idx), m)`` (a
    point meeting their rule, whose distance then sets the scale); write the certified answers
    into ``u`` ``(N, m)`` and their certificates into ``ok`` ``(N,)`` in place."""
    Pf = P.subset(idx)
    Sm = Scaled(Pf, centre=centre)
    # the centre meets the rule, so the problem is feasible and a growing multiplier is no
    # sign of infeasibility: no cap. A rank-one rule of 2e3 .. 2e5 with |p| ~ 1e-5 .. 1e-4
    # whose feasible set is a slab 1e-5 thin has its optimum at a multiplier of 4e11 (rows
    # normalised), beyond the cap of 1e10, and the search stopped there uncertified
    # (campaign seed 13 agents 56 and 197, false "infeasible" answers)
    e, _, _, _ = certified_solve(Sm.conic, CERT_TOL, diverged=float("inf"))
    uf, okf = refine(Pf, Sm.to_u(e), CERT_TOL)
    u[idx] = torch.where(okf[:, None], uf, u[idx])
    ok[idx] = okf


def _from_known_points(P: Problem, tol: float, extra=()):
    """``(u, ok)``: the certified optimum of agents the stages left uncertified, solved in
    coordinates centred on a known point of ``U`` that meets the rule and the rows exactly
    (``Proj_U(0)``, then the centre of the box, then the points ``extra``, each ``(N, m)``:
    the stage-1 violation minimiser, a phase-1 point). Why: a rank-one ``H`` with
    rounding-level eigenvalues and ``u_t`` 675 from a small box left every stage uncertified
    although ``u = 0`` meets the rule (campaign seed 13, agent 226: a false "infeasible" with
    the safe input); with ``s > 0`` neither ``0`` nor the centre meets it, but the violation
    minimiser does (seed 13 agents 56 and 197)."""
    u = P.project_U(P.u_nom)
    ok = torch.zeros(P.N, dtype=torch.bool, device=u.device)
    zero = P.project_U(torch.zeros_like(P.u_nom))
    cands = [zero] + ([(0.5 * (P.lo + P.hi)).expand_as(zero)] if P.kind == "box" else []) + list(extra)
    for c in cands:
        meets = ~ok & (P.rule(c, convex=True) <= 0) & primal_ok(P, c, CERT_TOL, skip_rule=True)
        idx = meets.nonzero().squeeze(-1)
        if idx.numel() == 0:
            continue
        _solve_centred(P, idx, c[idx], u, ok)
    return u, ok


def _lexicographic(Pi: Problem, tol: float, rotate: bool = True):
    """Stages 2 and 3 of the module docstring for agents ``Pi`` the main problem did not
    certify: ``(u, feas_ok, inf_ok, n_it)`` (neither: the safe input). ``rotate``: agents
    left uncertified without bounds or with a norm bound are tried again in the eigenbasis of
    their rule (:func:`_in_eigenbasis`)."""
    Si = Scaled(Pi, trust=(Pi.kind == "none"))
    Ki = Si.conic
    uv, okv, fstar, fterms, n_it = stage1(Pi, Si)
    # infeasible: the least violation exceeds tol in the rule's units (the caller's
    # absolute tolerance) and the rounding level of its terms
    # (both judged in untranslated coordinates, free of the translation's cancellation)
    f_abs = Pi.rule(uv, convex=True)
    infeas = okv & ~primal_ok(Pi, uv, CERT_TOL) & ~(f_abs <= tol)
    far_u, far_ok, far_met, far_c = uv, torch.zeros_like(infeas), torch.zeros_like(infeas), uv
    if Si.trust and bool(infeas.any()):
        far_u, far_ok, far_met, far_c = _far_feasible(Pi, uv, Si.trust_radius(), tol, infeas)
        # a point meeting the rule was found: never "infeasible", certified optimum or not
        infeas = infeas & ~far_ok & ~far_met
    # the least violation where it is positive: infeasible agents, and those whose least
    # violation is within tol (a rule ball of radius ~1e-6, or empty by 1e-11: the rule is
    # met to tol only at its violation minimiser; level 0 left stage 2 empty, and the
    # answer was the safe input, violating the rule by up to 4)
    level = fstar.clamp(min=0) + _SLACK * fterms
    e2, z2, ok2, it2 = certified_solve(shift_rule(Ki, level), CERT_TOL)
    n_it = max(n_it, int(it2.max()))
    ok2 = ok2 & okv
    u2 = Si.to_u(e2)
    # feasible (to tol): certify the stage-2 answer as the main problem's, centred on it
    u2r, ok2r = refine(Pi, u2, CERT_TOL)
    held = ok2 & (Pi.rule(u2, convex=True) <= tol) & primal_ok(Pi, u2, CERT_TOL, skip_rule=True)
    feas_ok = (okv & ~infeas & ~far_ok & (ok2r | held)) | far_ok
    u_feas = torch.where(far_ok[:, None], far_u, torch.where(ok2r[:, None], u2r, u2))
    # infeasible: the stage-2 answer (U and rows exact), or where stage 2 is degenerate (a
    # unique violation minimiser leaves it a tiny ball) the certified minimiser of stage 1
    u2s = restore(Pi, u2, skip_rule=True)
    s2 = ok2 & primal_ok(Pi, u2s, CERT_TOL, skip_rule=True)
    # stage 2 must not violate the rule more than the certified minimiser does
    v2, vv = violation_of(Pi, u2s), violation_of(Pi, uv)
    sz = Scaled(Pi, translate=False)
    t2 = term_sizes(sz.conic, sz.to_e(uv))[:, 0]
    s2 = s2 & (v2 <= vv + 1e-13 * t2)
    uvs = restore(Pi, uv, skip_rule=True)
    # a certified least violation above tol but within the rounding of the rule's terms
    # (|u| ~ 1e9 at the trust ball: 4e7 against terms of 3e18) is not "feasible to
    # rounding" unless stage 2 certifies a point: it is reported infeasible with the
    # certified minimiser (before: the unverified safe input)
    undecided = okv & ~infeas & ~feas_ok & ~(f_abs <= tol) & ~far_met
    inf_ok = okv & (infeas | undecided) & (s2 | primal_ok(Pi, uvs, CERT_TOL, skip_rule=True))
    u_inf = torch.where(s2[:, None], u2s, uvs)
    # the minimisers form a set (a rank-deficient H+): the one closest to u_t (_minimisers)
    u_inf, inf_ok = closest_answers(Pi, uvs, u_inf, inf_ok, ~feas_ok & ~inf_ok & ~far_met, tol)
    # Proj_U(u_t) minimises the distance over U, so where it also meets the rule and the rows it
    # is the answer, whatever the stages certified (a box with lower = upper in one coordinate
    # and a target of 1e-100 left both stages uncertified: "infeasible" with the right point).
    # The rule must hold at it exactly (<= 0, not to tol): an agent at its goal whose rule is
    # 7.6e-10 there stays uncertified, as its weight of 1e6 would make Theorem 1's sum 7.6e-4
    proj = Pi.project_U(Pi.u_nom)
    proj_ok = ~feas_ok & (Pi.rule(proj, convex=True) <= 0) & primal_ok(Pi, proj, CERT_TOL, skip_rule=True)
    feas_ok = feas_ok | proj_ok
    inf_ok = inf_ok & ~proj_ok
    rest = (~feas_ok & ~inf_ok).nonzero().squeeze(-1)
    if rest.numel():
        uk, okk = _from_known_points(Pi.subset(rest), tol, extra=[snap(Pi, uvs)[rest], far_c[rest]])
        u_feas, feas_ok = u_feas.clone(), feas_ok.clone()
        u_feas[rest[okk]] = uk[okk]
        feas_ok[rest[okk]] = True
    ui = torch.where(feas_ok[:, None], torch.where(proj_ok[:, None], proj, u_feas),
                     torch.where(inf_ok[:, None], u_inf, proj))
    rest = (~feas_ok & ~inf_ok).nonzero().squeeze(-1)
    if rotate and Pi.kind in ROTATABLE and rest.numel():
        _in_eigenbasis(Pi.subset(rest), tol, rest, ui, feas_ok, inf_ok)
    ui = _safe_answer(Pi, ui, ~feas_ok & ~inf_ok, far_met, far_c, uvs)
    return ui, feas_ok, inf_ok, n_it


def _safe_answer(Pi: Problem, ui: torch.Tensor, left: torch.Tensor, far_met: torch.Tensor,
                 far_c: torch.Tensor, uvs: torch.Tensor) -> torch.Tensor:
    """The safe answer (fallback 3, not certified) of the agents ``left``: ``Proj_U(u_t)``
    (``ui``, (N, m)) except where a known point is checked to be better: the far search's point
    where it meets the rule and the rows (``Proj_U(u_t)`` breaks the rule), and, where
    ``Proj_U(u_t)`` breaks an extra row, the stage-1 violation minimiser ``uvs`` where it meets
    ``U`` and the rows (``Proj_U(u_t)`` ignores the rows: with no bounds it is ``u_t``, which
    broke a row by 76 and the rule by 3e4 against a least violation of 13, campaign seed 31)."""
    met = left & far_met & (Pi.rule(far_c, convex=True) <= 0) & (zeroed_rule(Pi, far_c) <= 0) \
        & primal_ok(Pi, far_c, CERT_TOL, skip_rule=True)
    ui = torch.where(met[:, None], far_c, ui)
    rows_met = primal_ok(Pi, uvs, CERT_TOL, skip_rule=True) & torch.isfinite(uvs).all(-1)
    better = left & ~met & rows_met & ~primal_ok(Pi, ui, CERT_TOL, skip_rule=True)
    return torch.where(better[:, None], uvs, ui)


def _in_eigenbasis(P: Problem, tol: float, idx, u, feas_ok, inf_ok) -> None:
    """Agents ``idx`` the stages left uncertified, solved again (stages 1-3) in the eigenbasis
    of their rule (``_rotate``); the answers that meet ``U`` and the rows in the original
    coordinates are written into ``u``, ``feas_ok``, ``inf_ok`` in place."""
    Pr, V = eigenbasis(P)
    wr, fr, ir, _ = _lexicographic(Pr, tol, rotate=False)
    ur = to_original(V, wr)
    ok = (fr | ir) & primal_ok(P, ur, CERT_TOL, skip_rule=True)
    ok = ok & (~fr | (P.rule(ur, convex=True) <= tol))
    u[idx] = torch.where(ok[:, None], ur, u[idx])
    feas_ok[idx] = feas_ok[idx] | (ok & fr)
    inf_ok[idx] = inf_ok[idx] | (ok & ir & ~fr)


def solve_general(P: Problem, tol: float):
    """Solve every agent of ``P`` (any H, U, rows).

    Returns
    -------
    u : (N, m); feasible : (N,) bool; fallback : (N,) int8 (``Fallback`` codes);
    iters : int, the most interior-point iterations an agent needed
    """
    S = Scaled(P)
    K, const_bad = constant_rules(S.conic, P, tol)
    e, z, ok, it = certified_solve(K, CERT_TOL)
    n_it = int(it.max()) if it.numel() else 0
    fallback = torch.where(const_bad, int(Fallback.INFEASIBLE), int(Fallback.NONE)).to(torch.int8)
    # polish and certify again centred on the answer: the translation to u_t leaves
    # cancellation in the constraint values when u_t is far from the answer
    u, ok = refine(P, S.to_u(e), CERT_TOL)
    feasible = ok & ~const_bad
    todo = ~ok
    if P.kind == "none" and P.k <= MAX_ROWS and bool(todo.any()):
        # no bounds: the faces of the rows (no rows: R^m) in the rule's eigenbasis (``_row_faces``;
        # the interior point's one unit of length misjudges a far optimum of a rank-deficient H+)
        idx = todo.nonzero().squeeze(-1)
        uf, okf = solve_row_faces(P.subset(idx), tol, CERT_TOL)
        okf = okf & ~const_bad[idx]
        u[idx] = torch.where(okf[:, None], uf, u[idx])
        feasible[idx] = okf
        todo[idx] = ~okf
        # and the infeasible ones: the certified violation minimiser closest to u_t (_row_violation)
        idx = idx[~okf]
        if idx.numel():
            uv, okv = violation_row_faces(P.subset(idx), tol, CERT_TOL)
            okv = okv & ~const_bad[idx]
            u[idx] = torch.where(okv[:, None], uv, u[idx])
            fallback[idx] = torch.where(okv, int(Fallback.INFEASIBLE), fallback[idx]).to(torch.int8)
            todo[idx] = ~okv
    if bool(todo.any()):
        idx = todo.nonzero().squeeze(-1)
        ui, feas_ok, inf_ok, itl = _lexicographic(P.subset(idx), tol)
        n_it = max(n_it, itl)
        cb = const_bad[idx]
        u[idx] = ui
        feasible[idx] = feas_ok & ~cb
        fallback[idx] = torch.where(feas_ok & ~cb, int(Fallback.NONE),
                                    torch.where(inf_ok | (feas_ok & cb), int(Fallback.INFEASIBLE),
                                                int(Fallback.SAFE))).to(torch.int8)
    u = snap(P, u)
    return u, feasible, fallback, n_it
