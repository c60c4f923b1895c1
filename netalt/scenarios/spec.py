"""Scenario specifications: a nested dict (from TOML or built in), validated field by field.

Schema (every key optional unless marked; see docs/scenarios.md)::

    name, description, dt (> 0), steps (>= 1), integrator (a name in netalt.integrators.INTEGRATORS:
    "rk4" | "euler"), arrive_tol (> 0), seed (>= 0), colors = [...]  # one matplotlib colour per agent
    solver (a name in netalt.qp.SOLVERS: "auto" | "exact" | "qpth");  objective = "track" | "min_norm" | "inclusive"
    horizon (> 0 [s], optional: look-ahead benefit terms, netalt.lookahead)
    [agents]   type = "single_integrator" | "unicycle" | "double_integrator" | "rider"
                      | "package.module:ClassName",  params = {...} (constructor arguments),
               lookahead (passed to types that take it, e.g. unicycle),
               groups = [{type, count, lookahead, params}],  # heterogeneous teams instead of type
               initial = [[...], ...]  (required, (n, d)),  goals = [[...], ...] (required, (n, p))
               weights = w | [...] | [[t, [...]], ...]   # constant or a piecewise-constant schedule
               jitter (>= 0, std of noise added to initial, drawn from seed)
    [certificate] type = "quadratic" (sigma1, sigma2) | "lookahead" (tau, sigma1, sigma2)
                         | "cruise" (speeds (n,), sigma1, sigma2; goals are finish lines)
                         | "package.module:ClassName" (its constructor's keywords; goals passed)
    [[couplings]] type = "repulsion" (gamma, delta, cutoff, eps)
                       | "formation" (gain, offsets, edges = [[src, dst], ...] (required), directed)
                       | "drafting" (r_max, decay, bike_length, range, mode, guard_gap, guard_decel,
                                     rho, cda, mass)
                       | "package.module:ClassName" (its constructor's keywords)
    [[barriers]]  type = "pairwise" (distance, sensing) | "obstacles" (centers, radii, margin)
                       | "walls" (lower, upper, margin) | "package.module:ClassName"
                  and alpha1, alpha2, relative_degree (split for pairwise)   (docs/barriers.md)
    [rule]     enabled, order, quadratic, rate, accounting, team, damping, sigma2_range, cross_drift
               (netalt.RuleOptions)
    [nominal]  type = "clf" (eps) | "goto" (gain, vmax) | "package.module:ClassName"
                      | "own_goal" (certificate = {a [certificate] table} (required), eps)
    [bounds]   kind = "none" | "box" (lower, upper) | "norm" (radius),
               on = "command" (u + u_N, what the robot receives) | "input" (u alone, the paper)

Every problem is a :class:`ScenarioError` naming the field and the value.  Checks that need
the built objects (state and input sizes) are made by :func:`netalt.scenarios.build`.
"""
from __future__ import annotations

import copy

from ..filter import BOUNDS_ON
from ..nominal import OwnGoalCLF
from ..rule import RuleOptions
from . import checks as C
from .errors import ScenarioError, suggest
from .registry import resolve, table_params

__all__ = ["ScenarioError", "validate_spec", "apply_overrides", "set_path", "DEFAULTS", "DT_MIN", "STEPS_MAX"]

#: Smallest accepted time step: below it ``(u - u_prev) / dt`` overflows the rule's rows.
DT_MIN = 1e-9
#: Largest accepted number of steps (every step is recorded in memory).
STEPS_MAX = 10_000_000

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
    "horizon": None,
    "agents": {"type": "single_integrator", "lookahead": 0.1, "params": {}, "groups": [], "initial": None,
               "goals": None, "weights": None, "jitter": 0.0},
    "certificate": {"type": "quadratic"},
    "couplings": [],
    "barriers": [],
    "rule": {"enabled": True, "order": "second", "quadratic": True, "rate": "backward", "accounting": "out", "team": "off", "damping": 0.0,
             "sigma2_range": None, "cross_drift": "source"},
    "nominal": {"type": "clf"},
    "bounds": {"kind": "none", "radius": None, "lower": None, "upper": None, "on": "command"},
}
_GROUP_KEYS = {"type", "count", "lookahead", "params"}
_TYPED = {"certificate": "certificate", "nominal": "nominal"}  # sections whose keys depend on their type


