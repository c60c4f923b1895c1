"""Second-order CCLF terms by autograd, edge-local (never a dense n x n Jacobian).

For agent ``i`` with ``F_i = L_f V_i = dV_i/dx_i . fbar_i(x_i, x_{N_i^+})`` and
``G_i = L_g V_i = dV_i/dx_i g_i(x_i)`` (``(1, m)``), differentiating along the flow gives
(``eq:ddot_Vi``)::

    L_f^2 V_i       = dF_i/dx_i . fbar_i          L_gi L_fi V_i = dF_i/dx_i g_i
    L_fj L_fi V_i   = dF_i/dx_j . fbar_j          L_gj L_fi V_i = dF_i/dx_j g_j      (edge j -> i)
    L_fi L_gi V_i   = dG_i/dx_i fbar_i            L_gi^2 V_i[k, l] = dG_ik/dx_i . g_i[:, l]

``dF_i/dx_j`` is read off per edge: every edge gets its own copy of the source state as a
leaf tensor, so one backward pass over ``sum_i F_i`` yields all of them at a cost linear in
the number of edges.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from .edges import EdgeIndex
from .network import Network
from .ops import dot, gather_rows, vec_mat

__all__ = ["LieTerms", "lie_terms"]


@dataclass
class LieTerms:
    """Every Lie derivative the CCLF needs, at one state of a batch of scenarios.

    Node terms have shape ``(B, n, ...)``; edge terms ``(E, ...)`` follow ``edges`` (the
    union of all couplings' edge lists; edge ``e`` is ``src -> dst``, so the
    ``cross_*`` terms are those of the *destination's* certificate along the *source's* flow).

    Attributes
    ----------
    V : (B, n)
    LfV : (B, n)               ``L_f V_i`` (``f`` is the coupled drift ``fbar``)
    LgV : (B, n, m)
    Lf2V : (B, n)
    LgLfV : (B, n, m)          ``L_gi L_fi V_i``
    LfLgV : (B, n, m)          ``L_fi L_gi V_i``
    Lg2V : (B, n, m, m)        ``L_gi^2 V_i`` (not zero: docs/theory.md erratum 1)
    cross_f : (E,)             ``L_{f_src} L_{f_dst} V_dst``
    cross_g : (E, m)           ``L_{g_src} L_{f_dst} V_dst``
    edges : EdgeIndex
    fbar : (B, n, d)
    g : (B, n, d, m)
    induced : (B, n, m) or None
        The induced couplings' input command ``u_N`` at the state (part of ``fbar``; what
        :meth:`Network.induced_input` returns, evaluated with ``fbar``); None when no coupling
        is induced.
    """

    V: torch.Tensor
    LfV: torch.Tensor
    LgV: torch.Tensor
    Lf2V: torch.Tensor
    LgLfV: torch.Tensor
    LfLgV: torch.Tensor
    Lg2V: torch.Tensor
    cross_f: torch.Tensor
    cross_g: torch.Tensor
    edges: EdgeIndex
    fbar: torch.Tensor
    g: torch.Tensor
    induced: torch.Tensor | None = None

    def detach(self) -> "LieTerms":
        vals = {}
        for f in fields(self):
            v = getattr(self, f.name)
            vals[f.name] = v.detach() if isinstance(v, torch.Tensor) else v
        return LieTerms(**vals)


def _join(edge_lists: list[EdgeIndex], B: int, n: int, device) -> EdgeIndex:
    if not edge_lists:
        return EdgeIndex.empty(B, n, device=device)
    out = edge_lists[0]
    for e in edge_lists[1:]:
        out = out.cat(e)
    return out


def lie_terms(
    net: Network,
    x: torch.Tensor,
    *,
    edges: list[EdgeIndex] | None = None,
    create_graph: bool = False,
) -> LieTerms:
    """All first- and second-order Lie derivatives of the certificates at ``x``.

    Parameters
    ----------
    net : Network
    x : (B, n, d)
        States.
    edges : list of EdgeIndex, optional
        One per coupling, as from :meth:`Network.edges`; computed from ``x`` if omitted.
    create_graph : bool
        Keep the graph so the terms can be differentiated further (for gradients of a run
        with respect to parameters). Default False.

    Returns
    -------
    LieTerms
    """
    B, n, d = x.shape
    edges = net.edges(x) if edges is None else edges
    live = [k for k, e in enumerate(edges) if e.num_edges > 0]
    G0, eye = net.constant_g(), net.g_is_identity
    with torch.enable_grad():
        # With a graph to keep (x depends on parameters), X is a copy of x and the per-edge
        # source states are gathered from x itself: derivatives taken with respect to X and to
        # the source copies stay separate (edge-local), and both stay connected to x
        # (netalt.diff; without this, d/dx of the terms misses every neighbour's influence).
        keep = create_graph and x.requires_grad
        X = x.clone() if keep else x.detach().requires_grad_(True)
        Y = net.output(X)
        V = net.V(X, y=Y)
        (gradV,) = _vjp(V, torch.ones_like(V), [X], create_graph=True)
        if gradV is None:
            raise RuntimeError(f"the certificate V of {type(net.certificate).__name__} does not depend on the state")
        G = net.g(X)
        LgV = vec_mat(gradV, G, G0, eye=eye)
        xf = x.reshape(B * n, d) if keep else X.detach().reshape(B * n, d)
        src_states: list = [None] * len(edges)
        for k in live:
            leaf = gather_rows(xf, edges[k].src_flat)
            src_states[k] = leaf if keep else leaf.requires_grad_(True)
        fbar, u_N = net.drift_and_induced(X, edges, src_states=src_states, g=None if G0 is not None else G, y=Y)
        LfV = dot(gradV, fbar)

        grads = _vjp(LfV, torch.ones_like(LfV), [X] + [src_states[k] for k in live], create_graph=create_graph)
        dF_dxi = _zero_if_none(grads[0], X)
        fb = fbar if create_graph else fbar.detach()
        Gd = G if create_graph else G.detach()
        Lf2V = dot(dF_dxi, fb)
        LgLfV = vec_mat(dF_dxi, Gd, G0, eye=eye)
        cross_f, cross_g = _cross_terms(edges, live, grads[1:], src_states, fb, Gd, G0, eye)
        LfLgV, Lg2V = _input_terms(gradV, LgV, X, fb, Gd, G0, eye, create_graph=create_graph)

    terms = dict(
        V=V, LfV=LfV, LgV=LgV, Lf2V=Lf2V, LgLfV=LgLfV, LfLgV=LfLgV, Lg2V=Lg2V,
        cross_f=cross_f, cross_g=cross_g, fbar=fb, g=Gd, induced=u_N,
    )
    if not create_graph:
        # (Only V, LfV, LgV and u_N carry a graph: the other terms came out of backward passes without one.)
        terms = {k: None if v is None else v.detach() for k, v in terms.items()}
    return LieTerms(**terms, edges=_join([edges[k] for k in live], B, n, x.device))


def _vjp(output: torch.Tensor, grad_output: torch.Tensor, inputs: list, *, create_graph: bool):
    """``torch.autograd.grad`` of ``sum(output * grad_output)`` (the same numbers as passing
    ``grad_output``: the backward of the sum and the product hands ``grad_output`` on exactly),
    keeping the graph of ``output`` (later passes reuse it); ``None`` for an input ``output``
    does not depend on. A scalar output rather than a ``grad_outputs`` tensor: torch checks
    the shape of such a tensor through ``torch.fx.experimental.symbolic_shapes``, whose first
    import (sympy) cost 2.3 s of the README's 20-step example at load 9."""
    return torch.autograd.grad((output * grad_output).sum(), inputs, retain_graph=True, create_graph=create_graph,
                               allow_unused=True)


