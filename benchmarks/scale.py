"""Whole-step scaling of the filter: steps/s vs team size, beside a hand-derived reference.

(a) ``n`` single integrators with the paper's repulsion (gamma = 0.1, delta = 0.5), about 6
neighbours per agent (box side ``L = sqrt(n pi delta^2 / 6)``), norm bound ``|u| <= 1``,
``MinNormCLF`` nominal, exact QP solver, random weights in [1, 10].  Starts are a jittered
square lattice (spacing ``L / sqrt(n)``, jitter +-0.3 spacing, agents numbered at random):
uniform random starts put a few pairs at distance ~1e-3, whose repulsion (speed ~100) makes a
``dt = 0.01`` step meaningless.  Each pipeline runs its own trajectory from the same start:

* ``netalt``: ``HamiltonFilter`` (edges, autograd terms, rule, exact solve) + one
  ``netalt.integrators`` step (Euler or RK4), i.e. what ``simulate`` does per step minus the
  recording;
* ``ref``: ``radius_edges`` + hand-derived terms + the same nominal, ``rule_rows`` and
  ``qp.solve(solver='exact')`` + an integrator step whose drift is the hand-derived field with a
  fresh ``radius_edges`` per stage (the same math, vectorized by hand).  The terms are
  ``benchmarks/_ref.py``: the formulas of ``netalt.analytic.repulsion_terms`` written for speed
  (flat ``index_select`` gathers, 2-term dots written out), ~3x faster than that clear-but-slow
  test reference, so the ratio is not flattered;
* ``ref+VL``: the same, with its neighbour searches answered by its own ``NeighborCache``
  (the Verlet list netalt's ``Repulsion`` uses; bit-identical edges), so that ``ratio VL``
  compares everything but the search strategy.

Each size runs in a fresh subprocess (peak RSS from ``resource.getrusage``; tracemalloc cannot
see torch).  ``CPU ms`` is ``time.process_time`` per step (all threads of the process): on a
shared machine it is steadier than the wall clock, which is also shown as steps/s.

(b) Sweep throughput: ``B`` copies of the built-in ``swap2-weighted`` (``sweep.build_batch``)
run by ``simulate(..., record_edges=False)`` for ``--sweep-steps`` steps; scenario-steps/s.

    python benchmarks/scale.py [--sizes 100 1000 10000 100000] [--reps 5] [--threads 2] [--quick]
    python benchmarks/scale.py --stages 100000 --reps 5      # where the time of one step goes
"""
from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # benchmarks/_ref.py

GAMMA, DELTA, DT = 0.1, 0.5, 0.01


# ---------------------------------------------------------------------------- (a) one size
def _setup(n: int, seed: int = 0):
    import torch

    from netalt import HamiltonFilter, InputBounds, Network, QuadraticGoal, Repulsion, SingleIntegrator

    gen = torch.Generator().manual_seed(seed)
    L = math.sqrt(n * math.pi * DELTA**2 / 6)
    k = math.ceil(math.sqrt(n))
    a = L / k
    ij = torch.stack(torch.meshgrid(torch.arange(k), torch.arange(k), indexing="ij"), -1).reshape(-1, 2)
    ij = ij[torch.randperm(k * k, generator=gen)[:n]].to(torch.float64)
    x0 = ((ij + 0.5) * a + (torch.rand(n, 2, generator=gen, dtype=torch.float64) - 0.5) * 0.6 * a)[None]
    goals = torch.rand(n, 2, generator=gen, dtype=torch.float64) * L
    w = 1.0 + 9.0 * torch.rand(n, generator=gen, dtype=torch.float64)
    net = Network(SingleIntegrator(2), n=n, couplings=[Repulsion(GAMMA, DELTA)], certificate=QuadraticGoal(goals))
    # bounds_on="input": the bound on the filtered input, the problem the hand-derived reference
    # solves (the default "command" bounds u + u_N, a different QP with its own coupling sum).
    filt = HamiltonFilter(net, weights=w, dt=DT, bounds=InputBounds("norm", radius=1.0), solver="exact",
                          bounds_on="input")
    return net, filt, x0, goals, w


