"""Violation minimisers of rules whose convexified H has a null space, found in the rule's
eigenbasis (netalt/qp/_rotate.py) and certified only where the certificate centred on them
holds: campaign misses of scripts/qp_campaign.py (--problems 4000 --seed 1), each checked
against an independent least violation (Clarabel), not against stored answers."""
import numpy as np
import pytest
import torch

import netalt.qp as Q
from netalt.qp._scale import TRUST_FACTOR

D = torch.float64
pytestmark = pytest.mark.usefixtures("one_thread")

# s1_114: m = 5, norm bound, rank-deficient H+ (|H| ~ 2e6), |p| ~ 1e-6: the interior point
# stopped 0.5 % above the least violation and the answer was the safe input. s1_39: m = 6, no
# bounds, one row, the least violation 4 % below the safe input's. s1_23: indefinite H
# (H+ rank two), s = 2.2e7, |p| = 5e-6, no bounds, three rows: the untranslated violation solve
# was certified (terms of |u / sigma|^2 ~ 1e16 times the rule's variation) 2e3 above the least
# violation.
CASES = {
    's1_69_none_rows': {'H': [0.7186874316583538, -0.03577621372366698, -0.4671001531818974, -0.3451094102894427, 0.034103787695175324, -0.03577621372366698, 0.3824153206085383, 0.14256803796971657, 0.1968337096109987, 0.14338110352628847, -0.4671001531818974, 0.14256803796971657, 0.6376071574293641, 0.03937793874133401, 0.42621123804640526, -0.3451094102894427, 0.1968337096109987, 0.03937793874133401, 1.0952662574758079, 0.019924890481191927, 0.034103787695175324, 0.14338110352628847, 0.42621123804640526, 0.019924890481191927, 0.7732715342215728], 'p': [-0.00020095344391153714, 0.000702669858170925, -0.0006928966502474358, -0.0008455576847310621, -0.0005859995857715607], 's': 75637633237.1601, 'u0': [-105.97686293983817, -135.23264410419642, -249.85280891399015, -573.0933207912027, 20.136476201629822], 'A': [[1.1559018456862586, 1.0239408073148253, 1.3096988082873342, 0.16392536888394132, 1.0171021465880874], [1.0806179597344714, -0.6423696456131264, 0.13796102386822043, -1.1062740435252412, -2.3974522905073674], [-0.9042136467354552, 1.4932574362659217, -0.5925555100272728, -0.43482970331324533, -0.16533069875757814]], 'b': [0.2386844742396232, -0.29869967471432435, 0.9400561673033048]},
    's1_114_norm': {'H': [211102.65321420724, -643144.6426753068, -85841.55912877302, 362917.3074980267, 1750.4096596662432, -643144.6426753068, 1959402.333907333, 261524.60915091145, -1105662.6645741959, -5332.792259882819, -85841.55912877302, 261524.60915091145, 34906.11397565663, -147574.59006844132, -711.7764367809608, 362917.3074980267, -1105662.6645741959, -147574.59006844132, 623909.6007380416, 3009.218269085485, 1750.4096596662432, -5332.792259882819, -711.7764367809608, 3009.218269085485, 14.513952951334531], 'p': [-0.136177728806046, 0.1367704118184053, 0.27472378121921665, -0.33667059945849376, -0.28106837677714896], 's': 474669.094297318, 'u0': [0.7278053688978349, -2.4306377811091435, 5.127778969976589, -8.544615508817698, 2.4938135183696306], 'radius': 0.13544363323465833},
    's1_39_none_row': {'H': [2815.880536996125, 2884.154088199438, 3171.458174006146, 2233.316827439117, 543.6230958091433, 950.7105509461761, 2884.154088199438, 884.0185860348007, 1230.6839193282726, -3506.8458446462123, -1741.7688778859797, -3182.9023987251207, 3171.458174006146, 1230.6839193282726, -271.2240017024989, 827.2803501933508, -2261.356185261296, -2028.8333348988351, 2233.316827439117, -3506.8458446462123, 827.2803501933508, 2714.721504484467, -775.5688459844459, 307.6617670517646, 543.6230958091433, -1741.7688778859797, -2261.356185261296, -775.5688459844459, -2588.94425615552, 2867.682276988289, 950.7105509461761, -3182.9023987251207, -2028.8333348988351, 307.6617670517646, 2867.682276988289, -2368.776811271633], 'p': [6.6963350078939384e-06, -7.285443069321553e-07, -3.638056909572031e-06, 4.584684752369241e-06, 7.005180518277505e-06, 3.8577586758312865e-06], 's': 101804072980.3638, 'u0': [83.4004885106537, -319.96074532934836, 1352.1522359577468, 115.54151196600435, 11.388497896681594, -241.33584552107686], 'A': [[-2.140936545573968, 3.9855532425866227, -1.4631741575097532, 0.010239578571209884, 1.663484596665266, 0.11429750792529125]], 'b': [-0.07177139709717806]},
    's1_23_none_rows': {'H': [-0.721516664739371, 0.05998961206905917, -0.671344875442638, -0.23994221751968325, 0.736421434736239, 0.05998961206905917, -0.40574723912136024, 0.2422842144268894, -0.34312424728395885, 0.45849218735797964, -0.671344875442638, 0.2422842144268894, -0.7681204495783738, -0.25791478277538077, -0.5605634389171777, -0.23994221751968325, -0.34312424728395885, -0.25791478277538077, -0.35757046954496435, -1.3493552368749049, 0.736421434736239, 0.45849218735797964, -0.5605634389171777, -1.3493552368749049, -1.3179302003733206], 'p': [1.1886944413831443e-06, -3.180053939717888e-06, 3.9480558439921366e-07, -2.554610492698076e-06, 2.8491640211936965e-06], 's': 22405151.47782975, 'u0': [-0.06205584518132565, -0.03765838690273912, 0.07471084105764093, 0.029091264231931938, -0.18730505956785864], 'A': [[-0.03486615219322399, -2.1553320997982555, -0.6453017577609022, 0.06020990308247066, -0.4551294247512345], [-0.06898045199168795, -2.6753528782308753, -0.4779658285141021, 0.22746151159572847, 3.537131412182349], [1.549594407944428, -0.3639228907137947, 0.5300861067273662, -0.13174366665364, -1.6020733683625596]], 'b': [0.3890565042407871, 1.3704837011688835, -0.4216285611249304]},
}


