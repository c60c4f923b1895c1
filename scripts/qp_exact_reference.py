"""An independent high-precision reference for ``scripts/qp_campaign.py``: the convexified
problem without bounds and with extra rows, solved exactly in mpmath (50 digits).

``min |u - u_t|^2`` s.t. ``u^T H+ u + p.u + s <= 0``, ``A u <= b`` is convex, so a KKT point is its
global optimum, and where it is feasible (and the rule strictly so somewhere) one exists. For
every subset ``S`` of the rows taken as equalities (a face), the face is parametrised by an
orthonormal basis of the null space of ``A_S`` (mpmath QR), the rule restricted to it is
diagonalised (mpmath ``eigsy``), and the rule's multiplier is bisected (``g(y(lam))`` decreases
in ``lam``; 400 halvings in 50 digits); the face answer counts only where the rows' multipliers
(solved from stationarity) are ``>= 0`` and the other rows hold, to 1e-30 of their terms. ``H+``
is made from mpmath's eigenvalues of the float64 ``H`` as given, negative ones clipped, tiny
positive ones kept (the exact convexified rule of the stored matrix; netalt zeroes those below
``m eps max|d|``, a change within the rule's float64 rounding, judged by the campaign's
rounding floor).

Nothing here uses netalt or float64 linear algebra: no eigh, no Clarabel. Why it is needed: with
a rank-deficient ``H+``, ``|p| ~ 1e-6`` and three rows the optimum lies 4e6 .. 5e12 from ``u_t``,
and Clarabel reports such problems "infeasible" (it cannot scale them), so the campaign left a
feasible answer unjudged and an infeasible one judged against the wrong verdict.
"""
from __future__ import annotations

import itertools

import mpmath as mp

DPS = 50
_HALVINGS = 400


def _face(D, Qv, q, a, s, Ar, br, S, m):
    """The face ``A_S w = b_S`` (eigenbasis coordinates ``w``): ``(w, lam)`` of the rule alone on
    it, or ``None`` where the face has no point meeting the rule."""
    r = len(S)
    if r:
        AS = mp.matrix([[Ar[j, c] for c in range(m)] for j in S])
        Qf, Rf = mp.qr(AS.T, mode="full")
        if r > m or min(abs(Rf[i, i]) for i in range(r)) < mp.mpf(10) ** -30:
            return None
        w0 = Qf[:, 0:r] * mp.lu_solve(Rf[0:r, 0:r].T, mp.matrix([br[j] for j in S]))
        if r == m:  # a vertex: an answer only where the rule holds there (inactive, lam = 0)
            g0 = sum(D[i] * w0[i] ** 2 for i in range(m)) + sum(q[i] * w0[i] for i in range(m)) + s
            return (w0, mp.mpf(0)) if g0 <= 0 else None
        Nb = Qf[:, r:m]
    else:
        w0, Nb = mp.zeros(m, 1), mp.eye(m)
    n = Nb.cols
    Hr = Nb.T * mp.diag(D) * Nb
    if n > 1:
        Er, Ur = mp.eigsy(Hr)
    else:
        Er, Ur = mp.matrix([Hr[0, 0]]), mp.matrix([[1]])
    Er = [max(Er[i], 0) for i in range(n)]
    M = Nb * Ur
    ct = M.T * (a - w0)
    g0 = sum(D[i] * w0[i] ** 2 for i in range(m)) + sum(q[i] * w0[i] for i in range(m)) + s
    qr = M.T * (mp.matrix([2 * D[i] * w0[i] for i in range(m)]) + q)

    def y_of(lam):
        return [(ct[i] - lam * qr[i] / 2) / (1 + lam * Er[i]) for i in range(n)]

    def g_of(lam):
        y = y_of(lam)
        return sum(Er[i] * y[i] ** 2 + qr[i] * y[i] for i in range(n)) + g0

    if g_of(0) <= 0:
        lam = mp.mpf(0)
    else:
        hi = mp.mpf(1)
        while g_of(hi) > 0:
            hi *= 16
            if hi > mp.mpf(10) ** 40:
                return None
        lo = mp.mpf(0)
        for _ in range(_HALVINGS):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if g_of(mid) > 0 else (lo, mid)
        lam = hi
    return w0 + M * mp.matrix(y_of(lam)), lam


def exact_optimum(H, p, s, ut, A, b, *, zero_rounding=False):
    """``(u, dist2)`` of the convexified problem (numpy float64 data, ``A (k, m)``, ``b (k,)``,
    both ``None`` without rows):
    the optimum ``u`` (float64 list) and its squared distance to ``u_t`` (float), or ``(None,
    None)`` where no face has a KKT point (the problem is infeasible, or its rule meets the rows
    only on their boundary). ``zero_rounding``: eigenvalues ``|E_i| <= m eps max|E|`` set to 0
    first (netalt's rule, ``netalt/qp/_rotate.py``), for comparisons at 1e-9."""
    with mp.workdps(DPS):
        m = len(ut)
        E, Qv = mp.eigsy(mp.matrix([[float(x) for x in row] for row in H]))
        top = max(abs(E[i]) for i in range(m))
        cut = m * mp.mpf(2) ** -52 * top if zero_rounding else -1
        D = [0 if abs(E[i]) <= cut else max(E[i], 0) for i in range(m)]
        q = Qv.T * mp.matrix([float(x) for x in p])
        a = Qv.T * mp.matrix([float(x) for x in ut])
        k = 0 if b is None else len(b)
        norms = [mp.sqrt(sum(mp.mpf(float(x)) ** 2 for x in A[j])) for j in range(k)]
        Ar = mp.matrix([[mp.mpf(float(x)) / norms[j] for x in A[j]] for j in range(k)]) * Qv if k else None
        br = [mp.mpf(float(b[j])) / norms[j] for j in range(k)]
        sm = mp.mpf(float(s))
        best = None
        for r in range(0, min(k, m) + 1):
            for S in itertools.combinations(range(k), r):
                out = _face(D, Qv, q, a, sm, Ar, br, S, m)
                if out is None:
                    continue
                w, lam = out
                if not _kkt(D, q, a, Ar, br, S, w, lam, m, k):
                    continue
                f = sum((w[i] - a[i]) ** 2 for i in range(m))
                if best is None or f < best[0]:
                    best = (f, w)
        if best is None:
            return None, None
        u = Qv * best[1]
        return [float(u[i]) for i in range(m)], float(best[0])


def _kkt(D, q, a, Ar, br, S, w, lam, m, k):
    """The face answer is a KKT point of the whole problem: the rows of ``S``' multipliers from
    stationarity (least squares in 50 digits) are ``>= 0``, stationarity holds, the other rows
    are met (1e-30 of their terms)."""
    tiny = mp.mpf(10) ** -30
    res = mp.matrix([2 * (w[i] - a[i]) + lam * (2 * D[i] * w[i] + q[i]) for i in range(m)])
    scale = max(abs(res[i]) for i in range(m)) + 1
    if S:
        AS = mp.matrix([[Ar[j, c] for c in range(m)] for j in S])
        z = mp.lu_solve(AS * AS.T, -(AS * res))  # square where S is a vertex
        if any(z[i] < -tiny * scale for i in range(len(S))):
            return False
        res = res + AS.T * z
    if max(abs(res[i]) for i in range(m)) > mp.mpf(10) ** -20 * scale:
        return False
    for j in range(k):
        if j in S:
            continue
        v = sum(Ar[j, c] * w[c] for c in range(m)) - br[j]
        if v > tiny * (abs(br[j]) + sum(abs(Ar[j, c] * w[c]) for c in range(m))):
            return False
    return True
