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
