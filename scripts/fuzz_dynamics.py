#!/usr/bin/env python
"""Second fuzz campaign, dynamics part (issue 12; barriers for issue 14): batched short runs.

    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python scripts/fuzz_dynamics.py --families 300 --out /tmp/fd.jsonl
    .venv/bin/python scripts/fuzz_dynamics.py --family 17 -v         # one family, every error

A *family* (one seed) draws agent type (single integrators, unicycles, double integrators,
a mix), bounds (none / box / norm, on the command or the input, shared or per agent),
solver (exact, auto, qpth), rule options (order, quadratic, rate, accounting, team rule,
damping, disabled), pairwise barriers on or off, repulsion, nominal, dt, 4-12 steps, and a
batch of ``B = 8 .. 32`` scenarios (one *case* each) with their own initial states and goals, run in
one :func:`netalt.simulate` call. Invariants, per scenario (``check_scenario``):

* ``simulate`` raises nothing; every recorded state and input is finite;
* **bounded states**: a scenario the run-health monitor did not end stays within
  ``BOUND * L (1 + t)^2`` with ``L = 1 + max(|x0|, |goals|)`` (its own scale);
* **no finite divergence reported as success**: beyond ``1e6 L (1 + t)^2`` unflagged is a
  failure of its own (scripts/fuzz_invariants.py);
* **commands within bounds**: what the filter bounds (``u + u_N`` or ``u``) is in ``U`` to
  ``1e-9`` relative at every step;
* the rule holds wherever it is reported feasible; Theorem 1 where checked;
* **QP answers against cvxpy + Clarabel** on two sampled steps, two agents per scenario
  (agents re-solved for a barrier are skipped: their QP has the barrier's rows);
* **barriers** (on in a third of the families): the smallest distance between two agents
  over the run is at least ``D - BARRIER_TOL * D`` (minus, for unicycles, the look-ahead
  points' turn within a held step that the rows' sampled-data margin did not cover,
  :func:`turn_allowance`) unless a violated row was reported
  (``barrier_violated``: ``U`` excludes the rows), which is counted apart.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import traceback

import numpy as np
import torch

from netalt import (DoubleIntegrator, GoToGoal, HamiltonFilter, InputBounds, LookaheadGoal, MinNormCLF, Network, QuadraticGoal,
                    Repulsion, RuleOptions, SingleIntegrator, Unicycle, simulate)
from netalt.barriers import PairwiseDistance

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import fuzz_invariants  # noqa: E402

F64 = torch.float64
BOUND = 1e3  #: bounded-state factor over the scenario's own scale
BOUNDS_RTOL = 1e-9
RULE_RTOL = 1e-9
#: allowed shortfall of the closest approach below the barrier distance D, in units of D
BARRIER_TOL = 0.02
#: a scenario alone against the same scenario in its batch, relative to its scale
BATCH_RTOL = 1e-9


def draw_family(seed: int, *, stress: bool = False) -> dict:
    """A random family of ``B`` scenarios as a JSON-ready dict. ``stress``: barriers always on,
    every agent's goal is the next agent's start (paths cross), 20-40 steps of 0.05 s."""
    rng = np.random.default_rng(seed)
    ch = lambda xs: xs[int(rng.integers(len(xs)))]  # noqa: E731
    team = ch(["si", "si", "uni", "di", "mixed"])
    n = int(rng.integers(2, 9))
    kind = ch(["none", "box", "norm"])
    size = float(10 ** rng.uniform(-1, 0.7))
    bounds = dict(kind=kind, on=ch(["command", "command", "input"]), per_agent=bool(rng.random() < 0.3))
    if kind == "box":
        bounds["lower"] = [-size * float(rng.uniform(0.2, 1.0)) for _ in range(2)]
        bounds["upper"] = [size * float(rng.uniform(0.2, 1.0)) for _ in range(2)]
    elif kind == "norm":
        bounds["radius"] = size
    # The team rule needs L_g^2 V = h I (single integrators); elsewhere it is refused at step 0.
    teams = ["off", "off", "global", "connected"] if team == "si" else ["off"]
    if rng.random() < 0.2:
        rule = dict(enabled=False)
    else:
        rule = dict(enabled=True, order=ch(["second", "second", "first"]), quadratic=bool(rng.random() < 0.7),
                    rate=ch(["backward", "backward", "nominal"]), accounting=ch(["out", "in_out", "in"]),
                    team=ch(teams), damping=ch([0.0, 0.0, float(rng.uniform(0, 2))]))
    scale = float(10 ** rng.uniform(-0.5, 0.5))
    barrier = None
    if rng.random() < 1 / 3:
        barrier = dict(distance=scale * float(rng.uniform(0.05, 0.2)), alpha1=float(rng.uniform(1, 6)),
                       alpha2=float(rng.uniform(1, 6)))
    repulsion = None if rng.random() < 0.5 else dict(gamma=float(10 ** rng.uniform(-2, -0.5)),
                                                     delta=scale * float(rng.uniform(0.1, 0.5)))
    fam = dict(seed=seed, team=team, n=n, n_si=int(rng.integers(1, n)), B=int(rng.integers(8, 33)), bounds=bounds,
                solver=ch(["exact", "auto", "qpth"]), rule=rule, barrier=barrier, repulsion=repulsion,
                nominal=ch(["clf", "goto"]), objective=ch(["track", "track", "min_norm"]),
                weights=[float(10 ** rng.uniform(-3, 3)) for _ in range(n)], sigma=float(rng.uniform(0.2, 3)),
                dt=float(ch([0.01, 0.02, 0.05])), steps=int(rng.integers(4, 13)), integrator=ch(["rk4", "rk4", "euler"]),
                scale=scale, near=bool(barrier is None and rng.random() < 0.25), lookahead=float(rng.uniform(0.05, 0.3)))
    return {**fam, **_stress(rng, scale)} if stress else fam


def _stress(rng, scale) -> dict:
    return dict(stress=True, steps=int(rng.integers(20, 41)), dt=0.05, near=False,
                barrier=dict(distance=scale * float(rng.uniform(0.05, 0.2)), alpha1=float(rng.uniform(1, 6)),
                             alpha2=float(rng.uniform(1, 6))))


def _agents(fam):
    uni = Unicycle(fam["lookahead"])
    return {"si": SingleIntegrator(), "uni": uni, "di": DoubleIntegrator()}.get(fam["team"]) or \
        [(SingleIntegrator(), fam["n_si"]), (uni, fam["n"] - fam["n_si"])]


def _input_bounds(fam) -> InputBounds:
    bd, n = fam["bounds"], fam["n"]
    if bd["kind"] == "none":
        return InputBounds()
    if bd["kind"] == "box":
        lo, hi = np.array(bd["lower"]), np.array(bd["upper"])
        if bd["per_agent"]:  # agent i gets (1 + i / n) times the box
            k = 1 + np.arange(n)[:, None] / n
            lo, hi = lo * k, hi * k
        return InputBounds("box", lower=torch.as_tensor(lo, dtype=F64), upper=torch.as_tensor(hi, dtype=F64))
    r = bd["radius"] * (1 + np.arange(n) / n) if bd["per_agent"] else bd["radius"]
    return InputBounds("norm", radius=torch.as_tensor(r, dtype=F64))


def bounds_arrays(fam) -> dict:
    """The input set as plain arrays (for the checks), per agent where it is per agent."""
    b = _input_bounds(fam)
    out = dict(kind=b.kind)
    for k in ("lower", "upper", "radius"):
        v = getattr(b, k, None)
        if v is not None:
            out[k] = np.asarray(torch.as_tensor(v)).tolist()
    return out


def _positions(rng, B, n, scale, dmin):
    """(B, n, 2) points in [-scale, scale]^2, every pair at least ``dmin`` apart."""
    out = np.zeros((B, n, 2))
    for b in range(B):
        for i in range(n):
            for _ in range(500):
                p = rng.uniform(-scale, scale, 2)
                if i == 0 or np.min(np.linalg.norm(out[b, :i] - p, axis=-1)) >= dmin:
                    break
            out[b, i] = p
    return out


def build(fam, *, only: int | None = None):
    """(filter, x0 (B, n, d), goals (B, n, 2)) for a family; ``only``: scenario ``only`` alone (B = 1)."""
    rng = np.random.default_rng(fam["seed"] + 1_000_003)
    B, n, S = fam["B"], fam["n"], fam["scale"]
    dmin = 1.3 * fam["barrier"]["distance"] if fam["barrier"] else 0.0
    pos, goals = _positions(rng, B, n, S, dmin), _positions(rng, B, n, S, dmin)
    if fam.get("stress"):  # agent i heads for agent i+1's start: the paths cross
        goals = np.roll(pos, -1, axis=1)
    agents = _agents(fam)
    if fam["near"]:  # agent 1 of every scenario next to agent 0
        pos[:, 1] = pos[:, 0] + np.array([rng.choice([0.0, 1e-12, 1e-9, 1e-6, 1e-3]), 0.0])
    if only is not None:
        pos, goals = pos[only : only + 1], goals[only : only + 1]
        B = 1
    probe = Network(agents, n=None if isinstance(agents, list) else n, certificate=QuadraticGoal(goals))
    d = probe.d
    x0 = np.zeros((B, n, d))
    x0[..., :2] = pos
    if fam["team"] in ("uni", "mixed"):  # headings; place the look-ahead point where drawn
        th = rng.uniform(-math.pi, math.pi, (fam["B"], n))
        th = th[only : only + 1] if only is not None else th
        uni = np.arange(n) >= (fam["n_si"] if fam["team"] == "mixed" else 0)
        x0[..., 2] = np.where(uni, th, 0.0)
        x0[..., :2] -= uni[None, :, None] * fam["lookahead"] * np.stack([np.cos(th), np.sin(th)], -1)
    cpl = [Repulsion(fam["repulsion"]["gamma"], fam["repulsion"]["delta"])] if fam["repulsion"] else []
    # Double integrators: the position goal has L_g V = 0 (refused at build); the look-ahead goal.
    goal_cls = LookaheadGoal if fam["team"] == "di" else QuadraticGoal
    net = Network(agents, n=None if isinstance(agents, list) else n, couplings=cpl,
                  certificate=goal_cls(torch.as_tensor(goals), sigma1=fam["sigma"], sigma2=fam["sigma"]))
    bar = [PairwiseDistance(**fam["barrier"])] if fam["barrier"] else []
    rule = RuleOptions(**fam["rule"])
    nominal = MinNormCLF() if fam["nominal"] == "clf" else GoToGoal(gain=1.0, vmax=2.0 * S)
    filt = HamiltonFilter(net, weights=fam["weights"], dt=fam["dt"], rule=rule, nominal=nominal,
                          bounds=_input_bounds(fam), solver=fam["solver"], objective=fam["objective"],
                          barriers=bar, bounds_on=fam["bounds"]["on"])
    return filt, torch.as_tensor(x0, dtype=F64), goals


class SamplingFilter(HamiltonFilter):
    """A HamiltonFilter that keeps the rule scale of every call and the QP of sampled calls."""

    def __init__(self, inner: HamiltonFilter, sample_calls):
        self.__dict__.update(inner.__dict__)
        self.sample_calls, self.calls, self.scales, self.qps = set(sample_calls), 0, [], []

    def __call__(self, x, u_prev, t=0.0, *, create_graph=False):
        out = super().__call__(x, u_prev, t, create_graph=create_graph)
        r, u = out.rows, out.u
        quad = torch.einsum("bnk,bnkl,bnl->bn", u, r.H, u).abs()
        self.scales.append((1.0 + quad + (r.p * u).sum(-1).abs() + r.s.abs()).detach().numpy().copy())
        if out.qp is not None and self.calls in self.sample_calls:
            self.qps.append(self._snapshot(x, u_prev, out))
        self.calls += 1
        return out

    def _snapshot(self, x, u_prev, out):
        B, n, m = out.u.shape
        c = self.net.induced_input(x, out.edges) if self.bounds_on == "command" and self.bounds.kind != "none" else None
        c = torch.zeros_like(out.u) if c is None else c
        t0 = out.u_nom if self.objective == "track" else torch.zeros_like(out.u_nom)
        d = self.rule.damping
        target = (t0 + d * u_prev) / (1 + d)  # |u - t0|^2 + d |u - u_prev|^2, in u
        u_qp = out.qp.u.reshape(B, n, m) - c if c is not None else out.qp.u.reshape(B, n, m)
        skip = torch.zeros(B, n, dtype=torch.bool) if out.barrier is None else out.barrier.resolved.reshape(B, n)
        snap = dict(H=out.rows.H, p=out.rows.p, s=out.rows.s, target=target, u=u_qp, c=c)
        snap = {k: v.detach().reshape(B * n, *v.shape[2:]).numpy().copy() for k, v in snap.items()}
        snap.update(feasible=out.qp.feasible.reshape(-1).numpy().copy(), fallback=out.qp.fallback.reshape(-1).numpy().copy(),
                    skip=skip.reshape(-1).numpy().copy())
        return snap


# ----------------------------------------------------------------------------- checks
def _in_bounds(v, bd) -> float:
    """Largest relative excess of ``v: (T, n, m)`` over the input set (<= 0 inside)."""
    if bd["kind"] == "box":
        lo, hi = np.asarray(bd["lower"]), np.asarray(bd["upper"])
        tol = 1 + np.abs(lo) + np.abs(hi)
        return float(np.max(np.maximum(lo - v, v - hi) / tol))
    if bd["kind"] == "norm":
        r = np.asarray(bd["radius"], dtype=float).reshape(-1)
        r = r[None, :] if r.size > 1 else r
        return float(np.max((np.linalg.norm(v, axis=-1) - r) / (1 + r)))
    return -1.0


def check_scenario(fam, filt, traj, b, bd) -> tuple[list[str], dict]:
    """Violated invariants of scenario ``b`` of a batch run, and what was seen."""
    errs, seen = [], {}
    s = traj.steps
    health = s["health"][:, b] if "health" in s else np.zeros(traj.T, dtype=np.int8)
    ended = bool(health.any())
    T = int(np.argmax(health != 0)) + 1 if ended else traj.T  # the flagged step is kept as evidence
    seen["ended"] = ended
    x = traj.x[: T + 1, b]
    if not np.isfinite(x[:T]).all() or not np.isfinite(s["u"][: T - 1 if ended else T, b]).all():
        errs.append("non-finite state or input before the scenario was ended")
    L = 1 + max(float(np.abs(traj.x[0, b]).max()), float(np.abs(traj.goals[b] if traj.goals.ndim == 3 else traj.goals).max()))
    t = traj.t[: T + 1] - traj.t[0]
    big = np.abs(x).reshape(len(x), -1).max(-1)
    if not ended and (big > BOUND * L * (1 + t) ** 2).any():
        sev = "finite divergence reported as success" if (big > 1e6 * L * (1 + t) ** 2).any() else "unbounded state"
        errs.append(f"{sev}: |x| = {big.max():.3g}, scale {L:.3g}, not flagged")
    ok_steps = slice(0, T - 1 if ended else T)
    v = s["command"] if filt.bounds_on == "command" else s["u"]
    ex = _in_bounds(v[ok_steps, b], bd) if T > int(ended) else -1.0
    if ex > BOUNDS_RTOL:
        errs.append(f"{'command' if filt.bounds_on == 'command' else 'input'} outside U by {ex:.3g} (relative)")
    if filt.rule.enabled and T > int(ended):
        feas = s["feasible"][ok_steps, b].astype(bool)
        ratio = np.where(feas, s["rule_lhs"][ok_steps, b] / np.stack(filt.scales)[ok_steps, b], -np.inf)
        if (ratio > RULE_RTOL).any():
            errs.append(f"rule reported feasible but violated (ratio {ratio.max():.3g})")
    nv = int(s["consistency_violation"][:, b].sum())
    seen["theorem1_checked"] = int(s["consistency_checked"][:, b].sum())
    if nv:
        errs.append(f"Theorem 1 violated on {nv} steps")
    if fam["barrier"]:
        errs += _check_barrier(fam, filt, traj, b, T, seen)
    return errs, seen


def _check_barrier(fam, filt, traj, b, T, seen) -> list[str]:
    D = fam["barrier"]["distance"]
    y = filt.net.output(torch.as_tensor(traj.x[: T + 1, b])).numpy()  # (T+1, n, p)
    dist = np.linalg.norm(y[:, :, None] - y[:, None], axis=-1)
    iu = np.triu_indices(y.shape[1], 1)
    closest = float(dist[:, iu[0], iu[1]].min())
    seen["barrier_shortfall"] = (D - closest) / D
    reported = bool(traj.steps["barrier_violated"][:T, b].any())
    seen["barrier_reported"] = reported
    turn = turn_allowance(fam, traj, b, T)
    seen["barrier_turn"] = turn / D
    if closest < D * (1 - BARRIER_TOL) - turn and not reported:
        return [f"barrier: closest approach {closest:.6g} < D = {D:.6g} by {(D - closest) / D:.3g} D, none reported"
                f" (tolerance {BARRIER_TOL} D + the look-ahead points' turn {turn / D:.3g} D)"]
    return []


def turn_allowance(fam, traj, b, T) -> float:
    """What the barrier cannot see of a unicycle's held step: the largest sum, over two agents
    and a step, of how far a look-ahead point ends from the straight line along its velocity
    at the sample (the barrier's relative-degree-one model). With ``(v, omega)`` held over
    ``dt`` the point moves at the constant speed ``s = |(v, l omega)|`` while its direction
    turns at ``omega``: ``|y(t + dt) - y(t) - dt y'(t)| <= s min(2 dt, |omega| dt^2 / 2)``
    (the Euler step of the same input too). 0 for single and double integrators.

    Less, per agent and step, the deviation the barrier rows' sampled-data margin allowed for
    (``barrier_held_dev``, netalt.barriers.sampled; absent in runs before it): what is left is
    the turn of an answer that turns more than the command the margin was taken at."""
    team = fam.get("team")
    if team not in ("uni", "mixed"):
        return 0.0
    v = np.asarray(traj.steps["command"])[:T, b]  # (T, n, 2): (v, omega), what each robot receives
    uni = np.arange(v.shape[1]) >= (fam["n_si"] if team == "mixed" else 0)
    dt, l = fam["dt"], fam["lookahead"]
    eps = np.hypot(v[..., 0], l * v[..., 1]) * np.minimum(2 * dt, np.abs(v[..., 1]) * dt**2 / 2) * uni
    if "barrier_held_dev" in traj.steps:
        eps = np.clip(eps - np.asarray(traj.steps["barrier_held_dev"])[:T, b], 0.0, None)
    return float(np.sort(eps, axis=-1)[:, -2:].sum(-1).max())


def check_qps(fam, filt, b, bd) -> tuple[list[str], int]:
    """Two agents of scenario ``b`` on every sampled step against Clarabel."""
    n = fam["n"]
    errs, checked = [], 0
    for k, snap in enumerate(filt.qps):
        keep = [b * n + i for i in range(n) if not snap["skip"][b * n + i]]
        if not keep:
            continue
        sub = {key: val[keep] for key, val in snap.items()}
        sub_case = dict(n=len(keep), bounds=_rows_of(bd, [j % n for j in keep]))
        e, c = fuzz_invariants.check_qp(sub_case, sub, samples=2, seed=fam["seed"] * 7919 + 31 * b + k)
        errs += [f"sampled call {k}: {m}" for m in e]
        checked += c
    return errs, checked


def _rows_of(bd, agents):
    """The input set restricted to ``agents`` (per-agent arrays are indexed, shared ones kept)."""
    out = dict(bd)
    for key in ("lower", "upper", "radius"):
        if key in bd:
            a = np.asarray(bd[key], dtype=float)
            per_agent = a.ndim == 2 or (key == "radius" and a.ndim == 1 and a.size > 1)
            out[key] = a[agents].tolist() if per_agent else a.tolist()
    return out


# ----------------------------------------------------------------------------- campaign
def run_family(fam) -> list[dict]:
    """One result per scenario: ``{'family', 'b', 'status', 'errors', ...}``."""
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    try:
        inner, x0, _ = build(fam)
    except ValueError as exc:  # the generator makes valid inputs only: a rejection is reported
        return [dict(family=fam["seed"], b=b, status="rejected", errors=[f"{type(exc).__name__}: {exc}"])
                for b in range(fam["B"])]
    rng = np.random.default_rng(fam["seed"])
    filt = SamplingFilter(inner, rng.choice(fam["steps"], size=min(2, fam["steps"]), replace=False).tolist())
    try:
        traj = simulate(filt, x0, steps=fam["steps"], integrator=fam["integrator"], progress=False)
    except Exception as exc:  # noqa: BLE001 - anything here is a finding, for every scenario of the batch
        err = f"simulate raised {type(exc).__name__}: {exc}"
        return [dict(family=fam["seed"], b=b, status="fail", errors=[err], traceback=traceback.format_exc())
                for b in range(fam["B"])]
    bd = bounds_arrays(fam)
    out = []
    for b in range(fam["B"]):
        errs, seen = check_scenario(fam, filt, traj, b, bd)
        qerr, qn = check_qps(fam, filt, b, bd) if not seen["ended"] else ([], 0)
        out.append(dict(family=fam["seed"], b=b, status="fail" if errs + qerr else "pass", errors=errs + qerr,
                        qp_checked=qn, **seen))
    b = int(np.random.default_rng(fam["seed"] + 77).integers(fam["B"]))
    berr, out[b]["batch_gap"] = check_batch_independence(fam, traj, b)
    if berr:
        out[b].update(status="fail", errors=out[b]["errors"] + berr)
    out[0]["seconds"] = time.perf_counter() - t0
    return out


def state_gap(a: np.ndarray, b: np.ndarray, L: float) -> float:
    """Largest difference of two state histories ``(T, n, d)``, each step against the larger of
    the scenario's scale ``L`` and the step's largest state: round-off grows with the states, and
    a run that reached 8e8 from a scale of 1 (family 66087, cut by run health at that step)
    differed alone and in its batch by 7e-17 of its states, 4e-8 of its scale."""
    scale = np.maximum(L, np.abs(b).reshape(b.shape[0], -1).max(axis=1))
    return float((np.abs(a - b).reshape(a.shape[0], -1).max(axis=1) / scale).max())


def check_batch_independence(fam, traj, b) -> tuple[list[str], float]:
    """Scenario ``b`` run alone must give the states it had in the batch (``BATCH_RTOL`` of its
    scale), up to the step where the run-health monitor ended it; and be ended at the same step."""
    filt, x0, _ = build(fam, only=b)
    try:
        one = simulate(filt, x0, steps=fam["steps"], integrator=fam["integrator"], progress=False)
    except Exception as exc:  # noqa: BLE001
        return [f"scenario {b} alone: simulate raised {type(exc).__name__}: {exc}"], math.inf
    hb = traj.steps["health"][:, b] if "health" in traj.steps else np.zeros(traj.T, dtype=np.int8)
    ended_b = bool(hb.any())
    T = int(np.argmax(hb != 0)) + 1 if ended_b else traj.T
    errs = []
    if ended_b != bool(one.cut) or (ended_b and one.T != T):
        errs.append(f"scenario {b}: ended at step {T if ended_b else None} in the batch, alone "
                    f"{one.T if one.cut else None} ({one.cut_reason})")
    k = min(T, one.T) + 1
    L = 1 + max(float(np.abs(traj.x[0, b]).max()), float(np.abs(traj.goals[b]).max()))
    gap = state_gap(one.x[:k, 0], traj.x[:k, b], L) if k else 0.0
    if gap > BATCH_RTOL:
        errs.append(f"scenario {b}: alone its states differ from the batch's by {gap:.3g} of its scale")
    return errs, gap


def _category(fam) -> dict:
    r = fam["rule"]
    rule = "off" if not r["enabled"] else ("team" if r["team"] != "off" else ("paper" if (
        r["order"], r["quadratic"], r["rate"], r["accounting"]) == ("second", True, "backward", "out") else "options"))
    return dict(team=fam["team"], bounds=f"{fam['bounds']['kind']}/{fam['bounds']['on']}", solver=fam["solver"],
                rule=rule, barriers="on" if fam["barrier"] else "off")


def summarise(rows, fams) -> dict:
    """Counts per category (cases = scenarios), QP checks, barrier statistics, failures."""
    summ = dict(cases=len(rows), status={}, by={}, qp_checked=0, ended=0, theorem1_checked=0,
                barrier=dict(cases=0, reported=0, worst_shortfall=-math.inf, turned=0, worst_net=-math.inf),
                failures=[])
    for r in rows:
        summ["status"][r["status"]] = summ["status"].get(r["status"], 0) + 1
        for axis, val in _category(fams[r["family"]]).items():
            cell = summ["by"].setdefault(axis, {}).setdefault(val, {"cases": 0, "fail": 0})
            cell["cases"] += 1
            cell["fail"] += r["status"] != "pass"
        summ["qp_checked"] += r.get("qp_checked", 0)
        summ["ended"] += bool(r.get("ended"))
        summ["theorem1_checked"] += r.get("theorem1_checked", 0)
        if "barrier_shortfall" in r:
            bar = summ["barrier"]
            bar["cases"] += 1
            bar["reported"] += r["barrier_reported"]
            if not r["barrier_reported"]:
                bar["worst_shortfall"] = max(bar["worst_shortfall"], r["barrier_shortfall"])
                turn = r.get("barrier_turn", 0.0)
                bar["turned"] += turn > 0.01  # the turn the rows' margin did not cover allows more than 0.01 D
                bar["worst_net"] = max(bar["worst_net"], r["barrier_shortfall"] - turn)
        if r["status"] != "pass":
            summ["failures"].append(dict(family=r["family"], b=r["b"], errors=r["errors"][:3]))
    return summ


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--families", type=int, default=50)
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--family", type=int, default=None, help="run only this family (seed)")
    ap.add_argument("--out", default=None, help="JSON lines, one per scenario, appended as families finish; "
                    "families already in it are skipped (resume)")
    ap.add_argument("--stress", action="store_true", help="barrier stress families (draw_family(stress=True))")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    seeds = [args.family] if args.family is not None else list(range(args.start, args.start + args.families))
    rows, done = [], set()
    if args.out and os.path.exists(args.out):
        with open(args.out) as fh:
            rows = [json.loads(line) for line in fh if line.strip()]
        done = {r["family"] for r in rows}
    fams = {s: draw_family(s, stress=args.stress) for s in seeds}
    rows = [r for r in rows if r["family"] in fams]
    t0 = time.time()
    for s in seeds:
        if s in done:
            continue
        res = run_family(fams[s])
        rows += res
        if args.out:
            with open(args.out, "a") as fh:
                fh.writelines(json.dumps({k: v for k, v in r.items() if k != "traceback"}) + "\n" for r in res)
        if args.verbose:
            print(json.dumps(fams[s]), *[f"  b={r['b']} {r['status']} {r['errors']}" for r in res], sep="\n")
            tb = [r["traceback"] for r in res if r.get("traceback")]
            print(tb[0] if tb else "", end="")
    summ = summarise(rows, fams)
    print(f"netalt fuzz_dynamics: {summ['cases']} cases in {len(fams)} families ({time.time() - t0:.0f} s this run)")
    print(f"  status {summ['status']}, QP answers checked against Clarabel {summ['qp_checked']}, "
          f"scenarios ended by run health {summ['ended']}, Theorem-1-checked steps {summ['theorem1_checked']}")
    for axis, cells in summ["by"].items():
        print(f"  {axis}: " + ", ".join(f"{k} {v['cases']}/{v['fail']}" for k, v in sorted(cells.items())))
    bar = summ["barrier"]
    print(f"  barriers: {bar['cases']} cases, {bar['reported']} with a reported violated row, worst unreported "
          f"shortfall {bar['worst_shortfall']:.3g} D (tolerance {BARRIER_TOL} D; {bar['turned']} cases whose "
          f"look-ahead points turned, beyond the rows' sampled-data margin, by more than 0.01 D within a step, "
          f"worst shortfall net of that turn {bar['worst_net']:.3g} D)")
    for f in summ["failures"][:20]:
        print(f"  FAIL family {f['family']} scenario {f['b']}: {f['errors']}")
    return 1 if summ["failures"] else 0


if __name__ == "__main__":
    sys.exit(main())
