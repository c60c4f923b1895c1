"""Where Proj_U(u_t) meets the rule and the rows, it is the answer (it minimises |u - u_t|
over U), and the verdict is "feasible": a box with lower = upper in one coordinate and a tiny
target used to leave the interior point uncertified and reported the right point as
"infeasible" with the safe-input fallback (fuzz, test_fuzz_theorem1_undirected's shrunk case)."""
import torch

from netalt import qp
from netalt.qp.types import Fallback

D = torch.float64


def _box(lo, hi):
    return qp.InputBounds("box", lower=torch.tensor(lo, dtype=D), upper=torch.tensor(hi, dtype=D))


def test_degenerate_box_and_tiny_target_is_feasible():
    H = torch.eye(2, dtype=D).expand(3, 2, 2)
    p = torch.tensor([[-32.0, 32.0]], dtype=D).expand(3, 2)
    s = torch.zeros(3, dtype=D)
    t = torch.tensor([1.18863991e-232, 1e-100, 1e-20], dtype=D)
    target = torch.stack([t, -t], -1)
    r = qp.solve(H, p, s, target, bounds=_box([0.0, 0.0], [1.0, 0.0]))
    expected = torch.stack([t, torch.zeros_like(t)], -1)  # the projection onto the box
    assert bool(r.feasible.all()), r.feasible
    assert (r.fallback == int(Fallback.NONE)).all(), r.fallback
    assert torch.equal(r.u, expected)
    rule = (r.u * r.u).sum(-1) + (p * r.u).sum(-1) + s
    assert bool((rule <= 0).all())


def test_random_problems_whose_projection_meets_the_rule():
    g = torch.Generator().manual_seed(7)
    N, m = 400, 3
    A = torch.randn(N, m, m, generator=g, dtype=D)
    H = A @ A.transpose(-1, -2) * torch.rand(N, 1, 1, generator=g, dtype=D)
    lo = -torch.rand(N, m, generator=g, dtype=D)
    hi = torch.rand(N, m, generator=g, dtype=D)
    flat = torch.rand(N, m, generator=g) < 0.3  # degenerate coordinates: lower = upper
    hi = torch.where(flat, lo, hi)
    scale = 10.0 ** torch.randint(-200, 3, (N, 1), generator=g).to(D)
    target = torch.randn(N, m, generator=g, dtype=D) * scale
    proj = torch.minimum(torch.maximum(target, lo), hi)
    p = torch.randn(N, m, generator=g, dtype=D)
    # s chosen so that the projection meets the rule with a margin of its own size
    val = torch.einsum("nk,nkl,nl->n", proj, H, proj) + (p * proj).sum(-1)
    s = -val - 0.5 * (1 + val.abs())
    bounds = qp.InputBounds("box", lower=lo, upper=hi)
    r = qp.solve(H, p, s, target, bounds=bounds)
    assert bool(r.feasible.all()), int((~r.feasible).sum())
    err = (r.u - proj).abs().amax(-1) / (1e-300 + proj.abs().amax(-1).clamp(min=scale.squeeze(-1)))
    assert float(err.max()) <= 1e-9, float(err.max())


# campaign seed 13, agent 226: rank-one H (one eigenvalue 1e4, the rest at rounding level), u_t
# 675 from a small box; every stage was left uncertified and the answer was the safe input,
# labelled "infeasible", although u = 0 lies in the box and meets the rule (s = -1.25)
CASE_226 = {'H': [3954.6533944178427, -2135.600472324209, 3110.5383214259127, 1383.8085291071698, -3037.1826859999596, -2135.600472324209, 1153.271582240084, -1679.7596264179344, -747.2872723913089, 1640.145957648773, 3110.5383214259127, -1679.7596264179344, 2446.598395378071, 1088.436591024564, -2388.90041471381, 1383.8085291071698, -747.2872723913089, 1088.436591024564, 484.2209554781074, -1062.768057315947, -3037.1826859999596, 1640.145957648773, -2388.90041471381, -1062.768057315947, 2332.563122006764], 'p': [6.637279578427169, -3.0253611880355264, -0.9847393501444173, 2.632801680810473, -6.036020281784117], 's': -1.2502059676402095, 'u0': [352.78536589515386, 25.0396559261246, 377.4481499017131, -160.4555783787782, -403.2772509631808], 'lower': [-0.14387707244781373, -0.08937904556141134, -0.11708433943754881, -0.2478131461545936, -0.06596969550554907], 'upper': [0.043119005176717004, 0.06162654974289178, 0.06943349823584813, 0.03334008137434229, 0.20397046250364181]}


def test_uncertified_agent_solved_from_a_known_feasible_point():
    import cvxpy as cp
    import numpy as np

    d = CASE_226
    m = len(d["p"])
    H = np.array(d["H"]).reshape(m, m)
    p, s, u0 = np.array(d["p"]), d["s"], np.array(d["u0"])
    lo, hi = np.array(d["lower"]), np.array(d["upper"])
    assert (np.zeros(m) >= lo).all() and (np.zeros(m) <= hi).all() and s < 0  # u = 0 meets the rule
    r = qp.solve(torch.tensor(H)[None], torch.tensor(p)[None], torch.tensor([s], dtype=D), torch.tensor(u0)[None],
                 bounds=_box(lo.tolist(), hi.tolist()))
    assert bool(r.feasible[0]) and int(r.fallback[0]) == int(Fallback.NONE)
    u = r.u[0].numpy()
    assert (u >= lo - 1e-12).all() and (u <= hi + 1e-12).all()
    assert u @ H @ u + p @ u + s <= 1e-9
    # an independent check: the rule's PSD part (rank one) as a convex constraint in cvxpy
    ev, V = np.linalg.eigh(H)
    x = cp.Variable(m)
    L = V[:, ev > 0] * np.sqrt(ev[ev > 0])
    prob = cp.Problem(cp.Minimize(cp.sum_squares(x - u0)),
                      [cp.sum_squares(L.T @ x) + p @ x + s <= 0, x >= lo, x <= hi])
    prob.solve(solver=cp.CLARABEL)
    assert np.linalg.norm(u - u0) <= np.linalg.norm(x.value - u0) * (1 + 1e-6)
