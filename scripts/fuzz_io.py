#!/usr/bin/env python
"""Second fuzz campaign, the outside of a run (issue 12): resume, filesystem, sweeps.

    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python scripts/fuzz_io.py --cases 300 --start 0
    .venv/bin/python scripts/fuzz_io.py --case 17 -v          # one seed, what it did

Every case goes through ``netalt.cli.main`` in this process (a temporary folder per case) and
must end with exit 0, or exit 2 and one line ``netalt: error: ...``, or exit 1 and one line
``netalt: error: cannot write ...`` / ``netalt: run ...``; never a traceback; and no temporary
file (``.tmp*``, ``*.tmp.npz``, ``.probe-*``) left in any folder it wrote. Besides, per category
(``CATEGORIES``):

* **resume** (a built-in scenario with 0-2 valid overrides, ``N`` steps): ``extend`` (``k < N``
  steps, then ``--resume --set steps=N``: every array and metric equal to the uninterrupted
  ``N``-step run), ``again`` (``--resume`` of a finished run: exit 0, nothing changed),
  ``mismatch`` (another valid value of a field, or fewer steps: exit 2 naming ``--resume``, the
  saved file byte for byte unchanged), ``corrupt`` (a truncated, bit-flipped, empty or
  garbage ``trajectory.npz``, or a folder in its place: exit 2 naming the file), ``tamper``
  (a readable file whose arrays were changed: a non-finite or missing state, another team
  size, a missing field, a run of another scenario saved without its spec: exit 2, or a run
  equal to the uninterrupted one);
* **fs** (``--out`` that is a file, under a file, not writable; an output file that is a
  folder; a scenario or sweep path that is a folder, binary, empty, missing, not TOML):
  exit 2 naming the path, or 1 with "cannot write";
* **sweep** (a grid of 1-2 valid keys, batchable or not, 1-2 seeds, chunk 1-4, 2-5 steps):
  exit 0, one row per point and seed, strict JSON ``sweep.json``; one random row equal to its
  own single run (``run_scenario``) to ``1e-9``; the same sweep with another chunk size gives
  the same rows; a sweep whose table lost its last rows, resumed, gives the same rows again.

Prints counts per category and mode; exit 1 if any case misbehaved.
"""
from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import random
import sys
import tempfile
import time
import traceback
import warnings

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # scripts/fuzz_seeds.py
os.environ.setdefault("MPLBACKEND", "Agg")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from netalt.cli import main as cli_main  # noqa: E402
from netalt.scenarios import BUILTIN  # noqa: E402
from fuzz_seeds import campaign_args, finish, log_case  # noqa: E402

CATEGORIES = ("resume", "fs", "sweep")
RESUME_MODES = ("extend", "again", "mismatch", "corrupt", "tamper")
#: valid overrides: every value runs (checked by the ``extend`` mode of the campaign)
VALID = {"dt": [0.005, 0.01, 0.02], "integrator": ["euler", "rk4"], "rule.quadratic": [True, False],
         "solver": ["auto", "exact", "qpth"], "certificate.sigma1": [0.5, 1.0, 2.0], "rule.damping": [0.0, 0.5],
         "objective": ["track", "min_norm"], "seed": [0, 1, 7]}
SWEEP_KEYS = {"agents.weights.0": [0.1, 1.0, 10.0], "certificate.sigma2": [0.5, 1.0, 2.0], "seed": None,
              "agents.jitter": [0.0, 0.01], "dt": [0.01, 0.02], "rule.quadratic": [True, False]}
REL = 1e-9


# ----------------------------------------------------------------------------- running the CLI
def cli(argv) -> dict:
    """``netalt argv`` in process: ``{'rc', 'err' (lines), 'out', 'tb'}``; a traceback is caught."""
    err, out = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rc = cli_main(argv)
    except BaseException:  # noqa: BLE001 - the invariant under test
        return dict(rc=None, err=[], out="", tb=traceback.format_exc(limit=8))
    return dict(rc=rc, err=[ln for ln in err.getvalue().splitlines() if ln.strip()], out=out.getvalue(), tb=None)


