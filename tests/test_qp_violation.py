"""Violation minimisers of infeasible agents, the campaign's miss classes (scripts/qp_campaign.py,
docs/solvers.md "Campaign against Clarabel"), each checked against an independent minimum."""

import numpy as np
import pytest
import torch
from scipy.optimize import linprog, minimize_scalar

import netalt.qp as Q

DT = torch.float64
pytestmark = pytest.mark.usefixtures("one_thread")

# Rank-one rule of size 1e0..1e3 with |p| ~ 1e-6, a box far from u_t (|u_t| 37 .. 1e3):
# infeasible. The interior point's answer in coordinates translated to u_t passed a
# certificate whose scale was the rule's terms at u_t, 3e-3 (relative) above the least
# violation (campaign seed 12 agent 14 of its batch, seed 3 agent 129).
RANK_ONE_BOX = {
    "s12_14": dict(H=[106.6072698058269, -413.2494088791649, 247.56606305669206, -413.2494088791649, 1601.9083337377153, -959.6580927647791, 247.56606305669206, -959.6580927647791, 574.9040913346804], p=[-3.2721332614796503e-07, 9.149844739552729e-07, 1.9846983758726044e-06], s=7.04713184484911e-05,
                   u0=[-6.567381314374278, 5.617120034657588, -36.75166417202371], lower=[-1.76229291758556, -2.6513950645089137, -0.38208176140048317],
                   upper=[2.0539055380302202, 2.6248826044903453, 1.1655683145190232]),
    "s3_129": dict(H=[0.253703422111772, 0.27438965784486824, -0.7958081443970579, -0.20259446546267293, 0.27438965784486824, 0.29676258879572426, -0.8606960151884215, -0.2191134262078501, -0.7958081443970579, -0.8606960151884215, 2.496263540385657, 0.6354913318982881, -0.20259446546267293, -0.2191134262078501, 0.6354913318982881, 0.16178148916739296], p=[-1.2100885587574383e-06, 3.929801393257788e-06, 5.051296507608331e-06, 4.103476766058286e-06], s=0.00841903138687594,
                   u0=[-1036.2967333052643, -423.15238506717844, 175.22208268448256, -1057.8296550516986], lower=[-0.0063212300051529065, -0.009745075328176053, -0.024064457221132384, -0.02500189604371888],
                   upper=[0.03096629380647888, 0.011977140776787092, 0.009346361636623274, 0.015115246933323638]),
}


def _rank_one_box_minimum(H, p, s, lo, hi):
    """min over the box of ``lam (v.u)^2 + p.u + s`` (the rule with H replaced by its top
    eigenpair; the other eigenvalues are 1e-13 here): for each ``t = v.u`` an LP, then the
    best ``t``. Independent of netalt."""
    ev, V = np.linalg.eigh(H)
    v, lam = V[:, -1], ev[-1]

    def val(t):
        r = linprog(p, A_eq=v[None], b_eq=[t], bounds=list(zip(lo, hi)), method="highs")
        return lam * t * t + r.fun + s if r.status == 0 else np.inf

    tmax = float(np.abs(v) @ np.maximum(np.abs(lo), np.abs(hi)))
    t = minimize_scalar(val, bounds=(-tmax, tmax), method="bounded", options={"xatol": 1e-14}).x
    return val(t)


@pytest.mark.parametrize("name", sorted(RANK_ONE_BOX))
def test_rank_one_rule_far_box_violation_minimiser(name):
    d = RANK_ONE_BOX[name]
    m = len(d["p"])
    H = np.array(d["H"]).reshape(m, m)
    p, lo, hi = np.array(d["p"]), np.array(d["lower"]), np.array(d["upper"])
    r = Q.solve(torch.tensor(H)[None], torch.tensor(p)[None], torch.tensor([d["s"]], dtype=DT),
                torch.tensor(d["u0"])[None], bounds=Q.InputBounds("box", lower=torch.tensor(lo)[None],
                                                                   upper=torch.tensor(hi)[None]))
    assert int(r.fallback[0]) == int(Q.Fallback.INFEASIBLE) and not bool(r.feasible[0])
    u = r.u[0].numpy()
    assert (u >= lo).all() and (u <= hi).all()
    f = float(u @ H @ u + p @ u + d["s"])
    fref = _rank_one_box_minimum(H, p, d["s"], lo, hi)
    # before: 6.9531e-05 against 6.9316e-05 (s12_14), 8.418933e-3 against 8.418903e-3 (s3_129)
    assert f <= fref * (1 + 1e-9), (f, fref)
    assert f >= fref * (1 - 1e-9), (f, fref)  # the reference is the minimum: no point is lower


