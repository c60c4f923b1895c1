#!/usr/bin/env python
"""Fuzz campaign for netalt: random teams, couplings, weights, gains, rule options, bounds
and states (incl. near-coincident agents and agents exactly on their goals), a few steps of
:func:`netalt.simulate`, and the invariants every run must satisfy.

    .venv/bin/python scripts/fuzz.py --minutes 10            # campaign, seeds 0, 1, 2, ...
    .venv/bin/python scripts/fuzz.py --minutes 10 --workers 2 --start 100000
    .venv/bin/python scripts/fuzz.py --case 1234 -v          # reproduce one case (prints it)

A case is a JSON-ready dict of parameters drawn by a "picker": :class:`RngPick` (a numpy
generator seeded with the case's seed, used here) or :class:`HypPick` (hypothesis draws,
used by ``tests/test_fuzz.py`` so that failures shrink). :func:`run_case` builds the case
(directly through the Python API, or through :func:`netalt.scenarios.build` from a scenario
dict), simulates it and returns the list of violated invariants (empty = pass):

* construction may raise only ``ValueError`` (incl. ``ScenarioError``), and the generator
  only makes valid inputs, so any rejection is reported too (``rejected``);
* ``simulate`` raises nothing;
* x, u, phi2, rule_lhs, sum_w_phi2 are finite unless the run is ``cut`` with a reason;
* wherever an agent's rule is feasible and solved without fallback, the rule holds at the
  applied input: ``rule_lhs <= RULE_RTOL * (1 + |u^T H u| + |p.u| + |s|)`` with the rows
  rebuilt at that very step (a recording subclass of HamiltonFilter);
* the applied input is in U (box / ball, to 1e-9 relative);
* fallback codes are in {0,1,2,3}, ``fallback == 1`` implies ``feasible == False``;
* Theorem 1 (``traj.steps['consistency_violation'].sum() == 0``), which simulate checks on
  steps where the graph is undirected and every rule was feasible and solved;
* optionally (``--determinism P``) a second run of the same case is bit-identical.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import traceback

import networkx as nx
import numpy as np
import torch

import netalt
from netalt import (Formation, GoToGoal, HamiltonFilter, InputBounds, MinNormCLF, Network, QuadraticGoal,
                    Repulsion, RuleOptions, SingleIntegrator, Unicycle, simulate)
from netalt.scenarios import ScenarioError, build as build_spec

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import fuzz_invariants  # noqa: E402  (the second campaign's invariants, scripts/fuzz_invariants.py)

DT = torch.float64
#: relative tolerance of the rule at the applied input (solver tol is 1e-9 absolute)
RULE_RTOL = 1e-9
#: relative tolerance of the input bounds. (netalt.qp used to round bounds given as Python
#: numbers/lists to float32, so inputs left U by ~3e-8 relative; fixed, see
#: tests/test_fuzz.py::test_fuzz_finding_bounds_are_not_rounded_to_float32.)
BOUNDS_RTOL = 1e-9
#: fields that must be finite in an uncut run
FINITE_FIELDS = ("u", "phi2", "rule_lhs", "sum_w_phi2")


# ----------------------------------------------------------------------------- pickers
class RngPick:
    """Draws from a seeded numpy generator (the campaign)."""

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)

    def integer(self, lo: int, hi: int) -> int:  # inclusive
        return int(self.rng.integers(lo, hi + 1))

    def uniform(self, lo: float, hi: float) -> float:
        return float(self.rng.uniform(lo, hi))

    def log_uniform(self, lo: float, hi: float) -> float:
        return float(10 ** self.rng.uniform(math.log10(lo), math.log10(hi)))

    def choice(self, options):
        return options[int(self.rng.integers(len(options)))]

    def boolean(self, p: float = 0.5) -> bool:
        return bool(self.rng.random() < p)

    def permutation(self, n: int) -> list:
        return [int(v) for v in self.rng.permutation(n)]


class HypPick:
    """Draws through hypothesis' ``data.draw`` (the pytest property test; shrinks)."""

    def __init__(self, data):
        from hypothesis import strategies as st

        self.data, self.st = data, st

    def integer(self, lo, hi):
        return self.data.draw(self.st.integers(lo, hi))

    def uniform(self, lo, hi):
        return self.data.draw(self.st.floats(lo, hi, allow_nan=False, allow_infinity=False))

    def log_uniform(self, lo, hi):
        e = self.data.draw(self.st.floats(math.log10(lo), math.log10(hi), allow_nan=False))
        return float(min(max(10 ** e, lo), hi))

    def choice(self, options):
        return self.data.draw(self.st.sampled_from(list(options)))

    def boolean(self, p: float = 0.5):
        return self.data.draw(self.st.booleans())

    def permutation(self, n):
        return self.data.draw(self.st.permutations(list(range(n))))


