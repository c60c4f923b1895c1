"""CLI and TOML fuzz: random ``--set`` values, TOML types and sweep grids against the invariant
"exit 0, or exit 2 with one line naming a field, or (full runs only) exit 1 with a one-line
run message; never a traceback".

    .venv/bin/python scripts/fuzz_cli.py --cases 5000            # seeds 0..4999
    .venv/bin/python scripts/fuzz_cli.py --cases 200 --start 10000 -v
    .venv/bin/python scripts/fuzz_cli.py --case 1234 -v          # reproduce one seed

Each case takes a built-in scenario and applies 1-3 random mutations: a ``--set`` of a random
value of a random type at a path that exists, a misspelt one, one past the end of a list or
one into a number; or the same mutation written into a TOML file; or a sweep file whose grid
holds such values. Most cases stop where a run would start (``netalt run --check``, and for
sweeps the checks ``netalt sweep`` makes before running anything), so thousands are cheap; a
share (``--run-share``) runs the scenario for at most 3 steps through ``netalt run``.
Prints counts per category and outcome; exit 1 if any case broke the invariant.
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import io
import json
import math
import os
import random
import re
import sys
import tempfile
import time
import traceback
import warnings

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
os.environ.setdefault("MPLBACKEND", "Agg")

import torch  # noqa: E402

from netalt.cli import main as cli_main  # noqa: E402
from netalt.scenarios import BUILTIN, DEFAULTS, validate_spec  # noqa: E402

SCALARS = [0, 1, -1, 2, 3, 0.5, -0.5, 1e-300, 1e308, -1e308, 1e20, 9000000000000000000, math.nan, math.inf,
           -math.inf, True, False, None, "x", "", "rk4", "red", "tab:blue", "auto", "norm", "box", "formation",
           "unicycle", "cruise", "lookahead", "a:b", "os:path", "yes", "0.1"]


def _value(rng: random.Random, depth: int = 0):
    r = rng.random()
    if depth >= 3 or r < 0.55:
        return rng.choice(SCALARS)
    if r < 0.9:
        return [_value(rng, depth + 1) for _ in range(rng.randint(0, 4))]
    return rng.choice([{}, {"type": _value(rng, 3)}, {"a": _value(rng, depth + 1)}])


NAMES = ["single_integrator", "unicycle", "double_integrator", "rider", "quadratic", "lookahead", "cruise",
         "repulsion", "formation", "drafting", "clf", "goto", "rk4", "euler", "exact", "qpth", "auto", "none", "box",
         "norm", "hard", "smooth", "nearest", "all", "first", "second", "backward", "nominal", "out", "in_out", "in",
         "off", "global", "connected", "track", "min_norm", "tab:red", "#00ff00"]


def _plausible(rng: random.Random, current):
    """A value of the current one's kind: another number, another registered name, a list of
    another length; valid more often than not, so that the later checks are reached too."""
    if isinstance(current, bool):
        return rng.choice([not current, current, 0, 1, "true"])
    if isinstance(current, (int, float)):
        return rng.choice([0, 1, 2, -1, 0.5, 1e-3, 1e3, 1e-12, 1e12, 1e-200, 1e200, current, current * 2,
                           -current, float(current) if isinstance(current, int) else int(current), math.nan, math.inf])
    if isinstance(current, str):
        return rng.choice(NAMES + [current, current.upper(), current[:-1]])
    if isinstance(current, list):
        out = copy.deepcopy(current)
        if out and rng.random() < 0.5:
            k = rng.randrange(len(out))
            out[k] = _plausible(rng, out[k])
        elif out and rng.random() < 0.5:
            del out[rng.randrange(len(out))]
        elif out:
            out.append(copy.deepcopy(rng.choice(out)))
        return out
    if isinstance(current, dict) and current:
        out = copy.deepcopy(current)
        k = rng.choice(sorted(out))
        out[k] = _plausible(rng, out[k])
        return out
    return _value(rng)


def _mutated(rng: random.Random, current):
    """A value near the current one: one element of another type, one dropped or added, or a new value."""
    if rng.random() < 0.6:
        return _plausible(rng, current)
    if isinstance(current, list) and current and rng.random() < 0.6:
        out = copy.deepcopy(current)
        k = rng.randrange(len(out))
        choice = rng.random()
        if choice < 0.4:
            out[k] = _value(rng, 2)
        elif choice < 0.7:
            del out[k]
        else:
            out.append(copy.deepcopy(out[k]))
        return out
    if isinstance(current, (int, float)) and not isinstance(current, bool) and rng.random() < 0.4:
        return rng.choice([current * -1, current * 1e300, current * 1e-300, str(current), [current]])
    return _value(rng)


def _leaves(node, prefix=""):
    """Every dotted path of a spec (tables, list entries and leaves)."""
    out = []
    if isinstance(node, dict):
        for k, v in node.items():
            p = f"{prefix}{k}"
            out.append((p, v))
            out += _leaves(v, p + ".")
    elif isinstance(node, list):
        for i, v in enumerate(node):
            p = f"{prefix}{i}"
            out.append((p, v))
            out += _leaves(v, p + ".")
    return out


def _path(rng: random.Random, full: dict):
    paths = _leaves(full)
    path, cur = rng.choice(paths)
    r = rng.random()
    if r < 0.7:
        return path, cur
    parts = path.split(".")
    if r < 0.8:  # misspelt last key
        last = parts[-1]
        if len(last) > 2 and not last.isdigit():
            k = rng.randrange(len(last))
            parts[-1] = last[:k] + last[k + 1:]
        return ".".join(parts), None
    if r < 0.9:  # one level too deep (into a number, a string, a list)
        return path + "." + rng.choice(["x", "0", "9"]), None
    return path + ".9", None  # past the end of a list (or a new key of a table)


def _field_names() -> set:
    names = set()
    for k, v in DEFAULTS.items():
        names.add(k)
        if isinstance(v, dict):
            names |= set(v)
    from netalt.scenarios.registry import REGISTRIES, table_params

    for kind in ("agent", "coupling", "certificate", "nominal", "barrier"):
        if kind not in REGISTRIES:
            continue
        for cls in REGISTRIES[kind][0].values():
            names |= set(table_params(kind, cls)[0])
    # and the names of the inputs themselves (a file that is not TOML names the file)
    return names | {"type", "params", "count", "--set", "grid", "seeds", "chunk", "set", "base", "scenario", "sweep"}


FIELDS = _field_names()


def _names_a_field(msg: str) -> bool:
    words = set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*|--set", msg))
    return bool(words & FIELDS)


# ----------------------------------------------------------------------------- TOML writer (tomllib only reads)
def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v) if -(2**63) <= v < 2**63 else repr(float(v))
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v if x is not None) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items() if x is not None) + "}"
    raise TypeError(type(v))


def to_toml(spec: dict) -> str:
    return "\n".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in spec.items() if v is not None) + "\n"


def _set_raw(spec, path: str, value) -> bool:
    """Set a dotted path in a plain dict where it can be; False where it cannot (skipped)."""
    node = spec
    parts = path.split(".")
    for p in parts[:-1]:
        if isinstance(node, list) and p.isdigit() and int(p) < len(node):
            node = node[int(p)]
        elif isinstance(node, dict):
            node = node.setdefault(p, {})
        else:
            return False
    last = parts[-1]
    if isinstance(node, list) and last.isdigit() and int(last) < len(node):
        node[int(last)] = value
    elif isinstance(node, dict):
        node[last] = value
    else:
        return False
    return True


# ----------------------------------------------------------------------------- one case
def draw(seed: int, run_share: float) -> dict:
    rng = random.Random(seed)
    name = rng.choice(sorted(BUILTIN))
    full = validate_spec(BUILTIN[name])
    muts = []
    for _ in range(rng.choice([1, 1, 1, 2, 3])):
        path, cur = _path(rng, full)
        value = _mutated(rng, cur) if cur is not None and rng.random() < 0.8 else _value(rng)
        muts.append((path, value))
    r = rng.random()
    category = "set" if r < 0.55 else "toml" if r < 0.85 else "sweep"
    full_run = category != "sweep" and rng.random() < run_share
    return dict(seed=seed, scenario=name, category=category, mutations=muts, full_run=full_run,
                text_value=rng.random() < 0.15)


def _set_args(case) -> list:
    out = []
    for path, value in case["mutations"]:
        text = value if (case["text_value"] and isinstance(value, str)) else json.dumps(value)
        out += ["--set", f"{path}={text}"]
    return out


def _argv(case, tmp: str) -> list:
    steps = ["--set", "steps=3"] if case["full_run"] else []
    if case["category"] == "set":
        tail = steps + _set_args(case)
        head = ["run", case["scenario"]]
    elif case["category"] == "toml":
        spec = copy.deepcopy(BUILTIN[case["scenario"]])
        for path, value in case["mutations"]:
            _set_raw(spec, path, value)
        f = os.path.join(tmp, "s.toml")
        with open(f, "w") as fh:
            fh.write(to_toml(spec))
        head, tail = ["run", f], steps
    else:
        lines = [f'base = "{case["scenario"]}"', "seeds = [0]", "[set]", "steps = 2", "[grid]"]
        for path, value in dict(case["mutations"]).items():  # a key once (TOML forbids repeats)
            vals = [value] if isinstance(value, list) and value else value
            lines.append(f"{_toml_key(path)} = {_toml_value(vals if isinstance(vals, list) else [vals])}")
        f = os.path.join(tmp, "sweep.toml")
        with open(f, "w") as fh:
            fh.write("\n".join(lines) + "\n")
        return ["sweep", f, "--out", os.path.join(tmp, "out"), "--quiet"]
    if case["full_run"]:
        return head + ["--out", os.path.join(tmp, "out"), "--quiet", "--no-figures"] + tail
    return head + ["--check"] + tail


def _sweep_check(argv) -> int:
    """What `netalt sweep` does before running anything: load, plan (every point validated and built)."""
    from netalt.scenarios import ScenarioError
    from netalt.sweep import load_sweep, plan

    try:
        cfg = load_sweep(argv[1])
        plan(cfg["base"], cfg["grid"], seeds=cfg["seeds"], chunk=cfg["chunk"])
    except ScenarioError as exc:
        print(f"netalt: error: {exc}", file=sys.stderr)
        return 2
    return 0


def run_case(case) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        try:
            argv = _argv(case, tmp)
        except (TypeError, ValueError) as exc:  # a value TOML cannot hold (e.g. a mixed None)
            return dict(outcome="skipped", detail=str(exc))
        err, out = io.StringIO(), io.StringIO()
        try:  # warnings are recorded (counted), not printed: they are not the CLI's messages
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out), \
                    warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                rc = _sweep_check(argv) if argv[0] == "sweep" else cli_main(argv)
        except BaseException:  # noqa: BLE001 - the invariant under test
            return dict(outcome="FAIL", detail="traceback:\n" + traceback.format_exc(limit=6), argv=argv)
    lines = [ln for ln in err.getvalue().splitlines() if ln.strip()]
    res = _classify(case, rc, lines)
    res["warnings"] = len(caught)
    if res["outcome"] == "FAIL":
        res["argv"] = argv
    return res


def _classify(case, rc: int, lines: list) -> dict:
    if rc == 0:
        return dict(outcome="ok")
    if rc == 2 and len(lines) == 1 and lines[0].startswith("netalt: error: ") and _names_a_field(lines[0]):
        return dict(outcome="rejected", detail=lines[0])
    if rc == 1 and case["full_run"] and lines and all(ln.startswith("netalt: run") for ln in lines):
        return dict(outcome="run-failed", detail=lines[-1])
    return dict(outcome="FAIL", detail=f"exit {rc}, stderr {lines!r}")


def campaign(seeds, run_share: float, verbose: bool = False) -> dict:
    counts: dict = {}
    fails = []
    for seed in seeds:
        case = draw(seed, run_share)
        res = run_case(case)
        key = (case["category"] + ("+run" if case["full_run"] else ""), res["outcome"])
        counts[key] = counts.get(key, 0) + 1
        if res.get("warnings"):
            counts[("with-warnings", "-")] = counts.get(("with-warnings", "-"), 0) + 1
        if res["outcome"] == "FAIL":
            res.setdefault("argv", None)
            fails.append((seed, res))
        if verbose:
            print(seed, case["scenario"], case["category"], case["mutations"], "->", res["outcome"], res.get("detail", ""))
    return dict(counts=counts, fails=fails)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=1000)
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--case", type=int, default=None, help="run only this seed")
    ap.add_argument("--run-share", type=float, default=0.05, help="share of cases run for 3 steps (default 0.05)")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    seeds = [args.case] if args.case is not None else range(args.start, args.start + args.cases)
    t0 = time.time()
    res = campaign(seeds, args.run_share, args.verbose)
    n = sum(k for (c, _), k in res["counts"].items() if c != "with-warnings")
    print(f"netalt CLI/TOML fuzz: {n} cases (seeds {seeds[0]}..{seeds[-1]}) in {time.time() - t0:.0f} s")
    for (cat, outcome), k in sorted(res["counts"].items()):
        print(f"  {cat:10s} {outcome:10s} {k}")
    for seed, r in res["fails"][:20]:
        print(f"FAIL seed {seed}: {r['detail']}\n  argv: {r.get('argv')}")
    print(f"misbehaving: {len(res['fails'])}")
    return 1 if res["fails"] else 0


if __name__ == "__main__":
    sys.exit(main())
