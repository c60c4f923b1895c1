"""Any dynamics at the single integrators' speed? One step for four agent types at three team sizes.

Run:  .venv/bin/python benchmarks/general.py [--sizes 8 512 4096] [--threads 1] [--steps 5]
      [--readme] [--stages] [--reps 5] [--solver qpth] [--terms] [--kinds single_integrator unicycle ...]

Teams of ``n`` agents spread uniformly at about three neighbours each (``Repulsion(0.1, 0.5)``),
random goals, the paper's rule (default ``RuleOptions``), the solver ``--solver`` (default ``auto``), no
bounds, RK4, ``dt = 0.01``: single integrators, unicycles (``QuadraticGoal`` on the look-ahead
point), double integrators (``LookaheadGoal``) and the README's state-dependent agent
``SlowInTheMud`` (``x' = (1 + 0.5 sin x_0) u``). For each: milliseconds per ``simulate`` step
(median over ``--steps`` steps of one run, after one warm-up step; every recorder on), the solver that answered (agent-step
counts, and with ``--solver qpth`` the agent-steps whose qpth answer failed its certificate and
got the exact one), batched qpth calls and most interior-point iterations per step, and the ratio to the
single-integrator step at the same ``n`` (all with ``--threads`` torch threads, in one process).
The same median in process CPU time (``time.process_time``) and its ratio are printed beside
the wall clock: on a machine shared with other jobs they are the steadier of the two.
``--readme`` also times the README's "Your own dynamics" block as written (default threads, a
fresh interpreter). A run that the health monitor cut is marked "(run cut)" and its reason is
printed under the table. The header names the commit and the 1-minute load average (printed
again at the end).

``--stages`` adds a second table: where one step's time goes, per stage, on the state after
the first step (process CPU time, median of ``--reps`` calls of each stage on its own, the
stage's inputs computed once beforehand): ``lie_terms``, the nominal controller, ``rule_rows``,
``qp.solve`` on the step's rows, the induced command, one RK4 step (four drift evaluations, each
with its own neighbour search) and the whole filter call (edges, terms, nominal, rows, QP);
``rest`` = filter - qp.solve + rk4, the step without the QP, and its ratio to the single
integrators' (recorders not included). ``--terms`` prints only ``lie_terms`` and one ``xdot``
(edges fixed) at the start state, per agent type (for A/B runs of two trees).
"""
from __future__ import annotations

import argparse
import math
import os
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

import netalt
from netalt import (Agent, DoubleIntegrator, HamiltonFilter, LookaheadGoal, Network, QuadraticGoal, Repulsion,
                    SingleIntegrator, Unicycle, simulate)
from netalt.integrators import rk4
from netalt.qp import solve
from netalt.qp.types import FALLBACK_EXACT, SOLVER_NAMES
from netalt.recorders import Recorder
from netalt.rule import rule_rows
from netalt.simulate import SimulationError
from netalt.step import take_step
from netalt.terms import lie_terms

ROOT = Path(__file__).resolve().parent.parent
#: The checkout of the netalt being measured (PYTHONPATH may point at another one than this script's).
LIB = Path(netalt.__file__).resolve().parent.parent


class SlowInTheMud(Agent):
    """The README's agent: ``x' = (1 + 0.5 sin x_0) u``, a planar integrator whose gain depends on the state."""

    state_dim = input_dim = output_dim = 2

    def f(self, x):
        return torch.zeros_like(x)

    def g(self, x):
        gain = 1.0 + 0.5 * torch.sin(x[:, 0])
        return gain[:, None, None] * torch.eye(2, dtype=x.dtype).expand(x.shape[0], 2, 2)


