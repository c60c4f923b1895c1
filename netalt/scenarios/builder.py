"""From validated specs to objects: one builder, batched or not, through the registries.

``build(spec)`` builds one scenario; ``build(specs, batched=True)`` builds ``B`` scenarios of
one structure (they may differ only in :data:`BATCHABLE` fields) as one batch: states
``(B, n, d)``, goals ``(B, n, p)``, weights and gains ``(B, n)``. Both go through the same
functions, so scenario ``b`` of a batch is the scenario built alone.
"""
from __future__ import annotations

import copy
import inspect
import json
from dataclasses import dataclass, field

import networkx as nx
import numpy as np
import torch

from ..agents.rider import CruiseGoal
from ..certificates import LookaheadGoal
from ..couplings import Formation
from ..filter import HamiltonFilter
from ..network import Network
from ..nominal import OwnGoalCLF
from ..qp import InputBounds
from ..rule import RuleOptions
from . import checks as C
from .errors import ScenarioError
from .registry import resolve, table_params
from .spec import validate_spec

__all__ = ["Built", "build", "initial_states", "structure_key", "BATCHABLE"]

#: Fields that may differ between the scenarios of one batch.
BATCHABLE = (("agents", "initial"), ("agents", "goals"), ("agents", "weights"), ("agents", "jitter"),
             ("seed",), ("certificate", "sigma1"), ("certificate", "sigma2"), ("name",), ("description",),
             ("colors",), ("arrive_tol",))


@dataclass
class Built:
    """A built scenario (or batch): everything :func:`netalt.simulate` needs.

    ``x0`` is ``(B, n, d)`` (``B = 1`` for a single scenario); ``spec`` is the first full
    spec and ``specs`` all ``B`` of them.
    """

    spec: dict
    net: Network
    filter: HamiltonFilter
    x0: torch.Tensor
    steps: int
    integrator: str
    specs: list = field(default_factory=list)


def initial_states(full: dict) -> np.ndarray:
    """``agents.initial`` plus Gaussian noise of std ``agents.jitter`` drawn from ``seed``: ``(n, d)``."""
    ag = full["agents"]
    x0 = C.array(ag["initial"], "agents.initial", 2)
    if ag["jitter"] > 0:
        x0 = x0 + ag["jitter"] * np.random.default_rng(full["seed"]).standard_normal(x0.shape)
    return x0


def _goals_shared(full: dict) -> bool:
    """Whether goals are part of the structure (a built object keeps one (n, p) copy)."""
    cert = resolve("certificate", full["certificate"]["type"], "certificate.type")
    formation_on_goals = any(c["type"] == "formation" and c.get("offsets") is None for c in full["couplings"])
    return issubclass(cert, CruiseGoal) or formation_on_goals


def structure_key(full: dict) -> str:
    """Equal for two full specs exactly when they can share one batch."""
    s = copy.deepcopy(full)
    for path in BATCHABLE:
        if path == ("agents", "goals") and _goals_shared(full):
            continue
        node = s
        for p in path[:-1]:
            node = node[p]
        node.pop(path[-1], None)
    w = full["agents"]["weights"]
    if isinstance(w, list) and w and isinstance(w[0], (list, tuple)):
        s["agents"]["weights_schedule"] = w  # schedules are not batched
    return json.dumps(s, sort_keys=True, default=str)


def _make(cls, kwargs: dict, where: str):
    """``cls(**kwargs)``; whatever a constructor rejects becomes a ScenarioError naming ``where``."""
    try:
        return cls(**kwargs)
    except ScenarioError:
        raise
    except Exception as exc:  # the user-input boundary: constructors of user classes may raise anything
        kind = "" if isinstance(exc, (ValueError, TypeError)) else f"{type(exc).__name__}: "
        raise ScenarioError(f"{where}: {kind}{exc}") from None


def _agent(name, params: dict, lookahead, where: str):
    cls = resolve("agent", name, f"{where}.type")
    kwargs = dict(params)
    allowed, _ = table_params("agent", cls)
    if "lookahead" in allowed and "lookahead" not in kwargs:
        kwargs["lookahead"] = lookahead
    return _make(cls, kwargs, where)


def _team(ag: dict):
    if not ag["groups"]:
        return _agent(ag["type"], ag["params"], ag["lookahead"], "agents")
    return [(_agent(g["type"], g.get("params", {}), g.get("lookahead", ag["lookahead"]), f"agents.groups[{i}]"), g["count"])
            for i, g in enumerate(ag["groups"])]


