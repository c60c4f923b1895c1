"""The original indefinite rule with a box, by face enumeration (netalt/qp/_faces.py): an
analytic case the convexified rule calls infeasible, a grid (m = 2) and multistart SLSQP
(m = 3) that no certified answer may lose to, and batch independence."""

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

import netalt.qp as Q

DT = torch.float64
pytestmark = pytest.mark.usefixtures("one_thread")


def test_box_face_answer_where_the_convexified_rule_is_empty():
    # y^2 - x^2 + 1 <= 0, u_t = (0, 0.5), y <= 0.2: the rule's own optimum (y = 0.25) is cut
    # off; on the face y = 0.2, x^2 >= 1.04; the Lagrangian multiplier is 1 and I + H =
    # diag(0, 2) >= 0 (certified). The convexified rule y^2 + 1 <= 0 is empty.
    H = torch.tensor([[[-1.0, 0.0], [0.0, 1.0]]], dtype=DT)
    p, s, u_t = torch.zeros(1, 2, dtype=DT), torch.ones(1, dtype=DT), torch.tensor([[0.0, 0.5]], dtype=DT)
    box = Q.InputBounds("box", lower=torch.tensor([[-2.0, -1.0]], dtype=DT), upper=torch.tensor([[2.0, 0.2]], dtype=DT))
    r = Q.solve(H, p, s, u_t, bounds=box)
    assert bool(r.feasible[0]) and not bool(r.convexified[0])
    assert abs(abs(float(r.u[0, 0])) - 1.04 ** 0.5) < 1e-12 and float(r.u[0, 1]) == 0.2
    rc = Q.solve(H, p, s, u_t, bounds=box, nonconvex="convexify")
    assert bool(rc.convexified[0]) and not bool(rc.feasible[0])


def _random(seed, N, m):
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(N, m, m))
    H = (M + M.transpose(0, 2, 1)) / 2
    p, s = rng.normal(size=(N, m)), rng.normal(size=N)
    u0 = rng.normal(size=(N, m)) * 2
    lo, hi = -rng.uniform(0.2, 1.5, size=(N, m)), rng.uniform(0.2, 1.5, size=(N, m))
    return H, p, s, u0, lo, hi


def _solve(H, p, s, u0, lo, hi, **kw):
    return Q.solve(torch.tensor(H), torch.tensor(p), torch.tensor(s), torch.tensor(u0),
                   bounds=Q.InputBounds("box", lower=torch.tensor(lo), upper=torch.tensor(hi)), **kw)


def test_box_faces_not_beaten_by_a_grid():
    H, p, s, u0, lo, hi = _random(0, 150, 2)
    r = _solve(H, p, s, u0, lo, hi)
    rc = _solve(H, p, s, u0, lo, hi, nonconvex="convexify")
    exact = (~r.convexified & rc.convexified).numpy()
    n_face = 0
    for i in np.nonzero(exact)[0]:
        u = r.u[i].numpy()
        assert (u >= lo[i]).all() and (u <= hi[i]).all()
        terms = np.abs(u) @ np.abs(H[i]) @ np.abs(u) + np.abs(p[i]) @ np.abs(u) + abs(s[i])
        assert u @ H[i] @ u + p[i] @ u + s[i] <= 1e-9 * terms
        f = float((u - u0[i]) @ (u - u0[i]))
        gx, gy = np.meshgrid(np.linspace(lo[i, 0], hi[i, 0], 801), np.linspace(lo[i, 1], hi[i, 1], 801))
        pts = np.stack([gx.ravel(), gy.ravel()], 1)
        ok = np.einsum("ni,ij,nj->n", pts, H[i], pts) + pts @ p[i] + s[i] <= 0
        if ok.any():
            assert f <= ((pts[ok] - u0[i]) ** 2).sum(1).min() * (1 + 1e-12)
        on_face = np.isclose(u, lo[i], rtol=0, atol=1e-12).any() or np.isclose(u, hi[i], rtol=0, atol=1e-12).any()
        n_face += int(on_face and not np.allclose(u, np.clip(u0[i], lo[i], hi[i])))
    assert n_face >= 10  # answers on a face of the box, other than Proj_U(u_t) (before: none)