# ----------------------------------------------------------------------------- case drawing
def draw_case(pick, *, max_n: int = 12, max_steps: int = 4, allow_qpth: bool = True) -> dict:
    """A random, valid case as a JSON-ready dict."""
    team = pick.choice(["si", "uni", "mixed"])
    n = pick.integer(1, max_n)
    if team == "mixed" and n < 2:
        team = "si"
    n_si = {"si": n, "uni": 0}.get(team) if team != "mixed" else pick.integer(1, n - 1)
    lookahead = pick.uniform(0.05, 0.5)
    d = 2 if team == "si" else 3

    couplings = []
    for _ in range(pick.integer(0, 2)):
        if pick.boolean():
            couplings.append(dict(type="repulsion", gamma=pick.log_uniform(1e-3, 2.0), delta=pick.uniform(0.05, 2.0),
                                  cutoff=pick.choice(["hard", "smooth"]),
                                  eps=pick.choice([0.0, 0.0, 1e-6, pick.uniform(0.0, 0.1)])))
        else:
            directed = pick.boolean()
            pairs = []
            for _ in range(pick.integer(0, 2 * n)):
                a, b = pick.integer(0, n - 1), pick.integer(0, n - 1)
                if a != b:
                    pairs.append([a, b])
            couplings.append(dict(type="formation", directed=directed, edges=pairs, gain=pick.log_uniform(0.05, 5.0),
                                  offsets=[[pick.uniform(-2, 2), pick.uniform(-2, 2)] for _ in range(n)],
                                  nodelist=pick.permutation(n), labels=pick.boolean()))

    wmode = pick.choice(["loguniform", "loguniform", "extreme", "equal"])
    if wmode == "equal":
        weights = [pick.log_uniform(1e-6, 1e6)] * n
    else:
        weights = [pick.log_uniform(1e-6, 1e6) for _ in range(n)]
        if wmode == "extreme" and n >= 2:  # a ratio of exactly 1e12
            i, j = pick.integer(0, n - 1), pick.integer(0, n - 1)
            if i != j:
                weights[i], weights[j] = 1e-6, 1e6

    def gain():
        return pick.choice([0.0, 5.0, pick.uniform(0.0, 5.0), pick.uniform(0.0, 5.0)])

    per_agent = pick.boolean(0.3)
    sigma1 = [gain() for _ in range(n)] if per_agent else gain()
    sigma2 = [gain() for _ in range(n)] if per_agent else gain()

    if pick.boolean():  # the paper's rule (the one Theorem 1 is about) half of the time
        rule = dict(enabled=True, order="second", quadratic=True, rate="backward", accounting="out")
    else:
        rule = dict(enabled=pick.choice([True, True, True, False]), order=pick.choice(["second", "first"]),
                    quadratic=pick.boolean(), rate=pick.choice(["backward", "nominal"]),
                    accounting=pick.choice(["out", "in_out", "in"]))
    kind = pick.choice(["none", "box", "norm"])
    bounds = dict(kind=kind)
    if kind == "box":
        bounds["lower"] = [pick.choice([0.0, -pick.log_uniform(1e-3, 5.0)]) for _ in range(2)]
        bounds["upper"] = [pick.choice([0.0, pick.log_uniform(1e-3, 5.0)]) for _ in range(2)]
    elif kind == "norm":
        bounds["radius"] = pick.log_uniform(1e-3, 5.0)

    # 'exact' needs H = h I: single integrators only (unicycles raise a ValueError at step 0)
    solvers = ["auto", "auto", "auto"] + (["exact"] if team == "si" else []) + (["qpth"] if allow_qpth else [])
    solver = pick.choice(solvers)
    nominal = pick.choice([dict(type="clf"), dict(type="goto", gain=pick.log_uniform(0.1, 5.0), vmax=pick.log_uniform(0.1, 5.0))])

    scale = pick.log_uniform(0.05, 3.0)
    x0 = [[pick.uniform(-scale, scale), pick.uniform(-scale, scale)] + ([pick.uniform(-math.pi, math.pi)] if d == 3 else [])
          for _ in range(n)]
    goals = [[pick.uniform(-scale, scale), pick.uniform(-scale, scale)] for _ in range(n)]
    near = []  # (agent, other, offset): agent's output placed at other's output + offset
    for _ in range(pick.integer(0, 2) if n >= 2 else 0):
        i, j = pick.integer(0, n - 1), pick.integer(0, n - 1)
        if i != j:
            near.append([i, j, pick.choice([0.0, 1e-15, 1e-12, 1e-9, 1e-6, 1e-3])])
    on_goal = sorted({pick.integer(0, n - 1) for _ in range(pick.integer(0, 2))})

    return dict(
        team=team, n=n, n_si=n_si, lookahead=lookahead, couplings=couplings, weights=weights,
        sigma1=sigma1, sigma2=sigma2, rule=rule, bounds=bounds, solver=solver,
        objective=pick.choice(["track", "min_norm"]), nominal=nominal, x0=x0, goals=goals, near=near,
        on_goal=on_goal, dt=pick.uniform(1e-3, 0.05), steps=pick.integer(1, max_steps),
        integrator=pick.choice(["rk4", "euler"]), batch2=pick.boolean(0.15), via_spec=pick.boolean(0.3),
    )


