"""Benchmark of the batched rule-filter QP: exact vs qpth vs a per-agent cvxpy loop.

Run:  .venv/bin/python benchmarks/qp.py [--threads 1] [--repeat 3]
Prints a markdown table (median wall time per call, seconds). m = 2, ball rule (H = I),
box bounds [-1, 1]^2 with ~25 % infeasible agents and many rule/box conflicts.

``--nonconvex-ab``: instead, the exact solver with ``nonconvex='exact'`` against
``'convexify'`` on the same problems, interleaved (median CPU seconds, time.process_time),
with how many indefinite agents were answered on the original rule and how many answers got
closer to / farther from the nominal input.
"""
import argparse
import statistics
import time

import numpy as np
import torch

import netalt.qp as Q


def problem(N, seed=0, general=False):
    rng = np.random.default_rng(seed)
    H = torch.eye(2, dtype=torch.float64).expand(N, 2, 2).contiguous()
    if general:  # unicycle-like: symmetric, indefinite, rank-one PSD part
        M = torch.tensor(rng.normal(size=(N, 2, 2)))
        H = 0.5 * (M + M.transpose(-1, -2))
    p = torch.tensor(rng.normal(size=(N, 2)) * 2.5)
    s = torch.tensor(rng.normal(size=N) * 1.5)
    u0 = torch.tensor(rng.normal(size=(N, 2)) * 2.0)
    return H, p, s, u0, Q.InputBounds("box", lower=-1.0, upper=1.0)


def cvxpy_loop(H, p, s, u0):
    import cvxpy as cp

    out = np.zeros((len(s), 2))
    for i in range(len(s)):
        u = cp.Variable(2)
        pr = cp.Problem(cp.Minimize(cp.sum_squares(u - u0[i].numpy())),
                        [cp.sum_squares(u) + p[i].numpy() @ u + float(s[i]) <= 0, u >= -1, u <= 1])
        pr.solve(solver=cp.CLARABEL)
        out[i] = u.value if u.value is not None else np.nan
    return out


def timeit(fn, repeat):
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        r = fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), r


def nonconvex_ab(sizes, repeat, general):
    """``nonconvex='exact'`` vs ``'convexify'``: median CPU seconds per solve, interleaved."""
    print("| N | exact [CPU s] | convexify [CPU s] | indefinite | answered on the original rule | "
          "feasible (exact / convexify) | closer / farther than convexify |")
    print("|---|---|---|---|---|---|---|")
    for N in sizes:
        H, p, s, u0, b = problem(N, general=general)
        ts = {"exact": [], "convexify": []}
        for _ in range(repeat):
            for nc in ts:
                t0 = time.process_time()
                r = Q.solve(H, p, s, u0, bounds=b, solver="exact", nonconvex=nc)
                ts[nc].append(time.process_time() - t0)
        re = Q.solve(H, p, s, u0, bounds=b, solver="exact")
        rc = Q.solve(H, p, s, u0, bounds=b, solver="exact", nonconvex="convexify")
        de, dc = ((re.u - u0) ** 2).sum(-1), ((rc.u - u0) ** 2).sum(-1)
        closer, farther = int((de < dc * (1 - 1e-9)).sum()), int((de > dc * (1 + 1e-9)).sum())
        print(f"| {N} | {statistics.median(ts['exact']):.3g} | {statistics.median(ts['convexify']):.3g} | "
              f"{re.info['indefinite']} | {re.info['indefinite_exact']} | {int(re.feasible.sum())} / "
              f"{int(rc.feasible.sum())} | {closer} / {farther} |")
        del r


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--sizes", type=int, nargs="*", default=[8, 64, 512, 4096])
    ap.add_argument("--cvxpy-max", type=int, default=512)
    ap.add_argument("--qpth-max", type=int, default=4096)
    ap.add_argument("--general", action="store_true", help="indefinite general H instead of H = I")
    ap.add_argument("--nonconvex-ab", action="store_true", help="nonconvex='exact' vs 'convexify' (CPU s)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    if a.nonconvex_ab:
        nonconvex_ab(a.sizes, a.repeat, a.general)
        return
    what = "general indefinite H" if a.general else "H = I"
    print(f"torch threads = {a.threads}, m = 2, {what}, box [-1, 1]^2; median of {a.repeat} runs")
    print("| N | exact [s] | qpth [s] | qpth calls | qpth own / fallback 2 / infeasible | max |u_qpth - u_exact| | cvxpy loop [s] |")
    print("|---|---|---|---|---|---|---|")
    for N in a.sizes:
        H, p, s, u0, b = problem(N, general=a.general)
        te, re = timeit(lambda: Q.solve(H, p, s, u0, bounds=b, solver="exact"), a.repeat)
        if N > a.qpth_max:
            print(f"| {N} | {te:.3g} | - | - | - | - | - |")
            continue
        tq, rq = timeit(lambda: Q.solve(H, p, s, u0, bounds=b, solver="qpth"), a.repeat)
        c = rq.counts()
        diff = float((rq.u - re.u).norm(dim=-1).max())
        tc = "-"
        if N <= a.cvxpy_max:
            try:
                tcv, _ = timeit(lambda: cvxpy_loop(H, p, s, u0), 1)
                tc = f"{tcv:.3g}"
            except Exception as exc:  # cvxpy missing
                tc = f"n/a ({type(exc).__name__})"
        print(f"| {N} | {te:.3g} | {tq:.3g} | {rq.qpth_calls} | {c['fallback:none']} / "
              f"{c['fallback:qpth_failed_exact']} / {c['infeasible']} | {diff:.1e} | {tc} |")


if __name__ == "__main__":
    main()