def _case(name):
    d = CASES[name]
    m = len(d["p"])
    H = np.array(d["H"]).reshape(m, m)
    A = None if "A" not in d else np.array(d["A"])
    bb = None if "b" not in d else np.array(d["b"])
    return H, np.array(d["p"]), d["s"], np.array(d["u0"]), d.get("radius"), A, bb


def _solve(H, p, s, u0, radius, A, bb):
    bounds = Q.InputBounds("none") if radius is None else Q.InputBounds("norm", radius=torch.tensor([radius], dtype=D))
    return Q.solve(torch.tensor(H)[None], torch.tensor(p)[None], torch.tensor([s], dtype=D), torch.tensor(u0)[None],
                   bounds=bounds, A=None if A is None else torch.tensor(A)[None], b=None if bb is None else torch.tensor(bb)[None])


def _least_violation(H, p, s, u0, radius, A, bb):
    """Clarabel: min of the convexified rule over U ∩ rows (without bounds: within the trust
    ball of docs/solvers.md), in coordinates ``u = u_t + R w`` (``R`` the ball's radius, or the
    norm bound's) and the rule less its value at u_t divided by ``R |grad|`` (the rule's own
    scale there): the least violation."""
    import cvxpy as cp

    ev, V = np.linalg.eigh(H)
    Hp = (V * np.clip(ev, 0, None)) @ V.T
    L = V[:, ev > 0] * np.sqrt(ev[ev > 0])
    g0, c1 = u0 @ Hp @ u0 + p @ u0 + s, 2 * Hp @ u0 + p
    if radius is None:
        R = TRUST_FACTOR * max(np.linalg.norm(u0), g0 / np.linalg.norm(c1))
    else:
        R = radius + np.linalg.norm(u0)
    k = R * np.linalg.norm(c1)
    w = cp.Variable(len(p))
    cons = [cp.norm(w) <= 1] if radius is None else [cp.norm(u0 + R * w) <= radius]
    if A is not None:
        cons.append(R * (A @ w) <= bb - A @ u0)
    obj = (R * R * cp.sum_squares(L.T @ w) + R * (c1 @ w)) / k
    pr = cp.Problem(cp.Minimize(obj), cons)
    pr.solve(solver=cp.CLARABEL, tol_gap_abs=1e-14, tol_gap_rel=1e-14, tol_feas=1e-14, max_iter=400)
    assert pr.status in ("optimal", "optimal_inaccurate"), pr.status
    x = u0 + R * np.asarray(w.value)
    return float(x @ Hp @ x + p @ x + s), x


def _rule_terms(H, p, s, u):
    ev, V = np.linalg.eigh(H)
    y = V.T @ u
    return np.clip(ev, 0, None) @ (y * y) + np.abs(p) @ np.abs(u) + abs(s)