# ----------------------------------------------------------------------------- building
def _agents(case):
    n, n_si = case["n"], case["n_si"]
    uni = Unicycle(case["lookahead"])
    if case["team"] == "si":
        return SingleIntegrator(), [("single_integrator", n)]
    if case["team"] == "uni":
        return uni, [("unicycle", n)]
    return [(SingleIntegrator(), n_si), (uni, n - n_si)], [("single_integrator", n_si), ("unicycle", n - n_si)]


def _states(case) -> tuple[np.ndarray, np.ndarray]:
    """x0 (n, d) and goals (n, 2) after placing near-coincident and on-goal agents."""
    agents, _ = _agents(case)
    n = case["n"]
    x0 = np.array(case["x0"], dtype=np.float64)
    goals = np.array(case["goals"], dtype=np.float64)
    probe = Network(agents, n=n if not isinstance(agents, list) else None, certificate=QuadraticGoal(goals))
    y = probe.output(torch.as_tensor(x0).unsqueeze(0))[0].numpy()
    for i, j, off in case["near"]:
        # move agent i so that its output is at agent j's output + (off, 0)
        x0[i, :2] += (y[j] + np.array([off, 0.0])) - y[i]
        y = probe.output(torch.as_tensor(x0).unsqueeze(0))[0].numpy()
    for i in case["on_goal"]:
        goals[i] = y[i]
    return x0, goals


def _bounds(case) -> InputBounds:
    b = case["bounds"]
    return InputBounds(**{k: v for k, v in b.items()})


def _coupling(c, n):
    if c["type"] == "repulsion":
        return Repulsion(c["gamma"], c["delta"], cutoff=c["cutoff"], eps=c["eps"])
    G = nx.DiGraph() if c["directed"] else nx.Graph()
    label = (lambda k: f"agent-{k}") if c["labels"] else (lambda k: k)
    # graph node of agent k is label(nodelist[k]); add nodes in a shuffled order on purpose
    node_of = [label(v) for v in c["nodelist"]]
    G.add_nodes_from(reversed(node_of))
    G.add_edges_from((node_of[a], node_of[b]) for a, b in c["edges"])
    return Formation(G, c["offsets"], nodelist=node_of, gain=c["gain"])


