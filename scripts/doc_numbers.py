"""Recompute the numbers the docs quote about the demo run and check that the docs say them.

    .venv/bin/python scripts/doc_numbers.py               # runs swap8-weighted and its baseline (~1 min)
    .venv/bin/python scripts/doc_numbers.py --out runs/s8w  # reuse (or write) that run folder

Prints every number with the page that quotes it and exits 1 if a page no longer says what the
run gives.  ``tests/test_doc_numbers.py`` runs the same check.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import tempfile

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]


def run_demo(out: str) -> None:
    """Run swap8-weighted with its baseline into ``out`` unless it is there already."""
    if os.path.exists(os.path.join(out, "baseline", "metrics.json")):
        return
    from netalt.runner import run_scenario
    from netalt.scenarios import get_builtin

    run_scenario(get_builtin("swap8-weighted"), out, baseline=True, figures=False, progress=False)


def facts(out: str) -> dict[str, list[str]]:
    """``page -> phrases`` each page must contain, computed from the run in ``out``."""
    m = json.load(open(os.path.join(out, "metrics.json")))
    b = json.load(open(os.path.join(out, "baseline", "metrics.json")))
    z = np.load(os.path.join(out, "trajectory.npz"))
    det = m["detour"]
    unit_others = [det[i] for i in (2, 3, 4, 6, 7)]
    s, feas = z["sum_w_phi2"], z["feasible"].all(-1)
    big = s > 1e-3
    assert not (big & feas).any(), "a step with sum w phi2 > 1e-3 had every rule feasible"
    f3 = lambda v: f"{v:.3f}"  # noqa: E731
    T = m["steps"]
    detours = [f"(detour {f3(det[0])})", f"detours {f3(det[1])}", f"agent 5 ({f3(det[5])})",
               f"({f3(min(unit_others))} to {f3(max(unit_others))})"]
    feasible_max = float(s[feas].max())
    return {
        "docs/getting_started.md": detours + [
            f"on the {m['infeasible_steps']} shaded steps", f"about `{m['max_sum_w_phi2']:.1e}`".replace("e+03", "e3"),
            f"On the other {T - m['infeasible_steps']} steps", f"below `{_ceil1(feasible_max)}`",
            f"on {m['bound_holds_steps']} of the {T} steps", f"the other {T - m['bound_holds_steps']}",
            f"final distances {min(b['final_distance']):.2f} to {max(b['final_distance']):.2f}",
        ] + (["`all_arrived` false"] if not b["all_arrived"] else []),
        "docs/figures.md": [
            f"(detour {f3(det[0])})", f"detours {f3(det[1])}, more than agent 5 ({f3(det[5])})",
            f"agents ({f3(min(unit_others))} to {f3(max(unit_others))})",
            f"{m['infeasible_steps']} steps are shaded", f"all {int(big.sum())} steps with",
            f"stays below `{_ceil1(feasible_max)}`", f"{T - m['bound_holds_steps']} of {T} steps",
            f"reaches `{_ceil1(float(np.abs(s).max()), up=False)}` in magnitude",
        ],
    }


def _ceil1(v: float, *, up: bool = True) -> str:
    """``v`` to one significant digit (rounded up, or to nearest), as ``6e-4`` / ``2e8``."""
    e = int(np.floor(np.log10(abs(v))))
    d = v / 10.0 ** e
    d = int(np.ceil(d - 1e-12)) if up else int(round(d))
    if d == 10:
        d, e = 1, e + 1
    return f"{d}e{e}"


def check(out: str) -> list[str]:
    """The phrases a page no longer contains (empty when the docs are right)."""
    missing = []
    for page, phrases in facts(out).items():
        text = " ".join((ROOT / page).read_text().split())
        for ph in phrases:
            status = "ok" if ph in text else "MISSING"
            print(f"{status:8s} {page}: {ph}")
            if ph not in text:
                missing.append(f"{page}: {ph}")
    return missing


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="run folder (default: a temporary one)")
    args = ap.parse_args(argv)
    out = args.out or tempfile.mkdtemp(prefix="netalt-doc-numbers-")
    from netalt.threads import use_threads

    use_threads(8)  # the demo's 8 agents: one thread unless NETALT_THREADS says otherwise, as the CLI picks
    run_demo(out)
    return 1 if check(out) else 0


if __name__ == "__main__":
    sys.exit(main())
