"""Campaign: the qpth layer (solver="qpth") against the exact solver and an independent solver.

Run:  OMP_NUM_THREADS=1 .venv/bin/python scripts/qpth_campaign.py --problems 2000 [--seed 0]
      [--batch 250]

The random problems of ``scripts/qp_campaign.py`` (m 1..6; H PSD / rank one / indefinite / h I /
0 / negative; bounds none / box / norm; 0-3 extra rows; |p|, |s| 1e-6..1e12; |u_t| 1e-3..1e3;
mixed in every batch). Each batch is solved with ``solver="exact"`` and ``solver="qpth"`` (and
with qpth again in reversed order: batch independence). Counts, per problem:

* agreement with the exact answer: ``|u_qpth - u_exact| <= 1e-6 max(|u_exact|, |u_t|)``, and the
  same verdict (``feasible``);
* what answered: qpth itself (certified, fallback 0), its fallback (the exact answer, fallback
  2), or an infeasible verdict (the exact solver's, fallback 1);
* against cvxpy + Clarabel (1e-12, refined by SLSQP) on the convexified problem: answers qpth
  itself certified that are suboptimal by more than 1e-6 / 1e-8 relative, and wrong verdicts
  (a "feasible" answer that is not, or "infeasible" where the reference found a feasible point),
  on qpth's own answers and on those of its fallback (the exact solver's) apart;
* qpth calls per solve (a histogram over the batches).

Prints the counts; exit status 1 on any disagreement with the exact solver, any wrong verdict on
qpth's own answers, any certified answer suboptimal by more than 1e-6, or any batch-dependent
answer.
"""
from __future__ import annotations

import argparse
import collections
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import qp_campaign as C  # noqa: E402  (the problem generator and the reference solver)

import netalt.qp as Q  # noqa: E402

AGREE = 1e-6


def _solve(H, p, s, u0, b, A, bb, solver, order=None):
    sel = np.arange(len(s)) if order is None else order
    bt = C._bounds({k: (v[sel] if k != "kind" else v) for k, v in b.items()}, len(s))
    r = Q.solve(torch.tensor(H[sel]), torch.tensor(p[sel]), torch.tensor(s[sel]), torch.tensor(u0[sel]),
                bounds=bt, A=None if A is None else torch.tensor(A[sel]),
                b=None if bb is None else torch.tensor(bb[sel]), solver=solver,
                nonconvex="convexify")  # the SQP solves the convexified rule
    return r


def _reference(H, p, s, u0, b, i, Ai, bi):
    """(feasible?, candidate points): Clarabel, refined by SLSQP, kept where feasible."""
    x, st = C.reference(H[i], p[i], s[i], u0[i], b, i, Ai, bi)
    if x is None or st not in ("optimal", "optimal_inaccurate"):
        return (False if st in ("infeasible", "infeasible_inaccurate") else None), []
    cand = [x]
    y = C.refine(H[i], p[i], s[i], u0[i], b, i, Ai, bi, x)
    if y is not None:
        cand.append(y)
    cand = [c for c in cand if C.feasible_rel(H[i], p[i], s[i], c, b, i, Ai, bi)]
    return (True if cand else None), cand


def _verdict_key(fb) -> str:
    """Wrong verdicts on qpth's own answers, or on answers of its fallback (the exact solver's)."""
    return "wrong_verdict_own" if fb == Q.FALLBACK_NONE else "wrong_verdict_of_fallback"


