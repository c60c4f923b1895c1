"""Scenario specifications: a nested dict (from TOML or built in), validated, then built.

Schema (every key optional unless marked; see docs/scenarios.md)::

    name, description, dt (> 0), steps (>= 1), integrator ("rk4" | "euler"), arrive_tol
    colors = [...]                          # one matplotlib colour per agent (optional)
    [agents]   type = "single_integrator" | "unicycle" | "double_integrator", lookahead,
               groups = [{type, count, lookahead}],  # heterogeneous teams instead of type
               initial = [[...], ...]  (required, (n, d)),  goals = [[...], ...] (required, (n, p))
               weights = [...] | [[t, [...]], ...]   # constant or a piecewise-constant schedule
    [certificate] type = "quadratic" | "lookahead", sigma1, sigma2, tau
    [[couplings]] type = "repulsion", gamma, delta, cutoff, eps
                  type = "formation", gain, offsets, edges = [[src, dst], ...], directed
    [rule]     enabled, order, quadratic, rate, accounting, team
    [nominal]  type = "clf" | "goto", gain, vmax
    [bounds]   kind = "none" | "box" | "norm", radius, lower, upper
    solver = "auto" | "exact" | "qpth";  objective = "track" | "min_norm"
"""
from __future__ import annotations

import copy
import difflib
import math
from dataclasses import dataclass

import networkx as nx
import numpy as np
import torch

from ..agents import AGENTS
from ..certificates import LookaheadGoal, QuadraticGoal
from ..agents.rider import CruiseGoal
from ..couplings import Drafting, Formation, Repulsion
from ..filter import HamiltonFilter
from ..network import Network
from ..nominal import GoToGoal, MinNormCLF
from ..qp import InputBounds
from ..rule import RuleOptions

__all__ = ["ScenarioError", "validate_spec", "build", "Built", "apply_overrides", "DEFAULTS"]


class ScenarioError(ValueError):
    """A scenario field is missing, misspelt or out of range; the message names it."""


DEFAULTS = {
    "name": "custom",
    "description": "",
    "dt": 0.01,
    "steps": 1000,
    "integrator": "rk4",
    "arrive_tol": 0.05,
    "colors": [],
    "seed": 0,
    "solver": "auto",
    "objective": "track",
    "agents": {"type": "single_integrator", "lookahead": 0.1, "groups": [], "initial": None, "goals": None, "weights": None, "jitter": 0.0},
    "certificate": {"type": "quadratic", "sigma1": 1.0, "sigma2": 1.0, "tau": 0.5, "speeds": None},
    "couplings": [],
    "rule": {"enabled": True, "order": "second", "quadratic": True, "rate": "backward", "accounting": "out", "team": "off"},
    "nominal": {"type": "clf", "gain": 1.0, "vmax": 1.0},
    "bounds": {"kind": "none", "radius": None, "lower": None, "upper": None},
}
_COUPLING_KEYS = {
    "repulsion": {"type", "gamma", "delta", "cutoff", "eps"},
    "drafting": {"type", "r_max", "decay", "bike_length", "range", "mode", "guard_gap", "guard_decel", "rho", "cda", "mass"},
    "formation": {"type", "gain", "offsets", "edges", "directed"},
}
_GROUP_KEYS = {"type", "count", "lookahead"}


def _suggest(key, allowed):
    close = difflib.get_close_matches(str(key), list(allowed), n=1)
    return f"; did you mean {close[0]!r}?" if close else ""


def _check_keys(d: dict, allowed, where: str):
    for k in d:
        if k not in allowed:
            raise ScenarioError(f"unknown key {where}{k!r}{_suggest(k, allowed)} (allowed: {sorted(allowed)})")