def build_case(case):
    """(filter, x0 (B, n, d)) for a case; raises ValueError/ScenarioError on bad input."""
    x0, goals = _states(case)
    n = case["n"]
    if case["via_spec"] and not isinstance(case["sigma1"], list) and not isinstance(case["sigma2"], list):
        _, groups = _agents(case)
        couplings = []
        for c in case["couplings"]:
            if c["type"] == "repulsion":
                couplings.append({k: c[k] for k in ("type", "gamma", "delta", "cutoff", "eps")})
            else:  # the spec's formation uses agent indices as nodes
                couplings.append(dict(type="formation", gain=c["gain"], offsets=c["offsets"], edges=c["edges"],
                                      directed=c["directed"]))
        agents = dict(initial=x0.tolist(), goals=goals.tolist(), weights=case["weights"], lookahead=case["lookahead"])
        if len(groups) == 1:
            agents["type"] = groups[0][0]
        else:
            agents["groups"] = [dict(type=t, count=k) for t, k in groups]
        spec = dict(dt=case["dt"], steps=case["steps"], integrator=case["integrator"], solver=case["solver"],
                    objective=case["objective"], agents=agents,
                    certificate=dict(type="quadratic", sigma1=case["sigma1"], sigma2=case["sigma2"]),
                    couplings=couplings, rule=case["rule"], nominal=case["nominal"], bounds=case["bounds"])
        b = build_spec(spec)
        filt, x = b.filter, b.x0
    else:
        agents, _ = _agents(case)
        cert = QuadraticGoal(goals, sigma1=case["sigma1"], sigma2=case["sigma2"])
        net = Network(agents, n=n if not isinstance(agents, list) else None,
                      couplings=[_coupling(c, n) for c in case["couplings"]], certificate=cert)
        nom = case["nominal"]
        nominal = MinNormCLF() if nom["type"] == "clf" else GoToGoal(gain=nom["gain"], vmax=nom["vmax"])
        filt = HamiltonFilter(net, weights=case["weights"], dt=case["dt"], rule=RuleOptions(**case["rule"]),
                              nominal=nominal, bounds=_bounds(case), solver=case["solver"], objective=case["objective"])
        x = torch.as_tensor(x0, dtype=DT).unsqueeze(0)
    if case["batch2"]:  # a second scenario: the same team, mirrored states
        x2 = x.clone()
        x2[..., :2] = -x2[..., :2]
        x = torch.cat([x, x2], 0)
    return filt, x


class RecordingFilter(HamiltonFilter):
    """A HamiltonFilter that keeps each call's rule scale ``1 + |u^T H u| + |p.u| + |s|``."""

    def __init__(self, inner: HamiltonFilter):
        self.__dict__.update(inner.__dict__)
        self.scales = []
        self.last = None

    def __call__(self, x, u_prev, t=0.0, *, create_graph=False):
        out = super().__call__(x, u_prev, t, create_graph=create_graph)
        r, u = out.rows, out.u
        quad = torch.einsum("bnk,bnkl,bnl->bn", u, r.H, u).abs()
        self.scales.append((1.0 + quad + (r.p * u).sum(-1).abs() + r.s.abs()).detach().numpy().copy())
        if out.qp is not None:  # the last call's QP, for the cross-check against Clarabel
            B, n, m = u.shape
            target = out.u_nom if self.objective == "track" else torch.zeros_like(out.u_nom)
            # In command mode the QP's variable is the command v = u + c and U bounds v (c = u_N).
            c = self.net.induced_input(x, out.edges) if self.bounds_on == "command" else None
            c = torch.zeros_like(u) if c is None else c * self.net.input_mask().to(u.dtype)
            self.last = {k: v.detach().reshape(B * n, *v.shape[2:]).numpy().copy() for k, v in dict(
                H=r.H, p=r.p, s=r.s, target=target, u=u, c=c).items()}
            self.last.update(feasible=out.qp.feasible.reshape(-1).numpy().copy(),
                             fallback=out.qp.fallback.reshape(-1).numpy().copy())
        return out