def well_formed(r, *, allow=(0, 1, 2)) -> list[str]:
    """The invariant of every call: an allowed exit code and one message line of the right kind."""
    if r["tb"]:
        return ["traceback: " + r["tb"].strip().splitlines()[-1] + "\n" + r["tb"]]
    rc, lines = r["rc"], r["err"]
    if rc not in allow:
        return [f"exit {rc} (allowed {allow}), stderr {lines!r}"]
    if rc == 2 and not (len(lines) == 1 and lines[0].startswith("netalt: error: ")):
        return [f"exit 2 without one 'netalt: error:' line: {lines!r}"]
    if rc == 1 and not (lines and all(ln.startswith(("netalt: error: cannot write", "netalt: run")) for ln in lines)):
        return [f"exit 1 without a run / write message: {lines!r}"]
    return []


def junk(root: str) -> list[str]:
    """Temporary files left anywhere under ``root``."""
    out = []
    for d, _, files in os.walk(root):
        out += [os.path.join(d, f) for f in files if f.startswith((".tmp", ".probe-")) or f.endswith(".tmp.npz")]
    return [f"temporary file left behind: {os.path.relpath(p, root)}" for p in out]


def run_args(name, out, sets, *, resume=False):
    argv = ["run", name, "--out", out, "--quiet", "--no-figures"]
    for k, v in sets.items():
        argv += ["--set", f"{k}={json.dumps(v)}"]
    return argv + (["--resume"] if resume else [])