def _check_keys(d: dict, allowed, where: str):
    for k in d:
        if k not in allowed:
            raise ScenarioError(f"unknown key {where}{k!r}{suggest(k, allowed)} (allowed: {sorted(allowed)})")


def _merge(spec: dict) -> dict:
    if not isinstance(spec, dict):
        raise ScenarioError(f"a scenario must be a table/dict, got {type(spec).__name__}")
    _check_keys(spec, DEFAULTS, "")
    full = copy.deepcopy(DEFAULTS)
    for k, v in spec.items():
        if isinstance(DEFAULTS[k], dict):
            if not isinstance(v, dict):
                raise ScenarioError(f"{k} must be a table, got {v!r}")
            if k not in _TYPED:
                _check_keys(v, DEFAULTS[k], f"{k}.")
            full[k].update(copy.deepcopy(v))
        else:
            full[k] = copy.deepcopy(v)
    return full


def validate_spec(spec: dict) -> dict:
    """Merge ``spec`` over :data:`DEFAULTS` and check every field; returns the full spec.

    Raises :class:`ScenarioError` naming the field, the value and what is allowed.
    """
    full = _merge(spec)
    _check_top(full)
    n = _check_agents(full["agents"])
    _check_typed(full["certificate"], "certificate", "certificate", n)
    for key, kind in (("couplings", "coupling"), ("barriers", "barrier")):
        if not isinstance(full[key], list):
            raise ScenarioError(f"{key} must be a list of tables, got {full[key]!r}")
        for i, c in enumerate(full[key]):
            if not isinstance(c, dict):
                raise ScenarioError(f"{key}[{i}] must be a table, got {c!r}")
            _check_typed(c, kind, f"{key}[{i}]", n)
    _check_typed(full["nominal"], "nominal", "nominal", n)
    try:
        RuleOptions(**full["rule"])
    except (ValueError, TypeError) as exc:
        raise ScenarioError(str(exc)) from None
    _check_bounds(full["bounds"], n)
    if full["colors"]:
        C.colors(full["colors"], "colors", n)
    return full


def _check_top(full: dict) -> None:
    for key in ("name", "description"):
        if not isinstance(full[key], str):
            raise ScenarioError(f"{key} must be a string, got {full[key]!r}")
    dt = full["dt"]
    C.number(dt, "dt", gt=0, what="a finite number > 0")
    if dt < DT_MIN:
        raise ScenarioError(f"dt must be >= {DT_MIN:g} (smaller steps overflow the rate estimate (u - u_prev) / dt), got {dt!r}")
    st = full["steps"]
    if not (C.is_int(st) and st >= 1):
        raise ScenarioError(f"steps must be an integer >= 1, got {st!r}")
    if st > STEPS_MAX:
        raise ScenarioError(f"steps must be <= {STEPS_MAX} (every step is kept in memory), got {st!r}")
    resolve("integrator", full["integrator"], "integrator")
    resolve("solver", full["solver"], "solver")
    if full["objective"] not in ("track", "min_norm", "inclusive"):
        raise ScenarioError(f"objective must be 'track', 'min_norm' or 'inclusive', got {full['objective']!r}"
                            f"{suggest(full['objective'], ('track', 'min_norm', 'inclusive'))}")
    hz = full["horizon"]
    if hz is not None and not (isinstance(hz, (int, float)) and not isinstance(hz, bool) and 0 < hz < float("inf")):
        raise ScenarioError(f"horizon must be a finite number > 0 [s] (look-ahead benefit terms) or absent, got {hz!r}")
    C.number(full["arrive_tol"], "arrive_tol", gt=0, what="a finite number > 0")
    if not (C.is_int(full["seed"]) and full["seed"] >= 0):
        raise ScenarioError(f"seed must be an integer >= 0, got {full['seed']!r}")
    if not isinstance(full["colors"], list):
        raise ScenarioError(f"colors must be a list of matplotlib colours, one per agent, got {full['colors']!r}")


