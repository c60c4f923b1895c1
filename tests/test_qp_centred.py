"""Agents the interior point leaves uncertified although their rule is feasible, solved again
centred on a known point that meets it (netalt/qp/_general.py ``_from_known_points``): the
campaign's false "infeasible" answers (scripts/qp_campaign.py, docs/solvers.md), each checked
against Clarabel on the convexified problem (not against stored answers)."""
import numpy as np
import pytest
import torch

import netalt.qp as Q

D = torch.float64
pytestmark = pytest.mark.usefixtures("one_thread")

# Rank-one H (one eigenvalue 2.2e3 / 2.4e5, the others at rounding level, down to -5e-13),
# |p| ~ 1e-5 .. 1e-4, s > 0 (so neither u = 0 nor the box's centre meets the rule), u_t 48 / 742
# from a small U. The feasible set is a slab ~1e-5 thin around v.u = 0; the optimum's rule
# multiplier is 7e8 / 4e11 in the interior point's normalised rows, beyond its divergence cap
# (1e10) or reached only after passing it, so every stage stopped uncertified and the answer
# was the safe input labelled "infeasible" (campaign --problems 1500 --seed 13, agents 197 and
# 56 of their batches; Clarabel: optimal_inaccurate).
CASES = {
    "s13_197_norm_rows": {'H': [611.3257958759893, -647.3208182036016, 204.1910344137657, 670.3699598374309, -44.765566934204415, 264.9777037162656, -647.3208182036016, 685.4352368352888, -216.21385578398102, -709.8415179409658, 47.40137519254229, -280.57966003142354, 204.1910344137657, -216.21385578398102, 68.20255061414339, 223.91257895959475, -14.952301178974151, 88.5061153699202, 670.3699598374309, -709.8415179409658, 223.91257895959475, 735.1168330930386, -49.089195172568864, 290.57025533095845, -44.765566934204415, 47.40137519254229, -14.952301178974151, -49.089195172568864, 3.27804911302524, -19.403527892659902, 264.9777037162656, -280.57966003142354, 88.5061153699202, 290.57025533095845, -19.403527892659902, 114.85395175600955], 'p': [1.5092968958538441e-05, 9.47142093166366e-06, 2.6221436381155022e-05, -8.567026094706568e-06, 9.1746708306932e-06, -2.9510496006585026e-06], 's': 8.439286160639814e-06, 'u0': [12.15693076665867, -8.701281918645758, 6.4697144655419505, 23.439523384562463, 23.992129556267255, -30.73396454317966], 'radius': 7.1868069734547815, 'A': [[0.7939163990055447, 0.8759903781977626, -1.3244977413294474, 0.19748081269275597, -1.1368543945548517, 0.38908182889459386], [-0.5686796300698019, 1.7558417137260063, 0.11433521673264904, 0.6395588899823369, 0.1883100070154146, 1.4478927567207516], [0.1210581662155534, 1.9208747211527892, 1.1740238977852084, -1.79845653596346, -0.035552244356906154, -0.10148626245500388]], 'b': [1.7405145037424803, 2.3842108731354106, 1.0765320738010034]},
    "s13_56_box": {'H': [74831.59664403304, -109928.6205992652, -13826.929513763615, -109928.6205992652, 161486.62020858773, 20311.945177405265, -13826.929513763615, 20311.945177405265, 2554.8563488232353], 'p': [0.000293218249617823, -9.038705070423378e-05, -1.350910018313894e-05], 's': 4.6512304602151343e-07, 'u0': [293.8482712236904, -185.91580983861343, -655.0379915146066], 'lower': [-0.3721191092217916, -0.5467280205548523, -0.23838071070966102], 'upper': [0.4928787239627256, 0.11390641241837908, 0.39408214991310214]},
}


def _problem(d):
    m = len(d["p"])
    H = np.array(d["H"]).reshape(m, m)
    A = None if "A" not in d else np.array(d["A"])
    bb = None if "b" not in d else np.array(d["b"])
    if "radius" in d:
        bounds = Q.InputBounds("norm", radius=torch.tensor([d["radius"]], dtype=D))
    else:
        bounds = Q.InputBounds("box", lower=torch.tensor(d["lower"], dtype=D)[None],
                               upper=torch.tensor(d["upper"], dtype=D)[None])
    return H, np.array(d["p"]), d["s"], np.array(d["u0"]), bounds, A, bb


