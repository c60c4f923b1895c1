"""Probes of user callables at construction: graph breaks, locality, the sign of ``V``.

netalt differentiates the user's ``f``, ``g``, ``output``, ``velocity_to_input``, ``V`` and
coupling ``pair`` by autograd.  A function that copies numbers out of the graph
(``torch.tensor([...])`` of computed values, ``.item()``, ``float()``, NumPy) still returns
the right values, but its derivative silently becomes zero and every second-order term is
wrong (a drift ``f`` cut this way gave ``L_f^2 V`` half its value with no warning).  These
probes run each function on random inputs and raise ``ValueError`` naming the function:

* :func:`check_graph`: the directional derivative by autograd must match central finite
  differences;
* :func:`check_certificate`: ``V >= 0``, and row ``i`` of ``V`` depends on agent ``i`` only;
* :func:`check_coupling`: row ``e`` of ``pair`` depends on edge ``e``'s states only.
"""
from __future__ import annotations

from typing import Callable, Sequence

import torch

from .edges import EdgeIndex

__all__ = ["check_graph", "check_certificate", "check_coupling"]

_H = 1e-5  # finite-difference step (inputs are O(1) random states)


def check_graph(fn: Callable[..., torch.Tensor], inputs: Sequence[torch.Tensor], label: str, *, seed: int = 0) -> None:
    """Raise ``ValueError`` if ``fn(*inputs)`` changes with its inputs in a way autograd does not see.

    Compares ``w . J v`` by autograd with ``w . (fn(x + h v) - fn(x - h v)) / 2h`` for random
    ``v``, ``w``.  A mismatch far above the finite-difference error (``O(h^2)``, plus
    rounding) means part of ``fn`` is cut from the autograd graph.  Non-finite values skip
    the probe (it cannot tell).  ``label`` names the function in the message.
    """
    gen = torch.Generator().manual_seed(seed)
    xs = [t.detach() for t in inputs]
    vs = [torch.randn(t.shape, generator=gen, dtype=t.dtype).to(t.device) for t in xs]
    with torch.enable_grad():
        leaves = [t.clone().requires_grad_(True) for t in xs]
        out = fn(*leaves)
        w = torch.randn(out.shape, generator=gen, dtype=out.dtype).to(out.device)
        ad = 0.0
        if out.requires_grad:
            grads = torch.autograd.grad((out * w).sum(), leaves, allow_unused=True)
            ad = sum(float((g * v).sum()) for g, v in zip(grads, vs) if g is not None)
    with torch.no_grad():
        fp = fn(*[t + _H * v for t, v in zip(xs, vs)])
        fm = fn(*[t - _H * v for t, v in zip(xs, vs)])
        fd = float(((fp - fm) * w).sum()) / (2 * _H)
        size = float((out.detach() * w).abs().sum())
    if not all(map(_finite, (ad, fd, size))):
        return
    if abs(ad - fd) > 1e-4 * (abs(ad) + abs(fd)) + 1e-12 * size / _H:
        raise ValueError(
            f"{label} does not depend on x through autograd as it should: along a random direction it "
            f"changes at the rate {fd:.6g} (finite differences) but autograd says {ad:.6g}. Build it from "
            "torch operations on its inputs (torch.stack / torch.cat / broadcasting), not torch.tensor([...]), "
            ".item(), float() or NumPy, which cut the graph netalt differentiates"
        )


def check_certificate(net, x: torch.Tensor) -> None:
    """Probe ``net.V`` at the states ``x: (B, n, d)``: ``V >= 0``, locality, graph."""
    name = type(net.certificate).__name__
    with torch.no_grad():
        V = net.V(x)
        if not bool(torch.isfinite(V).all()):
            return
        scale = 1.0 + float(V.abs().max())
        if float(V.min()) < -1e-12 * scale:
            b, i = (int(k) for k in torch.nonzero(V == V.min())[0])
            raise ValueError(
                f"V(x, y) of {name} is negative ({float(V[b, i]):.6g} for agent {i} at a random state): a goal "
                "certificate must be >= 0 everywhere and 0 at the goal"
            )
        n = x.shape[1]
        for k in sorted({0, n - 1}) if n > 1 else ():
            x2 = x.clone()
            x2[:, k] += 0.37
            V2 = net.V(x2)
            others = torch.ones(n, dtype=torch.bool, device=x.device)
            others[k] = False
            moved = (V2 - V).abs()[:, others] > 1e-12 * scale
            if bool(moved.any()):
                i = int(torch.nonzero(others)[torch.nonzero(moved.any(0))[0]].item())
                raise ValueError(
                    f"V(x, y) of {name}: V_{i} changes when only agent {k}'s state changes; row i of V must "
                    "depend on agent i's own state (x[:, i], y[:, i]) only"
                )
    check_graph(net.V, [x], f"V(x, y) of {name}")


def check_coupling(net, c, x: torch.Tensor, *, seed: int = 0) -> None:
    """Probe ``c.pair`` on a few random edges of the team at states ``x: (1, n, d)``:
    edge-locality (row ``e`` depends on edge ``e``'s states only) and graph."""
    n = x.shape[1]
    if n < 2:
        return
    from .network import AgentGroup

    gen = torch.Generator().manual_seed(seed)
    E = 6
    src = torch.randint(0, n, (E,), generator=gen).to(x.device)
    dst = (src + torch.randint(1, n, (E,), generator=gen).to(x.device)) % n
    e = EdgeIndex(torch.zeros(E, dtype=torch.int64, device=x.device), src, dst, 1, n)
    xf = x[0]

    def pair(x_dst, x_src):
        y_dst = net.rows(AgentGroup.output, x_dst, dst)
        y_src = net.rows(AgentGroup.output, x_src, src)
        return c.pair(x_dst, x_src, y_dst, y_src, e)

    x_dst, x_src = xf[dst], xf[src]
    with torch.no_grad():
        base = pair(x_dst, x_src)
        if not bool(torch.isfinite(base).all()):
            return
        scale = 1.0 + float(base.abs().max())
        for which in ("dst", "src"):
            xd, xs = x_dst.clone(), x_src.clone()
            (xd if which == "dst" else xs)[0] += 0.37
            moved = (pair(xd, xs) - base)[1:].abs().amax(-1) > 1e-12 * scale
            if bool(moved.any()):
                raise ValueError(
                    f"pair() of {c!r}: the effect on edge {1 + int(torch.nonzero(moved)[0])} changes when only the "
                    f"{which} state of edge 0 changes; row e of pair() must depend on edge e's states only"
                )
    check_graph(pair, [x_dst, x_src], f"pair() of {c!r}", seed=seed)


def _finite(v: float) -> bool:
    return v == v and abs(v) != float("inf")