# ----------------------------------------------------------------------------- checking
def check_traj(case, filt: RecordingFilter, traj, *, bounds_rtol: float = BOUNDS_RTOL) -> list[str]:
    """The violated invariants of one run (empty = pass)."""
    errs = []
    s = traj.steps
    T = traj.T
    if traj.cut and not traj.cut_reason:
        errs.append("cut without a reason")
    if not traj.cut:
        if T != case["steps"]:
            errs.append(f"uncut run has {T} steps, expected {case['steps']}")
        if not np.isfinite(traj.x).all():
            errs.append("non-finite x in an uncut run")
        for k in FINITE_FIELDS:
            if not np.isfinite(s[k]).all():
                idx = np.argwhere(~np.isfinite(s[k]))[0].tolist()
                errs.append(f"non-finite {k} at {idx} in an uncut run")
    else:
        # every kept step must still be finite (the non-finite step is not recorded)
        if not np.isfinite(traj.x).all():
            errs.append(f"non-finite x kept in a cut run ({traj.cut_reason})")
    if T == 0:
        return errs
    fb, feas = s["fallback"], s["feasible"].astype(bool)
    if not np.isin(fb, [0, 1, 2, 3]).all():
        errs.append(f"unknown fallback codes {sorted(set(np.unique(fb).tolist()) - {0, 1, 2, 3})}")
    if (feas[fb == 1]).any():
        errs.append("fallback == 1 (infeasible) but feasible == True")
    if filt.rule.enabled:
        scale = np.stack(filt.scales[:T])
        # feasible => the rule holds, whatever the fallback (2: exact answer; 3: the violation
        # minimiser, which meets the rule when feasible; docs/solvers.md)
        lhs = s["rule_lhs"]
        ratio = np.where(feas, lhs / scale, -np.inf)
        if (ratio > RULE_RTOL).any():
            k, b, i = np.argwhere(ratio > RULE_RTOL)[0].tolist()
            errs.append(f"rule violated at step {k}, scenario {b}, agent {i}: rule_lhs={lhs[k, b, i]:.3e}, "
                        f"scale={scale[k, b, i]:.3e} (ratio {ratio[k, b, i]:.3e} > {RULE_RTOL}), "
                        f"solver={s['solver'][k, b, i]}, fallback={fb[k, b, i]}")
        if (s["solver"] < 0).any():
            errs.append("rule enabled but solver code -1 recorded")
    # bounds: on what the filter bounds, the total command u + u_N by default (bounds_on)
    u = s["command"] if filt.bounds_on == "command" else s["u"]
    bd = case["bounds"]
    if bd["kind"] == "box":
        lo, hi = np.array(bd["lower"]), np.array(bd["upper"])
        tol = bounds_rtol * (1 + np.abs(lo) + np.abs(hi))
        if ((u < lo - tol) | (u > hi + tol)).any():
            errs.append(f"input outside the box: max excess {max((lo - u).max(), (u - hi).max()):.3e}")
    elif bd["kind"] == "norm":
        r = bd["radius"]
        un = np.linalg.norm(u, axis=-1)
        if (un > r * (1 + bounds_rtol) + 1e-12).any():
            errs.append(f"input outside the ball: |u| = {un.max():.6g} > radius {r}")
    nv = int(s["consistency_violation"].sum())
    if nv:
        k = int(np.argwhere(s["consistency_violation"])[0][0])
        errs.append(f"Theorem 1 violated on {nv} (step, scenario) pairs, first at step {k}: "
                    f"sum_w_phi2={s['sum_w_phi2'][k].tolist()}")
    return errs


