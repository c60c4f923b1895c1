#!/usr/bin/env python
"""Second fuzz campaign, the Python API (issue 12): random values for the public constructors
and ``simulate``, against "a clear error naming the parameter, or a sane run".

    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python scripts/fuzz_api.py --cases 2000 --start 0
    .venv/bin/python scripts/fuzz_api.py --case 17 -v          # one seed, the traceback if any

A case builds a valid team (single integrators, unicycles or double integrators, ``n`` in 2..5,
repulsion, a pairwise barrier sometimes) and replaces 1-2 of its parameters (``SITES``: the
agents', the certificate's, the coupling's, the barrier's, ``InputBounds``, ``RuleOptions``,
``HamiltonFilter``'s, the nominal controller's and ``simulate``'s) with a value drawn from
``VALUES`` (other valid numbers and names, 0, negative, NaN, inf, 1e308, strings, None, bools,
lists of the wrong length, NumPy arrays, float32 tensors, tensors of the wrong shape, tables).
Then it runs 3 steps. Invariant (``judge``):

* it raises ``ValueError`` or ``TypeError`` while building, or ``SimulationError`` whose message
  is ``error at step k: ValueError|TypeError: ...``, and the message names the parameter (its
  name or its class's); or a ``SimulationError`` of a run that became non-finite (``dt = 1e308``:
  ``error at step 0: ValueError: y has non-finite position ...``, its partial run attached); or
* it runs, every recorded state and input is finite unless the run is cut with a reason, and
  no replaced value was NaN (NaN is never a meaningful parameter: accepting it is nonsense).

Anything else (another exception type, a message naming nothing, NaN accepted) misbehaves.
"""
from __future__ import annotations

import math
import os
import random
import re
import sys
import time
import traceback
import warnings

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # scripts/fuzz_seeds.py

from fuzz_seeds import campaign_args, finish, log_case  # noqa: E402

from netalt import (DoubleIntegrator, GoToGoal, HamiltonFilter, InputBounds, LookaheadGoal, MinNormCLF, Network,  # noqa: E402
                    QuadraticGoal, Repulsion, RuleOptions, SimulationError, SingleIntegrator, Unicycle, simulate)
from netalt.barriers import PairwiseDistance  # noqa: E402
from netalt.threads import use_threads  # noqa: E402

F64 = torch.float64
#: where a value goes: (owner, parameter); the owner's name and the parameter name may be named
SITES = [("agent", "lookahead"), ("agent", "tau"), ("agent", "dim"), ("certificate", "goals"), ("certificate", "sigma1"),
         ("certificate", "sigma2"), ("certificate", "tau"), ("Repulsion", "gamma"), ("Repulsion", "delta"),
         ("Repulsion", "cutoff"), ("Repulsion", "eps"), ("PairwiseDistance", "distance"), ("PairwiseDistance", "alpha1"),
         ("PairwiseDistance", "alpha2"), ("Network", "n"), ("InputBounds", "kind"), ("InputBounds", "lower"),
         ("InputBounds", "upper"), ("InputBounds", "radius"), ("RuleOptions", "enabled"), ("RuleOptions", "order"),
         ("RuleOptions", "quadratic"), ("RuleOptions", "rate"), ("RuleOptions", "accounting"), ("RuleOptions", "team"),
         ("RuleOptions", "damping"), ("RuleOptions", "sigma2_range"), ("HamiltonFilter", "weights"),
         ("HamiltonFilter", "dt"), ("HamiltonFilter", "solver"), ("HamiltonFilter", "objective"),
         ("HamiltonFilter", "bounds_on"), ("HamiltonFilter", "horizon"), ("GoToGoal", "gain"), ("GoToGoal", "vmax"),
         ("MinNormCLF", "eps"), ("simulate", "x0"), ("simulate", "steps"), ("simulate", "integrator"),
         ("simulate", "u_init"), ("simulate", "t0"), ("simulate", "theorem_tol"), ("simulate", "checkpoint_every")]
NAMES = ["none", "box", "norm", "hard", "smooth", "second", "first", "backward", "nominal", "out", "in", "in_out", "off",
         "global", "connected", "exact", "qpth", "auto", "track", "min_norm", "command", "input", "rk4", "euler", "dopri5"]