def team(kind: str, n: int, seed: int = 0, solver: str = "auto"):
    """``(filter, x0)`` for ``n`` agents of ``kind`` at about three neighbours each."""
    g = torch.Generator().manual_seed(seed)
    side = math.sqrt(n * math.pi * 0.5**2 / 3.0)
    pos = torch.rand(n, 2, generator=g, dtype=torch.float64) * side
    goals = torch.rand(n, 2, generator=g, dtype=torch.float64) * side
    if kind == "unicycle":
        agent, cert = Unicycle(0.1), QuadraticGoal(goals)
        x0 = torch.cat([pos, 2 * math.pi * torch.rand(n, 1, generator=g, dtype=torch.float64)], -1)
    elif kind == "double_integrator":
        agent, cert = DoubleIntegrator(), LookaheadGoal(goals, tau=0.5)
        x0 = torch.cat([pos, torch.zeros(n, 2, dtype=torch.float64)], -1)
    else:
        agent = SingleIntegrator() if kind == "single_integrator" else SlowInTheMud()
        cert, x0 = QuadraticGoal(goals), pos
    net = Network(agent, n=n, couplings=[Repulsion(0.1, 0.5)], certificate=cert)
    return HamiltonFilter(net, weights=torch.ones(n, dtype=torch.float64), dt=0.01, solver=solver), x0


class StepClock(Recorder):
    """Wall time of every step (between consecutive recorder calls) and the QP statistics."""

    def __init__(self):
        self.t, self.cpu, self.calls, self.iters = [], [], [], []

    def start(self, run):
        self.t.append(time.perf_counter())
        self.cpu.append(time.process_time())

    def step(self, k, s):
        self.t.append(time.perf_counter())
        self.cpu.append(time.process_time())
        self.calls.append(s.out.qp.qpth_calls)
        self.iters.append(s.out.qp.iterations)


def measure(kind: str, n: int, steps: int, solver: str = "auto") -> dict:
    """One row: a run of ``steps + 1`` steps; a run that fails is reported with its reason (NaN
    times if it did not get past its first step)."""
    filt, x0 = team(kind, n, solver=solver)
    clock = StepClock()
    try:
        traj = simulate(filt, x0, steps=steps + 1, record_edges=False, progress=False, recorders=[clock])
    except SimulationError as exc:
        traj = exc.trajectory
    dts = [b - a for a, b in zip(clock.t[:-1], clock.t[1:])][1:]  # the first step warms caches up
    cpus = [b - a for a, b in zip(clock.cpu[:-1], clock.cpu[1:])][1:]
    codes = traj.steps.get("solver")
    solver = {name: 0 if codes is None else int((codes[1:] == code).sum()) for code, name in SOLVER_NAMES.items()}
    # agent-steps whose qpth answer failed its certificate and got the exact answer instead
    fb = traj.steps.get("fallback")
    solver["qpth fallback to exact"] = 0 if fb is None else int((fb[1:] == FALLBACK_EXACT).sum())
    med = (lambda v: 1e3 * statistics.median(v)) if dts else (lambda v: math.nan)
    return {"ms": med(dts), "cpu": med(cpus), "solver": solver, "qpth_calls": max(clock.calls[1:], default=0),
            "iters": max(clock.iters[1:], default=0), "cut": bool(traj.cut), "reason": traj.cut_reason}


STAGES = ("lie_terms", "nominal", "rule_rows", "qp.solve", "induced", "rk4", "filter")


def _cpu_ms(fn, reps: int, prep=None) -> float:
    """Median process CPU time of ``reps`` calls of ``fn`` after one warm-up call, in ms;
    ``prep()`` runs (untimed) before each call."""
    fn()
    ts = []
    for _ in range(reps):
        if prep is not None:
            prep()
        t0 = time.process_time()
        fn()
        ts.append(time.process_time() - t0)
    return 1e3 * statistics.median(ts)