def _reference(net, filt, goals, w, cached: bool = False):
    """The hand-derived step: analytic terms, the shared rule/solver, analytic drift.

    ``cached``: the neighbour search goes through its own ``NeighborCache`` (the same Verlet
    list the netalt run uses), so that the ratio compares everything but the search."""
    import torch

    from _ref import repulsion_terms

    from netalt.cclf import scatter_nodes
    from netalt.neighbors import NeighborCache, radius_edges

    if cached:
        cache = NeighborCache(skin=0.25)

        def radius_edges(y, r):  # noqa: F811 - same answers, bit for bit
            return cache(y, r)
    from netalt.qp import solve
    from netalt.rule import rule_rows

    B, n = 1, net.n
    wB = w.expand(B, n)
    s1, s2 = net.certificate.gains(B, n)

    def xdot(x, u, e=None):
        e = radius_edges(x, DELTA) if e is None else e
        z = x.reshape(-1, 2).index_select(0, e.dst_flat) - x.reshape(-1, 2).index_select(0, e.src_flat)
        r2 = z[:, 0] * z[:, 0] + z[:, 1] * z[:, 1]
        return u + GAMMA * scatter_nodes(z / r2.unsqueeze(-1), e.dst_flat, B, n)

    def step(x, u_prev, integrator):
        e = radius_edges(x, DELTA)
        terms = repulsion_terms(x, goals, e, GAMMA)
        u_nom = filt.nominal(net, x, terms, 0.0)
        rows = rule_rows(terms, wB, s1, s2, u_prev=u_prev, u_nom=u_nom, dt=DT)
        res = solve(rows.H.reshape(n, 2, 2), rows.p.reshape(n, 2), rows.s.reshape(n), u_nom.reshape(n, 2),
                    bounds=filt.bounds, solver="exact")
        u = res.u.reshape(B, n, 2)
        if integrator == "euler":
            return x + DT * xdot(x, u, e), u
        k1 = xdot(x, u, e)
        k2 = xdot(x + 0.5 * DT * k1, u)
        k3 = xdot(x + 0.5 * DT * k2, u)
        k4 = xdot(x + DT * k3, u)
        return x + (DT / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4), u

    return step