def _value(rng: random.Random, n: int, shape):
    """A random value; ``shape``: the valid array shape of the site (None for a scalar)."""
    r = rng.random()
    if r < 0.35:
        return rng.choice([0, 1, 2, -1, 0.5, 1e-3, 1e3, 1e-300, 1e308, -1e308, math.nan, math.inf, -math.inf, -0.0, 3, 7])
    if r < 0.5:
        return rng.choice(NAMES + ["x", "", "1.0", "nan"])
    if r < 0.6:
        return rng.choice([None, True, False, {}, {"a": 1}, [], object(), complex(1, 1)])
    shp = shape or (n,)
    if r < 0.75:  # an array of the valid or a wrong shape
        wrong = rng.choice([shp, (n + 1,) + tuple(shp[1:]), tuple(shp[:-1]) + (3,), (1,), (), (2, n, 2)])
        a = np.asarray(np.random.default_rng(rng.randrange(1 << 30)).normal(size=wrong))
        if rng.random() < 0.3 and a.size:
            a.flat[rng.randrange(a.size)] = rng.choice([math.nan, math.inf, 0.0, -1.0])
        return rng.choice([a, torch.as_tensor(a), torch.as_tensor(a, dtype=torch.float32), a.tolist()])
    if r < 0.85:
        return [rng.choice([1.0, "x", None, math.nan]) for _ in range(rng.randint(0, n + 1))]
    return rng.choice([-1e-12, 1e-12, 1e12, -5, 10 ** rng.uniform(-3, 3), 0.05, 0.01])


def draw(seed: int) -> dict:
    rng = random.Random(seed)
    team = rng.choice(["si", "uni", "di"])
    n = rng.randint(2, 5)
    base = dict(team=team, n=n, repulsion=rng.random() < 0.6, barrier=rng.random() < 0.3,
                bounds=rng.choice(["none", "box", "norm"]), nominal=rng.choice(["clf", "goto"]))
    muts = {}
    for _ in range(rng.choice([1, 1, 2])):
        unused = _UNUSED[team] | {"clf": {"GoToGoal"}, "goto": {"MinNormCLF"}}[base["nominal"]]
        owner, name = rng.choice([s for s in SITES if s not in unused and s[0] not in unused])
        muts[(owner, name)] = _value(rng, n, _shape(name, n, team))  # one value per site
    muts = [(o, nm, v) for (o, nm), v in muts.items()]
    return dict(seed=seed, base=base, mutations=muts, pos=rng.randrange(1 << 30))


#: sites a team does not have (its value would be dropped unseen)
_UNUSED = {"si": {("agent", "lookahead"), ("agent", "tau"), ("certificate", "tau")},
           "uni": {("agent", "tau"), ("agent", "dim"), ("certificate", "tau")},
           "di": {("agent", "lookahead")}}


def _shape(name, n, team):
    d = {"si": 2, "uni": 3, "di": 4}[team]
    return {"goals": (n, 2), "x0": (1, n, d), "u_init": (1, n, 2), "lower": (2,), "upper": (2,), "radius": (n,),
            "weights": (n,)}.get(name)


def _kw(case, owner):
    return {name: v for o, name, v in case["mutations"] if o == owner}


def build_and_run(case):
    """Build the case's objects (mutations applied) and run 3 steps: the Trajectory."""
    b, n = case["base"], case["base"]["n"]
    rng = np.random.default_rng(case["pos"])
    agent_kw = _kw(case, "agent")
    if b["team"] == "si":
        agent = SingleIntegrator(**{k: v for k, v in agent_kw.items() if k == "dim"})
    elif b["team"] == "uni":
        agent = Unicycle(**{k: v for k, v in agent_kw.items() if k == "lookahead"})
    else:
        agent = DoubleIntegrator(**{k: v for k, v in agent_kw.items() if k in ("dim", "tau")})
    cert_kw = {"goals": torch.as_tensor(rng.uniform(-2, 2, (n, 2)), dtype=F64), **_kw(case, "certificate")}
    if b["team"] == "di":
        cert = LookaheadGoal(cert_kw.pop("goals"), **cert_kw)
    else:
        cert_kw.pop("tau", None)
        cert = QuadraticGoal(cert_kw.pop("goals"), **cert_kw)
    cpl = [Repulsion(**{"gamma": 0.05, "delta": 0.4, **_kw(case, "Repulsion")})] if b["repulsion"] or _kw(case, "Repulsion") else []
    net_kw = {"n": n, **_kw(case, "Network")}
    net = Network(agent, couplings=cpl, certificate=cert, **net_kw)
    bd = {"none": {}, "box": dict(lower=[-1.0, -1.0], upper=[1.0, 1.0]), "norm": dict(radius=1.0)}[b["bounds"]]
    bounds = InputBounds(**{"kind": b["bounds"], **bd, **_kw(case, "InputBounds")})
    rule = RuleOptions(**_kw(case, "RuleOptions"))
    nominal = GoToGoal(**_kw(case, "GoToGoal")) if b["nominal"] == "goto" else MinNormCLF(**_kw(case, "MinNormCLF"))
    bar = [PairwiseDistance(**{"distance": 0.1, **_kw(case, "PairwiseDistance")})] if b["barrier"] or _kw(case, "PairwiseDistance") else []
    filt_kw = {"weights": [1.0 + i for i in range(n)], "dt": 0.02, **_kw(case, "HamiltonFilter")}
    filt = HamiltonFilter(net, rule=rule, nominal=nominal, bounds=bounds, barriers=bar, **filt_kw)
    pos = rng.uniform(-2, 2, (1, n, net.d))
    if b["team"] == "uni":
        pos[..., 2] = rng.uniform(-3, 3, (1, n))
    if b["team"] == "di":
        pos[..., 2:] = 0.0
    sim_kw = {"x0": torch.as_tensor(pos, dtype=F64), "steps": 3, **_kw(case, "simulate")}
    return simulate(filt, sim_kw.pop("x0"), progress=False, **sim_kw)