def validate_spec(spec: dict) -> dict:
    """Merge ``spec`` over :data:`DEFAULTS` and check every field; returns the full spec.

    Raises :class:`ScenarioError` naming the field, the value and what is allowed.
    """
    if not isinstance(spec, dict):
        raise ScenarioError(f"a scenario must be a table/dict, got {type(spec).__name__}")
    _check_keys(spec, DEFAULTS, "")
    full = copy.deepcopy(DEFAULTS)
    for k, v in spec.items():
        if isinstance(DEFAULTS[k], dict):
            if not isinstance(v, dict):
                raise ScenarioError(f"{k} must be a table, got {v!r}")
            _check_keys(v, DEFAULTS[k], f"{k}.")
            full[k].update(copy.deepcopy(v))
        else:
            full[k] = copy.deepcopy(v)
    dt = full["dt"]
    if not (isinstance(dt, (int, float)) and not isinstance(dt, bool) and math.isfinite(dt) and dt > 0):
        raise ScenarioError(f"dt must be a finite number > 0, got {dt!r}")
    st = full["steps"]
    if not (isinstance(st, int) and not isinstance(st, bool) and st >= 1):
        raise ScenarioError(f"steps must be an integer >= 1, got {st!r}")
    if full["integrator"] not in ("rk4", "euler"):
        raise ScenarioError(f"integrator must be 'rk4' or 'euler', got {full['integrator']!r}{_suggest(full['integrator'], ('rk4', 'euler'))}")
    if full["solver"] not in ("auto", "exact", "qpth"):
        raise ScenarioError(f"solver must be 'auto', 'exact' or 'qpth', got {full['solver']!r}{_suggest(full['solver'], ('auto', 'exact', 'qpth'))}")
    if full["objective"] not in ("track", "min_norm"):
        raise ScenarioError(f"objective must be 'track' or 'min_norm', got {full['objective']!r}")
    ag = full["agents"]
    for key in ("initial", "goals"):
        if ag[key] is None:
            raise ScenarioError(f"agents.{key} is required")
    if ag["groups"]:
        for i, g in enumerate(ag["groups"]):
            _check_keys(g, _GROUP_KEYS, f"agents.groups[{i}].")
            if g.get("type") not in AGENTS:
                raise ScenarioError(f"agents.groups[{i}].type must be one of {sorted(AGENTS)}, got {g.get('type')!r}{_suggest(g.get('type'), AGENTS)}")
    elif ag["type"] not in AGENTS:
        raise ScenarioError(f"agents.type must be one of {sorted(AGENTS)}, got {ag['type']!r}{_suggest(ag['type'], AGENTS)}")
    if full["certificate"]["type"] not in ("quadratic", "lookahead", "cruise"):
        raise ScenarioError(f"certificate.type must be 'quadratic' or 'lookahead', got {full['certificate']['type']!r}")
    if not isinstance(full["couplings"], list):
        raise ScenarioError(f"couplings must be a list of tables, got {full['couplings']!r}")
    for i, c in enumerate(full["couplings"]):
        if not isinstance(c, dict) or c.get("type") not in _COUPLING_KEYS:
            t = c.get("type") if isinstance(c, dict) else c
            raise ScenarioError(f"couplings[{i}].type must be one of {sorted(_COUPLING_KEYS)}, got {t!r}{_suggest(t, _COUPLING_KEYS)}")
        _check_keys(c, _COUPLING_KEYS[c["type"]], f"couplings[{i}].")
    if full["nominal"]["type"] not in ("clf", "goto"):
        raise ScenarioError(f"nominal.type must be 'clf' or 'goto', got {full['nominal']['type']!r}")
    try:
        RuleOptions(**full["rule"])
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
    return full


@dataclass
class Built:
    """A built scenario: everything :func:`netalt.simulate` needs."""

    spec: dict
    net: Network
    filter: HamiltonFilter
    x0: torch.Tensor
    steps: int
    integrator: str


def _agents(ag: dict):
    def make(t, lookahead):
        cls = AGENTS[t]
        return cls(lookahead=lookahead) if t == "unicycle" else cls()

    if ag["groups"]:
        out = []
        for g in ag["groups"]:
            cnt = g.get("count")
            if not (isinstance(cnt, int) and cnt >= 1):
                raise ScenarioError(f"agents.groups count must be an integer >= 1, got {cnt!r}")
            out.append((make(g["type"], g.get("lookahead", ag["lookahead"])), cnt))
        return out
    return make(ag["type"], ag["lookahead"])