# Rank-one rule, no bounds, three extra rows, the violation minimiser at the trust ball
# (|u - u_t| = 9.4e4 and 1.75e9). s12_183: the violation problem handed to the centred
# certificate without its rows' rounding sizes, so the trust ball and an extra row active at
# the candidate (values ~ rounding) looked violated / far inactive: certified nothing, the
# safe input. s12_216: the least violation 4.3e7 is above tol but 1e-11 of the rule's terms
# (3e18), neither "infeasible" nor certified feasible: the safe input (g = 8.6e7).
FAR_ROWS = {
    "s12_183": dict(H=[6.887448492149787, 3.5870310725850714, -5.461195266632353, 1.8704796125542023, 3.5870310725850714, 1.8681507281479037, -2.8442284740412305, 0.9741587902277835, -5.461195266632353, -2.8442284740412305, 4.330290640181384, -1.4831405879922435, 1.8704796125542023, 0.9741587902277835, -1.4831405879922435, 0.5079811464243512], p=[-0.000489971893809219, 0.0001805022263296659, -0.001159898857568366, 0.0002769172256476405], s=10001.303068904006,
                   u0=[0.005538923362969015, -0.018952711196845634, 0.05568553700269233, -0.02408948667403855], A=[-0.17008953849968517, 0.3232767037205345, -1.0092698434854679, -0.5394528469329235, 0.9327614640655466, -0.31219530034580634, 0.07859492146633366, 1.3758044327978545, 0.6986607205017618, 0.19473149275410478, -1.9520123046949214, -0.23705593724651094], b=[1.6222017702516989, -0.4392989724418964, 1.2831872375561222]),
    "s12_216": dict(H=[0.9033134039061638, 0.6016308873447378, -0.48825789967648814, 0.5208305529988944, 0.6016308873447378, 0.40070226240638945, -0.32519282030487656, 0.34688707861742946, -0.48825789967648814, -0.32519282030487656, 0.2639125862249024, -0.28151871852551474, 0.5208305529988944, 0.34688707861742946, -0.28151871852551474, 0.3002993908472026], p=[-0.05548124367572504, -0.03834129917268126, -0.024008061284344587, 0.004815191102426644], s=86201496.54670645,
                   u0=[0.12143021247103143, 0.02817216177983966, -0.0621270156028637, 0.05513906867281323], A=[-0.40668262385820486, 0.36175356751367943, 0.719452733394716, 0.33104310699751666, 2.338469215005078, -0.7629727095358568, -0.0689791430615312, 1.0865631436133747, 0.41376441365770467, 1.9334809987264039, -0.2992785191117059, 0.2923294363152026], b=[0.8356875280249089, 1.3370072917614282, 0.6503732971091801]),
}


def _kkt_violation(H, p, u, u0, R, A, b):
    """Independent KKT test of ``min rule`` s.t. ``A u <= b``, ``|u - u0| <= R`` at ``u``
    (convex: KKT is optimality): nonnegative multipliers of the active rows by NNLS, the
    stationarity residual relative to the gradient's terms."""
    from scipy.optimize import nnls

    grad = 2 * H @ u + p
    rows = [2 * (u - u0)] if np.linalg.norm(u - u0) >= R * (1 - 1e-9) else []
    for a, bi in zip(A, b):
        if a @ u - bi >= -1e-9 * (abs(bi) + np.abs(a) @ np.abs(u)):
            rows.append(a)
    if not rows:
        return np.abs(grad).max() / (2 * np.abs(H) @ np.abs(u) + np.abs(p)).max()
    J = np.array(rows).T
    sc = np.abs(J).max(0)
    z, _ = nnls(J / sc, -grad)
    res = grad + (J / sc) @ z
    return np.abs(res).max() / (2 * np.abs(H) @ np.abs(u) + np.abs(p) + np.abs(J / sc) @ z).max()