def _clarabel(d, H, p, s, u0, A, bb):
    """Clarabel on the convexified problem (H's eigenvalues below 1e-9 of the largest set to
    0, the rule divided by its largest coefficient): the optimal point."""
    import cvxpy as cp

    ev, V = np.linalg.eigh(H)
    keep = ev > 1e-9 * ev.max()
    L = V[:, keep] * np.sqrt(ev[keep])
    c = max(np.abs(H).max(), np.abs(p).max(), abs(s))
    x = cp.Variable(len(p))
    cons = [cp.sum_squares(L.T @ x) / c + (p / c) @ x + s / c <= 0]
    if "radius" in d:
        cons.append(cp.norm(x) <= d["radius"])
    else:
        cons += [x >= np.array(d["lower"]), x <= np.array(d["upper"])]
    if A is not None:
        cons.append(A @ x <= bb)
    prob = cp.Problem(cp.Minimize(cp.sum_squares(x - u0)), cons)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12, max_iter=400)
    assert prob.status in ("optimal", "optimal_inaccurate"), prob.status
    return np.asarray(x.value)


@pytest.mark.parametrize("name", sorted(CASES))
def test_thin_slab_rule_far_target_is_solved_not_infeasible(name):
    d = CASES[name]
    H, p, s, u0, bounds, A, bb = _problem(d)
    assert s > 0  # u = 0 does not meet the rule: the known points of U are no help
    r = Q.solve(torch.tensor(H)[None], torch.tensor(p)[None], torch.tensor([s], dtype=D), torch.tensor(u0)[None],
                bounds=bounds, A=None if A is None else torch.tensor(A)[None],
                b=None if bb is None else torch.tensor(bb)[None])
    assert bool(r.feasible[0]) and int(r.fallback[0]) == int(Q.Fallback.NONE), (r.feasible, r.fallback)
    u = r.u[0].numpy()
    # feasible with H as given: the rule to 1e-12 of its terms, U and the rows exactly
    terms = np.abs(u) @ np.abs(H) @ np.abs(u) + np.abs(p) @ np.abs(u) + abs(s)
    assert u @ H @ u + p @ u + s <= 1e-12 * terms
    if "radius" in d:
        assert np.linalg.norm(u) <= d["radius"] * (1 + 1e-14)
    else:
        assert (u >= np.array(d["lower"])).all() and (u <= np.array(d["upper"])).all()
    if A is not None:
        assert (A @ u <= bb + 1e-12 * (np.abs(A) @ np.abs(u) + np.abs(bb))).all()
    x = _clarabel(d, H, p, s, u0, A, bb)
    f, fr = float((u - u0) @ (u - u0)), float((x - u0) @ (x - u0))
    # not beaten by Clarabel's point (which meets its rule to its own 1e-12 slack only)
    assert f <= fr * (1 + 1e-8), (f, fr)
    # and the same point: Clarabel's is "optimal_inaccurate" here, 2.4e-6 away at |u_t| ~ 48
    assert np.linalg.norm(u - x) <= 1e-7 * np.linalg.norm(u0), np.linalg.norm(u - x)


# No bounds, rows, rank-one H (563 / 4.2, the rest at rounding level), |p| ~ 1e-5 .. 1e-4 and
# s = 1.8 / 631: the feasible set lies 2.2e4 / 5e7 from u_t, beyond the trust ball. The larger
# balls of the far-feasible search found points meeting the rule, but the solve centred there
# (1e8 away: 5e3 times the optimal distance, or never certified) stopped uncertified, and the
# trust ball's violation minimiser was returned as a certified "infeasible" (campaign
# --problems 4000 --seed 1, agents 117 and 167 of their batches).
FAR = {
    "s1_117": {'H': [107.38450359932676, -149.08420076287044, -90.34228170878227, -27.374987517956875, -127.24617117666682, -40.420351813428354, -149.08420076287044, 206.97678130574513, 125.4241199819853, 38.005280075008336, 176.6585782320244, 56.116438058356735, -90.34228170878227, 125.4241199819853, 76.00470822868473, 23.030500223285134, 107.0518469377963, 34.00552861818813, -27.374987517956875, 38.005280075008336, 23.030500223285134, 6.978566892709395, 32.43822181891519, 10.304155527808984, -127.24617117666682, 176.6585782320244, 107.0518469377963, 32.43822181891519, 150.78142130763737, 47.896436017094416, -40.420351813428354, 56.116438058356735, 34.00552861818813, 10.304155527808984, 47.896436017094416, 15.21453083042015], 'p': [2.8206422618637518e-05, -1.7291501763329543e-05, 2.3843374353931767e-05, 6.459091980492198e-05, -1.9123681618385217e-06, 3.185525091235845e-05], 's': 1.785446771629392, 'u0': [-0.03662501594900099, -0.03855914080638973, 0.0017739431522857123, -0.01407921902588573, -0.021835703292470747, 0.009667562487154226], 'A': [[-0.14339636323168334, -0.3702631904389854, -0.29494779732185816, 0.7386298174527456, -1.0381299470986496, -0.021727896474492473]], 'b': [0.8772118002100169]},
    "s1_167": {'H': [1.8760409255736021, 1.8372823487548202, 0.720536426205361, 0.6330319654387515, 1.8372823487548202, 1.7993245152761963, 0.7056503082933689, 0.6199536696901123, 0.720536426205361, 0.7056503082933689, 0.2767384945667194, 0.24313040501050553, 0.6330319654387515, 0.6199536696901123, 0.24313040501050553, 0.21360379925865694], 'p': [-5.4055726356526096e-06, 2.4488469016028405e-06, -1.1533767395692542e-05, -7.322184340327128e-06], 's': 631.0999382597658, 'u0': [-885.2854436200481, 675.077969805942, 1335.5406583415404, 592.3582562151026], 'A': [[0.6322307773240824, 1.3430486511576933, -0.8154496844110357, 0.7184217534464928], [0.366422116586215, -1.0134561908911361, -1.2102466738887057, -0.9065579163995512], [1.171757208939878, -1.7266943207171572, -0.4076995156986342, 0.012664176649859964]], 'b': [1.5280682011160545, -0.19421281072115842, 0.061065617700257036]},
}


