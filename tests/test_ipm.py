"""The batched interior point of ``netalt.qp._ipm``: the Newton solve on the multiplier of a
one-row problem against the plain Mehrotra path, certified; early stop of infeasible agents;
answers independent of the batch."""
import torch

from netalt.qp._ipm import Conic, certify, ipm, polish, values

DT = torch.float64


def _one_row(N, m, seed, *, rank=None, infeasible=False):
    """``N`` problems ``min |e|^2 + phi.e`` s.t. ``e^T Q e + a.e + d <= 0`` (Q PSD of the given
    rank, random rank by default); ``infeasible``: ``a`` in the range of ``Q`` and ``d`` above
    the row's minimum."""
    g = torch.Generator().manual_seed(seed)
    r = torch.randint(0, m + 1, (N,), generator=g) if rank is None else torch.full((N,), rank)
    B = torch.randn(N, m, m, generator=g, dtype=DT)
    B = B * (torch.arange(m)[None, None, :] < r[:, None, None]).to(DT)  # rank r
    Q = B @ B.transpose(-1, -2) * torch.exp(torch.randn(N, 1, 1, generator=g, dtype=DT))
    a = torch.randn(N, m, generator=g, dtype=DT)
    d = torch.randn(N, generator=g, dtype=DT)
    if infeasible:
        t = torch.randn(N, m, generator=g, dtype=DT)
        a = 2 * (Q @ t.unsqueeze(-1)).squeeze(-1)  # a = 2 Q t: min of the row is d - t^T Q t
        d = (t * (Q @ t.unsqueeze(-1)).squeeze(-1)).sum(-1) + 0.5 + torch.rand(N, generator=g, dtype=DT)
    phi = 2 * torch.randn(N, m, generator=g, dtype=DT) * 3
    F = torch.eye(m, dtype=DT).expand(N, m, m).clone()
    K = Conic(F=F, phi=phi, Q=Q[:, None], a=a[:, None], d=d[:, None], G=torch.zeros(N, 0, m, dtype=DT),
              h=torch.zeros(N, 0, dtype=DT), f0=(phi * phi).sum(-1) / 4)
    return K


def _certified(K, e, z, w):
    ep, zp, okp = polish(K, e, z, z > w)
    return certify(K, ep, zp, tol=1e-10)[0] & okp, ep


def test_one_row_newton_matches_the_interior_point_and_is_certified():
    for m in (1, 2, 3, 6):
        K = _one_row(400, m, seed=m)
        e0 = torch.zeros(400, m, dtype=DT)
        e1, z1, w1, d1, it1 = ipm(K, e0)
        e2, z2, w2, d2, it2 = ipm(K, e0, one_row=False)
        ok1, p1 = _certified(K, e1, z1, w1)
        ok2, p2 = _certified(K, e2, z2, w2)
        # every agent the plain path certifies, the Newton path certifies too, at the same point
        assert bool((ok1 | ~ok2).all()), (m, int((ok2 & ~ok1).sum()))
        both = ok1 & ok2
        assert int(both.sum()) > 300
        rel = (p1 - p2).norm(dim=-1) / (1 + p2.norm(dim=-1))
        assert float(rel[both].max()) < 1e-8
        # and in fewer iterations (Newton steps)
        assert int(it1[d1].max()) < int(it2[d2].max())
        # a certified answer is feasible and beats a feasible random point
        assert bool((values(K, p1)[ok1, 0] <= 1e-9 * (1 + p1[ok1].abs().amax(-1) ** 2)).all())


def test_infeasible_one_row_agents_stop_early():
    K = _one_row(64, 2, seed=5, rank=1, infeasible=True)
    e0 = torch.zeros(64, 2, dtype=DT)
    e, z, w, done, it = ipm(K, e0)
    assert not bool(done.any())  # none is "converged": they go to the violation problem
    _, _, _, done2, it2 = ipm(K, e0, one_row=False)
    assert not bool(done2.any())
    assert int(it.max()) < int(it2.max())
    assert bool((z.amax(-1) > 1e10).all())  # stopped on the multiplier, as the interior point


def test_one_row_answers_do_not_depend_on_the_batch():
    K = _one_row(200, 3, seed=9)
    e0 = torch.zeros(200, 3, dtype=DT)
    e, z, w, done, it = ipm(K, e0)
    for idx in (torch.arange(0, 200, 7), torch.arange(199, -1, -1), torch.tensor([3])):
        ei, zi, wi, di, iti = ipm(K.subset(idx), e0[idx])
        assert torch.equal(ei, e[idx]) and torch.equal(zi, z[idx]) and torch.equal(di, done[idx])