def _names(msg: str, owner: str, name: str) -> bool:
    words = set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", msg))
    owners = {"agent": {"SingleIntegrator", "Unicycle", "DoubleIntegrator"}, "certificate": {"QuadraticGoal", "LookaheadGoal"}}
    aliases = {"x0": {"x", "x0", "state"}, "lower": {"lower", "bounds"}, "upper": {"upper", "bounds"},
               "radius": {"radius", "bounds"}, "kind": {"kind", "bounds"}, "goals": {"goals", "certificate"},
               "sigma2_range": {"sigma2_range", "sigma2"},
               "dim": {"dim", "goals"}}  # another dim: the goals no longer fit (named)
    return bool(words & (aliases.get(name, {name}) | owners.get(owner, {owner})))


def judge(case) -> tuple[str, list[str]]:
    """``(outcome, errors)``: outcome ``rejected`` (a named error), ``ran`` or ``cut``."""
    muts = case["mutations"]
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            traj = build_and_run(case)
    except SimulationError as exc:
        msg = str(exc)
        m = re.match(r"error at step \d+: (ValueError|TypeError|ScenarioError): ", msg)
        if m and any(_names(msg, o, nm) for o, nm, _ in muts):
            return "rejected", []
        if m and "non-finite" in msg:  # the run became non-finite: loud, with the step and the partial run
            return "run-failed", []
        return "FAIL", [f"SimulationError not naming the parameter: {msg[:400]}"]
    except (ValueError, TypeError) as exc:
        msg = str(exc)
        if any(_names(msg, o, nm) for o, nm, _ in muts):
            return "rejected", []
        return "FAIL", [f"{type(exc).__name__} not naming {[f'{o}.{nm}' for o, nm, _ in muts]}: {msg[:400]}\n"
                        + traceback.format_exc(limit=4)]
    except Exception as exc:  # noqa: BLE001 - the invariant under test
        return "FAIL", [f"{type(exc).__name__}: {str(exc)[:400]}\n" + traceback.format_exc(limit=6)]
    errs = []
    T = traj.T
    if not traj.cut and not (np.isfinite(traj.x).all() and np.isfinite(traj.steps["u"]).all()):
        errs.append("non-finite state or input in an uncut run")
    nan_given = [f"{o}.{nm}" for o, nm, v in muts if isinstance(v, float) and math.isnan(v)]
    if nan_given:
        errs.append(f"NaN accepted for {nan_given} (the run {'was cut' if traj.cut else f'ran {T} steps'})")
    return ("cut" if traj.cut else "ran") if not errs else "FAIL", errs


def main(argv=None) -> int:
    args, seeds = campaign_args(argv, __doc__.splitlines()[0], cases=500)
    # teams of 2-5 agents: one thread unless NETALT_THREADS says otherwise (netalt.threads; the
    # default threads oversubscribe such small batched ops, docs/performance.md "Threads")
    use_threads(5)
    counts, fails, t0 = {}, [], time.time()
    for seed in seeds:
        case = draw(seed)
        outcome, errs = judge(case)
        counts[outcome] = counts.get(outcome, 0) + 1
        if errs:
            fails.append((seed, case, errs))
        log_case(args.out, dict(seed=seed, outcome=outcome, errors=errs, sites=[f"{o}.{nm}" for o, nm, _ in case["mutations"]]))
        if args.verbose:
            print(seed, case["base"], [(o, nm, repr(v)[:60]) for o, nm, v in case["mutations"]], "->", outcome, *errs)
    print(f"netalt fuzz_api: {len(seeds)} cases (seeds {seeds[0]}..{seeds[-1]}) in {time.time() - t0:.0f} s: {counts}")
    return finish(fails, _describe, most=25)


def _describe(case, errs) -> str:
    return f"{[(o, nm, repr(v)[:40]) for o, nm, v in case['mutations']]}: {errs[0].splitlines()[0][:300]}"


if __name__ == "__main__":
    sys.exit(main())
