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
