"""The multiplier search of the eigenbasis solves (internal; ``_gtrs``, ``_spectral``, ``_faces``).

Per agent, the smallest ``t`` with ``g_at(t) <= 0`` for a function that decreases in ``t``:
:func:`smallest_feasible` bisects the binary exponent, then ``t`` within its octave;
:func:`smallest_feasible_newton` brackets the exponent on grids and takes safeguarded Newton
steps within the octave. Only ``+, *, /`` (correctly rounded in every code path) and an agent's
own values decide its steps, so its answer does not depend on its batch: the batch only sets
how many rows one evaluation holds (agents already done are dropped from the evaluations of a
large batch, :data:`COMPACT_ROWS`, which changes no row's numbers).
"""
from __future__ import annotations

import torch

__all__ = ["smallest_feasible", "smallest_feasible_newton", "COMPACT_ROWS", "ZERO", "HALF", "ONE", "TWO"]

_SPACINGS = (128, 16, 1)  # exponent spacings of the bracket's grids (each divides the one before)
_GRID_ROWS = 2**16  # rows of one grid evaluation (agents times exponents): chunks bound the memory
#: the Newton loop drops the agents already done from its evaluations once at least this many
#: rows are evaluated and half of them are done (at 4096 unicycles 5 of its 40 iterations had
#: more than 67 of the 2126 agents left: the other 35 evaluated the whole batch for them)
COMPACT_ROWS = 64
# constants of the loops as 0-dim tensors: an operation with a Python number costs a tensor
# made from it (2-4x the operation itself on small batches); the same numbers
ZERO, HALF, ONE, TWO = (torch.tensor(x, dtype=torch.float64) for x in (0.0, 0.5, 1.0, 2.0))
_ULP, _EIGHT = torch.tensor(2.0**-52, dtype=torch.float64), torch.tensor(8.0, dtype=torch.float64)


def smallest_feasible(g_at, args, *, exp_lo: int, exp_hi, bisections: int) -> torch.Tensor:
    """Per agent, the smallest ``t`` in ``[2^exp_lo, 2^exp_hi]`` with ``g_at(t, *args) <= 0``
    (``g_at`` decreasing in ``t``; ``2^exp_hi`` where none; ``exp_hi`` an int or ``(N,)`` per
    agent): the binary exponent by bisection
    (powers of two, exact), then ``t`` within its octave by ``bisections`` halvings. ``args[0]``
    fixes the batch ``(N, ...)``, dtype and device. Only ``+, *, /`` (correctly rounded in
    every code path), so an agent's answer does not depend on its batch. Returns ``(N,)``."""
    ref = args[0]
    one = torch.ones(ref.shape[0], dtype=ref.dtype, device=ref.device)
    klo = torch.full_like(one, float(exp_lo))
    khi = torch.full_like(one, float(exp_hi)) if isinstance(exp_hi, int) else exp_hi.to(one.dtype)
    while bool((khi - klo > 1).any()):
        kmid = torch.floor(0.5 * (klo + khi))
        ok = g_at(torch.ldexp(one, kmid), *args) <= 0
        khi, klo = torch.where(ok, kmid, khi), torch.where(ok, klo, kmid)
    lo, hi = torch.ldexp(one, klo), torch.ldexp(one, khi)
    for _ in range(bisections):
        mid = 0.5 * (lo + hi)
        ok = g_at(mid, *args) <= 0
        hi, lo = torch.where(ok, mid, hi), torch.where(ok, lo, mid)
    return hi


