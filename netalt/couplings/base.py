"""The :class:`Coupling` abstraction: how agents affect each other, and who interacts."""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Literal

import torch

from ..edges import EdgeIndex

__all__ = ["Coupling", "coupling_pair", "check_pair_vjp"]


class Coupling(ABC):
    """A pairwise-additive interaction between agents.

    Agent ``i``'s drift is ``fbar_i = f_i(x_i) + sum_{j in N_i^+} c(x_i, x_j)`` for a *natural*
    coupling, or ``fbar_i = f_i(x_i) + g_i(x_i) k_i(x_i, sum_{j in N_i^+} v(x_i, x_j))`` for an
    *induced* one (``eq:induced_net_dyn``: a velocity command ``u_{N_i}`` added through ``g_i``;
    ``k_i`` is the agent's :meth:`~netalt.agents.Agent.velocity_to_input`).

    Subclass it and write :meth:`edges` (who interacts, as an :class:`~netalt.edges.EdgeIndex`
    with edge ``(src, dst)`` meaning *src affects dst*) and :meth:`pair` (the effect of one
    edge).  ``pair`` must be differentiable in both states: netalt takes the second-order
    CCLF terms of every edge by autograd.

    Optionally, write :meth:`pair_vjp` too: the derivatives of ``pair`` in closed form
    (like a PyG ``MessagePassing`` that overrides ``message_and_aggregate``).  netalt then
    uses them instead of differentiating ``pair`` by autograd, for coupling instances whose
    :attr:`use_pair_vjp` is true.  Check them against autograd with
    :func:`netalt.couplings.check_pair_vjp`.

    Attributes
    ----------
    kind : {"induced", "natural"}
        ``"induced"``: :meth:`pair` returns an output-space velocity ``(E, p)``.
        ``"natural"``: :meth:`pair` returns a state-space drift ``(E, d)``.
    """

    kind: Literal["induced", "natural"] = "induced"
    use_pair_vjp: bool = True
    """Use :meth:`pair_vjp` where the class writes one (set False to differentiate :meth:`pair`
    by autograd instead)."""

    @abstractmethod
    def edges(self, x: torch.Tensor, y: torch.Tensor) -> EdgeIndex:
        """Who interacts now. ``x: (B, n, d)``, ``y: (B, n, p)`` (no gradient needed)."""

    @abstractmethod
    def pair(
        self,
        x_dst: torch.Tensor,
        x_src: torch.Tensor,
        y_dst: torch.Tensor,
        y_src: torch.Tensor,
        edges: EdgeIndex,
    ) -> torch.Tensor:
        """Effect of ``src`` on ``dst`` for every edge.

        ``x_dst, x_src: (E, d)``, ``y_dst, y_src: (E, p)`` ``-> (E, p)`` (induced) or
        ``(E, d)`` (natural).
        """

    def pair_forward(self, x_dst, x_src, y_dst, y_src, edges: EdgeIndex):
        """``(pair(...), saved)``: the value of :meth:`pair` and what :meth:`pair_vjp` needs of
        its computation (optional, with :meth:`pair_vjp`; the default saves the four inputs).

        netalt calls it without autograd, and again with autograd (from the saved inputs)
        when the derivatives themselves are differentiated (``create_graph``).
        """
        return self.pair(x_dst, x_src, y_dst, y_src, edges), (x_dst, x_src, y_dst, y_src)

    def pair_vjp(self, saved, edges: EdgeIndex, grad: torch.Tensor):
        """Vector-Jacobian products of :meth:`pair` in closed form (optional; by default
        autograd differentiates :meth:`pair`).

        ``saved``: the second result of :meth:`pair_forward`; ``grad``: ``(E, p)`` (induced)
        or ``(E, d)`` (natural), a cotangent of ``pair``'s result.  Return
        ``(gx_dst, gx_src, gy_dst, gy_src)``, the cotangents of the four inputs (``(E, d)``
        or ``(E, p)``), ``None`` for an input ``pair`` does not depend on.  Write them with
        differentiable torch operations: under ``create_graph`` netalt differentiates them
        again.  Only called when the class overrides it and :attr:`use_pair_vjp` is true.
        """
        raise NotImplementedError(f"{type(self).__name__} has no closed-form pair_vjp")

    def check(self, n: int, p: int) -> None:
        """Check that the coupling fits a team of ``n`` agents with output size ``p``.

        :class:`~netalt.network.Network` calls it at construction; raise ``ValueError``
        naming the mismatched field. The default accepts every team.
        """

    def is_symmetric(self) -> bool:
        """True when every edge ``(j, i)`` comes with ``(i, j)`` (an undirected graph)."""
        return False

    def __repr__(self) -> str:
        return f"{type(self).__name__}(kind={self.kind!r})"