def _check_agents(ag: dict) -> int:
    for key in ("initial", "goals"):
        if ag[key] is None:
            raise ScenarioError(f"agents.{key} is required")
    x0 = C.array(ag["initial"], "agents.initial", 2, max_abs=C.COORD_MAX)
    n = x0.shape[0]
    if n < 1:
        raise ScenarioError("agents.initial must have at least one row (one agent)")
    goals = C.array(ag["goals"], "agents.goals", 2, max_abs=C.COORD_MAX)
    if goals.shape[0] != n:
        raise ScenarioError(f"agents.goals has {goals.shape[0]} rows but agents.initial has {n}")
    C.number(ag["lookahead"], "agents.lookahead", gt=0, what="a finite number > 0")
    C.number(ag["jitter"], "agents.jitter", ge=0, what="a finite number >= 0")
    if ag["jitter"] > C.COORD_MAX:
        raise ScenarioError(f"agents.jitter must be <= {C.COORD_MAX:g} (the states must stay finite), got {ag['jitter']!r}")
    if not isinstance(ag["groups"], list):
        raise ScenarioError(f"agents.groups must be a list of tables {{type, count}}, got {ag['groups']!r}")
    if ag["groups"]:
        total = 0
        for i, g in enumerate(ag["groups"]):
            where = f"agents.groups[{i}]"
            if not isinstance(g, dict):
                raise ScenarioError(f"{where} must be a table {{type, count}}, got {g!r}")
            _check_keys(g, _GROUP_KEYS, f"{where}.")
            cnt = g.get("count")
            if not (C.is_int(cnt) and cnt >= 1):
                raise ScenarioError(f"{where}.count must be an integer >= 1, got {cnt!r}")
            total += cnt
            if "lookahead" in g:
                C.number(g["lookahead"], f"{where}.lookahead", gt=0, what="a finite number > 0")
            _check_agent_type(g.get("type"), g.get("params", {}), f"{where}.type", f"{where}.params")
        if total != n:
            raise ScenarioError(f"agents.groups counts add up to {total} agents but agents.initial has {n} rows")
    else:
        _check_agent_type(ag["type"], ag["params"], "agents.type", "agents.params")
    C.weights(ag["weights"], "agents.weights", n)
    return n


def _check_agent_type(name, params, field: str, pfield: str) -> None:
    cls = resolve("agent", name, field)
    if not isinstance(params, dict):
        raise ScenarioError(f"{pfield} must be a table of {cls.__name__}'s constructor arguments, got {params!r}")
    allowed, any_key = table_params("agent", cls)
    if not any_key:
        _check_keys(params, allowed, f"{pfield}.")
    C.param_types(params, allowed, pfield)


def _check_typed(table: dict, kind: str, where: str, n: int) -> None:
    cls = resolve(kind, table.get("type"), f"{where}.type")
    allowed, any_key = table_params(kind, cls)
    rest = {k: v for k, v in table.items() if k != "type"}
    if not any_key:
        _check_keys(rest, allowed, f"{where}.")
    for k, default in allowed.items():
        if default is C.REQUIRED and k not in rest:
            raise ScenarioError(f"{where}.{k} is required for {where}.type = {table.get('type')!r}")
    C.param_types(rest, allowed, where)
    for g in ("sigma1", "sigma2"):
        if g in rest:
            arr = C.per_agent(rest[g], f"{where}.{g}", n, ge=0)
            if arr.size and arr.max() > C.GAIN_MAX:
                raise ScenarioError(f"{where}.{g} must be <= {C.GAIN_MAX:g} (sigma1 sigma2 V must stay finite), got {rest[g]!r}")
    if kind == "certificate" and "speeds" in rest:
        C.per_agent(rest["speeds"], f"{where}.speeds", n, scalar=False)
        C.array(rest["speeds"], f"{where}.speeds", 1, max_abs=C.COORD_MAX)
    if kind == "nominal" and issubclass(cls, OwnGoalCLF):  # the nominal's own certificate W
        sub = rest["certificate"]
        if not isinstance(sub, dict):
            raise ScenarioError(f"{where}.certificate must be a certificate table {{type = ..., ...}} "
                                f"(like [certificate]), got {sub!r}")
        _check_typed(sub, "certificate", f"{where}.certificate", n)
    if kind == "coupling" and table.get("type") == "formation":
        C.edges(rest["edges"], f"{where}.edges", n)
        if rest.get("offsets") is not None:
            C.array(rest["offsets"], f"{where}.offsets", 2, max_abs=C.COORD_MAX)