def npz(path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def same_arrays(a: dict, b: dict, *, skip=("meta",)) -> list[str]:
    errs = []
    for k in sorted(set(a) | set(b)):
        if k in skip:
            continue
        if k not in a or k not in b:
            errs.append(f"array {k!r} only in one of the two runs")
        elif a[k].shape != b[k].shape or not np.array_equal(a[k], b[k], equal_nan=True):
            errs.append(f"array {k!r} differs ({a[k].shape} vs {b[k].shape})")
    return errs


def same_metrics(a: dict, b: dict, prefix="") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        return [e for k in sorted(set(a) | set(b)) for e in same_metrics(a.get(k), b.get(k), f"{prefix}{k}.")]
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [e for i, (x, y) in enumerate(zip(a, b)) for e in same_metrics(x, y, f"{prefix}{i}.")]
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        if math.isclose(a, b, rel_tol=REL, abs_tol=1e-12):
            return []
    elif a == b:
        return []
    return [f"metric {prefix.rstrip('.')}: {a!r} vs {b!r}"]


# ----------------------------------------------------------------------------- resume
def draw_resume(rng: random.Random) -> dict:
    name = rng.choice(sorted(BUILTIN))
    sets = {k: rng.choice(VALID[k]) for k in rng.sample(sorted(VALID), rng.randint(0, 2))}
    N = rng.randint(3, 25)
    return dict(category="resume", mode=rng.choice(RESUME_MODES), scenario=name, sets=sets, N=N, k=rng.randint(1, N - 1),
                how=rng.randrange(1 << 30))


def case_resume(case, tmp) -> list[str]:
    name, sets, N, k = case["scenario"], case["sets"], case["N"], case["k"]
    full, part = os.path.join(tmp, "full"), os.path.join(tmp, "part")
    ref = cli(run_args(name, full, {**sets, "steps": N}))
    errs = well_formed(ref, allow=(0, 1))
    if errs or ref["rc"] != 0:  # a run the monitor cut (exit 1) is judged elsewhere; resume needs a finished one
        return errs
    mode, rng = case["mode"], random.Random(case["how"])
    if mode == "again":
        before = open(os.path.join(full, "trajectory.npz"), "rb").read()
        r = cli(run_args(name, full, {**sets, "steps": N}, resume=True))
        errs = well_formed(r, allow=(0,))
        if open(os.path.join(full, "trajectory.npz"), "rb").read() != before:
            errs.append("--resume of a finished run changed trajectory.npz")
        return errs
    first = cli(run_args(name, part, {**sets, "steps": k}))
    if well_formed(first, allow=(0,)):
        return ["the k-step run: " + e for e in well_formed(first, allow=(0,))]
    if mode == "extend":
        return _extend(name, sets, N, full, part)
    if mode == "mismatch":
        return _mismatch(name, sets, N, k, part, rng)
    if mode == "corrupt":
        return _corrupt(name, sets, N, part, rng)
    return _tamper(name, sets, N, k, full, part, tmp, rng)


def _extend(name, sets, N, full, part) -> list[str]:
    r = cli(run_args(name, part, {**sets, "steps": N}, resume=True))
    errs = well_formed(r, allow=(0,))
    if errs:
        return errs
    errs += same_arrays(npz(os.path.join(full, "trajectory.npz")), npz(os.path.join(part, "trajectory.npz")))
    with open(os.path.join(full, "metrics.json")) as a, open(os.path.join(part, "metrics.json")) as b:
        errs += same_metrics(json.load(a), json.load(b))
    return errs


def _mismatch(name, sets, N, k, part, rng) -> list[str]:
    path = os.path.join(part, "trajectory.npz")
    before = open(path, "rb").read()
    if rng.random() < 0.25:
        asked = {**sets, "steps": rng.randint(1, k - 1)} if k > 1 else None
        if asked is None:
            return []
    else:
        key = rng.choice(sorted(VALID))
        others = [v for v in VALID[key] if v != sets.get(key, _default(name, key))]
        asked = {**sets, key: rng.choice(others), "steps": N}
    r = cli(run_args(name, part, asked, resume=True))
    errs = well_formed(r, allow=(2,))
    if not errs and "--resume" not in r["err"][0]:
        errs.append(f"the refusal does not name --resume: {r['err'][0]}")
    if open(path, "rb").read() != before:
        errs.append("a refused --resume changed trajectory.npz")
    return errs


def _default(name, key):
    from netalt.scenarios import validate_spec

    node = validate_spec(BUILTIN[name])
    for p in key.split("."):
        node = node.get(p) if isinstance(node, dict) else None
    return node


def _corrupt(name, sets, N, part, rng) -> list[str]:
    path = os.path.join(part, "trajectory.npz")
    data = open(path, "rb").read()
    how = rng.choice(["truncate", "flip", "empty", "garbage", "folder"])
    if how == "folder":
        os.remove(path)
        os.makedirs(path)
    else:
        if how == "truncate":
            data = data[: rng.randrange(len(data))]
        elif how == "flip":
            data = bytearray(data)
            for _ in range(rng.randint(1, 8)):
                data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
            data = bytes(data)
        else:
            data = b"" if how == "empty" else bytes(rng.randrange(256) for _ in range(rng.randint(1, 4000)))
        with open(path, "wb") as fh:
            fh.write(data)
    r = cli(run_args(name, part, {**sets, "steps": N}, resume=True))
    # a flip may hit only padding or a field the run rewrites (exit 0 is fine there); never a traceback
    return [f"{how}: {e}" for e in well_formed(r, allow=(0, 2) if how == "flip" else (2,))]


def _tamper(name, sets, N, k, full, part, tmp, rng) -> list[str]:
    path = os.path.join(part, "trajectory.npz")
    z = npz(path)
    meta = json.loads(str(z["meta"]))
    how = rng.choice(["nan_state", "inf_state", "no_x", "fewer_agents", "no_field", "no_spec", "other_scenario",
                      "short_t", "bad_meta"])
    if how in ("nan_state", "inf_state"):
        z["x"] = z["x"].copy()
        z["x"][-1, rng.randrange(z["x"].shape[1]), 0] = math.nan if how == "nan_state" else math.inf
    elif how == "no_x":
        del z["x"]
    elif how == "fewer_agents":
        z["x"] = z["x"][:, :-1]
    elif how == "no_field":
        del z[rng.choice(sorted(k2 for k2 in z if k2 not in ("x", "t", "meta", "cut")))]
    elif how == "short_t":
        z["t"] = z["t"][:-1]
    elif how == "bad_meta":
        z["meta"] = np.array("{not json")
    else:  # a file without a spec (as Trajectory.save from the Python API writes it), maybe of another scenario
        if how == "other_scenario":
            other = rng.choice([s for s in sorted(BUILTIN) if s != name])
            r = cli(run_args(other, os.path.join(tmp, "other"), {"steps": k}))
            if well_formed(r, allow=(0,)):
                return []
            z = npz(os.path.join(tmp, "other", "trajectory.npz"))
            meta = json.loads(str(z["meta"]))
        meta.pop("spec", None)
        z["meta"] = np.array(json.dumps(meta))
    np.savez_compressed(path, **z)
    r = cli(run_args(name, part, {**sets, "steps": N}, resume=True))
    errs = well_formed(r, allow=(0, 1, 2))
    if not errs and r["rc"] == 0:  # accepted: then it must be the run it claims to continue
        if how in ("nan_state", "inf_state"):
            errs.append(f"{how}: a resume from a non-finite state exited 0")
        elif how not in ("no_spec",):
            errs += same_arrays(npz(os.path.join(full, "trajectory.npz")), npz(path))
    return [f"{how}: {e}" for e in errs]


# ----------------------------------------------------------------------------- filesystem
FS_MODES = ("out_is_file", "out_under_file", "out_not_writable", "traj_is_folder", "metrics_is_folder",
            "scenario_folder", "scenario_binary", "scenario_empty", "scenario_missing", "scenario_not_toml",
            "scenario_latin1", "sweep_out_is_file", "sweep_file_folder", "sweep_table_is_folder",
            "sweep_resume_garbage_json", "sweep_resume_garbage_csv")


def draw_fs(rng: random.Random) -> dict:
    return dict(category="fs", mode=rng.choice(FS_MODES), scenario=rng.choice(sorted(BUILTIN)), how=rng.randrange(1 << 30))


def case_fs(case, tmp) -> list[str]:
    mode, name, rng = case["mode"], case["scenario"], random.Random(case["how"])
    out = os.path.join(tmp, "out")
    steps = {"steps": 3}
    target = name
    if mode == "out_is_file":
        open(out, "w").close()
    elif mode == "out_under_file":
        open(os.path.join(tmp, "f"), "w").close()
        out = os.path.join(tmp, "f", "out")
    elif mode == "out_not_writable":
        out = rng.choice(["/proc/netalt-out", "/sys/netalt-out", "/proc/1/netalt"])
    elif mode in ("traj_is_folder", "metrics_is_folder"):
        os.makedirs(os.path.join(out, "trajectory.npz" if mode == "traj_is_folder" else "metrics.json"))
    elif mode.startswith("scenario_"):
        target = _scenario_file(mode, tmp, rng)
    elif mode.startswith("sweep_"):
        return _fs_sweep(mode, name, tmp, rng)
    r = cli(run_args(target, out, steps))
    errs = well_formed(r, allow=(1, 2))
    if not errs and mode in ("out_is_file", "out_under_file", "out_not_writable") and r["rc"] != 2:
        errs.append(f"an unusable --out gave exit {r['rc']}, not 2 before the run")
    return errs + junk(tmp)


def _scenario_file(mode, tmp, rng) -> str:
    path = os.path.join(tmp, "s.toml")
    if mode == "scenario_folder":
        os.makedirs(path)
    elif mode == "scenario_binary":
        with open(path, "wb") as fh:
            fh.write(bytes(rng.randrange(256) for _ in range(rng.randint(1, 500))) + b"\x00\xff")
    elif mode == "scenario_empty":
        open(path, "w").close()
    elif mode == "scenario_not_toml":
        with open(path, "w") as fh:
            fh.write(rng.choice(["dt = ", "[agents\n", "steps = 3\nsteps = 4\n", "{}", "x = [1, 2", "= 1"]))
    elif mode == "scenario_latin1":
        with open(path, "wb") as fh:
            fh.write('name = "caf\u00e9"\n'.encode("latin-1"))
    else:
        path = os.path.join(tmp, "missing", "s.toml")
    return path


def _fs_sweep(mode, name, tmp, rng) -> list[str]:
    f = os.path.join(tmp, "sweep.toml")
    with open(f, "w") as fh:
        fh.write(f'base = "{name}"\nseeds = [0, 1]\n[set]\nsteps = 2\n')
    out = os.path.join(tmp, "out")
    resume = []
    if mode == "sweep_out_is_file":
        open(out, "w").close()
    elif mode == "sweep_file_folder":
        os.remove(f)
        os.makedirs(f)
    elif mode == "sweep_table_is_folder":
        os.makedirs(os.path.join(out, "results.csv"))
    else:
        r = cli(["sweep", f, "--out", out, "--quiet"])
        if well_formed(r, allow=(0,)):
            return ["the sweep to resume: " + e for e in well_formed(r, allow=(0,))]
        which = "sweep.json" if mode == "sweep_resume_garbage_json" else "results.csv"
        with open(os.path.join(out, which), "wb") as fh:
            fh.write(rng.choice([b"", b"\xff\xfe\x00", b"{", b"index\nx\n", b"[1, 2]", b'"a"']))
        resume = ["--resume"]
    r = cli(["sweep", f, "--out", out, "--quiet"] + resume)
    return well_formed(r, allow=(0, 1, 2)) + junk(tmp)


# ----------------------------------------------------------------------------- sweeps
def draw_sweep(rng: random.Random) -> dict:
    name = rng.choice(sorted(BUILTIN))
    keys = rng.sample(sorted(SWEEP_KEYS), rng.randint(1, 2))
    grid = {}
    for key in keys:
        if key == "seed":
            continue
        vals = SWEEP_KEYS[key]
        grid[key] = rng.sample(vals, rng.randint(1, len(vals)))
    return dict(category="sweep", mode="grid", scenario=name, grid=grid, seeds=sorted(rng.sample(range(5), rng.randint(1, 2))),
                chunk=rng.randint(1, 4), chunk2=rng.randint(1, 4), steps=rng.randint(2, 5), how=rng.randrange(1 << 30))


def _sweep_file(case, path):
    lines = [f'base = "{case["scenario"]}"', f"seeds = {json.dumps(case['seeds'])}", f"chunk = {case['chunk']}",
             "[set]", f"steps = {case['steps']}", "[grid]"]
    lines += [f'"{k}" = {json.dumps(v)}'.replace("true", "true").replace("True", "true") for k, v in case["grid"].items()]
    with open(path, "w") as fh:
        fh.write("\n".join(lines) + "\n")


def read_rows(path) -> list[dict]:
    with open(path, newline="") as fh:
        return sorted(csv.DictReader(fh), key=lambda r: int(r["index"]))


def same_rows(a: list[dict], b: list[dict], what: str) -> list[str]:
    if [r["index"] for r in a] != [r["index"] for r in b]:
        return [f"{what}: indices {[r['index'] for r in a]} vs {[r['index'] for r in b]}"]
    errs = []
    for ra, rb in zip(a, b):
        for k in sorted(set(ra) | set(rb)):
            va, vb = ra.get(k), rb.get(k)
            if va == vb:
                continue
            try:
                if math.isclose(float(va), float(vb), rel_tol=REL, abs_tol=1e-12) or (math.isnan(float(va)) and math.isnan(float(vb))):
                    continue
            except (TypeError, ValueError):
                pass
            errs.append(f"{what}: row {ra['index']} {k}: {va!r} vs {vb!r}")
    return errs[:5]


def case_sweep(case, tmp) -> list[str]:
    f, out = os.path.join(tmp, "sweep.toml"), os.path.join(tmp, "out")
    _sweep_file(case, f)
    r = cli(["sweep", f, "--out", out, "--quiet"])
    errs = well_formed(r, allow=(0,))
    if errs:
        return errs
    rows = read_rows(os.path.join(out, "results.csv"))
    want = math.prod(len(v) for v in case["grid"].values()) * len(case["seeds"])
    if len(rows) != want or sorted(int(x["index"]) for x in rows) != list(range(want)):
        return [f"{len(rows)} rows, expected {want} (one per point and seed)"]
    try:
        with open(os.path.join(out, "sweep.json")) as fh:
            json.load(fh, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
    except ValueError as exc:
        errs.append(f"sweep.json is not strict JSON: {exc}")
    rng = random.Random(case["how"])
    errs += _single_equals_row(case, rows, rng.randrange(want), tmp)
    r2 = cli(["sweep", f, "--out", os.path.join(tmp, "out2"), "--quiet", "--chunk", str(case["chunk2"])])
    errs += well_formed(r2, allow=(0,)) or same_rows(rows, read_rows(os.path.join(tmp, "out2", "results.csv")), "chunk")
    keep = rng.randrange(want)
    table = os.path.join(out, "results.csv")
    with open(table, newline="") as fh:
        lines = fh.readlines()
    with open(table, "w", newline="") as fh:
        fh.writelines(lines[: 1 + keep])
    r3 = cli(["sweep", f, "--out", out, "--quiet", "--resume"])
    errs += well_formed(r3, allow=(0,)) or same_rows(rows, read_rows(table), "resume")
    return errs + junk(tmp)


def _single_equals_row(case, rows, i, tmp) -> list[str]:
    from netalt.scenarios import apply_overrides, get_builtin
    from netalt.sweep import expand_grid

    base = apply_overrides(get_builtin(case["scenario"]), [f"steps={case['steps']}"])
    spec, point = expand_grid(base, case["grid"], case["seeds"])[i]
    sets = {k: v for k, v in point.items() if "," not in k}
    sets["steps"] = case["steps"]
    one = os.path.join(tmp, f"single{i}")
    r = cli(run_args(case["scenario"], one, sets))
    if well_formed(r, allow=(0, 1)):
        return ["single run: " + e for e in well_formed(r, allow=(0, 1))]
    with open(os.path.join(one, "metrics.json")) as fh:
        m = json.load(fh)
    row = rows[i]
    errs = []
    checks = {"infeasible_steps": m.get("infeasible_steps"), "consistency_violations": m.get("consistency_violations"),
              "min_separation": m.get("min_separation"), "all_arrived": m.get("all_arrived"), "cut": m.get("cut")}
    checks.update({f"detour_{j}": d for j, d in enumerate(m.get("detour", []))})
    for k, v in checks.items():
        if k not in row:
            continue
        got = row[k]
        if isinstance(v, bool) or v is None:
            ok = got == str(v) or (v is None and got in ("", "None"))
        else:
            try:
                ok = math.isclose(float(got), float(v), rel_tol=REL, abs_tol=1e-12)
            except ValueError:
                ok = False
        if not ok:
            errs.append(f"row {i} {k} = {got!r}, its single run gives {v!r}")
    return errs


# ----------------------------------------------------------------------------- campaign
DRAW = {"resume": draw_resume, "fs": draw_fs, "sweep": draw_sweep}
RUN = {"resume": case_resume, "fs": case_fs, "sweep": case_sweep}


def draw(seed: int) -> dict:
    rng = random.Random(seed)
    cat = rng.choices(CATEGORIES, weights=(5, 2, 3))[0]
    return dict(seed=seed, **DRAW[cat](rng))


def run_case(case) -> list[str]:
    with tempfile.TemporaryDirectory() as tmp:
        try:
            return RUN[case["category"]](case, tmp)
        except Exception:  # noqa: BLE001 - a failure of the campaign itself is reported, not hidden
            return ["campaign error: " + traceback.format_exc(limit=6)]
        finally:
            for d, dirs, _ in os.walk(tmp):  # folders the case made read-only
                for x in dirs:
                    with contextlib.suppress(OSError):
                        os.chmod(os.path.join(d, x), 0o755)


def main(argv=None) -> int:
    args, seeds = campaign_args(argv, __doc__.splitlines()[0], cases=200)
    counts, fails, t0 = {}, [], time.time()
    for seed in seeds:
        case = draw(seed)
        errs = run_case(case)
        key = f"{case['category']}/{case['mode']}"
        cell = counts.setdefault(key, [0, 0])
        cell[0] += 1
        cell[1] += bool(errs)
        if errs:
            fails.append((seed, case, errs))
        log_case(args.out, dict(seed=seed, category=case["category"], mode=case["mode"], errors=errs))
        if args.verbose:
            print(seed, json.dumps(case, default=str), "->", errs or "ok")
    print(f"netalt fuzz_io: {len(seeds)} cases (seeds {seeds[0]}..{seeds[-1]}) in {time.time() - t0:.0f} s")
    for cat in CATEGORIES:
        cells = {k: v for k, v in counts.items() if k.startswith(cat + "/")}
        tot = [sum(v[0] for v in cells.values()), sum(v[1] for v in cells.values())]
        print(f"  {cat}: {tot[0]}/{tot[1]} (" + ", ".join(f"{k.split('/')[1]} {v[0]}/{v[1]}" for k, v in sorted(cells.items())) + ")")
    return finish(fails, _describe, most=20)


def _describe(case, errs) -> str:
    return f"{case['category']}/{case['mode']} {case.get('scenario')}: {errs[0][:600]}"


if __name__ == "__main__":
    sys.exit(main())