def coupling_pair(c: Coupling, x_dst, x_src, y_dst, y_src, edges: EdgeIndex) -> torch.Tensor:
    """``c.pair(...)``, differentiated through ``c.pair_vjp`` where the coupling writes one
    (and :attr:`Coupling.use_pair_vjp` is true), else by autograd of ``pair`` itself."""
    inputs = (x_dst, x_src, y_dst, y_src)
    if (not c.use_pair_vjp or type(c).pair_vjp is Coupling.pair_vjp or not torch.is_grad_enabled()
            or not any(t.requires_grad for t in inputs)):
        return c.pair(*inputs, edges)
    return _PairWithVJP.apply(c, edges, *inputs)


class _PairWithVJP(torch.autograd.Function):
    """One autograd node for ``pair`` whose backward is the coupling's ``pair_vjp``."""

    @staticmethod
    def forward(ctx, c, edges, x_dst, x_src, y_dst, y_src):
        val, saved = c.pair_forward(x_dst, x_src, y_dst, y_src, edges)
        ctx.coupling, ctx.edges, ctx.saved = c, edges, saved
        ctx.save_for_backward(x_dst, x_src, y_dst, y_src)
        return val

    @staticmethod
    def backward(ctx, grad):
        c, saved = ctx.coupling, ctx.saved
        if torch.is_grad_enabled():
            # create_graph: what forward saved has no autograd history; recompute it from the
            # inputs (which have theirs), so that the derivatives can be differentiated again.
            _, saved = c.pair_forward(*ctx.saved_tensors, ctx.edges)
        return (None, None, *c.pair_vjp(saved, ctx.edges, grad))


def check_pair_vjp(c: Coupling, x_dst, x_src, y_dst, y_src, edges: EdgeIndex, *, rtol: float = 1e-10) -> float:
    """Compare ``c.pair_forward`` / ``c.pair_vjp`` with ``c.pair`` and its autograd derivatives
    at the given inputs: the value, the first derivatives and the second (the second through a random cotangent of the first); return the largest error over
    the scale of the answer, raise ``AssertionError`` above ``rtol``.

    ``x_dst, x_src: (E, d)``, ``y_dst, y_src: (E, p)`` (float64 recommended).
    """
    gen = torch.Generator().manual_seed(0)
    leaves = [t.detach().clone().requires_grad_(True) for t in (x_dst, x_src, y_dst, y_src)]
    val = c.pair(*leaves, edges)
    grad = torch.randn(val.shape, generator=gen, dtype=val.dtype).to(val.device)
    want = torch.autograd.grad(val, leaves, grad, allow_unused=True, create_graph=True)
    val2, saved = c.pair_forward(*leaves, edges)
    worst = _rel(val2, val)
    got = c.pair_vjp(saved, edges, grad)
    for name, w, g, leaf in zip(("x_dst", "x_src", "y_dst", "y_src"), want, got, leaves):
        w = torch.zeros_like(leaf) if w is None else w
        g = torch.zeros_like(leaf) if g is None else g
        worst = max(worst, _rel(g, w))
        # second order: d/d(inputs) of <cotangent, vjp>
        probe = torch.randn(leaf.shape, generator=gen, dtype=leaf.dtype).to(leaf.device)
        w2 = _grads((w * probe).sum(), leaves)
        g2 = _grads((g * probe).sum(), leaves)
        worst = max(worst, *(_rel(a, b) for a, b in zip(g2, w2)))
        if worst > rtol:
            raise AssertionError(f"{c!r}.pair_vjp differs from autograd for {name}: relative error {worst:.2e} > {rtol:.0e}")
    return worst


def _grads(out, leaves):
    if not out.requires_grad:
        return [torch.zeros_like(t) for t in leaves]
    gs = torch.autograd.grad(out, leaves, allow_unused=True, retain_graph=True)
    return [torch.zeros_like(t) if g is None else g for g, t in zip(gs, leaves)]


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach(), b.detach()
    if b.numel() == 0:
        return 0.0
    return float((a - b).abs().max()) / max(1.0, float(b.abs().max()))