def run_case(case, *, determinism: bool = False, bounds_rtol: float = BOUNDS_RTOL) -> dict:
    """Build, simulate, check. Returns {'status': 'pass'|'rejected'|'fail', 'errors': [...], ...}."""
    try:
        inner, x0 = build_case(case)
    except (ScenarioError, ValueError) as exc:
        return dict(status="rejected", errors=[f"{type(exc).__name__}: {exc}"])
    filt = RecordingFilter(inner)
    t0 = time.perf_counter()
    try:
        traj = simulate(filt, x0, steps=case["steps"], integrator=case["integrator"], progress=False)
    except Exception as exc:  # noqa: BLE001 - anything here is a finding
        return dict(status="fail", errors=[f"simulate raised {type(exc).__name__}: {exc}"],
                    traceback=traceback.format_exc())
    errs = check_traj(case, filt, traj, bounds_rtol=bounds_rtol) + fuzz_invariants.check_divergence(case, traj)
    qp_checked = 0
    if filt.last is not None and traj.T == case["steps"] and not traj.cut:
        qp_errs, qp_checked = fuzz_invariants.check_qp(case, filt.last, seed=case.get("seed", 0))
        errs += qp_errs
    for extra in fuzz_invariants.EXTRA_CHECKS:
        errs += extra(case, filt, traj)
    info = dict(seconds=time.perf_counter() - t0, cut=bool(traj.cut), cut_reason=traj.cut_reason, qp_checked=qp_checked,
                fallback={int(k): int(v) for k, v in zip(*np.unique(traj.steps["fallback"], return_counts=True))}
                if traj.T else {},
                consistency_checked=int(traj.steps["consistency_checked"].sum()) if traj.T else 0,
                events={k: int(traj.steps[k].sum()) for k in ("coincident_pairs", "vanishing_normal", "at_goal")}
                if traj.T else {})
    if determinism and not errs:
        again, x0b = build_case(case)
        tr2 = simulate(again, x0b, steps=case["steps"], integrator=case["integrator"], progress=False)
        if not (np.array_equal(tr2.x, traj.x, equal_nan=True)
                and np.array_equal(tr2.steps["u"], traj.steps["u"], equal_nan=True)):
            errs.append("re-run is not bit-identical")
    return dict(status="fail" if errs else "pass", errors=errs, **info)


# ----------------------------------------------------------------------------- campaign
def _one(args):
    seed, determinism, bounds_rtol, max_steps = args
    torch.set_num_threads(1)
    case = draw_case(RngPick(seed), max_steps=max_steps)
    try:
        res = run_case(case, determinism=determinism, bounds_rtol=bounds_rtol)
    except Exception as exc:  # noqa: BLE001 - a bug in the case builder itself
        res = dict(status="fail", errors=[f"harness error {type(exc).__name__}: {exc}"], traceback=traceback.format_exc())
    return seed, case, res


def _bounded(pool, jobs, depth: int):
    """Results of ``_one`` over ``jobs`` with at most ``depth`` cases in flight, so that the
    deadline checked by ``jobs`` is honoured (imap would drain the generator up front)."""
    import collections

    pending = collections.deque()
    for job in jobs:
        pending.append(pool.apply_async(_one, (job,)))
        while len(pending) >= depth:
            yield pending.popleft().get()
    while pending:
        yield pending.popleft().get()