def child(n: int, reps: int, threads: int, integrators: list[str]) -> dict:
    import torch

    torch.set_num_threads(threads)
    from netalt.integrators import INTEGRATORS

    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    net, filt, x0, goals, w = _setup(n)
    ref = _reference(net, filt, goals, w)
    ref_vl = _reference(net, filt, goals, w, cached=True)
    out = dict(n=n, threads=threads, reps=reps)

    def run(fn, label):
        x, u = x0.clone(), torch.zeros(1, n, 2, dtype=torch.float64)
        x, u = fn(x, u)  # warm-up step
        wall, cpu = [], []
        for _ in range(reps):
            t0, c0 = time.perf_counter(), time.process_time()
            x, u = fn(x, u)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        assert bool(torch.isfinite(x).all()), label
        out[label] = dict(wall=sorted(wall)[len(wall) // 2], cpu=sorted(cpu)[len(cpu) // 2],
                          cpu_mean=sum(cpu) / len(cpu))
        return x

    cache = net.couplings[0].neighbors
    for name in integrators:
        step_fn = INTEGRATORS[name]

        def ours(x, u, step_fn=step_fn):
            o = filt(x, u)
            return step_fn(net, x, o.u, DT), o.u

        if cache is not None:
            cache.clear()
            q0, b0 = cache.queries, cache.rebuilds
        xa = run(ours, f"netalt_{name}")
        if cache is not None:
            out[f"rebuilds_{name}"] = (cache.rebuilds - b0, cache.queries - q0)
        xb = run(lambda x, u, name=name: ref(x, u, name), f"ref_{name}")
        xc = run(lambda x, u, name=name: ref_vl(x, u, name), f"refvl_{name}")
        out[f"dev_{name}"] = max(float((xa - xb).abs().max()), float((xa - xc).abs().max()))
    out["edges"] = int(net.edges(x0)[0].num_edges)
    out["rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out["rss0_mb"] = rss0 / 1024
    return out


def stages(n: int, reps: int, threads: int) -> list[tuple[str, float]]:
    """Median CPU ms of each stage of one filter + Euler step at size ``n`` (Verlet-list
    queries without rebuilds: the trajectory is advanced between repetitions)."""
    import torch

    torch.set_num_threads(threads)
    from netalt.integrators import euler
    from netalt.qp import solve
    from netalt.qp._common import validate
    from netalt.qp._exact import solve_exact_problem
    from netalt.rule import rule_rows
    from netalt.terms import lie_terms

    net, filt, x0, goals, w = _setup(n)
    x, u = x0.clone(), torch.zeros(1, n, 2, dtype=torch.float64)
    o = filt(x, u)
    x, u = euler(net, x, o.u, DT), o.u
    s1, s2 = net.certificate.gains(1, n)
    wB = w.expand(1, n)
    T: dict[str, list[float]] = {}

    def t(name, fn):
        c = time.process_time()
        r = fn()
        T.setdefault(name, []).append(time.process_time() - c)
        return r

    for _ in range(reps):
        edges = t("edges (Verlet-list query)", lambda: net.edges(x))
        terms = t("lie_terms (autograd)", lambda: lie_terms(net, x, edges=edges))
        un = t("nominal (MinNormCLF)", lambda: filt.nominal(net, x, terms, 0.0))
        rows = t("rule_rows", lambda: rule_rows(terms, wB, s1, s2, u_prev=u, u_nom=un, dt=DT))
        args = (rows.H.reshape(n, 2, 2), rows.p.reshape(n, 2), rows.s.reshape(n), un.reshape(n, 2))
        P = t("qp: validate (incl. eigh convexify)", lambda: validate(*args, filt.bounds, None, None, 1e-9, 50))
        t("qp: exact solve proper", lambda: solve_exact_problem(P, 1e-9))
        res = t("qp.solve(solver='exact'), all of it", lambda: solve(*args, bounds=filt.bounds, solver="exact"))
        t("HamiltonFilter call, all of it", lambda: filt(x, u))
        uu = res.u.reshape(1, n, 2)
        x = t("euler step (xdot)", lambda: euler(net, x, uu, DT))
        u = uu
    return [(k, 1e3 * sorted(v)[len(v) // 2]) for k, v in T.items()]


# ---------------------------------------------------------------------------- (b) sweeps
def sweep(Bs: list[int], steps: int) -> list[dict]:
    import torch

    from netalt.scenarios import get_builtin
    from netalt.simulate import simulate
    from netalt.sweep import build_batch

    rows = []
    for B in Bs:
        spec = get_builtin("swap2-weighted")
        built, _ = build_batch([spec] * B)
        simulate(built.filter, built.x0, steps=1, integrator=built.integrator, record_edges=False, progress=False)
        t0, c0 = time.perf_counter(), time.process_time()
        traj = simulate(built.filter, built.x0, steps=steps, integrator=built.integrator, record_edges=False,
                        progress=False)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        assert traj.T == steps
        rows.append(dict(B=B, steps=steps, wall=wall, cpu=cpu, integrator=built.integrator,
                         n=built.net.n, rule=built.filter.rule.order))
    return rows


# ---------------------------------------------------------------------------- driver
def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 1_000, 10_000, 100_000])
    ap.add_argument("--reps", type=int, default=5, help="timed steps per pipeline (median), after one warm-up step")
    ap.add_argument("--threads", type=int, default=1, help="torch.set_num_threads in the benchmark processes")
    ap.add_argument("--integrators", nargs="+", default=["euler", "rk4"], choices=["euler", "rk4"])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 16, 256, 4096])
    ap.add_argument("--sweep-steps", type=int, default=20)
    ap.add_argument("--quick", action="store_true", help="sizes 100..10000, 2 reps, B up to 256, 5 sweep steps")
    ap.add_argument("--no-sweep", action="store_true")
    ap.add_argument("--stages", type=int, default=None, metavar="N",
                    help="only print the CPU time of each stage of one step at n = N (median of --reps)")
    ap.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.stages is not None:
        print(f"n = {args.stages}, {args.threads} threads, median CPU ms of {args.reps} steps, "
              f"load average {os.getloadavg()[0]:.1f}")
        print("| stage | CPU ms |\n|---|---|")
        for name, v in stages(args.stages, args.reps, args.threads):
            print(f"| {name} | {v:.1f} |")
        return
    if args.child is not None:
        print(json.dumps(child(args.child, args.reps, args.threads, args.integrators)))
        return
    if args.quick:
        args.sizes = [s for s in args.sizes if s <= 10_000] or [100, 1000]
        args.reps, args.sweep_steps = 2, 5
        args.batches = [b for b in args.batches if b <= 256]
    import torch

    print(f"torch {torch.__version__}, {args.threads} threads, float64 CPU, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.1f}; gamma={GAMMA}, delta={DELTA}, dt={DT}, |u| <= 1, exact solver")
    results = []
    for n in args.sizes:
        cmd = [sys.executable, os.path.abspath(__file__), "--child", str(n), "--reps", str(args.reps),
               "--threads", str(args.threads), "--integrators", *args.integrators]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode:
            print(proc.stderr, file=sys.stderr)
            raise SystemExit(f"size {n} failed")
        results.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    print("\n(a) one step = filter + integrator step; --reps consecutive steps of a trajectory after a warm-up step")
    print("    steps/s: 1 / median wall time; CPU ms: median process_time per step (mean in brackets, which")
    print("    includes the Verlet-list rebuild steps); ratio = netalt / ref median CPU time")
    hdr = (f"| {'n':>6} | {'edges':>7} | {'integr.':>7} | {'netalt steps/s':>14} | {'netalt CPU ms':>15} | "
           f"{'ref CPU ms':>15} | {'ratio':>5} | {'ref+VL CPU ms':>15} | {'ratio VL':>8} | {'searches':>8} | "
           f"{'peak RSS MB':>11} | {'KB/agent':>8} | {'max dx':>7} |")
    print(hdr)
    print("|" + "|".join("-" * (len(c)) for c in hdr.split("|")[1:-1]) + "|")

    def ms(t):
        return f"{1e3 * t['cpu']:.1f} ({1e3 * t['cpu_mean']:.0f})"

    for r in results:
        for name in args.integrators:
            a, b, c = r[f"netalt_{name}"], r[f"ref_{name}"], r[f"refvl_{name}"]
            reb = r.get(f"rebuilds_{name}")
            reb_s = f"{reb[0]}/{reb[1]}" if reb else "-"
            kb = (r["rss_mb"] - r["rss0_mb"]) * 1024 / r["n"]
            print(f"| {r['n']:>6} | {r['edges']:>7} | {name:>7} | {1 / a['wall']:>14.2f} | {ms(a):>15} | "
                  f"{ms(b):>15} | {a['cpu'] / b['cpu']:>5.2f} | {ms(c):>15} | {a['cpu'] / c['cpu']:>8.2f} | "
                  f"{reb_s:>8} | {r['rss_mb']:>11.0f} | {kb:>8.2f} | {r[f'dev_{name}']:>7.1e} |")
    print("    ref = radius_edges afresh at every evaluation; ref+VL = the same with its own Verlet list")
    print("    searches = full neighbour searches / edge queries of the netalt run (Verlet list);")
    print("    peak RSS = ru_maxrss of the size's process; KB/agent = (peak RSS - RSS after importing torch) / n;")
    print("    max dx = largest state difference netalt vs ref (either) after the same number of steps")
    if args.no_sweep:
        return
    torch.set_num_threads(args.threads)
    rows = sweep(args.batches, args.sweep_steps)
    print(f"\n(b) sweep throughput: B x swap2-weighted (n = {rows[0]['n']}, {rows[0]['rule']}-order rule, "
          f"{rows[0]['integrator']}), simulate(record_edges=False), {args.sweep_steps} steps")
    hdr = f"| {'B':>5} | {'wall s':>7} | {'CPU s':>7} | {'scenario-steps/s':>16} | {'ms/step':>8} |"
    print(hdr)
    print("|" + "|".join("-" * (len(c)) for c in hdr.split("|")[1:-1]) + "|")
    for r in rows:
        print(f"| {r['B']:>5} | {r['wall']:>7.2f} | {r['cpu']:>7.2f} | {r['B'] * r['steps'] / r['wall']:>16.0f} | "
              f"{1e3 * r['wall'] / r['steps']:>8.1f} |")


if __name__ == "__main__":
    main()