def test_box_faces_not_beaten_by_multistart_slsqp():
    H, p, s, u0, lo, hi = _random(1, 60, 3)
    r = _solve(H, p, s, u0, lo, hi)
    rng = np.random.default_rng(5)
    for i in np.nonzero((~r.convexified).numpy() & r.feasible.numpy())[0]:
        u = r.u[i].numpy()
        f = float((u - u0[i]) @ (u - u0[i]))
        cons = [{"type": "ineq", "fun": lambda x, i=i: -(x @ H[i] @ x + p[i] @ x + s[i])}]
        for x0 in [u0[i]] + [rng.uniform(lo[i], hi[i]) for _ in range(8)]:
            y = minimize(lambda x, i=i: (x - u0[i]) @ (x - u0[i]), np.clip(x0, lo[i], hi[i]), method="SLSQP",
                         bounds=list(zip(lo[i], hi[i])), constraints=cons, options={"ftol": 1e-14, "maxiter": 300}).x
            if y @ H[i] @ y + p[i] @ y + s[i] <= 0 and (y >= lo[i]).all() and (y <= hi[i]).all():
                assert f <= float((y - u0[i]) @ (y - u0[i])) * (1 + 1e-8)


def test_box_faces_batch_independent():
    H, p, s, u0, lo, hi = _random(2, 40, 3)
    r = _solve(H, p, s, u0, lo, hi)
    rev = np.arange(40)[::-1].copy()
    rr = _solve(H[rev], p[rev], s[rev], u0[rev], lo[rev], hi[rev])
    assert torch.equal(r.u[rev], rr.u) and torch.equal(r.convexified[rev], rr.convexified)
    for i in range(0, 40, 7):
        ri = _solve(H[i:i + 1], p[i:i + 1], s[i:i + 1], u0[i:i + 1], lo[i:i + 1], hi[i:i + 1])
        assert torch.equal(ri.u[0], r.u[i])


def _gradient_matches_fd(solve_one, data: dict, i: int, c: np.ndarray):
    """The derivative of ``c.u`` at agent ``i`` with respect to each array of ``data`` (name ->
    numpy array with the agents first) against central differences (step 1e-6) of
    ``solve_one(**arrays of agent i)``, a one-agent ``QPResult``. Returns the differentiated
    result (for the caller's checks)."""
    leaves = {k: torch.tensor(v[i:i + 1]).requires_grad_(True) for k, v in data.items()}
    res = solve_one(**leaves)
    (res.u[0] @ torch.tensor(c)).backward()
    for name, arr in data.items():
        x = np.atleast_1d(arr[i]).astype(float)
        fd = np.zeros_like(x)
        for j in range(x.size):
            vals = []
            for h in (1e-6, -1e-6):
                args = {k: torch.tensor(v[i:i + 1]) for k, v in data.items()}
                xj = x.copy()
                xj[j] += h
                args[name] = torch.tensor(xj.reshape(arr[i:i + 1].shape))
                vals.append(float(solve_one(**args).u[0].detach().numpy() @ c))
            fd[j] = (vals[0] - vals[1]) / 2e-6
        np.testing.assert_allclose(leaves[name].grad.numpy().ravel(), fd, rtol=1e-4, atol=1e-6, err_msg=f"{name} agent {i}")
    return res


def test_box_face_gradient_matches_finite_differences():
    H, p, s, u0, lo, hi = _random(0, 150, 2)
    r = _solve(H, p, s, u0, lo, hi)
    on_face = (np.isclose(r.u.numpy(), lo, rtol=0, atol=1e-12) | np.isclose(r.u.numpy(), hi, rtol=0, atol=1e-12)).any(1)
    idx = np.nonzero(on_face & ~r.convexified.numpy() & r.feasible.numpy()
                     & ~np.isclose(r.u.numpy(), np.clip(u0, lo, hi), rtol=0, atol=1e-9).all(1))[0][:6]
    assert idx.size >= 3
    c = np.random.default_rng(3).normal(size=2)
    for i in idx:
        box = Q.InputBounds("box", lower=torch.tensor(lo[i:i + 1]), upper=torch.tensor(hi[i:i + 1]))
        Hi = torch.tensor(H[i:i + 1])
        ri = _gradient_matches_fd(lambda p, s, u0: Q.solve(Hi, p, s, u0, bounds=box), dict(p=p, s=s, u0=u0), i, c)
        assert not bool(ri.convexified[0])


# ---- the norm bound (netalt/qp/_faces.py::ball_sphere) -----------------------------------