def stages(kind: str, n: int, reps: int, names=STAGES) -> dict:
    """CPU ms of each of :data:`STAGES` on the state after one step of the benchmark's team."""
    filt, x0 = team(kind, n)
    net, dt, m = filt.net, filt.dt, filt.net.m
    x, u0 = x0.unsqueeze(0), torch.zeros(1, n, m, dtype=x0.dtype)
    first = take_step(filt, x, u0, 0, 0.0, integrate=rk4)
    x, up, t = first.x_new, first.out.u, dt
    edges = net.edges(x)
    terms = lie_terms(net, x, edges=edges)
    u_nom = filt.nominal(net, x, terms, t)
    w = filt.weights(t, 1, n, dtype=x.dtype, device=x.device)
    s1, s2 = net.certificate.gains(1, n, dtype=x.dtype, device=x.device)
    rows = rule_rows(terms, w, s1, s2, u_prev=up, u_nom=u_nom, dt=dt, options=filt.rule)
    calls = {
        "lie_terms": lambda: lie_terms(net, x, edges=edges),
        "nominal": lambda: filt.nominal(net, x, terms, t),
        "rule_rows": lambda: rule_rows(terms, w, s1, s2, u_prev=up, u_nom=u_nom, dt=dt, options=filt.rule),
        "qp.solve": lambda: solve(rows.H.reshape(n, m, m), rows.p.reshape(n, m), rows.s.reshape(n),
                                  u_nom.reshape(n, m), bounds=filt.bounds, solver=filt.solver),
        "induced": lambda: net.induced_input(x, edges),
        "rk4": lambda: rk4(net, x, up, dt),
        "filter": lambda: filt(x, up, t),
    }
    # Every call starts from the neighbour cache at x (the RK4 stages move it to other states),
    # as the filter call of a step does: its search at x is the previous step's last one.
    out = {name: math.nan for name in STAGES}
    for name in names:
        try:
            out[name] = _cpu_ms(calls[name], reps, prep=lambda: net.edges(x))
        except RuntimeError as exc:  # a stage that fails (e.g. an integrator giving up) is reported, not fatal
            print(f"stage {name} of {kind} n={n} failed: {exc}", flush=True)
            out[name] = math.nan
    return out


def terms_table(sizes, reps: int) -> None:
    """CPU ms of ``lie_terms`` and of one ``xdot`` (edges fixed) at the start state, per agent type."""
    print(f"\nCPU ms at the start state, edges fixed (median of {reps} calls each):")
    print("| agents | n | lie_terms | xdot |")
    print("|---|---|---|---|")
    for n in sizes:
        for kind in KINDS:
            filt, x0 = team(kind, n)
            net, x = filt.net, x0.unsqueeze(0)
            edges = net.edges(x)
            u = torch.randn(1, n, net.m, dtype=x.dtype, generator=torch.Generator().manual_seed(0))
            lt = _cpu_ms(lambda: lie_terms(net, x, edges=edges), reps)
            xd = _cpu_ms(lambda: net.xdot(x, u, edges), reps)
            print(f"| {kind} | {n} | {lt:.3f} | {xd:.3f} |", flush=True)


def load_average() -> str:
    try:
        return "%.2f %.2f %.2f" % os.getloadavg()
    except (AttributeError, OSError):
        return "unknown"


def commit() -> str:
    """The short commit of the netalt checkout being measured, with ``+changes`` when its tracked
    files differ from it."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=LIB,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, cwd=LIB, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+changes" if dirty else "")


def readme_block_seconds() -> float:
    """Wall time of the README's "Your own dynamics" block in a fresh interpreter, default threads."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text[text.index("## Your own dynamics"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    wrapped = "import time\n_t0 = time.perf_counter()\n" + code + "\nprint('SECONDS', time.perf_counter() - _t0)\n"
    r = subprocess.run([sys.executable, "-c", wrapped], capture_output=True, text=True, cwd=ROOT, check=True)
    return float(r.stdout.split("SECONDS")[-1])


KINDS = ("single_integrator", "unicycle", "double_integrator", "slow_in_the_mud")


