"""Lie derivatives of barrier functions by autograd, per constraint (never a dense Jacobian).

Every constraint gets its own copy of its agents' states as leaf tensors (as the CCLF terms
give every edge its own source copy), so one backward pass over ``sum_c h_c`` yields each
constraint's ``dh_c/dx_a`` and ``dh_c/dx_b`` and a second one the Hessian-vector products.
The drift is the network's coupled drift ``fbar``.  For relative degree two::

    L_f^2 h   = (H_aa F_a + H_ab F_b).F_a + (H_ba F_a + H_bb F_b).F_b + dh/dx_a.F'_a + dh/dx_b.F'_b
    L_ga L_f h = (H_aa F_a + H_ab F_b)^T g_a + dh/dx_a^T (dF_a/dx_a) g_a

with ``F' = (dfbar/dx) fbar`` the drift's rate along the whole coupled flow (one
Jacobian-vector product) and ``dF_a/dx_a`` the agent's own drift Jacobian.  Neglected: the
input of agent ``b`` acting on ``h`` through agent ``a``'s coupled drift, i.e.
``dh/dx_a^T (dF_a/dx_b) g_b``.  It is zero whenever ``h`` sees only coordinates whose drift
carries no coupling (positions of double integrators and riders: ``p' = v``), which is every
built-in case; tests check the rows against finite differences of ``h''``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..edges import EdgeIndex
from ..network import AgentGroup, Network
from .base import Barrier, BarrierIndex

__all__ = ["BarrierTerms", "barrier_terms"]


@dataclass
class BarrierTerms:
    """One barrier's constraints as ``c_a . u_a + c_b . u_b + d >= 0``.

    Attributes
    ----------
    index : BarrierIndex (K constraints)
    h : (K,) barrier values
    Lfh : (K,) ``L_f h`` along the coupled drift
    degree : (K,) int8, the relative degree used (1 or 2)
    c_a, c_b : (K, m) the input coefficients (``L_g h`` or ``L_g L_f h``); ``c_b = 0`` for one-agent constraints
    d : (K,) the drift part with the class-K terms, less the sampled-data margin where one was
        applied (:func:`netalt.barriers.sampled.with_held_margin`)
    hy_a, hy_b : (K, p) ``dh/dy_a``, ``dh/dy_b``, the gradients in the two outputs (zero for ``b`` of a
        one-agent constraint); ``None`` if not computed
    margin : (K,) the sampled-data margin taken off ``d`` (``None``: none applied)
    """

    index: BarrierIndex
    h: torch.Tensor
    Lfh: torch.Tensor
    degree: torch.Tensor
    c_a: torch.Tensor
    c_b: torch.Tensor
    d: torch.Tensor
    hy_a: torch.Tensor | None = None
    hy_b: torch.Tensor | None = None
    margin: torch.Tensor | None = None

    def value(self, u: torch.Tensor) -> torch.Tensor:
        """The centralized constraint's left-hand side ``c_a u_a + c_b u_b + d`` at ``u: (B, n, m) -> (K,)``."""
        i = self.index
        ua = u[i.batch, i.a]
        ub = u[i.batch, i.b.clamp(min=0)] * i.pairwise.unsqueeze(-1).to(u.dtype)
        return (self.c_a * ua).sum(-1) + (self.c_b * ub).sum(-1) + self.d


