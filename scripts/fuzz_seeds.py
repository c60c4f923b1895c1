"""The command line and the case log shared by the seeded campaigns (scripts/fuzz_api.py,
scripts/fuzz_io.py): one case per seed, ``--cases N --start S`` or ``--case SEED``."""
from __future__ import annotations

import argparse
import json

import torch


def campaign_args(argv, description: str, *, cases: int):
    """Parse ``--cases`` (default ``cases``), ``--start``, ``--case``, ``--out``, ``-v``; set one
    torch thread (tiny batched ops oversubscribe otherwise). Returns ``(args, seeds)``."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--cases", type=int, default=cases)
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--case", type=int, default=None, help="run only this seed")
    ap.add_argument("--out", default=None, help="JSON lines, one per case (appended)")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    seeds = [args.case] if args.case is not None else list(range(args.start, args.start + args.cases))
    return args, seeds


def log_case(path, record: dict) -> None:
    """Append ``record`` as one JSON line to ``path`` (nothing when ``path`` is None)."""
    if path:
        with open(path, "a") as fh:
            fh.write(json.dumps(record, default=str) + "\n")


def finish(fails: list, describe, *, most: int) -> int:
    """Print the first ``most`` failures ``(seed, case, errs)`` as ``FAIL seed S <describe(case,
    errs)>`` and their count; the exit status (1 if any)."""
    for seed, case, errs in fails[:most]:
        print(f"FAIL seed {seed} {describe(case, errs)}")
    print(f"misbehaving: {len(fails)}")
    return 1 if fails else 0
