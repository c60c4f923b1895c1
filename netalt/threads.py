"""How many torch threads the command line and scripts use; the library itself sets none.

``import netalt`` leaves ``torch.get_num_threads()`` as it was: a library that changed a global
setting would slow down (or speed up) the rest of its user's program behind their back.  The
``netalt`` command line picks a count with :func:`pick_threads` and sets it once, before a run:

1. ``--threads N`` if given;
2. else the environment variable ``NETALT_THREADS``;
3. else one thread for fewer than :data:`SMALL_ROWS` agent rows (scenarios x agents): netalt's
   ops on small batches are dominated by per-call overhead, which extra threads only add to
   (docs/performance.md, "Threads"); above it, the cores this process may run on that are idle
   (its CPU affinity minus the 1-minute load average), at least one, never more than torch's own
   default (which follows ``OMP_NUM_THREADS``).  On a machine shared with other jobs this is
   one thread: there a second thread made every path slower, up to 10x.
"""
from __future__ import annotations

import os

import torch

__all__ = ["ENV", "SMALL_ROWS", "available_cores", "idle_cores", "pick_threads", "use_threads"]

#: Environment variable that overrides the automatic choice.
ENV = "NETALT_THREADS"
#: Below this many agent rows per step one thread is used (measured: benchmarks/threads.py).
SMALL_ROWS = 16384


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS reports one)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def idle_cores() -> int:
    """:func:`available_cores` minus the 1-minute load average (rounded down), at least 1."""
    cores = available_cores()
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):  # no load average on this OS: assume an idle machine
        load = 0.0
    return max(1, min(cores, int(cores - load)))


def _positive_int(value, where: str) -> int:
    try:
        k = int(str(value).strip())
    except ValueError:
        raise ValueError(f"Invalid value for {where}: got {value!r}, expected a positive integer") from None
    if k < 1:
        raise ValueError(f"Invalid value for {where}: got {value!r}, expected a positive integer")
    return k


def pick_threads(rows: int, *, requested: int | None = None, environ=None) -> int:
    """The thread count for a run of ``rows`` agent rows per step (scenarios x agents).

    Parameters
    ----------
    rows : int
    requested : int, optional
        An explicit count (``--threads``); wins over everything.
    environ : mapping, optional
        Where to read ``NETALT_THREADS`` (default ``os.environ``).

    Returns
    -------
    int >= 1, never more than :func:`idle_cores` unless requested (option or environment).
    """
    if requested is not None:
        return _positive_int(requested, "--threads")
    env = os.environ if environ is None else environ
    if env.get(ENV, "").strip():
        return _positive_int(env[ENV], ENV)
    if rows < SMALL_ROWS:
        return 1
    return max(1, min(idle_cores(), torch.get_num_threads()))


def use_threads(rows: int, *, requested: int | None = None) -> int:
    """Set torch's thread count to :func:`pick_threads` and return it (command line only)."""
    k = pick_threads(rows, requested=requested)
    torch.set_num_threads(k)
    return k