def _per_scenario(fulls, section: str, key: str, default, n: int) -> np.ndarray:
    """``(B, n)``: each scenario's value of ``section.key`` broadcast to the team."""
    return np.stack([np.broadcast_to(np.asarray(f[section].get(key, default), dtype=np.float64), (n,)) for f in fulls])


def _certificate(fulls, goals: np.ndarray, batched: bool, types):
    gains = {g: _per_scenario(fulls, "certificate", g, 1.0, goals.shape[1]) for g in ("sigma1", "sigma2")} if batched else {}
    return _certificate_of(fulls[0]["certificate"], gains, goals, batched, types, "certificate")


def _certificate_of(table: dict, gains: dict, goals: np.ndarray, batched: bool, types, where: str):
    """A certificate from its table (``[certificate]``, or a nominal's own ``nominal.certificate``)."""
    cls = resolve("certificate", table["type"], f"{where}.type")
    kwargs = {**{k: v for k, v in table.items() if k != "type"}, **gains}
    if issubclass(cls, LookaheadGoal):
        for t in types:
            if t.state_dim < 2 * t.output_dim:
                raise ScenarioError(
                    f"{where}.type = {table['type']!r} needs agents whose state is (position, velocity), "
                    f"state_dim >= 2 * output_dim (e.g. double_integrator); {type(t).__name__} has "
                    f"state_dim {t.state_dim}, output_dim {t.output_dim}")
    if issubclass(cls, CruiseGoal):  # goals are finish lines s = goal (docs/platoon.md)
        kwargs["finish"] = goals[0, :, 0]
    elif _takes_goals(cls):
        kwargs["goals"] = goals if batched else goals[0]
    return _make(cls, kwargs, where)


def _nominal(table: dict, goals: np.ndarray, batched: bool, types):
    cls = resolve("nominal", table["type"], "nominal.type")
    kwargs = {k: v for k, v in table.items() if k != "type"}
    if issubclass(cls, OwnGoalCLF):
        kwargs["certificate"] = _certificate_of(kwargs["certificate"], {}, goals, batched, types, "nominal.certificate")
    return _make(cls, kwargs, "nominal")


def _takes_goals(cls) -> bool:
    try:
        return "goals" in inspect.signature(cls.__init__).parameters
    except (TypeError, ValueError):  # pragma: no cover
        return False


def _coupling(table: dict, i: int, goals0: np.ndarray):
    where = f"couplings[{i}]"
    cls = resolve("coupling", table["type"], f"{where}.type")
    kwargs = {k: v for k, v in table.items() if k != "type"}
    if cls is Formation:
        n = goals0.shape[0]
        G = nx.DiGraph() if kwargs.pop("directed", False) else nx.Graph()
        G.add_nodes_from(range(n))
        G.add_edges_from(tuple(e) for e in kwargs.pop("edges"))
        offsets = kwargs.pop("offsets", None)
        offsets = goals0 if offsets is None else C.array(offsets, f"{where}.offsets", 2)
        return _make(cls, dict(graph=G, offsets=offsets, nodelist=list(range(n)), **kwargs), where)
    return _make(cls, kwargs, where)


def _barrier(table: dict, i: int):
    where = f"barriers[{i}]"
    cls = resolve("barrier", table["type"], f"{where}.type")
    return _make(cls, {k: v for k, v in table.items() if k != "type"}, where)


def _fits(kw: dict, table: dict, n: int, m: int, B: int) -> None:
    """Bounds must broadcast to (B n, m) (box) or (B n,) (radius): checked here, not at step 0."""
    for key, shape in (("lower", (B * n, m)), ("upper", (B * n, m)), ("radius", (B * n,))):
        if key in kw:
            arr = np.asarray(kw[key], dtype=np.float64)
            try:
                np.broadcast_to(arr.reshape(-1) if key == "radius" else arr, shape)
            except ValueError:
                want = "one number, or one per agent" if key == "radius" else f"one number, (m,) = ({m},) or (n, m) = ({n}, {m})"
                raise ScenarioError(f"bounds.{key} of shape {np.shape(table[key])} does not fit the team: expected {want}") from None


