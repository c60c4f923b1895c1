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

from .metrics import compute_metrics
from .scenarios import BATCHABLE, ScenarioError, build, set_path, structure_key, validate_spec
from .simulate import simulate

__all__ = ["expand_grid", "build_batch", "run_batch", "sweep", "plan", "BATCHABLE", "load_sweep", "write_rows", "read_done"]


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
                # "a,b" sets several fields to one value (e.g. a start and its goal).
                for sub in k.split(","):
                    set_path(spec, sub.strip(), copy.deepcopy(v), where=f"grid key {k!r}")
            spec["seed"] = int(seed)
            point["seed"] = int(seed)
            out.append((spec, point))
    return out


def build_batch(specs: Sequence[dict]):
    """One batched :class:`~netalt.scenarios.Built` for specs of one structure:
    ``build(specs, batched=True)``, returned as ``(built, full_specs)``. ``built.x0`` is
    ``(B, n, d)``; goals ``(B, n, p)``, weights and gains ``(B, n)``, per scenario.
    """
    built = build(specs, batched=True)
    return built, built.specs


def _scalar_metrics(m: dict, n: int) -> dict:
    row = {}
    for k in ("all_arrived", "min_separation", "infeasible_steps", "infeasible_agent_steps", "consistency_violations",
              "consistency_checked_steps", "max_sum_w_phi2", "cut", "cut_reason"):
        if k in m:
            row[k] = m[k]
    row["health"] = m["health"]["flag"] or "ok"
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


def _point_label(point: dict) -> str:
    vals = ", ".join(f"{k} = {v!r}" for k, v in point.items() if k != "index")
    return f"grid point {point.get('index', '?')} ({vals})"


def plan(base: dict, grid: dict | None = None, *, seeds: Iterable[int] = (0,), chunk: int = 256,
         done: set | None = None) -> tuple[list, int]:
    """The batches a sweep will run, every scenario validated and every batch built first.

    Returns ``(tasks, n_todo)``: ``tasks`` is a list of chunks, each a list of ``(spec, point)``.
    Raises :class:`ScenarioError` naming the first bad grid point before anything runs.
    """
    if not (isinstance(chunk, int) and not isinstance(chunk, bool) and chunk >= 1):
        raise ScenarioError(f"chunk must be an integer >= 1, got {chunk!r}")
    seeds = list(seeds)
    if not seeds or not all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in seeds):
        raise ScenarioError(f"seeds must be a non-empty list of integers >= 0, got {seeds!r}")
    items = expand_grid(base, grid, seeds)
    for i, (spec, point) in enumerate(items):
        point["index"] = i
    todo = [it for it in items if not done or it[1]["index"] not in done]
    groups: dict[str, list] = {}
    for spec, point in todo:
        try:
            key = structure_key(validate_spec(spec))
        except ScenarioError as exc:
            raise ScenarioError(f"{_point_label(point)}: {exc}") from None
        groups.setdefault(key, []).append((spec, point))
    tasks = [c for g in groups.values() for c in _chunks(g, chunk)]
    for c in tasks:  # what only the built objects can check (sizes), before any run
        try:
            build([s for s, _ in c], batched=True)
        except ScenarioError as exc:
            bad = next((p for s, p in c if not _builds(s)), c[0][1])
            raise ScenarioError(f"{_point_label(bad)}: {exc}") from None
    return tasks, len(todo)


def _builds(spec: dict) -> bool:
    try:
        build(spec)
        return True
    except ScenarioError:
        return False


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
    tasks, n_todo = plan(base, grid, seeds=seeds, chunk=chunk, done=done)
    rows: list[dict] = []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_todo, desc="sweep", unit="scenario")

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
    from .scenarios import load_scenario
    from .scenarios.errors import suggest
    from .scenarios.files import read_toml

    cfg = read_toml(path, what="sweep file")
    allowed = {"base", "scenario", "set", "grid", "seeds", "chunk"}
    for k in cfg:
        if k not in allowed:
            raise ScenarioError(f"unknown key {k!r} in sweep file{suggest(k, allowed)} (allowed: {sorted(allowed)})")
    if ("base" in cfg) == ("scenario" in cfg):
        raise ScenarioError("a sweep file needs exactly one of base = NAME_OR_FILE or a [scenario] table")
    base = load_scenario(cfg["base"]) if "base" in cfg else cfg["scenario"]
    if not isinstance(base, dict):
        raise ScenarioError(f"scenario must be a table, got {base!r}")
    sets = cfg.get("set", {})
    if not isinstance(sets, dict):
        raise ScenarioError(f"[set] must be a table of dotted keys, got {sets!r}")
    for k, v in sets.items():
        set_path(base, k, v, where="[set]")
    validate_spec(base)
    seeds = cfg.get("seeds", [0])
    if not (isinstance(seeds, list) and seeds and all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in seeds)):
        raise ScenarioError(f"seeds must be a non-empty list of integers >= 0, got {seeds!r}")
    grid = cfg.get("grid", {})
    if not isinstance(grid, dict):
        raise ScenarioError(f"[grid] must be a table of dotted key = [values], got {grid!r}")
    chunk = cfg.get("chunk", 256)
    if not (isinstance(chunk, int) and not isinstance(chunk, bool) and chunk >= 1):
        raise ScenarioError(f"chunk must be an integer >= 1, got {chunk!r}")
    return {"base": base, "grid": grid, "seeds": seeds, "chunk": chunk}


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
    try:
        with open(path, newline="") as fh:
            return {int(r["index"]) for r in csv.DictReader(fh) if (r.get("index") or "").isdigit()}
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ScenarioError(f"--resume: {path!r} is not a readable results table ({exc}); remove it or drop --resume") from None
