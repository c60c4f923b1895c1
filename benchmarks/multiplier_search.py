"""The exact solver's multiplier search: Newton (``_gtrs.smallest_feasible_newton``) against the
bisection it replaced (``_gtrs.smallest_feasible``, still the eigenbasis solve's path for
rank-deficient ``H+``), on random rules, answers and verdicts of ``netalt.qp.solve`` compared.

Run:  .venv/bin/python benchmarks/multiplier_search.py [--seeds 8] [--batch 500]

For each seed and ``m`` in 1, 2, 3, 4, 6, a batch of ``--batch`` random rules of three shapes:
indefinite ``H`` (random symmetric; rank one minus a small rank one, the unicycles' shape; ``u_t``
and ``p`` almost orthogonal to the negative eigenvector, the near-hard case), and positive
definite ``H`` of condition 1 .. 1e8; every coefficient scaled by 1e-6 .. 1e12. Each batch is
solved with the bisection everywhere and with Newton where the solver takes it (order alternated
between seeds). Prints the largest relative difference of the answers (and of the indefinite
solve's multiplier), the number of verdicts (feasible, fallback, convexified) and hard cases
that differ, and the process CPU time of the indefinite multiplier search alone and of
``qp.solve``.
"""
from __future__ import annotations

import argparse
import contextlib
import time

import torch

import netalt.qp as Q
from netalt.qp import _gtrs, _spectral
from netalt.qp._common import validate
from netalt.qp.types import InputBounds

DT = torch.float64
NEWTON = _gtrs.smallest_feasible_newton


def bisection(g_at, g_slope, args, *, exp_lo, exp_hi, max_steps, stop=None):
    """The search before Newton, with Newton's signature (``stop``, Newton's stopping band, is
    not used)."""
    return _gtrs.smallest_feasible(g_at, args, exp_lo=exp_lo, exp_hi=exp_hi, bisections=max_steps)


@contextlib.contextmanager
def searching_with(fn):
    _gtrs.smallest_feasible_newton = _spectral.smallest_feasible_newton = fn
    try:
        yield
    finally:
        _gtrs.smallest_feasible_newton = _spectral.smallest_feasible_newton = NEWTON


def indefinite(seed: int, N: int, m: int):
    g = torch.Generator().manual_seed(seed)
    M = torch.randn(N, m, m, generator=g, dtype=DT)
    H = (M + M.transpose(1, 2)) / 2
    kind = torch.randint(0, 3, (N,), generator=g)
    v, w = torch.randn(N, m, generator=g, dtype=DT), torch.randn(N, m, generator=g, dtype=DT)
    H = torch.where((kind == 1)[:, None, None], v[:, :, None] * v[:, None, :] - 0.1 * w[:, :, None] * w[:, None, :], H)
    H, p, s, t = _scaled(g, H, N, m)
    e0 = torch.linalg.eigh(H)[1][:, :, 0]
    eps = 10.0 ** -torch.randint(0, 16, (N, 1), generator=g).to(DT)
    near = (kind == 2)[:, None]
    t = torch.where(near, t - (1 - eps) * (t * e0).sum(-1, keepdim=True) * e0, t)
    p = torch.where(near, p - (1 - eps) * (p * e0).sum(-1, keepdim=True) * e0, p)
    return H, p, s, t


def definite(seed: int, N: int, m: int):
    g = torch.Generator().manual_seed(seed)
    V = torch.linalg.qr(torch.randn(N, m, m, generator=g, dtype=DT))[0]
    ev = 10.0 ** (-8 * torch.rand(N, m, generator=g, dtype=DT) * torch.rand(N, 1, generator=g, dtype=DT))
    return _scaled(g, V @ torch.diag_embed(ev) @ V.transpose(1, 2), N, m)


def _scaled(g, H, N, m):
    sc = 10.0 ** torch.randint(-6, 13, (N, 4), generator=g).to(DT)
    p = torch.randn(N, m, generator=g, dtype=DT) * sc[:, 1:2]
    s = torch.randn(N, generator=g, dtype=DT) * 3 * sc[:, 2]
    t = torch.randn(N, m, generator=g, dtype=DT) * sc[:, 3:4]
    return H * sc[:, 0, None, None], p, s, t