def _bounds(table: dict, n: int, m: int, B: int) -> InputBounds:
    kw = {k: v for k, v in table.items() if v is not None and k != "on"}
    if B > 1 and n > 1:  # per-agent bounds (one row / entry per agent) repeat for every scenario
        if "radius" in kw and np.ndim(kw["radius"]) == 1 and len(kw["radius"]) == n:
            kw["radius"] = np.tile(np.asarray(kw["radius"], dtype=np.float64), B)
        for key in ("lower", "upper"):
            if key in kw and np.ndim(kw[key]) == 2 and len(kw[key]) == n:
                kw[key] = np.tile(np.asarray(kw[key], dtype=np.float64), (B, 1))
    _fits(kw, table, n, m, B)
    return _make(InputBounds, kw, "bounds")


def _weights(fulls, n: int, batched: bool):
    w = fulls[0]["agents"]["weights"]
    if w is None and not batched:
        return [1.0] * n
    if isinstance(w, list) and w and isinstance(w[0], (list, tuple)):
        return w  # a schedule: the same for the whole batch (structure_key)
    if not batched:
        return w
    return np.stack([np.broadcast_to(np.asarray(1.0 if f["agents"]["weights"] is None else f["agents"]["weights"],
                                                dtype=np.float64), (n,)) for f in fulls])


def build(spec, *, batched: bool = False) -> Built:
    """Validate and build one scenario, or (``batched=True``) a sequence of specs as one batch.

    Parameters
    ----------
    spec : dict, or sequence of dict when ``batched``
        Scenario specs (see :mod:`netalt.scenarios.spec`); a batch must share its structure
        (:func:`structure_key`).
    batched : bool, keyword-only
        Build ``B = len(spec)`` scenarios as one batch.

    Returns
    -------
    Built
        ``x0: (B, n, d)``; for a batch, goals ``(B, n, p)`` and weights, gains ``(B, n)``.
    """
    specs = list(spec) if batched else [spec]
    if not specs:
        raise ScenarioError("build(batched=True) needs at least one scenario, got none")
    fulls = [validate_spec(s) for s in specs]
    if len({structure_key(f) for f in fulls}) != 1:
        raise ScenarioError("a batch needs scenarios that differ only in batchable fields "
                            f"{['.'.join(p) for p in BATCHABLE]}")
    f0 = fulls[0]
    x0 = np.stack([initial_states(f) for f in fulls])
    goals = np.stack([C.array(f["agents"]["goals"], "agents.goals", 2) for f in fulls])
    B, n = x0.shape[:2]
    team = _team(f0["agents"])
    types = [t for t, _ in team] if isinstance(team, list) else [team]
    widths = {t.output_dim for t in types}
    # before the certificate reads the goals (a platoon's CruiseGoal takes goals[0, :, 0])
    if len(widths) == 1 and goals.shape[2] not in widths:
        raise ScenarioError(f"agents.goals must have shape (n, p) = ({n}, {widths.pop()}) (p = the agents' output "
                            f"size), got {goals.shape[1:]}")
    cert = _certificate(fulls, goals, batched, types)
    couplings = [_coupling(c, i, goals[0]) for i, c in enumerate(f0["couplings"])]
    try:
        net = Network(team, n=None if f0["agents"]["groups"] else n, couplings=couplings, certificate=cert)
    except (ValueError, TypeError) as exc:
        raise ScenarioError(str(exc)) from None
    if x0.shape[1:] != (net.n, net.d):
        raise ScenarioError(f"agents.initial must have shape (n, d) = ({net.n}, {net.d}), got {x0.shape[1:]}")
    if goals.shape[2] != net.p:
        raise ScenarioError(f"agents.goals must have shape (n, p) = ({net.n}, {net.p}) (p = the agents' output size), "
                            f"got {goals.shape[1:]}")
    nominal = _nominal(f0["nominal"], goals, batched, types)
    bounds = _bounds(f0["bounds"], n, net.m, B)
    try:
        filt = HamiltonFilter(net, weights=_weights(fulls, n, batched), dt=f0["dt"], rule=RuleOptions(**f0["rule"]),
                              nominal=nominal, bounds=bounds, solver=f0["solver"], objective=f0["objective"],
                              barriers=[_barrier(c, i) for i, c in enumerate(f0["barriers"])], bounds_on=f0["bounds"]["on"],
                              horizon=f0["horizon"])
    except (ValueError, TypeError) as exc:
        raise ScenarioError(str(exc)) from None
    return Built(f0, net, filt, torch.as_tensor(x0), f0["steps"], f0["integrator"], fulls)