def _solve_with_rows(d):
    """The recorded problem ``d`` (flat H, p, s, u0, rows A, b) as arrays, and qp.solve's answer."""
    m = len(d["p"])
    H = np.array(d["H"]).reshape(m, m)
    p, s, u0 = np.array(d["p"]), d["s"], np.array(d["u0"])
    A, b = np.array(d["A"]).reshape(-1, m), np.array(d["b"])
    r = Q.solve(torch.tensor(H)[None], torch.tensor(p)[None], torch.tensor([s], dtype=DT), torch.tensor(u0)[None],
                A=torch.tensor(A)[None], b=torch.tensor(b)[None])
    return H, p, s, u0, A, b, r


# s1_239 (campaign --problems 4000 --seed 1 at deb013c): no bounds, three rows, H+ of rank three
# (a 5 x 5 indefinite H), s = 1.4e5: infeasible (the exact reference finds no KKT point of the
# distance problem), its least violation 144634.82 reached on a segment 21 from u_t; the
# interior point's violation problem certified none and the answer was the safe input, 108
# above the least violation. Now netalt/qp/_row_violation.py.
CASE_239 = {'H': [1.905302615027395, -0.2755123251215407, 0.7148298686710551, -0.006952278596774164, -0.4269358205837844, -0.2755123251215407, -0.7275382775555346, 0.44219831796995657, 0.5103812840455538, 0.48388196472418593, 0.7148298686710551, 0.44219831796995657, 0.014159769650730528, -1.0623217082238974, 0.06764401459905767, -0.006952278596774164, 0.5103812840455538, -1.0623217082238974, 0.43523100615367294, -0.45571970126335104, -0.4269358205837844, 0.48388196472418593, 0.06764401459905767, -0.45571970126335104, -0.026294402706709775], 'p': [0.19295444893132008, 0.1485698826944616, 0.0629630814929864, 0.0946178757740855, 0.19419029797777515], 's': 144635.27868638295, 'u0': [-1.7961832549086612, -11.934085952022958, 11.367907719848311, -0.46162514079257644, 6.878486532612948], 'A': [-1.0076290514546222, -0.20340007520312628, -0.4628562473065552, -0.47883470526356753, 1.4528004575994131, 1.0678308584571856, 0.5780821250088221, -2.249452464584825, 1.0170845387897898, -0.1395365126228552, -1.328967647172012, 0.559539560992408, 0.9213941455400877, 1.0234002607838326, -0.37529419723659135], 'b': [0.36978610104373233, -0.6209971300268714, 1.7910742263525772]}


def test_violation_minimiser_on_a_flat_of_the_rows_is_certified_and_closest():
    import cvxpy as cp

    H, p, s, u0, A, b, r = _solve_with_rows(CASE_239)
    assert int(r.fallback[0]) == int(Q.Fallback.INFEASIBLE) and not bool(r.feasible[0]), r.fallback
    u = r.u[0].numpy()
    assert (A @ u - b <= 1e-12 * (np.abs(b) + np.abs(A) @ np.abs(u))).all()
    ev, V = np.linalg.eigh(H)
    Hp = (V * np.clip(ev, 0, None)) @ V.T
    assert _kkt_violation(Hp, p, u, u0, np.inf, A, b) <= 1e-8  # a minimiser of the violation
    # the closest one: the minimisers of a convex quadratic over a polyhedron share its
    # gradient, so they are the rows with H+ x = H+ u and p.x = p.u; Clarabel projects u0 on
    # that polyhedron (linear constraints only)
    keep = ev > 1e-9 * ev.max()
    L = V[:, keep] * np.sqrt(ev[keep])
    x = cp.Variable(len(p))
    pr = cp.Problem(cp.Minimize(cp.sum_squares(x - u0)), [L.T @ x == L.T @ u, p @ x == p @ u, A @ x <= b])
    pr.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12, max_iter=400)
    assert pr.status in ("optimal", "optimal_inaccurate"), pr.status
    d, dref = np.linalg.norm(u - u0), np.linalg.norm(np.asarray(x.value) - u0)
    assert d <= dref * (1 + 1e-6), (d, dref)


