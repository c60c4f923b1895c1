"""Sweeps: many scenarios of one structure advance as one batched tensor program.

A sweep is a base scenario, a grid of overrides and a list of seeds. Grid points that differ
only in *batchable* fields (initial states and their jitter/seed, goals, weights, sigma gains)
share one :class:`~netalt.network.Network` and one QP call per step; other fields (``dt``,
coupling parameters, rule options, ...) split the sweep into groups run one after the other.
Chunks of a group can run on a Dask cluster: each worker runs the vectorized path.
"""
from __future__ import annotations

import copy
import itertools
import json
import math
import os
from typing import Iterable, Sequence

import numpy as np
import torch

from .certificates import LookaheadGoal, QuadraticGoal
from .filter import HamiltonFilter
from .metrics import compute_metrics
from .network import Network
from .scenarios.spec import ScenarioError, _array, build, initial_states, validate_spec
from .simulate import simulate

__all__ = ["expand_grid", "build_batch", "run_batch", "sweep", "BATCHABLE"]

#: Fields that may differ between scenarios of one batch.
BATCHABLE = (("agents", "initial"), ("agents", "goals"), ("agents", "weights"), ("agents", "jitter"),
             ("seed",), ("certificate", "sigma1"), ("certificate", "sigma2"), ("name",), ("description",), ("colors",))


def _set(spec: dict, key: str, value):
    node = spec
    parts = key.split(".")
    for p in parts[:-1]:
        node = node[int(p)] if isinstance(node, list) else node.setdefault(p, {})
    last = parts[-1]
    if isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value


def expand_grid(base: dict, grid: dict[str, Sequence] | None = None, seeds: Iterable[int] = (0,)) -> list[tuple[dict, dict]]:
    """Every combination of the grid's values times every seed.

    Parameters
    ----------
    base : dict
        A scenario spec.
    grid : dict of dotted key -> list of values
        E.g. ``{"agents.weights.1": [1, 10, 100], "agents.initial.1.1,agents.goals.1.1": [0.0, 0.1]}``
        (a comma-separated key sets each of its fields to the value).
    seeds : iterable of int
        Written to ``seed`` (used by ``agents.jitter``).

    Returns
    -------
    list of (spec, point) with ``point`` the grid values and seed of each spec.
    """
    grid = dict(grid or {})
    for k, v in grid.items():
        if not isinstance(v, (list, tuple)) or not v:
            raise ScenarioError(f"grid[{k!r}] must be a non-empty list of values, got {v!r}")
    keys = list(grid)
    out = []
    for combo in itertools.product(*[grid[k] for k in keys]):
        for seed in seeds:
            spec = copy.deepcopy(base)
            point = dict(zip(keys, combo))
            for k, v in point.items():
                try:
                    # "a,b" sets several fields to one value (e.g. a start and its goal).
                    for sub in k.split(","):
                        _set(spec, sub.strip(), copy.deepcopy(v))
                except (IndexError, ValueError, KeyError, TypeError):
                    raise ScenarioError(f"grid key {k!r} does not address a field of the base scenario") from None
            spec["seed"] = int(seed)
            point["seed"] = int(seed)
            out.append((spec, point))
    return out


def _structure_key(full: dict) -> str:
    s = copy.deepcopy(full)
    for path in BATCHABLE:
        node = s
        for p in path[:-1]:
            node = node[p]
        node.pop(path[-1], None)
    w = full["agents"]["weights"]
    if w is not None and w and isinstance(w[0], (list, tuple)):
        s["agents"]["weights_schedule"] = w  # schedules are not batched
    return json.dumps(s, sort_keys=True, default=str)