def _far_reference(H, p, s, u0, A, bb):
    """Clarabel on the problem with the rule by its top eigenpair (the rest is at rounding
    level) divided by its largest coefficient: the optimal point."""
    import cvxpy as cp

    ev, V = np.linalg.eigh(H)
    c = max(np.abs(H).max(), np.abs(p).max(), abs(s))
    x = cp.Variable(len(p))
    pr = cp.Problem(cp.Minimize(cp.sum_squares(x - u0) / max(1.0, float(u0 @ u0))),
                    [ev[-1] / c * cp.square(V[:, -1] @ x) + (p / c) @ x + s / c <= 0, A @ x <= bb])
    pr.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12, max_iter=400)
    assert pr.status in ("optimal", "optimal_inaccurate"), pr.status
    return np.asarray(x.value)


def _solve_far(name):
    d = FAR[name]
    m = len(d["p"])
    H, p, u0, A, bb = np.array(d["H"]).reshape(m, m), np.array(d["p"]), np.array(d["u0"]), np.array(d["A"]), np.array(d["b"])
    r = Q.solve(torch.tensor(H)[None], torch.tensor(p)[None], torch.tensor([d["s"]], dtype=D), torch.tensor(u0)[None],
                A=torch.tensor(A)[None], b=torch.tensor(bb)[None])
    return H, p, d["s"], u0, A, bb, r


def test_far_feasible_set_solved_from_the_segment_point():
    H, p, s, u0, A, bb, r = _solve_far("s1_117")
    assert bool(r.feasible[0]) and int(r.fallback[0]) == int(Q.Fallback.NONE), (r.feasible, r.fallback)
    u = r.u[0].numpy()
    terms = np.abs(u) @ np.abs(H) @ np.abs(u) + np.abs(p) @ np.abs(u) + abs(s)
    assert u @ H @ u + p @ u + s <= 1e-12 * terms
    assert (A @ u <= bb).all()
    x = _far_reference(H, p, s, u0, A, bb)
    f, fr = float((u - u0) @ (u - u0)), float((x - u0) @ (x - u0))
    # the rule is known to m eps terms (|u| ~ 2e4 along H's null directions: terms 7e10), and
    # its multiplier turns that into a band of the optimal distance; ours lies 1.3e-6 above
    # Clarabel's, inside that band (1e-4), and may not leave it on either side
    grad = 2 * H @ u + p
    band = len(p) * np.finfo(float).eps * terms * 2 * np.linalg.norm(u - u0) / np.linalg.norm(grad)
    assert abs(f - fr) <= band, (f, fr, band)


def test_far_feasible_set_is_never_certified_infeasible():
    H, p, s, u0, A, bb, r = _solve_far("s1_167")
    x = _far_reference(H, p, s, u0, A, bb)
    V = np.linalg.eigh(H)[1][:, -1]
    lam = np.linalg.eigvalsh(H)[-1]
    # the reference meets the rule (in the eigenbasis of its top eigenpair, free of the matrix
    # form's 1e15 terms) and the rows: the problem is feasible, 5e7 from u_t
    assert lam * (V @ x) ** 2 + p @ x + s <= 1e-9 * abs(s) and (A @ x <= bb + 1e-6).all()
    assert int(r.fallback[0]) != int(Q.Fallback.INFEASIBLE), "a feasible agent certified infeasible"
    if bool(r.feasible[0]):
        u = r.u[0].numpy()
        terms = np.abs(u) @ np.abs(H) @ np.abs(u) + np.abs(p) @ np.abs(u) + abs(s)
        assert u @ H @ u + p @ u + s <= 1e-12 * terms