def test_ball_answer_where_the_convexified_rule_is_empty():
    # y^2 - x^2 + 1 <= 0, u_t = (0, 0.5), |u| <= 1.05: the rule's own optimum (|u| = 1.06) is
    # cut off; on both boundaries 1 + 2 y^2 = r^2, y = sqrt(0.05125) (the objective decreases
    # in y up to 0.25); multipliers lam = 1 + mu, mu = 0.25 / y - 1, Lagrangian Hessian
    # diag(0, 2 + 2 mu) >= 0 (certified). The convexified rule y^2 + 1 <= 0 is empty.
    H = torch.tensor([[[-1.0, 0.0], [0.0, 1.0]]], dtype=DT)
    p, s, u_t = torch.zeros(1, 2, dtype=DT), torch.ones(1, dtype=DT), torch.tensor([[0.0, 0.5]], dtype=DT)
    ball = Q.InputBounds("norm", radius=1.05)
    r = Q.solve(H, p, s, u_t, bounds=ball)
    assert bool(r.feasible[0]) and not bool(r.convexified[0])
    assert abs(abs(float(r.u[0, 0])) - 1.05125 ** 0.5) < 1e-9 and abs(float(r.u[0, 1]) - 0.05125 ** 0.5) < 1e-9
    rc = Q.solve(H, p, s, u_t, bounds=ball, nonconvex="convexify")
    assert bool(rc.convexified[0]) and not bool(rc.feasible[0])


def _ball_solve(H, p, s, u0, R, **kw):
    return Q.solve(torch.tensor(H), torch.tensor(p), torch.tensor(s), torch.tensor(u0),
                   bounds=Q.InputBounds("norm", radius=torch.tensor(R)), **kw)


def test_ball_answers_not_beaten_by_a_grid_and_batch_independent():
    H, p, s, u0, lo, _ = _random(4, 120, 2)
    R = -lo[:, 0] + 0.1
    r = _ball_solve(H, p, s, u0, R)
    rc = _ball_solve(H, p, s, u0, R, nonconvex="convexify")
    n_sphere = 0
    th, rad = np.linspace(0, 2 * np.pi, 2001), np.linspace(0, 1, 401)
    for i in np.nonzero((~r.convexified & rc.convexified).numpy())[0]:
        u = r.u[i].numpy()
        assert np.linalg.norm(u) <= R[i] * (1 + 1e-15)
        terms = np.abs(u) @ np.abs(H[i]) @ np.abs(u) + np.abs(p[i]) @ np.abs(u) + abs(s[i])
        assert u @ H[i] @ u + p[i] @ u + s[i] <= 1e-9 * terms
        T, Rr = np.meshgrid(th, rad * R[i])
        pts = np.stack([(Rr * np.cos(T)).ravel(), (Rr * np.sin(T)).ravel()], 1)
        ok = np.einsum("ni,ij,nj->n", pts, H[i], pts) + pts @ p[i] + s[i] <= 0
        f = float((u - u0[i]) @ (u - u0[i]))
        if ok.any():
            assert f <= ((pts[ok] - u0[i]) ** 2).sum(1).min() * (1 + 1e-12)
        n_sphere += int(np.linalg.norm(u) >= R[i] * (1 - 1e-12) and np.linalg.norm(u0[i]) > R[i] * (1 + 1e-9)
                        and not np.allclose(u, u0[i] * R[i] / np.linalg.norm(u0[i])))
    assert n_sphere >= 10  # answers on the sphere other than Proj_U(u_t) (before: none)
    rev = np.arange(120)[::-1].copy()
    rr = _ball_solve(H[rev], p[rev], s[rev], u0[rev], R[rev])
    assert torch.equal(r.u[rev], rr.u)
    for i in range(0, 120, 17):
        assert torch.equal(_ball_solve(H[i:i + 1], p[i:i + 1], s[i:i + 1], u0[i:i + 1], R[i:i + 1]).u[0], r.u[i])


def test_ball_gradient_matches_finite_differences():
    H, p, s, u0, lo, _ = _random(4, 120, 2)
    R = -lo[:, 0] + 0.1
    r = _ball_solve(H, p, s, u0, R)
    rc = _ball_solve(H, p, s, u0, R, nonconvex="convexify")
    nrm = np.linalg.norm(r.u.numpy(), axis=1)
    proj = u0 * np.minimum(1, R / np.linalg.norm(u0, axis=1))[:, None]
    idx = np.nonzero((~r.convexified & rc.convexified & r.feasible).numpy() & (nrm >= R * (1 - 1e-12))
                     & ~np.isclose(r.u.numpy(), proj, rtol=0, atol=1e-9).all(1))[0][:4]
    assert idx.size >= 3
    c = np.random.default_rng(7).normal(size=2)
    for i in idx:
        ball = Q.InputBounds("norm", radius=torch.tensor(R[i:i + 1]))
        Hi, si = torch.tensor(H[i:i + 1]), torch.tensor(s[i:i + 1])
        _gradient_matches_fd(lambda p, u0: Q.solve(Hi, p, si, u0, bounds=ball), dict(p=p, u0=u0), i, c)