def test_far_rows_s12_216_is_feasible_and_solved():
    """s12_216 was taken for infeasible (its violation minimiser on the trust ball, 4.3e7 above
    tol but 1e-11 of the rule's terms) and judged as a violation minimiser; the exact optimum in
    50 digits (scripts/qp_exact_reference.py, no netalt) shows it feasible, 3.5e9 from u_t. Its
    answer is that optimum, certified on the faces of the rows (netalt/qp/_row_faces.py)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    from qp_exact_reference import exact_optimum

    H, p, s, u0, A, b, r = _solve_with_rows(FAR_ROWS["s12_216"])
    assert bool(r.feasible[0]) and int(r.fallback[0]) == int(Q.Fallback.NONE), (r.feasible, r.fallback)
    u = r.u[0].numpy()
    _, f_exact = exact_optimum(H, p, s, u0, A, b, zero_rounding=True)
    f = float((u - u0) @ (u - u0))
    assert abs(f - f_exact) <= 1e-9 * f_exact, (f, f_exact)
    assert (A @ u - b <= 1e-12 * (np.abs(b) + np.abs(A) @ np.abs(u))).all()


def test_far_rows_case_is_feasible_far_away():
    """s12_183 is feasible: along the null space of its rank-one H (``v.u = 0``) the rows leave
    a direction in which ``p.u`` decreases without bound (an LP, independent of netalt), so the
    rule holds 8.5e6 from u_t. The trust ball's violation minimiser had been certified as
    "infeasible" (Clarabel, scaled by the rule's largest coefficient, says "infeasible" too);
    the far-feasible search finds the point now, from a point of its larger ball that meets the
    rule without being a certified minimiser there."""
    from scipy.optimize import linprog, nnls

    H, p, s, u0, A, b, r = _solve_with_rows(FAR_ROWS["s12_183"])
    ev, V = np.linalg.eigh(H)
    v = V[:, -1]
    lp = linprog(p, A_ub=A, b_ub=b, A_eq=v[None], b_eq=[0.0], bounds=[(-1e8, 1e8)] * len(p), method="highs")
    assert lp.status == 0
    x = lp.x
    rest = np.abs(ev[:-1]).max() * float(x @ x)  # the rounding-level eigenvalues' share, at most
    assert p @ x + s + rest < 0, (p @ x + s, rest)  # strictly feasible: the problem is feasible
    assert bool(r.feasible[0]) and int(r.fallback[0]) == int(Q.Fallback.NONE), (r.feasible, r.fallback)
    u = r.u[0].numpy()
    terms = np.abs(u) @ np.abs(H) @ np.abs(u) + np.abs(p) @ np.abs(u) + abs(s)
    assert u @ H @ u + p @ u + s <= 1e-12 * terms
    assert (A @ u - b <= 1e-12 * (np.abs(b) + np.abs(A) @ np.abs(u))).all()
    # KKT (convex: optimality) to the rounding of the gradient: nonnegative multipliers of the
    # rule and the active rows (NNLS) cancel 2 (u - u_t), up to the rule gradient's rounding
    # (m eps |H| |u|, 3e-7 at |u| = 8.5e6) times its multiplier (2e10): 2e4 of a gradient of 1.7e7
    act = [2 * H @ u + p] + [a for a, bi in zip(A, b) if a @ u - bi >= -1e-9 * (abs(bi) + np.abs(a) @ np.abs(u))]
    J = np.array(act).T
    sc = np.abs(J).max(0)
    z, res = nnls(J / sc, -2 * (u - u0))
    band = len(p) * np.finfo(float).eps * (2 * np.abs(H) @ np.abs(u)).max() * z[0] / sc[0]
    assert res <= band + 1e-9 * np.linalg.norm(2 * (u - u0)), (res, band)


# Rank-one rule, |p| ~ 1e-4, s = 10, three rows, no bounds: feasible, but only ~7e4 from u_t
# (2000 times the trust ball of docs/solvers.md); the interior point gave up and the
# violation minimiser in the trust ball made the verdict: a certified false "infeasible"
# (campaign seed 12 agent 228).
FAR_FEASIBLE = dict(H=[0.9433490846819974, -0.1371910576004622, -0.7711232478959041, -1.6085792925315072, -0.1371910576004622, 0.019951666452168157, 0.11214429063108136, 0.23393534584389067, -0.7711232478959041, 0.11214429063108136, 0.6303404255127655, 1.314903367901326, -1.6085792925315072, 0.23393534584389067, 1.314903367901326, 2.742916044947898], p=[6.92397819907049e-05, 2.2286964200366484e-05, 0.00014799810540944822, 7.536252392852304e-05], s=10.126592400671399,
                    u0=[-3.2497079225356806, -5.9584721387670205, 6.994556731071858, 35.11072642641247], A=[2.342981549672358, 0.20495977546753333, 1.0354623420963374, 0.11536218973091977, 0.9548885390487738, 1.0329101508824523, -0.2429950773633654, 0.0065208947281151465, 1.0253030974079105, -0.4100811009969247, 0.9163023023054016, -0.26933809181730384], b=[-1.5795095864042779, -0.06138880958451398, -1.303738903827846])


def test_far_feasible_set_without_bounds_is_found():
    import cvxpy as cp

    H, p, s, u0, A, b, r = _solve_with_rows(FAR_FEASIBLE)
    m = len(p)
    assert bool(r.feasible[0]) and int(r.fallback[0]) == int(Q.Fallback.NONE)
    u = r.u[0].numpy()
    terms = np.abs(u) @ np.abs(H) @ np.abs(u) + np.abs(p) @ np.abs(u) + abs(s)
    assert u @ H @ u + p @ u + s <= 1e-10 * terms
    assert (A @ u - b <= 1e-10 * (np.abs(b) + np.abs(A) @ np.abs(u))).all()
    # independent: Clarabel on the same problem (the rule by its top eigenpair, 1e-16 the rest)
    # may not do better (it stops 7e-6 above), and KKT holds (convex: optimality) to the
    # rounding of the gradient at |u| = 6e4 with a multiplier of 8e8 (eps |H| |u| lam / |u - u0|
    # = 3e-7)
    ev, V = np.linalg.eigh(H)
    x = cp.Variable(m)
    sc = 1e5
    pr = cp.Problem(cp.Minimize(cp.sum_squares(x - u0 / sc)),
                    [ev[-1] * sc * cp.square(V[:, -1] @ x) + p @ x + s / sc <= 0, A @ x <= b / sc])
    pr.solve(solver=cp.CLARABEL, tol_gap_abs=1e-14, tol_gap_rel=1e-14, tol_feas=1e-14)
    fref = float(np.sum((x.value * sc - u0) ** 2))
    f = float((u - u0) @ (u - u0))
    assert f <= fref * (1 + 1e-9), (f, fref)
    from scipy.optimize import nnls

    act = [2 * H @ u + p] + [a for a, bi in zip(A, b) if a @ u - bi >= -1e-9 * (abs(bi) + np.abs(a) @ np.abs(u))]
    J = np.array(act).T
    z, res = nnls(J / np.abs(J).max(0), -2 * (u - u0))
    assert res <= 1e-6 * np.linalg.norm(2 * (u - u0))