def _check_bounds(b: dict, n: int) -> None:
    kind = b["kind"]
    if kind not in ("none", "box", "norm"):
        raise ScenarioError(f"bounds.kind must be 'none', 'box' or 'norm', got {kind!r}{suggest(kind, ('none', 'box', 'norm'))}")
    if b["on"] not in BOUNDS_ON:
        raise ScenarioError(f"bounds.on must be one of {BOUNDS_ON}, got {b['on']!r}{suggest(b['on'], BOUNDS_ON)}")
    if b["radius"] is not None:
        C.per_agent(b["radius"], "bounds.radius", n, gt=0)
    for key in ("lower", "upper"):
        if b[key] is not None:
            arr = C.array(b[key], f"bounds.{key}", (0, 1, 2))
            if arr.ndim == 2 and arr.shape[0] not in (1, n):
                raise ScenarioError(f"bounds.{key} has {arr.shape[0]} rows, expected 1 or one per agent (n = {n})")


# ----------------------------------------------------------------------------- overrides
def _parse_value(text: str):
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    try:
        import json

        return json.loads(text)
    except ValueError:
        return text


def set_path(spec: dict, key: str, value, *, where: str = "") -> None:
    """Set the field at dotted ``key`` (``couplings.0.gamma``) of ``spec`` to ``value``.

    Tables on the way are created; list indices must exist. ``where`` names the source of
    the key in errors (``--set``, ``grid``).
    """
    parts = key.strip().split(".")
    src = f" in {where}" if where else ""
    if parts[0] not in DEFAULTS:
        raise ScenarioError(f"unknown key {parts[0]!r}{src}{suggest(parts[0], DEFAULTS)} (allowed: {sorted(DEFAULTS)})")
    node, path = spec, []
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        here = ".".join(path) or "the scenario"
        if isinstance(node, list):
            try:
                idx = int(part)
            except ValueError:
                raise ScenarioError(f"{key!r}{src}: {here} is a list, {part!r} is not an index") from None
            if not -len(node) <= idx < len(node):
                raise ScenarioError(f"{key!r}{src}: {here} has {len(node)} entries, index {idx} is out of range")
            if last:
                node[idx] = value
            else:
                node = node[idx]
        elif isinstance(node, dict):
            if last:
                node[part] = value
            else:
                node = node.setdefault(part, {})
        else:
            raise ScenarioError(f"{key!r}{src}: {here} is {node!r}, not a table or a list")
        path.append(part)


def apply_overrides(spec: dict, items) -> dict:
    """Apply ``key=value`` overrides with dotted keys (``rule.quadratic=false``,
    ``couplings.0.gamma=0.2``, ``agents.weights=[1,1e3]``); values parse as JSON when they can."""
    spec = copy.deepcopy(spec)
    for item in items or ():
        if not isinstance(item, str) or "=" not in item:
            raise ScenarioError(f"--set expects key=value, got {item!r}")
        key, text = item.split("=", 1)
        set_path(spec, key, _parse_value(text), where=f"--set {item!r}")
    return spec