# seed 1 agent 106: no bounds, 3 rows, its violation minimiser on the trust ball but not judged
# infeasible (within the rounding of the rule's terms: reported infeasible with that minimiser).
# The far-feasible search ran on it whenever another agent of its batch was infeasible, and
# then made it the safe input: its answer depended on its batch (campaign batch_dependent 1)
CASE_106 = {'H': [0.049149142860758444, 0.045087222506718594, 0.29925055787733507, 0.07457470830177178, 0.045087222506718594, 0.04136099868780055, 0.27451905980333247, 0.06841149755350448, 0.29925055787733507, 0.27451905980333247, 1.8220235629255563, 0.454057217764069, 0.07457470830177178, 0.06841149755350448, 0.454057217764069, 0.11315328802477771], 'p': [-0.00017610591785438746, 0.00018046021226879343, 0.00022904611211382403, -3.504338482861388e-06], 's': 110903.63680540938, 'u0': [-0.00030789070606358673, -0.0008368916512387518, 0.0012590214768247092, 0.0005765370682263667], 'A': [[0.09866307162170437, -0.8635778064034771, -1.2888987049934528, -0.38593293859193445], [-1.115993297101148, 0.2505418910717794, -0.6269247647910077, -2.9197483700009723], [1.0952640770225957, -1.2573175529976106, -1.0526883248250476, -1.1033434648532428]], 'b': [0.13652946223421047, 0.7318688535590547, -0.4924896514781193]}


def test_far_search_of_an_agent_does_not_depend_on_its_batch():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    import qp_campaign

    d = CASE_106
    m, k = len(d["p"]), len(d["b"])
    answers = []
    rng = np.random.default_rng(1)
    for N in (1, 7, 7, 50):
        H, p, s, u0, _, A, bb = qp_campaign.random_problem(rng, N, m, "none", k)
        H[0], p[0], s[0], u0[0] = np.array(d["H"]).reshape(m, m), d["p"], d["s"], d["u0"]
        A[0], bb[0] = d["A"], d["b"]
        r = Q.solve(torch.tensor(H), torch.tensor(p), torch.tensor(s), torch.tensor(u0), A=torch.tensor(A), b=torch.tensor(bb))
        answers.append((r.u[0].numpy(), int(r.fallback[0]), bool((r.fallback[1:] == int(Q.Fallback.INFEASIBLE)).any())))
    # some batches have infeasible companions (the condition under which the search ran)
    assert any(a[2] for a in answers[1:])
    for u, fb, _ in answers[1:]:
        assert fb == answers[0][1]
        assert np.linalg.norm(u - answers[0][0]) <= 1e-12 * (1 + np.linalg.norm(answers[0][0]))


def test_far_point_is_the_answer_when_nothing_is_certified(monkeypatch):
    """Where the far search found a point meeting the rule and the rows but no solve certified
    anything, the answer is that point (fallback 3, labelled not certified), not Proj_U(u_t) =
    u_t, which breaks the rule (review finding on ``_lexicographic``; fails before its fix).
    The certified solves are switched off to reach that state: seed 1 agent 117 (no bounds, one
    row, feasible set ~2e4 from u_t)."""
    from netalt.qp import _general

    def nothing_certified(P, idx, centre, u, ok):
        ok[idx] = False

    def no_faces(P, tol, cert_tol):
        return P.u_nom.clone(), torch.zeros(P.N, dtype=torch.bool)

    monkeypatch.setattr(_general, "_solve_centred", nothing_certified)
    monkeypatch.setattr(_general, "solve_row_faces", no_faces, raising=False)
    H, p, s, u0, A, bb, r = _solve_far("s1_117")
    assert int(r.fallback[0]) == int(Q.Fallback.SAFE) and not bool(r.feasible[0]), (r.fallback, r.feasible)
    u = r.u[0].numpy()
    assert u0 @ H @ u0 + p @ u0 + s > 0  # the safe input would break the rule
    ev, V = np.linalg.eigh(H)
    w = V.T @ u
    # the rule in its eigenbasis (rounding-level eigenvalues at zero) and in the matrix form
    keep = np.abs(ev) > len(p) * np.finfo(float).eps * np.abs(ev).max()
    assert (ev[keep] * w[keep] ** 2).sum() + p @ u + s <= 0
    terms = np.abs(u) @ np.abs(H) @ np.abs(u) + np.abs(p) @ np.abs(u) + abs(s)
    assert u @ H @ u + p @ u + s <= 1e-12 * terms
    assert (A @ u <= bb + 1e-12 * (np.abs(A) @ np.abs(u) + np.abs(bb))).all()