def _check_batch(counts, H, p, s, u0, b, A, bb):
    re = _solve(H, p, s, u0, b, A, bb, "exact")
    rq = _solve(H, p, s, u0, b, A, bb, "qpth")
    N = len(s)
    rev = np.arange(N)[::-1].copy()
    rr = _solve(H, p, s, u0, b, A, bb, "qpth", rev)
    counts["calls"][rq.qpth_calls] += 1
    ue, uq = re.u.numpy(), rq.u.numpy()
    u_rev = np.empty_like(uq)
    u_rev[rev] = rr.u.numpy()
    fq, fe, fb = rq.feasible.numpy(), re.feasible.numpy(), rq.fallback.numpy()
    for i in range(N):
        counts["problems"] += 1
        Ai = None if A is None else A[i]
        bi = None if bb is None else bb[i]
        scale = max(np.linalg.norm(ue[i]), np.linalg.norm(u0[i]), 1e-300)
        if np.linalg.norm(u_rev[i] - uq[i]) > 1e-12 * (1 + np.linalg.norm(uq[i])):
            counts["batch_dependent"] += 1
        agree = np.linalg.norm(uq[i] - ue[i]) <= AGREE * scale and fq[i] == fe[i]
        counts["agree_exact"] += int(agree)
        counts["qpth_own"] += int(fb[i] == Q.FALLBACK_NONE)
        counts["fallback_exact"] += int(fb[i] == Q.FALLBACK_EXACT)
        counts["infeasible"] += int(not fq[i])
        if not agree:
            counts["examples"].append(("disagree", i, int(fb[i]), float(np.linalg.norm(uq[i] - ue[i]) / scale)))
        ref_feas, cand = _reference(H, p, s, u0, b, i, Ai, bi)
        if ref_feas is None:
            counts["reference_failed"] += 1
            continue
        # "feasible" is wrong only if the answer is not (relative 1e-9, or the caller's absolute
        # tol); "infeasible" is wrong if the reference found a feasible point
        if fq[i] and not C.feasible_rel(H[i], p[i], s[i], uq[i], b, i, Ai, bi) \
                and C.conv_rule(H[i], p[i], s[i], uq[i])[0] > 1e-9:
            counts[_verdict_key(fb[i])] += 1
            counts["examples"].append(("false_feasible", i, int(fb[i])))
        if not fq[i] and ref_feas:
            counts[_verdict_key(fb[i])] += 1
            counts["examples"].append(("false_infeasible", i, int(fb[i])))
        if fq[i] and ref_feas and fb[i] == Q.FALLBACK_NONE:
            f = float((uq[i] - u0[i]) @ (uq[i] - u0[i]))
            fr = min(float((c - u0[i]) @ (c - u0[i])) for c in cand)
            rel = 0.0 if f <= fr else (np.inf if fr == 0 else (f - fr) / fr)
            counts["worst_rel_sub"] = max(counts["worst_rel_sub"], rel)
            counts["suboptimal_1e-6"] += int(rel > 1e-6)
            counts["suboptimal_1e-8"] += int(rel > 1e-8)


def collect(problems: int, batch: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    counts = collections.Counter()
    counts["calls"] = collections.Counter()
    counts["examples"] = []
    counts["worst_rel_sub"] = 0.0
    while counts["problems"] < problems:
        m = int(rng.integers(1, 7))
        kind = ["none", "box", "norm"][int(rng.integers(3))]
        k = int(rng.choice([0, 0, 1, 3]))
        _check_batch(counts, *C.random_problem(rng, batch, m, kind, k))
    return counts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--problems", type=int, default=2000)
    ap.add_argument("--batch", type=int, default=250)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    counts = collect(a.problems, a.batch, a.seed)
    examples, calls = counts.pop("examples"), counts.pop("calls")
    for key in ("problems", "agree_exact", "qpth_own", "fallback_exact", "infeasible", "wrong_verdict_own",
                "wrong_verdict_of_fallback",
                "suboptimal_1e-6", "suboptimal_1e-8", "worst_rel_sub", "batch_dependent", "reference_failed"):
        print(f"{key}: {counts[key]}")
    print("qpth calls per solve (calls: batches):", dict(sorted(calls.items())))
    for ex in examples[:20]:
        print("example:", ex)
    bad = (counts["problems"] - counts["agree_exact"]) + counts["wrong_verdict_own"] + counts["suboptimal_1e-6"] \
        + counts["batch_dependent"]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
