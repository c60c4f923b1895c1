#!/usr/bin/env python
"""Closest approach against the barrier distance ``D`` as the step ``dt`` shrinks (docs/barriers.md).

    OMP_NUM_THREADS=1 .venv/bin/python scripts/fuzz_barrier_dt.py --case 57033:3:stress --case 91005:2:stress

Each case is a family of ``scripts/fuzz_dynamics.py`` (``SEED:SCENARIO[:stress]``), run alone for
the same time span at ``dt``, ``dt / 2``, ``dt / 4``, ``dt / 8``. Printed per run: the closest
approach of two outputs over the run in units of ``D`` (at the samples), the largest turn of a
held step ``max |omega| dt``, the largest sum over two agents of the output deviation off the
straight line within a held step (``turn_allowance`` without the margin's record, in ``D``), the
part of it the barrier rows' sampled-data margin did not cover (``turn_allowance``, the campaign's
allowance; the same as the deviation before the margin) and whether a barrier row was reported violated.
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import torch

from netalt import simulate

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import fuzz_dynamics as fd  # noqa: E402


def closest_approach(fam, filt, traj) -> float:
    """The smallest distance between two agents' outputs over the run, in units of ``D``."""
    y = filt.net.output(torch.as_tensor(traj.x[:, 0])).numpy()
    iu = np.triu_indices(fam["n"], 1)
    return float(np.linalg.norm(y[:, :, None] - y[:, None], axis=-1)[:, iu[0], iu[1]].min()) / fam["barrier"]["distance"]


def dict_steps(traj):
    """The run without its sampled-data margin record: ``turn_allowance`` then gives the whole turn."""
    return type("Steps", (), {"steps": {k: v for k, v in traj.steps.items() if k != "barrier_held_dev"}})()


def run_case(seed: int, scenario: int, stress: bool, factor: int) -> dict:
    fam = fd.draw_family(seed, stress=stress)
    fam = dict(fam, dt=fam["dt"] / factor, steps=fam["steps"] * factor)
    filt, x0, _ = fd.build(fam, only=scenario)
    traj = simulate(filt, x0, steps=fam["steps"], integrator=fam["integrator"], progress=False)
    cmd = np.asarray(traj.steps["command"])[:, 0]
    D = fam["barrier"]["distance"]
    return dict(uncovered=fd.turn_allowance(fam, traj, 0, traj.T) / D, closest=closest_approach(fam, filt, traj), turn=float(np.abs(cmd[..., 1]).max() * fam["dt"])
                if fam["team"] in ("uni", "mixed") else 0.0, dev=fd.turn_allowance(fam, dict_steps(traj), 0, traj.T) / D,
                reported=bool(traj.steps["barrier_violated"].any()), dt=fam["dt"], team=fam["team"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", action="append", required=True, help="SEED:SCENARIO[:stress]")
    ap.add_argument("--factors", default="1,2,4,8", help="dt divided by each of these")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    print("| case | dt | closest / D | max omega dt | deviation / D | uncovered / D | row reported |")
    print("|---|---|---|---|---|---|---|")
    for spec in args.case:
        parts = spec.split(":")
        seed, sc, stress = int(parts[0]), int(parts[1]), len(parts) > 2 and parts[2] == "stress"
        for f in (int(k) for k in args.factors.split(",")):
            r = run_case(seed, sc, stress, f)
            print(f"| {spec} ({r['team']}) | {r['dt']:.4g} | {r['closest']:.4f} | {r['turn']:.3g} | {r['dev']:.3g} | {r['uncovered']:.3g} "
                  f"| {'yes' if r['reported'] else 'no'} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