def _jvp(fn, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``(dfn/dx) v`` by two reverse passes (the double-backward trick; public autograd only)."""
    with torch.enable_grad():
        xr = x.detach().requires_grad_(True)
        out = fn(xr)
        if not out.requires_grad:  # a constant function (no drift): zero derivative
            return torch.zeros_like(out)
        w = torch.zeros_like(out, requires_grad=True)
        (gx,) = torch.autograd.grad(out, xr, w, create_graph=True, allow_unused=True)
        if gx is None:
            return torch.zeros_like(out)
        (jv,) = torch.autograd.grad(gx, w, v, allow_unused=True)
    return torch.zeros_like(out) if jv is None else jv


def _own_drift(net: Network, edges, x: torch.Tensor) -> torch.Tensor:
    """``fbar`` with the neighbours' states held fixed: its Jacobian is block diagonal (own state)."""
    B, n, d = x.shape
    xf = x.detach().reshape(B * n, d)
    src = [xf.index_select(0, e.src_flat) for e in edges]
    return net.drift(x, edges, src_states=src)


def barrier_terms(net: Network, barrier: Barrier, x: torch.Tensor, *, edges: list[EdgeIndex],
                  fbar: torch.Tensor, g: torch.Tensor) -> BarrierTerms:
    """The constraint rows of ``barrier`` at ``x: (B, n, d)``.

    ``edges`` are the couplings' edges, ``fbar: (B, n, d)`` and ``g: (B, n, d, m)`` the
    coupled drift and input matrices at ``x`` (as in :class:`~netalt.terms.LieTerms`).
    """
    B, n, d = x.shape
    m = g.shape[-1]
    X = x.detach()
    with torch.no_grad():
        idx = barrier.constraints(X, net.output(X))
    _check_index(idx, B, n, barrier)
    K = idx.num
    if K == 0:
        z = X.new_zeros(0)
        p = net.p
        return BarrierTerms(idx, z, z, torch.zeros(0, dtype=torch.int8), X.new_zeros(0, m), X.new_zeros(0, m), z,
                            X.new_zeros(0, p), X.new_zeros(0, p))
    pair = idx.pairwise.to(X.dtype).unsqueeze(-1)
    fa = idx.batch * n + idx.a
    fb = idx.batch * n + idx.b.clamp(min=0)
    Xf, Ff, Gf = X.reshape(B * n, d), fbar.detach().reshape(B * n, d), g.detach().reshape(B * n, d, m)
    Fa, Fb, Ga, Gb = Ff[fa], Ff[fb] * pair, Gf[fa], Gf[fb] * pair.unsqueeze(-1)
    with torch.enable_grad():
        xa = Xf[fa].clone().requires_grad_(True)
        xb = (Xf[fb] * pair).requires_grad_(True)
        ya = net.rows(AgentGroup.output, xa, idx.a)
        yb = net.rows(AgentGroup.output, xb, idx.b.clamp(min=0)) * pair
        h = barrier.h(xa, ya, xb, yb, idx)
        if not isinstance(h, torch.Tensor) or tuple(h.shape) != (K,):
            got = tuple(h.shape) if isinstance(h, torch.Tensor) else type(h).__name__
            raise ValueError(f"Invalid shape for h() of {barrier!r}: got {got}, expected (K,) = ({K},)")
        if not h.requires_grad:  # its Lie derivatives are taken by autograd
            raise ValueError(f"Invalid value for h() of {barrier!r}: it is not on the autograd graph of the states "
                             "(a constant, a detached tensor, or one built with torch.tensor([...]) from them)")
        hy_a, hy_b = _output_gradients(h, ya, yb, pair)
        ha, hb = torch.autograd.grad(h.sum(), (xa, xb), create_graph=True, allow_unused=True)
        ha = torch.zeros_like(xa) if ha is None else ha
        hb = torch.zeros_like(xb) if hb is None else hb * pair
        Lfh = (ha * Fa).sum(-1) + (hb * Fb).sum(-1)
        Lga, Lgb = torch.einsum("kd,kdm->km", ha, Ga), torch.einsum("kd,kdm->km", hb, Gb)
        out1 = _output_degree_one(xa, ya, Ga) | (idx.pairwise & _output_degree_one(xb, yb, Gb))
        degree = _degree(barrier, ha, hb, Lga, Lgb, Ga, out1)
        h_, Lfh_ = h.detach(), Lfh.detach()
        a1, a2 = barrier.alpha1, barrier.alpha2
        c_a, c_b, dd = Lga.detach(), Lgb.detach(), Lfh_ + a1 * h_
        if bool((degree == 2).any()):
            # h linear in the states (a wall for a double integrator): no Hessian at all.
            HFa, HFb = (torch.autograd.grad(Lfh.sum(), (xa, xb), allow_unused=True)
                        if Lfh.requires_grad else (None, None))
            HFa = torch.zeros_like(xa) if HFa is None else HFa
            HFb = torch.zeros_like(xb) if HFb is None else HFb * pair
            ha, hb = ha.detach(), hb.detach()
            JG = torch.stack([_jvp(lambda z: _own_drift(net, edges, z), X, g.detach()[..., k]) for k in range(m)], -1)
            Fdot = _jvp(lambda z: net.drift(z, edges), X, fbar.detach()).reshape(B * n, d)
            JGf = JG.reshape(B * n, d, m)
            c2a = torch.einsum("kd,kdm->km", HFa, Ga) + torch.einsum("kd,kdm->km", ha, JGf[fa])
            c2b = (torch.einsum("kd,kdm->km", HFb, Gb) + torch.einsum("kd,kdm->km", hb, JGf[fb])) * pair
            Lf2h = (HFa * Fa).sum(-1) + (HFb * Fb).sum(-1) + (ha * Fdot[fa]).sum(-1) + (hb * Fdot[fb] * pair).sum(-1)
            two = (degree == 2).unsqueeze(-1)
            c_a, c_b = torch.where(two, c2a, c_a), torch.where(two, c2b, c_b)
            dd = torch.where(degree == 2, Lf2h + (a1 + a2) * Lfh_ + a1 * a2 * h_, dd)
    return BarrierTerms(idx, h_, Lfh_, degree, c_a, c_b, dd, hy_a, hy_b)


def _output_gradients(h: torch.Tensor, ya: torch.Tensor, yb: torch.Tensor, pair: torch.Tensor):
    """``dh/dy_a, dh/dy_b: (K, p)`` (zeros where ``h`` does not read an output); the graph is kept."""
    outs = [y for y in (ya, yb) if y.requires_grad]
    got = torch.autograd.grad(h.sum(), outs, retain_graph=True, allow_unused=True) if outs and h.requires_grad else []
    it = iter(got)
    res = []
    for y in (ya, yb):
        gy = next(it) if y.requires_grad else None
        res.append(torch.zeros_like(y).detach() if gy is None else gy.detach())
    return res[0], res[1] * pair


def _output_degree_one(x: torch.Tensor, y: torch.Tensor, G: torch.Tensor) -> torch.Tensor:
    """(K,) bool: the input moves the output directly (``dy/dx g != 0``: single integrators,
    unicycle look-ahead points), so a barrier on outputs has relative degree one even where
    its gradient happens to vanish."""
    if not y.requires_grad:
        return torch.zeros(x.shape[0], dtype=torch.bool)
    tot = x.new_zeros(x.shape[0])
    for k in range(y.shape[-1]):
        (jy,) = torch.autograd.grad(y[:, k].sum(), x, retain_graph=True, allow_unused=True)
        if jy is not None:
            tot = tot + torch.einsum("kd,kdm->km", jy.detach(), G).abs().sum(-1)
    return tot > 0


def _degree(barrier: Barrier, ha, hb, Lga, Lgb, Ga, out1) -> torch.Tensor:
    """Relative degree per constraint: 1 where ``L_g h`` is not zero to round-off or the
    outputs have relative degree one, else 2."""
    if barrier.relative_degree is not None:
        return torch.full((ha.shape[0],), barrier.relative_degree, dtype=torch.int8)
    lg = torch.linalg.vector_norm(torch.cat([Lga, Lgb], -1), dim=-1).detach()
    scale = (torch.linalg.vector_norm(ha, dim=-1) + torch.linalg.vector_norm(hb, dim=-1)).detach()
    gs = Ga.detach().abs().flatten(1).amax(-1)
    one = (lg > 1e-10 * scale * (1.0 + gs)) | out1
    return torch.where(one, 1, 2).to(torch.int8)


def _check_index(idx: BarrierIndex, B: int, n: int, barrier: Barrier) -> None:
    if not isinstance(idx, BarrierIndex):
        raise TypeError(f"constraints() of {barrier!r} must return a BarrierIndex, got {type(idx).__name__}")
    K = idx.num
    for name in ("batch", "a", "b", "tag"):
        t = getattr(idx, name)
        if t.dtype != torch.int64 or tuple(t.shape) != (K,):
            raise ValueError(f"Invalid {name} in constraints() of {barrier!r}: expected int64 of shape ({K},), "
                             f"got {t.dtype} of shape {tuple(t.shape)}")
    if K and (int(idx.a.min()) < 0 or int(idx.a.max()) >= n or int(idx.b.max()) >= n or int(idx.b.min()) < -1
              or int(idx.batch.min()) < 0 or int(idx.batch.max()) >= B):
        raise ValueError(f"constraints() of {barrier!r} has agent or batch indices outside n = {n}, B = {B}")
    if K and bool((idx.a == idx.b).any()):
        raise ValueError(f"constraints() of {barrier!r} pairs an agent with itself")