def _rel(a, b):
    ok = torch.isfinite(a).all(-1) & torch.isfinite(b).all(-1)
    den = torch.maximum(a.abs().amax(-1), b.abs().amax(-1)).clamp(min=1e-300)
    d = ((a - b).abs().amax(-1) / den)[ok]
    return float(d.max()) if d.numel() else 0.0


def compare(problem, order, stats, key):
    res = {}
    for name, fn in order:
        with searching_with(fn):
            t0 = time.process_time()
            res[name] = Q.solve(*problem)
            stats["qp_" + name] += time.process_time() - t0
    a, b = res["bisection"], res["newton"]
    stats[key + "_u"] = max(stats[key + "_u"], _rel(a.u, b.u))
    stats[key + "_verdicts"] += int(((a.feasible != b.feasible) | (a.fallback != b.fallback)
                                     | (a.convexified != b.convexified)).sum())
    stats[key + "_n"] += a.u.shape[0]


def search_alone(problem, order, stats):
    """The indefinite multiplier search on its own: the multipliers and the hard cases."""
    P = validate(*problem, InputBounds(), None, None, 1e-9, 50)
    P = P.subset((torch.linalg.eigvalsh(P.H)[:, 0] < 0).nonzero().squeeze(-1))
    d, _, a, q, s, _, _ = _gtrs.scaled_eig(P)
    args, active = (d, a, q, s), ~(_gtrs._g(a, d, q, s) <= 0)
    kw = dict(exp_lo=_gtrs._EXP_LO, exp_hi=_gtrs._EXP_HI, max_steps=_gtrs._BISECTIONS)
    rho, hard = {}, {}
    for name, fn in order:
        t0 = time.process_time()
        rho[name] = fn(_gtrs._g_at, _gtrs._g_and_slope, args, **kw)
        stats["search_" + name] += time.process_time() - t0
        with searching_with(fn):
            hard[name] = _gtrs.solve_unbounded(P)[1]
    r = ((rho["newton"] - rho["bisection"]).abs() / rho["bisection"])[active]
    stats["rho"] = max(stats["rho"], float(r.max()) if r.numel() else 0.0)
    stats["hard"] += int((hard["newton"] != hard["bisection"]).sum())
    stats["active"] += int(active.sum())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--batch", type=int, default=500)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    stats = {k: 0 for k in ("qp_bisection", "qp_newton", "search_bisection", "search_newton", "ind_u", "ind_verdicts",
                            "ind_n", "pd_u", "pd_verdicts", "pd_n", "rho", "hard", "active")}
    for seed in range(a.seeds):
        order = (("bisection", bisection), ("newton", NEWTON))
        order = order if seed % 2 else order[::-1]
        for m in (1, 2, 3, 4, 6):
            prob = indefinite(1000 * seed + m, a.batch, m)
            search_alone(prob, order, stats)
            compare(prob, order, stats, "ind")
            if m > 1:
                compare(definite(5000 + 1000 * seed + m, a.batch, m), order, stats, "pd")
    print(f"indefinite H: {stats['ind_n']} problems, {stats['active']} indefinite agents with an active rule: "
          f"answers within {stats['ind_u']:.3g} relative, multipliers within {stats['rho']:.3g}, "
          f"{stats['ind_verdicts']} verdicts and {stats['hard']} hard cases differing")
    print(f"positive definite H: {stats['pd_n']} problems: answers within {stats['pd_u']:.3g} relative, "
          f"{stats['pd_verdicts']} verdicts differing")
    print(f"process CPU s: indefinite multiplier search bisection {stats['search_bisection']:.3f}, Newton "
          f"{stats['search_newton']:.3f}; qp.solve (all batches) bisection {stats['qp_bisection']:.2f}, Newton "
          f"{stats['qp_newton']:.2f}")


if __name__ == "__main__":
    main()