def _values_at(g_at, args, k: torch.Tensor) -> torch.Tensor:
    """``g_at(2^k[i, j], *args[i])``: ``k: (N, K)`` exponents -> ``(N, K)``, each agent's data
    ``(N, 1, ...)`` broadcast over its ``K`` points (``g_at`` works element by element: the
    same numbers as one call per exponent), in chunks of at most :data:`_GRID_ROWS` points."""
    N, K = k.shape
    per = max(1, _GRID_ROWS // K)
    out = []
    for i in range(0, N, per):
        sl = slice(i, min(N, i + per))
        kk = k[sl]
        out.append(g_at(torch.ldexp(torch.ones_like(kk), kk), *[a[sl].unsqueeze(1) for a in args]))
    return torch.cat(out, 0) if len(out) > 1 else out[0]


def _exponent_bracket(g_at, args, one, exp_lo: int, exp_hi):
    """Per agent, ``2^k`` infeasible and ``2^(k+1)`` feasible, ``k`` in ``[exp_lo, exp_hi)``
    (``k + 1`` the smallest exponent found feasible), with the rule's values at both ends; where
    ``2^exp_lo`` is feasible, ``lo = 2^exp_lo`` with its value (``<= 0``), where none is,
    ``hi = 2^exp_hi`` with its value (``> 0``). ``exp_hi``: an int, or ``(N,)`` per agent (the
    grid of the largest, every point above an agent's own end moved down to it: the same
    points and bracket as its own grid). Found on grids of exponents: every
    ``_SPACINGS[0]``-th one, then every ``_SPACINGS[1]``-th in the interval where the first
    feasible lies, and so on to every one: three batched evaluations (34 points per agent) in
    place of the ~11 in sequence of a bisection of the exponent (the same bracket where
    ``g(2^k)`` decreases with ``k``, which it does up to the rounding of ``g`` at its root).
    Exponents are exact powers of two and only an agent's own values decide: no dependence on
    the batch. Returns ``(lo, hi, f_lo, f_hi)``, each ``(N,)``."""
    N = one.shape[0]
    rows = torch.arange(N, device=one.device)
    top_end = exp_hi if isinstance(exp_hi, int) else int(exp_hi.max()) if N else exp_lo + 1
    coarse = torch.tensor(list(range(exp_lo, top_end, _SPACINGS[0])) + [top_end], dtype=one.dtype, device=one.device)
    if isinstance(exp_hi, int):
        pts, last = coarse.expand(N, -1), torch.full_like(rows, coarse.numel() - 1)
    else:  # the agent's own grid, padded with its end (its index: the points below the end)
        ends = exp_hi.to(one.dtype).unsqueeze(1)
        pts, last = torch.minimum(coarse, ends), (coarse < ends).sum(1)
    v = _values_at(g_at, args, pts)
    base = bval = None  # the last point before the first feasible one (infeasible) and its value
    low = None
    for level, step in enumerate(_SPACINGS):
        if level:
            width = _SPACINGS[level - 1] // step
            pts = torch.minimum(base.unsqueeze(1) + step * torch.arange(1, width + 1, dtype=one.dtype,
                                                                        device=one.device), top.unsqueeze(1))
            v = _values_at(g_at, args, pts)
        ff = v <= 0
        none = last if level == 0 else torch.full_like(rows, pts.shape[1] - 1)
        i = torch.where(ff.any(1), ff.to(torch.int8).argmax(1), none)
        prev = (i - 1).clamp(min=0)
        if level == 0:
            low = i == 0  # 2^exp_lo itself feasible
            base, bval = pts[rows, prev], v[rows, prev]
        else:
            base, bval = torch.where(i > 0, pts[rows, prev], base), torch.where(i > 0, v[rows, prev], bval)
        top, tval = pts[rows, i], v[rows, i]
    klo = torch.where(low, coarse[0].expand(N), base)
    flo = torch.where(low, tval, bval)
    khi = torch.where(low, klo + 1, top)
    return torch.ldexp(one, klo), torch.ldexp(one, khi), flo, torch.where(low, flo, tval)


def _adjacent(lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """``lo`` and ``hi`` are adjacent doubles (or equal): their midpoint rounds to one of them."""
    mid = 0.5 * (lo + hi)
    return (mid == lo) | (mid == hi)


def _newton_step(it, t, lo, hi, done, steps, f, fp, size, stops, max_steps):
    """One safeguarded Newton step of :func:`smallest_feasible_newton` from ``t`` with ``g``
    ``f``, its slope ``fp`` and the size of its terms ``size`` there; ``stops``: ``(-stop,
    stop / 4)`` (tensors). Returns ``(t, lo, hi, done, steps)``."""
    feas, live = f <= 0, ~done
    ok, no = feas & live, live & ~feas
    hi, lo = torch.where(ok, t, hi), torch.where(no, t, lo)
    mid = (lo + hi) * HALF
    # closed (adjacent doubles: the midpoint rounds to an end), or a feasible point whose
    # value is within the rounding of g of 0 (the root is then within that rounding over
    # the slope of it: bisecting on would be choosing between doubles whose g differ by
    # rounding only)
    done = done | (mid == lo) | (mid == hi) | ok & (f >= stops[0] * size)
    tiny = hi * _ULP
    # Newton, at least an ulp, and a quarter of the stopping band (g's rounding) over its
    # slope, towards the root: past it once Newton has converged, into the band where g
    # rounds to about 0 (with a push wider than the band, 2^-50 for a band of 2^-52, the
    # steps jumped over it: 9 steps on the benchmark's 512 unicycles instead of 7)
    push = torch.maximum(tiny, stops[1] * size / fp.abs())
    push = torch.where(torch.isfinite(push), push, tiny)
    nt = t - f / fp
    nt = torch.where(ok, torch.minimum(nt, t - push), torch.maximum(nt, t + push))
    step = (nt - t).abs()
    if it >= max_steps:
        bisect = torch.ones_like(done)
    else:
        bisect = ~torch.isfinite(nt) | (nt <= lo) | (nt >= hi) | (hi - lo <= tiny * _EIGHT)
        if it >= 2:  # slow: the step did not halve in two steps
            bisect = bisect | (step > steps[0] * HALF)
    t = torch.where(bisect, mid, nt)
    return t, lo, hi, done, [steps[1], torch.where(bisect, (hi - lo) * HALF, step)]


def smallest_feasible_newton(g_at, g_slope, args, *, exp_lo: int, exp_hi, max_steps: int,
                             stop=2.0**-48) -> torch.Tensor:
    """:func:`smallest_feasible` (the same answer: the smallest double ``t`` with ``g_at(t,
    *args) <= 0``, up to the rounding of ``g`` near its root), with Newton steps
    within the octave instead of bisections: the exponent is bracketed (three batched
    evaluations on grids, :func:`_exponent_bracket`), then Newton on the bracket ``[lo, hi]``
    (``g(lo) > 0 >= g(hi)``), each step at least an ulp and a quarter of ``stop`` times g's
    size over its slope towards the root (so that the other end closes in once Newton has
    converged, where g is rounding noise), a bisection where it leaves the bracket, where the
    step did not halve in two steps (rounding noise in ``g`` near its root, a kink), in the last
    8 ulps and after ``max_steps``, until ``lo`` and ``hi`` are adjacent doubles or a feasible
    point's ``g`` is within its rounding (``stop`` times the size of its terms) of 0.
    ``g_slope(t, *args)``: ``(g, dg/dt, size of g's terms)``, with ``g`` the same numbers as
    ``g_at``. ``exp_hi`` and ``stop``: numbers, or ``(N,)`` per agent. (Measured against the
    bisection on the indefinite rules: answers within 1e-14 relative, 4-6 Newton steps on the
    unicycles' rules; the eigenbasis solve of a rank-deficient convexified rule keeps the
    bisection: its far feasible sets, ``|y| ~ 1e15``, are certified only at the bisection's
    last-bit root.)
    Only ``+, *, /`` and an agent's own values decide its steps (an agent whose bracket is
    closed is frozen, and dropped from the evaluations of a large batch), so its answer does not
    depend on its batch. Returns ``(N,)``."""
    one = torch.ones(args[0].shape[0], dtype=args[0].dtype, device=args[0].device)
    lo, hi, flo, fhi = _exponent_bracket(g_at, args, one, exp_lo, exp_hi)
    low_ok = flo <= 0  # 2^exp_lo feasible: 2^exp_lo, as the bisection gives
    hi = torch.where(low_ok, lo, hi)
    done = low_ok | ~(fhi <= 0) | _adjacent(lo, hi)  # ~(fhi <= 0): none feasible, 2^exp_hi
    t = (lo * fhi - hi * flo) / (fhi - flo)  # the first point: false position
    # (every later point lies strictly inside its agent's bracket: Newton's where it does, else
    # the midpoint of a bracket that is not closed)
    t = torch.where(torch.isfinite(t) & (t > lo) & (t < hi), t, 0.5 * (lo + hi))
    steps = [hi - lo] * 2  # the last two step lengths
    out = rows = None  # every agent's last upper end; rows: the agents still evaluated (None: all)
    per_row_stop = isinstance(stop, torch.Tensor)
    stops = (-stop, 0.25 * stop) if per_row_stop else tuple(torch.tensor(x, dtype=one.dtype) for x in (-stop, 0.25 * stop))
    for it in range(4 * max_steps):
        if bool(done.all()):
            break
        n = done.shape[0]
        if n >= COMPACT_ROWS and 2 * int(done.sum()) >= n:
            # the agents done keep their answer: evaluate the others only (row by row the
            # same numbers)
            if rows is None:
                out = hi.clone()
            else:
                out[rows] = hi
            keep = (~done).nonzero().squeeze(-1)
            rows = keep if rows is None else rows[keep]
            t, lo, hi, done = t[keep], lo[keep], hi[keep], done[keep]
            steps = [s[keep] for s in steps]
            args = tuple(a[keep] for a in args)
            stops = tuple(x[keep] for x in stops) if per_row_stop else stops
        f, fp, size = g_slope(t, *args)
        t, lo, hi, done, steps = _newton_step(it, t, lo, hi, done, steps, f, fp, size, stops, max_steps)
    if rows is None:
        return hi
    out[rows] = hi
    return out