# s1_69 (m = 5, no bounds, three rows, |e| = 4e-4 in the untranslated coordinates): right when
# certified by the untranslated solve; the certificate centred on it rejected it (the safe input)
# while that one was required everywhere, before the data-scale rule (|e| <= 1) of _general
@pytest.mark.parametrize("name", ["s1_114_norm", "s1_69_none_rows"])
def test_violation_minimiser_found_in_the_eigenbasis(name):
    H, p, s, u0, radius, A, bb = _case(name)
    r = _solve(H, p, s, u0, radius, A, bb)
    assert int(r.fallback[0]) == int(Q.Fallback.INFEASIBLE) and not bool(r.feasible[0]), r.fallback
    u = r.u[0].numpy()
    if radius is not None:
        assert np.linalg.norm(u) <= radius * (1 + 1e-14)
    if A is not None:
        assert (A @ u - bb <= 1e-12 * (np.abs(bb) + np.abs(A) @ np.abs(u))).all()
    ev, V = np.linalg.eigh(H)
    Hp = (V * np.clip(ev, 0, None)) @ V.T
    f = float(u @ Hp @ u + p @ u + s)
    fref, x = _least_violation(H, p, s, u0, radius, A, bb)
    tol = 1e-9 * max(_rule_terms(H, p, s, u), _rule_terms(H, p, s, x))
    # the least violation to 1e-9 of the rule's terms, from above (and Clarabel's point, which
    # meets U only to its own tolerance, may not be beaten by more)
    assert fref - tol <= f <= fref + tol, (f, fref, tol)


@pytest.mark.parametrize("name", ["s1_23_none_rows", "s1_39_none_row"])
def test_far_feasible_rows_are_solved_not_infeasible(name):
    """s1_23 and s1_39 were taken for infeasible (Clarabel within the trust ball) and judged as
    violation minimisers; the exact optimum in 50 digits (scripts/qp_exact_reference.py) shows
    them feasible, 5.3e12 and 2.3e16 from u_t (no bounds: the rule demands it). Their answer is
    now that optimum, certified on the faces of the rows (netalt/qp/_row_faces.py)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    from qp_exact_reference import exact_optimum

    H, p, s, u0, radius, A, bb = _case(name)
    r = _solve(H, p, s, u0, radius, A, bb)
    assert bool(r.feasible[0]) and int(r.fallback[0]) == int(Q.Fallback.NONE), (r.feasible, r.fallback)
    u = r.u[0].numpy()
    _, f_exact = exact_optimum(H, p, s, u0, A, bb, zero_rounding=True)
    f = float((u - u0) @ (u - u0))
    assert abs(f - f_exact) <= 1e-9 * f_exact, (f, f_exact)
    assert (A @ u - bb <= 1e-12 * (np.abs(bb) + np.abs(A) @ np.abs(u))).all()


@pytest.mark.parametrize("name", ["s1_114_norm", "s1_39_none_row"])
def test_eigenbasis_answer_independent_of_its_batch(name):
    H, p, s, u0, radius, A, bb = _case(name)
    m = len(p)
    rng = np.random.default_rng(3)
    n = 9
    Hs = np.stack([H] + [(lambda M: M @ M.T)(rng.normal(size=(m, 2))) for _ in range(n - 1)])
    ps = np.vstack([p, rng.normal(size=(n - 1, m)) * 1e-5])
    ss = np.concatenate([[s], rng.uniform(-1, 1e3, size=n - 1)])
    us = np.vstack([u0, rng.normal(size=(n - 1, m)) * 10])
    kw = {}
    if radius is not None:
        kw["bounds"] = Q.InputBounds("norm", radius=torch.tensor(np.concatenate([[radius], rng.uniform(0.1, 2, n - 1)])))
    if A is not None:
        As = np.concatenate([A[None], rng.normal(size=(n - 1,) + A.shape)])
        kw.update(A=torch.tensor(As), b=torch.tensor(np.vstack([bb, rng.uniform(0, 1, size=(n - 1, len(bb)))])))
    alone = _solve(H, p, s, u0, radius, A, bb).u[0].numpy()
    for order in (np.arange(n), np.arange(n)[::-1].copy()):
        sel = {k: (v if k == "bounds" else v[order]) for k, v in kw.items()}
        if "bounds" in sel:
            sel["bounds"] = Q.InputBounds("norm", radius=kw["bounds"].radius[order])
        r = Q.solve(torch.tensor(Hs[order]), torch.tensor(ps[order]), torch.tensor(ss[order]), torch.tensor(us[order]), **sel)
        u = r.u.numpy()[int(np.nonzero(order == 0)[0][0])]
        assert np.linalg.norm(u - alone) <= 1e-12 * (1 + np.linalg.norm(alone)), (u, alone)