def build_batch(specs: Sequence[dict]):
    """One batched :class:`~netalt.scenarios.spec.Built` for specs of one structure.

    Returns ``(built, fulls)``: ``built.x0`` is ``(B, n, d)``; goals, weights and gains are per
    scenario.
    """
    fulls = [validate_spec(s) for s in specs]
    keys = {_structure_key(f) for f in fulls}
    if len(keys) != 1:
        raise ScenarioError("build_batch needs scenarios that differ only in batchable fields "
                            f"{['.'.join(p) for p in BATCHABLE]}")
    b0 = build(fulls[0])
    n = b0.net.n
    x0 = np.stack([initial_states(f) for f in fulls])
    goals = np.stack([_array(f["agents"]["goals"], "agents.goals", 2) for f in fulls])
    if any(f["agents"]["weights"] is not None and f["agents"]["weights"] and isinstance(f["agents"]["weights"][0], (list, tuple)) for f in fulls):
        weights = b0.filter.weights
    else:
        weights = np.stack([np.broadcast_to(np.asarray(f["agents"]["weights"] if f["agents"]["weights"] is not None else [1.0] * n, dtype=np.float64), (n,)) for f in fulls])

    def gain(name):
        return np.stack([np.broadcast_to(np.asarray(f["certificate"][name], dtype=np.float64), (n,)) for f in fulls])

    c = fulls[0]["certificate"]
    if c["type"] == "quadratic":
        cert = QuadraticGoal(goals, sigma1=gain("sigma1"), sigma2=gain("sigma2"))
    else:
        cert = LookaheadGoal(goals, tau=c["tau"], sigma1=gain("sigma1"), sigma2=gain("sigma2"))
    team = [(t, len(g)) for t, g in zip(b0.net.agent_types, b0.net.groups)]
    if b0.net.homogeneous:
        net = Network(b0.net.agent_types[0], n=n, couplings=b0.net.couplings, certificate=cert)
    else:
        net = Network([b0.net.agent_types[int(k)] for k in b0.net.type_index], couplings=b0.net.couplings, certificate=cert)
    del team
    f0 = b0.filter
    filt = HamiltonFilter(net, weights=weights, dt=f0.dt, rule=f0.rule, nominal=f0.nominal, bounds=f0.bounds,
                          solver=f0.solver, objective=f0.objective)
    b0.net, b0.filter, b0.x0 = net, filt, torch.as_tensor(x0)
    return b0, fulls


def _scalar_metrics(m: dict, n: int) -> dict:
    row = {}
    for k in ("all_arrived", "min_separation", "infeasible_steps", "infeasible_agent_steps", "theorem1_violations",
              "theorem1_checked_steps", "max_sum_w_phi2", "cut"):
        if k in m:
            row[k] = m[k]
    arr = [a if a is not None else math.nan for a in m["arrival_time"]]
    row["deadlock"] = bool(any(m.get("deadlocked", [])))
    row["arrival_max"] = float(np.nanmax(arr)) if not all(math.isnan(a) for a in arr) else math.nan
    row["detour_mean"] = float(np.mean(m["detour"]))
    for i in range(n):
        row[f"arrival_time_{i}"] = arr[i]
        row[f"detour_{i}"] = m["detour"][i]
    return row


def run_batch(specs: Sequence[dict], points: Sequence[dict] | None = None, *, traj_dir: str | None = None,
              progress: bool = False) -> list[dict]:
    """Run specs of one structure as one batch; one tidy row of metrics per scenario."""
    built, fulls = build_batch(specs)
    traj = simulate(built.filter, built.x0, steps=built.steps, integrator=built.integrator,
                    record_edges=traj_dir is not None, progress=progress)
    rows = []
    for b, full in enumerate(fulls):
        m = compute_metrics(traj, scenario=b, arrive_tol=full["arrive_tol"])
        row = dict(points[b] if points is not None else {})
        row.update(_scalar_metrics(m, built.net.n))
        if traj_dir is not None:
            os.makedirs(traj_dir, exist_ok=True)
            name = f"scenario_{row.get('index', b):05d}.npz"
            traj.meta["spec"] = full
            traj.save(os.path.join(traj_dir, name), scenario=b)
            row["trajectory"] = name
        rows.append(row)
    return rows


def _chunks(items, size):
    for i in range(0, len(items), size):
        yield items[i : i + size]