def _array(value, name, ndim):
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ScenarioError(f"{name} must be a numeric array, got {value!r}") from None
    if arr.ndim != ndim:
        raise ScenarioError(f"{name} must be {ndim}-D, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ScenarioError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def initial_states(full: dict) -> np.ndarray:
    """``agents.initial`` plus Gaussian noise of std ``agents.jitter`` drawn from ``seed``."""
    ag = full["agents"]
    x0 = _array(ag["initial"], "agents.initial", 2)
    jit = ag["jitter"]
    if not (isinstance(jit, (int, float)) and math.isfinite(jit) and jit >= 0):
        raise ScenarioError(f"agents.jitter must be a finite number >= 0, got {jit!r}")
    if jit > 0:
        seed = full["seed"]
        if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
            raise ScenarioError(f"seed must be an integer >= 0, got {seed!r}")
        x0 = x0 + jit * np.random.default_rng(seed).standard_normal(x0.shape)
    return x0


def build(spec: dict) -> Built:
    """Validate ``spec`` and build the network, filter and initial state."""
    full = validate_spec(spec)
    ag = full["agents"]
    x0 = initial_states(full)
    goals = _array(ag["goals"], "agents.goals", 2)
    n = x0.shape[0]
    if goals.shape[0] != n:
        raise ScenarioError(f"agents.goals has {goals.shape[0]} rows but agents.initial has {n}")
    cert = full["certificate"]
    try:
        if cert["type"] == "quadratic":
            certificate = QuadraticGoal(goals, sigma1=cert["sigma1"], sigma2=cert["sigma2"])
        else:
            certificate = LookaheadGoal(goals, tau=cert["tau"], sigma1=cert["sigma1"], sigma2=cert["sigma2"])
        if cert["type"] == "cruise":  # riders: target speeds, goals = finish lines (docs/platoon.md)
            if cert["speeds"] is None:
                raise ScenarioError("certificate.speeds is required for a cruise certificate")
            certificate = CruiseGoal(cert["speeds"], finish=goals[:, 0], sigma1=cert["sigma1"], sigma2=cert["sigma2"])
        couplings = []
        for i, c in enumerate(full["couplings"]):
            kw = {k: v for k, v in c.items() if k != "type"}
            if c["type"] == "repulsion":
                couplings.append(Repulsion(**kw))
            elif c["type"] == "drafting":
                couplings.append(Drafting(**kw))
            else:
                edges = kw.pop("edges", None)
                directed = kw.pop("directed", False)
                offsets = _array(kw.pop("offsets", goals.tolist()), f"couplings[{i}].offsets", 2)
                G = nx.DiGraph() if directed else nx.Graph()
                G.add_nodes_from(range(n))
                if edges is None:
                    raise ScenarioError(f"couplings[{i}].edges is required for a formation")
                G.add_edges_from([tuple(e) for e in edges])
                couplings.append(Formation(G, offsets, nodelist=list(range(n)), **kw))
        net = Network(_agents(ag), n=None if ag["groups"] else n, couplings=couplings, certificate=certificate)
    except ScenarioError:
        raise
    except (ValueError, TypeError) as exc:
        raise ScenarioError(str(exc)) from None
    if x0.shape != (net.n, net.d):
        raise ScenarioError(f"agents.initial must have shape (n, d) = ({net.n}, {net.d}), got {x0.shape}")
    weights = ag["weights"] if ag["weights"] is not None else [1.0] * n
    nom = full["nominal"]
    nominal = MinNormCLF() if nom["type"] == "clf" else GoToGoal(gain=nom["gain"], vmax=nom["vmax"])
    b = full["bounds"]
    try:
        bounds = InputBounds(**{k: v for k, v in b.items() if v is not None})
        filt = HamiltonFilter(net, weights=weights, dt=full["dt"], rule=RuleOptions(**full["rule"]),
                              nominal=nominal, bounds=bounds, solver=full["solver"], objective=full["objective"])
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
    return Built(full, net, filt, torch.as_tensor(x0).unsqueeze(0), full["steps"], full["integrator"])


def _parse_value(text: str):
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    try:
        import json

        return json.loads(text)
    except ValueError:
        return text


def apply_overrides(spec: dict, items) -> dict:
    """Apply ``key=value`` overrides with dotted keys (``rule.quadratic=false``,
    ``couplings.0.gamma=0.2``, ``agents.weights=[1,1e3]``); values parse as JSON when they can."""
    spec = copy.deepcopy(spec)
    for item in items or ():
        if "=" not in item:
            raise ScenarioError(f"--set expects key=value, got {item!r}")
        key, text = item.split("=", 1)
        parts = key.strip().split(".")
        if parts[0] not in DEFAULTS:
            raise ScenarioError(f"unknown key {parts[0]!r} in --set {item!r}{_suggest(parts[0], DEFAULTS)}")
        node = spec
        for part in parts[:-1]:
            if isinstance(node, list):
                node = node[int(part)]
            else:
                if part not in node:
                    node[part] = {}
                node = node[part]
        last = parts[-1]
        if isinstance(node, list):
            node[int(last)] = _parse_value(text)
        else:
            node[last] = _parse_value(text)
    return spec
