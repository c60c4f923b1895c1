"""The qpth layer's batch (solver='qpth'): the agents whose indefinite rule the exact solver
answers (netalt/qp/_gtrs.py) are left out of the SQP, whose answers for them were discarded;
every agent's answer does not depend on the other agents of its batch."""
import pytest
import torch

from netalt.qp import InputBounds, _qpth, solve, validate
from netalt.qp.solvers import _Acc, _indefinite_exact

F64 = torch.float64

pytestmark = pytest.mark.usefixtures("one_thread")
qpth = pytest.importorskip("qpth")


def _indefinite(N=24, seed=0):
    g = torch.Generator().manual_seed(seed)
    Q, _ = torch.linalg.qr(torch.randn(N, 2, 2, generator=g, dtype=F64))
    d = torch.stack([-torch.rand(N, generator=g, dtype=F64) - 0.05, torch.rand(N, generator=g, dtype=F64) * 2], -1)
    H = Q @ torch.diag_embed(d) @ Q.transpose(-1, -2)
    H = 0.5 * (H + H.transpose(-1, -2))
    p = torch.randn(N, 2, generator=g, dtype=F64) * 2
    s = torch.randn(N, generator=g, dtype=F64) + 0.5
    t = torch.randn(N, 2, generator=g, dtype=F64) * 1.5
    return H, p, s, t


def _old_way(P):
    """What QpthSolver did before: the SQP on every agent, then the exact answers written over it."""
    acc = _Acc(P)
    _qpth.run(P, acc, 1e-9, 50)
    ug, orig = _indefinite_exact(P, "exact")
    u = torch.where(orig.unsqueeze(-1), ug, acc.u)
    return u, acc.feasible | orig, orig


def test_exactly_solved_agents_leave_the_sqp_batch(monkeypatch):
    H, p, s, t = _indefinite()
    bounds = InputBounds("norm", radius=1.5)
    P = validate(H, p, s, t, bounds, None, None, 1e-9, 50)
    u_old, feas_old, orig = _old_way(P)
    assert 0 < int(orig.sum()) < P.N  # both kinds in the batch
    sizes = []
    real = _qpth.qp_call

    def counting(Q, q, G, h, stats):
        sizes.append(Q.shape[0])
        return real(Q, q, G, h, stats)

    monkeypatch.setattr(_qpth, "qp_call", counting)
    res = solve(H, p, s, t, bounds=bounds, solver="qpth")
    assert sizes and max(sizes) == P.N - int(orig.sum())  # before: the first call had all P.N agents
    assert res.info["qpth_batch"] == P.N - int(orig.sum())
    assert torch.equal(res.feasible, feas_old)
    assert torch.equal(res.u[orig], u_old[orig])  # the exact answers, bit for bit
    torch.testing.assert_close(res.u, u_old, rtol=0, atol=1e-9)
    assert bool((res.solver[orig] == 0).all()) and bool((res.solver[~orig] == 1).all())


def _mixed(seed, N, kind, k):
    """A batch mixing easy and hard agents: PSD, rank-one and indefinite H, scales 1e-3..1e3,
    the targets inside and far outside U, ``k`` extra rows through 0."""
    g = torch.Generator().manual_seed(seed)
    m = 2
    L = torch.randn(N, m, m, generator=g, dtype=F64)
    H = L @ L.transpose(-1, -2)
    H[: N // 4] = H[: N // 4] - 1.5 * torch.eye(m, dtype=F64)  # some indefinite
    v = torch.randn(N, m, generator=g, dtype=F64)
    H[N // 4: N // 2] = v[N // 4: N // 2, :, None] * v[N // 4: N // 2, None, :]
    sc = 10.0 ** torch.randint(-3, 4, (N, 1), generator=g).to(F64)
    p = torch.randn(N, m, generator=g, dtype=F64) * sc
    s = torch.randn(N, generator=g, dtype=F64) * sc[:, 0]
    t = torch.randn(N, m, generator=g, dtype=F64) * 10.0 ** torch.randint(-1, 2, (N, 1), generator=g).to(F64)
    bounds = {"none": InputBounds(), "box": InputBounds("box", lower=-1.0, upper=1.0),
              "norm": InputBounds("norm", radius=1.0)}[kind]
    A = b = None
    if k:
        A = torch.randn(N, k, m, generator=g, dtype=F64)
        b = torch.rand(N, k, generator=g, dtype=F64) * 0.9 + 0.1
    return H, p, s, t, bounds, A, b


@pytest.mark.parametrize("kind,k", [("norm", 0), ("box", 0), ("norm", 2), ("none", 2)])
def test_qpth_answers_do_not_depend_on_the_batch(kind, k):
    """Each agent solved in its batch, in the reversed batch and in chunks of 5: the same
    verdict, fallback and solver, and the same answer to 1e-12 relative (scripts/qp_campaign.py
    --qpth-batch counts the same). Before, qpth's batch-wide stopping (the batch ran until no
    agent improved) and a re-solve made only when other agents' QPs were solved changed agents'
    SQP paths: a verdict flip in the dynamics fuzz (family 57052, scenario 5)."""
    H, p, s, t, bounds, A, b = _mixed(11 + k, 60, kind, k)
    N = t.shape[0]

    def run(idx):
        return solve(H[idx], p[idx], s[idx], t[idx], bounds=bounds, A=None if A is None else A[idx],
                     b=None if b is None else b[idx], solver="qpth")

    full = run(torch.arange(N))
    rev = torch.arange(N - 1, -1, -1)
    alt = [(rev, run(rev))] + [(torch.arange(c, min(N, c + 5)), None) for c in range(0, N, 5)]
    for idx, r in alt:
        r = run(idx) if r is None else r
        for name in ("feasible", "fallback", "solver"):
            assert torch.equal(getattr(r, name), getattr(full, name)[idx]), name
        gap = (r.u - full.u[idx]).norm(dim=-1) / (1 + full.u[idx].norm(dim=-1))
        assert float(gap.max()) <= 1e-12, (idx[gap.argmax()].item(), float(gap.max()))