def sweep(base: dict, grid: dict | None = None, *, seeds: Iterable[int] = (0,), chunk: int = 256,
          scheduler: str | None = None, traj_dir: str | None = None, progress: bool = True,
          done: set | None = None, on_rows=None) -> list[dict]:
    """Run every grid point and seed; returns one row of metrics per scenario.

    Parameters
    ----------
    base, grid, seeds :
        See :func:`expand_grid`.
    chunk : int
        Scenarios per batch (per Dask task).
    scheduler : None, "local", or a Dask scheduler address
        ``None`` runs in this process; ``"local"`` starts a Dask ``LocalCluster``; an address
        (``tcp://host:8786``) connects to a running cluster.
    traj_dir : str, optional
        Also write every scenario's trajectory there.
    done : set of int, optional
        Scenario indices to skip (a resumed sweep).
    on_rows : callable, optional
        Called with each finished chunk's rows (e.g. to append them to a file).
    """
    if not (isinstance(chunk, int) and chunk >= 1):
        raise ValueError(f"chunk must be an integer >= 1, got {chunk!r}")
    items = expand_grid(base, grid, seeds)
    for i, (spec, point) in enumerate(items):
        point["index"] = i
    todo = [it for it in items if not done or it[1]["index"] not in done]
    groups: dict[str, list] = {}
    for spec, point in todo:
        groups.setdefault(_structure_key(validate_spec(spec)), []).append((spec, point))
    tasks = [c for g in groups.values() for c in _chunks(g, chunk)]
    rows: list[dict] = []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(todo), desc="sweep", unit="scenario")

    def collect(r):
        rows.extend(r)
        if on_rows is not None:
            on_rows(r)
        if bar is not None:
            bar.update(len(r))

    if scheduler is None:
        for c in tasks:
            collect(run_batch([s for s, _ in c], [p for _, p in c], traj_dir=traj_dir))
    else:
        from dask.distributed import Client, LocalCluster, as_completed

        cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True) if scheduler == "local" else None
        client = Client(cluster if cluster is not None else scheduler)
        try:
            futs = [client.submit(run_batch, [s for s, _ in c], [p for _, p in c], traj_dir=traj_dir, pure=False) for c in tasks]
            for fut in as_completed(futs):
                collect(fut.result())
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    if bar is not None:
        bar.close()
    rows.sort(key=lambda r: r["index"])
    return rows


def load_sweep(path: str) -> dict:
    """Read a sweep TOML file: ``base`` (built-in name or scenario path) or an inline
    ``[scenario]`` table, optional ``[set]`` overrides, ``[grid]``, ``seeds``, ``chunk``."""
    import tomllib

    from .scenarios import load_scenario
    from .scenarios.spec import _suggest

    try:
        with open(path, "rb") as fh:
            cfg = tomllib.load(fh)
    except FileNotFoundError:
        raise ScenarioError(f"sweep file {path!r} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"sweep file {path!r} is not valid TOML: {exc}") from None
    allowed = {"base", "scenario", "set", "grid", "seeds", "chunk"}
    for k in cfg:
        if k not in allowed:
            raise ScenarioError(f"unknown key {k!r} in sweep file{_suggest(k, allowed)} (allowed: {sorted(allowed)})")
    if ("base" in cfg) == ("scenario" in cfg):
        raise ScenarioError("a sweep file needs exactly one of base = NAME_OR_FILE or a [scenario] table")
    base = load_scenario(cfg["base"]) if "base" in cfg else cfg["scenario"]
    for k, v in cfg.get("set", {}).items():
        _set(base, k, v)
    validate_spec(base)
    seeds = cfg.get("seeds", [0])
    if not (isinstance(seeds, list) and all(isinstance(x, int) and x >= 0 for x in seeds) and seeds):
        raise ScenarioError(f"seeds must be a non-empty list of integers >= 0, got {seeds!r}")
    return {"base": base, "grid": cfg.get("grid", {}), "seeds": seeds, "chunk": cfg.get("chunk", 256)}


def write_rows(rows: list[dict], path: str, *, append: bool = False) -> None:
    """Append/write rows to a CSV table (columns from the first row written)."""
    import csv

    exists = append and os.path.exists(path)
    fields = None
    if exists:
        with open(path, newline="") as fh:
            fields = next(csv.reader(fh), None)
    if not fields:
        fields = sorted({k for r in rows for k in r}, key=lambda k: (k != "index", k))
        exists = False
    with open(path, "a" if exists else "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields, extrasaction="ignore")
        if not exists:
            w.writeheader()
        for r in rows:
            w.writerow({k: (json.dumps(v) if isinstance(v, (list, dict)) else v) for k, v in r.items()})


def read_done(path: str) -> set:
    """Indices already in a results CSV (to resume a sweep)."""
    import csv

    if not os.path.exists(path):
        return set()
    with open(path, newline="") as fh:
        return {int(r["index"]) for r in csv.DictReader(fh) if r.get("index", "").isdigit()}
