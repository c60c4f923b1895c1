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