def _kind(err: str) -> str:
    """An error message without its numbers: the kind of invariant violated."""
    import re

    head = err.split(":")[0] if not err.startswith("simulate raised") else err[:120]
    return re.sub(r"[-+]?\d[\d.e+-]*", "#", head)[:90]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=1.0, help="wall-clock budget of the campaign")
    ap.add_argument("--start", type=int, default=0, help="first seed")
    ap.add_argument("--max-cases", type=int, default=0, help="stop after this many cases (0: no limit)")
    ap.add_argument("--workers", type=int, default=1, help="processes (each uses 1 torch thread)")
    ap.add_argument("--determinism", type=float, default=0.1, help="fraction of cases re-run for bit-identity")
    ap.add_argument("--bounds-rtol", type=float, default=BOUNDS_RTOL,
                    help=f"relative tolerance of the input bounds (default {BOUNDS_RTOL})")
    ap.add_argument("--max-steps", type=int, default=6, help="steps per case are drawn in 1..MAX_STEPS")
    ap.add_argument("--case", type=int, default=None, help="run only this seed and print it")
    ap.add_argument("--json", default=None, help="write every failure/rejection (case + errors) here")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    import signal

    signal.signal(signal.SIGTERM, signal.default_int_handler)  # kill -TERM: stop and summarise

    if args.case is not None:
        seed, case, res = _one((args.case, True, args.bounds_rtol, args.max_steps))
        print(json.dumps(case, indent=1))
        print(json.dumps({k: v for k, v in res.items() if k != "traceback"}, indent=1))
        if "traceback" in res:
            print(res["traceback"])
        return 0 if res["status"] != "fail" else 1

    deadline = time.time() + 60 * args.minutes
    rng = np.random.default_rng(args.start)

    def jobs():
        seed = args.start
        while time.time() < deadline and (not args.max_cases or seed - args.start < args.max_cases):
            yield seed, bool(rng.random() < args.determinism), args.bounds_rtol, args.max_steps
            seed += 1

    counts = {"pass": 0, "fail": 0, "rejected": 0}
    failures, rejected = [], []
    stats = dict(cut=0, qp_checked=0, fallback={}, consistency_checked=0, events={}, seconds=0.0, teams={}, solvers={})
    t_start = time.time()
    if args.workers > 1:
        import multiprocessing as mp

        pool = mp.get_context("spawn").Pool(args.workers)
        results = _bounded(pool, jobs(), 2 * args.workers)
    else:
        pool = None
        results = map(_one, jobs())
    try:
        for seed, case, res in results:
            counts[res["status"]] += 1
            stats["teams"][case["team"]] = stats["teams"].get(case["team"], 0) + 1
            stats["solvers"][case["solver"]] = stats["solvers"].get(case["solver"], 0) + 1
            if res["status"] == "fail":
                failures.append(dict(seed=seed, errors=res["errors"], case=case, traceback=res.get("traceback")))
                print(f"FAIL seed={seed}: {res['errors'][0][:300]}", flush=True)
            elif res["status"] == "rejected":
                rejected.append(dict(seed=seed, errors=res["errors"], case=case))
                if args.verbose:
                    print(f"rejected seed={seed}: {res['errors'][0][:200]}", flush=True)
            if res["status"] != "rejected" and "seconds" in res:
                stats["cut"] += res["cut"]
                stats["seconds"] += res["seconds"]
                stats["consistency_checked"] += res["consistency_checked"]
                stats["qp_checked"] += res.get("qp_checked", 0)
                for k, v in res["fallback"].items():
                    stats["fallback"][k] = stats["fallback"].get(k, 0) + v
                for k, v in res["events"].items():
                    stats["events"][k] = stats["events"].get(k, 0) + v
            done = sum(counts.values())
            if args.verbose and done % 50 == 0:
                print(f"  {done} cases, {counts}", flush=True)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
    finally:
        if pool is not None:
            pool.terminate()

    total = sum(counts.values())
    print(f"\nnetalt {netalt.__version__} fuzz: {total} cases in {time.time() - t_start:.0f} s "
          f"(seeds {args.start}..{args.start + total - 1}, not necessarily contiguous with --workers > 1)")
    print(f"  pass {counts['pass']}, fail {counts['fail']}, rejected {counts['rejected']}")
    print(f"  teams {stats['teams']}, solvers {stats['solvers']}")
    print(f"  cut runs {stats['cut']}, fallback agent-steps {dict(sorted(stats['fallback'].items()))}, "
          f"Theorem-1-checked steps {stats['consistency_checked']}, events {stats['events']}")
    print(f"  QP answers checked against Clarabel: {stats['qp_checked']} agents")
    by_msg: dict = {}
    for f in failures:  # every violated invariant of every failing case, by kind
        for key in sorted({_kind(e) for e in f["errors"]}):
            by_msg.setdefault(key, []).append(f["seed"])
    for key, seeds in sorted(by_msg.items(), key=lambda kv: -len(kv[1])):
        print(f"  FAIL x{len(seeds)}: {key}...  seeds {seeds[:10]}  (reproduce: scripts/fuzz.py --case {seeds[0]})")
    rej_msg: dict = {}
    for r in rejected:
        rej_msg.setdefault(r["errors"][0][:80], []).append(r["seed"])
    for key, seeds in sorted(rej_msg.items(), key=lambda kv: -len(kv[1])):
        print(f"  rejected x{len(seeds)}: {key}  seeds {seeds[:5]}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(dict(counts=counts, stats=stats, failures=failures, rejected=rejected), fh, indent=1, default=str)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