def step_table(sizes, steps: int, solver: str = "auto", kinds=KINDS) -> list[str]:
    """Print the ms-per-step table; return the cut reasons of the runs that were cut."""
    print("| agents | n | ms / step | CPU ms / step | solver (agent-steps) | qpth calls / step | IP iterations (max) "
          "| ratio to single integrators (wall) | ratio (CPU) |")
    print("|---|---|---|---|---|---|---|---|---|")
    cuts = []
    for n in sizes:
        base = None
        for kind in kinds:
            r = measure(kind, n, steps, solver)
            base = (r["ms"], r["cpu"]) if kind == "single_integrator" else base
            used = ", ".join(f"{k} {v}" for k, v in r["solver"].items() if v)
            ratio = (f"{r['ms'] / base[0]:.2f} | {r['cpu'] / base[1]:.2f}" if base else "- | -")
            print(f"| {kind} | {n} | {r['ms']:.1f} | {r['cpu']:.1f} | {used} | {r['qpth_calls']} | {r['iters']} "
                  f"| {ratio} |"
                  + (" (run cut)" if r["cut"] else ""), flush=True)
            if r["cut"]:
                cuts.append(f"{kind} n={n}: {r['reason']}")
    return cuts


def stage_table(sizes, reps: int, kinds=KINDS, names=STAGES) -> None:
    """Print :data:`STAGES` per agent type; ``rest`` is the step without the QP (filter - qp.solve
    + rk4) and ``rest ratio`` its ratio to the single integrators' (what the solver does not decide)."""
    print(f"\nCPU ms per stage on the state after the first step (median of {reps} calls each):")
    print("| agents | n | " + " | ".join(STAGES) + " | rest | rest ratio |")
    print("|---|---|" + "---|" * (len(STAGES) + 2))
    for n in sizes:
        base = None
        for kind in kinds:
            try:
                r = stages(kind, n, reps, names)
            except RuntimeError as exc:  # the first step itself failed
                print(f"| {kind} | {n} | failed: {exc} |", flush=True)
                continue
            rest = r["filter"] - r["qp.solve"] + r["rk4"]
            base = rest if kind == "single_integrator" else base
            ratio = rest / base if base else math.nan
            print(f"| {kind} | {n} | " + " | ".join(f"{r[k]:.2f}" for k in STAGES) + f" | {rest:.2f} | {ratio:.2f} |",
                  flush=True)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="*", default=[8, 512, 4096])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--readme", action="store_true", help="also time the README's custom-dynamics block")
    ap.add_argument("--stages", action="store_true", help="also print the per-stage CPU time table")
    ap.add_argument("--reps", type=int, default=5, help="calls per stage for --stages and --terms")
    ap.add_argument("--solver", default="auto", help="the filter's QP solver (a key of netalt.qp.SOLVERS)")
    ap.add_argument("--terms", action="store_true", help="only the lie_terms / xdot table (no runs)")
    ap.add_argument("--only-stages", nargs="*", default=list(STAGES), choices=STAGES,
                    help="with --stages: time only these stages (the others print nan)")
    ap.add_argument("--no-runs", action="store_true", help="skip the simulate table (with --stages)")
    ap.add_argument("--kinds", nargs="*", default=list(KINDS), choices=KINDS,
                    help="agent types to run (ratios need single_integrator first)")
    a = ap.parse_args(argv)
    default_threads = torch.get_num_threads()
    torch.set_num_threads(a.threads)
    print(f"netalt {commit()}, torch {torch.__version__}, {a.threads} thread(s), load average {load_average()}; "
          f"median ms per simulate step over {a.steps} steps (RK4, dt 0.01), solver {a.solver!r}")
    if a.terms:
        terms_table(a.sizes, a.reps)
        torch.set_num_threads(default_threads)
        return
    cuts = [] if a.no_runs else step_table(a.sizes, a.steps, a.solver, tuple(a.kinds))
    for c in cuts:
        print(f"cut: {c}")
    if a.stages:
        stage_table(a.sizes, a.reps, tuple(a.kinds), tuple(a.only_stages))
    torch.set_num_threads(default_threads)
    if a.readme:
        print(f"README custom block: {readme_block_seconds():.2f} s (fresh interpreter, torch's default threads)")
    print(f"load average at the end: {load_average()}")


if __name__ == "__main__":
    main()
