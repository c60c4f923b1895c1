"""The closed-form certificate of scalar agents (H = h I, no rows) against the general one."""

import numpy as np
import pytest
import torch

import netalt.qp as Q
from netalt.qp import _certify, _exact
from netalt.qp._common import validate
from netalt.qp.solvers import CERT_TOL

pytestmark = pytest.mark.usefixtures("one_thread")


def _scalar_problem(seed, N, m, kind):
    rng = np.random.default_rng(seed)
    h = rng.uniform(0, 2, N) * (rng.random(N) < 0.8)
    H = torch.tensor(h[:, None, None] * np.eye(m))
    p = torch.tensor(rng.normal(size=(N, m)) * 10.0 ** rng.uniform(-6, 8, (N, 1)))
    s = torch.tensor(rng.normal(size=N) * 10.0 ** rng.uniform(-6, 8, N))
    u0 = torch.tensor(rng.normal(size=(N, m)) * 10.0 ** rng.uniform(-3, 3, (N, 1)))
    if kind == "box":
        b = Q.InputBounds("box", lower=torch.tensor(-rng.uniform(0.1, 2, (N, m))),
                          upper=torch.tensor(rng.uniform(0.1, 2, (N, m))))
    elif kind == "norm":
        b = Q.InputBounds("norm", radius=torch.tensor(rng.uniform(0.1, 2, N)))
    else:
        b = Q.InputBounds("none")
    return validate(H, p, s, u0, b, None, None, 1e-9, 50)


@pytest.mark.parametrize("kind", ["none", "box", "norm"])
@pytest.mark.parametrize("m", [1, 2, 3])
def test_closed_form_certificate_agrees_with_the_general_one(kind, m):
    """On closed-form answers (most optimal, some not) both certificates accept the same
    agents; moving an accepted answer by 1e-6 of its distance to u_t is rejected by both."""
    P = _scalar_problem(10 * m + len(kind), 3000, m, kind)
    u, feas, infs, _, proj = _exact.solve_exact_problem(P, 1e-9)
    cand = feas & ~infs
    fast = _certify.scalar_certificate(P, u, CERT_TOL) & cand
    general = _certify.certificate(P, u, CERT_TOL)[0] & cand
    assert int(fast.sum()) > 0.8 * int(cand.sum())
    assert torch.equal(fast, general)
    # the answers taken without a certificate (Proj_U(u_t) meeting the rule) pass both
    assert int(proj.sum()) > 0 and bool((fast | ~proj).all())
    # a point off the optimum along the objective's gradient: strictly better objective or
    # an infeasible point; neither is an optimum
    moved = fast & ((u - P.u_nom).abs().amax(-1) > 0)
    v = u + 1e-6 * (P.u_nom - u)
    bad_fast = _certify.scalar_certificate(P, v, CERT_TOL) & moved
    bad_general = _certify.certificate(P, v, CERT_TOL)[0] & moved
    assert int(moved.sum()) > 0
    assert not bool(bad_fast.any()) and not bool(bad_general.any())


def test_closed_form_certificate_rejects_a_wrong_multiplier_sign():
    """u on the ball |u| = 1 pointing away from u_t (the rule inactive): the ball's multiplier
    would be negative, so it is not an optimum."""
    P = validate(torch.eye(2, dtype=torch.float64)[None] * 0, torch.zeros(1, 2, dtype=torch.float64),
                 torch.tensor([-1.0], dtype=torch.float64), torch.tensor([[0.5, 0.0]], dtype=torch.float64),
                 Q.InputBounds("norm", radius=1.0), None, None, 1e-9, 50)
    good = torch.tensor([[0.5, 0.0]], dtype=torch.float64)
    bad = torch.tensor([[-1.0, 0.0]], dtype=torch.float64)
    assert bool(_certify.scalar_certificate(P, good, CERT_TOL).all())
    assert not bool(_certify.scalar_certificate(P, bad, CERT_TOL).any())