def _input_terms(gradV, LgV, X, fb, Gd, G0, eye, *, create_graph: bool):
    """``L_fi L_gi V_i: (B, n, m)`` and ``L_gi^2 V_i: (B, n, m, m)``, one backward pass per input column."""
    # d(L_gk V)/dx for each input column k: a backward pass of L_g V with the k-th unit
    # vector as its output gradient.  For a constant g, L_g V = gradV G0 and the same pass
    # starts at gradV with the column G0[:, k] (the chain rule through the product).
    m = Gd.shape[-1]
    LfLgV, Lg2V_rows = [], []
    for col in range(m):
        if G0 is not None:
            (dGk,) = _vjp(gradV, G0[:, col].to(X.dtype).expand(gradV.shape), [X], create_graph=create_graph)
        else:
            unit = torch.zeros(m, dtype=X.dtype, device=X.device)
            unit[col] = 1.0
            (dGk,) = _vjp(LgV, unit.expand(LgV.shape), [X], create_graph=create_graph)
        dGk = _zero_if_none(dGk, X)
        LfLgV.append(dot(dGk, fb))
        Lg2V_rows.append(vec_mat(dGk, Gd, G0, eye=eye))
    return torch.stack(LfLgV, -1), torch.stack(Lg2V_rows, -2)


def _cross_terms(edges, live, grads, src_states, fb, Gd, G0, eye):
    """``cross_f: (E,)`` and ``cross_g: (E, m)`` of the live couplings, from ``dF_dst/dx_src``."""
    B, n, d = fb.shape
    m = Gd.shape[-1]
    fb_flat = fb.reshape(B * n, d)
    G_flat = Gd.reshape(B * n, d, m) if G0 is None else None
    cross_f, cross_g = [], []
    for k, grad in zip(live, grads):
        dF_dxj = _zero_if_none(grad, src_states[k])
        src = edges[k].src_flat
        cross_f.append(dot(dF_dxj, gather_rows(fb_flat, src)))
        cross_g.append(vec_mat(dF_dxj, None if G_flat is None else G_flat.index_select(0, src), G0, eye=eye))
    if not cross_f:
        return fb.new_zeros(0), fb.new_zeros(0, m)
    if len(cross_f) == 1:
        return cross_f[0], cross_g[0]
    return torch.cat(cross_f), torch.cat(cross_g)


def _zero_if_none(t, like):
    return torch.zeros_like(like) if t is None else t
