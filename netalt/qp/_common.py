"""Validation, convexification and shared helpers of the QP filter (internal)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from .types import InputBounds

DTYPE = torch.float64


def _shape(t) -> tuple:
    return tuple(t.shape)


def as_float64(name: str, x, device=None) -> torch.Tensor:
    """``x`` as a float64 tensor (``TypeError`` naming ``name`` if it cannot be one)."""
    try:
        # Python numbers and lists go through NumPy, which keeps Python floats as float64
        # (torch.as_tensor would make them float32 and round e.g. a radius before the cast).
        t = torch.as_tensor(x if isinstance(x, torch.Tensor) else np.asarray(x), device=device)
    except Exception as exc:  # pragma: no cover - exotic inputs
        raise TypeError(f"Invalid value for {name}: cannot convert {type(x).__name__} to a tensor ({exc})")
    if t.is_complex():
        raise TypeError(f"Invalid dtype for {name}: got {t.dtype}, expected a real floating dtype")
    if t.dtype == torch.bool:
        raise TypeError(f"Invalid dtype for {name}: got {t.dtype}, expected a real floating dtype")
    t = t.to(DTYPE)
    return t


def check_finite(name: str, t: torch.Tensor) -> None:
    """Raise ``ValueError`` naming ``name``, the first non-finite entry and its index, and how
    many there are, if ``t`` (any shape) has a NaN or an infinite entry."""
    if not bool(torch.isfinite(t).all()):
        bad = (~torch.isfinite(t)).nonzero()
        idx = tuple(int(i) for i in bad[0])
        raise ValueError(
            f"Invalid value for {name}: non-finite entry {t[idx].item()} at index {idx} "
            f"({bad.shape[0]} non-finite entries in total)"
        )


def _check_shape(name: str, t: torch.Tensor, expected: tuple, symbolic: str) -> None:
    if _shape(t) != expected:
        raise ValueError(f"Invalid shape for {name}: got {_shape(t)}, expected {symbolic} = {expected}")


def _broadcast(name: str, t: torch.Tensor, shape: tuple, symbolic: str) -> torch.Tensor:
    try:
        return torch.broadcast_to(t, shape).clone()
    except RuntimeError:
        raise ValueError(
            f"Invalid shape for {name}: got {_shape(t)}, not broadcastable to {symbolic} = {shape}"
        ) from None


@dataclass
class Problem:
    """Validated float64 data of N per-agent QPs (made by :func:`validate`).

    ``H`` (N, m, m) symmetric and ``Hc`` its PSD part, ``p`` (N, m), ``s`` (N,), ``u_nom``
    (N, m); the input set ``kind`` with ``lo``/``hi`` (N, m) or ``r`` (N,); extra rows ``A``
    (N, k, m), ``b`` (N, k) normalised to unit rows (``None`` without rows); ``convexified``
    (N,) whether ``H`` had a negative eigenvalue; ``h_scalar`` (N,) and ``is_scalar`` (N,)
    where ``Hc = h I``.
    """

    H: torch.Tensor  # (N,m,m) original (symmetric)
    Hc: torch.Tensor  # (N,m,m) convexified (PSD part)
    p: torch.Tensor
    s: torch.Tensor
    u_nom: torch.Tensor
    kind: str
    lo: Optional[torch.Tensor]
    hi: Optional[torch.Tensor]
    r: Optional[torch.Tensor]
    A: Optional[torch.Tensor]
    b: Optional[torch.Tensor]
    convexified: torch.Tensor  # (N,) bool
    h_scalar: torch.Tensor  # (N,) h with Hc ≈ h I (valid where is_scalar)
    is_scalar: torch.Tensor  # (N,) bool

    @property
    def N(self) -> int:
        return self.u_nom.shape[0]

    @property
    def m(self) -> int:
        return self.u_nom.shape[1]

    @property
    def k(self) -> int:
        return 0 if self.A is None else self.A.shape[1]

    def exact_mask(self) -> torch.Tensor:
        """Agents for which the exact solver applies (Hc = h I, no extra rows)."""
        if self.k > 0:
            return torch.zeros(self.N, dtype=torch.bool, device=self.u_nom.device)
        return self.is_scalar.clone()

    def subset(self, idx: torch.Tensor) -> "Problem":
        def sel(t):
            return None if t is None else t[idx]

        return Problem(
            H=self.H[idx], Hc=self.Hc[idx], p=self.p[idx], s=self.s[idx], u_nom=self.u_nom[idx],
            kind=self.kind, lo=sel(self.lo), hi=sel(self.hi), r=sel(self.r), A=sel(self.A),
            b=sel(self.b), convexified=self.convexified[idx], h_scalar=self.h_scalar[idx],
            is_scalar=self.is_scalar[idx],
        )

    # ---- shared numerics -------------------------------------------------
    def project_U(self, x: torch.Tensor) -> torch.Tensor:
        """Euclidean projection onto U (closed form), shape (N, m)."""
        if self.kind == "box":
            return torch.minimum(torch.maximum(x, self.lo), self.hi)
        if self.kind == "norm":
            n = torch.linalg.vector_norm(x, dim=-1)
            scale = torch.where(n > self.r, self.r / torch.clamp(n, min=1e-300), torch.ones_like(n))
            return x * scale.unsqueeze(-1)
        return x.clone()

    def rule(self, u: torch.Tensor, convex: bool = True) -> torch.Tensor:
        H = self.Hc if convex else self.H
        # two batched products: the numbers of einsum("ni,nij,nj->n") at a third of its cost
        return torch.bmm(torch.bmm(u.unsqueeze(1), H), u.unsqueeze(-1)).reshape(u.shape[0]) + (self.p * u).sum(-1) + self.s

    def bounds_residual(self, u: torch.Tensor) -> torch.Tensor:
        """Max positive violation of U and of the extra rows, shape (N,)."""
        res = torch.zeros(u.shape[0], dtype=u.dtype, device=u.device)
        if self.kind == "box":
            res = torch.maximum(res, (self.lo - u).amax(-1))
            res = torch.maximum(res, (u - self.hi).amax(-1))
        elif self.kind == "norm":
            res = torch.maximum(res, torch.linalg.vector_norm(u, dim=-1) - self.r)
        if self.k > 0:
            res = torch.maximum(res, (torch.einsum("nkm,nm->nk", self.A, u) - self.b).amax(-1))
        return res.clamp(min=0)


def mv(A: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``A (N, r, m) @ x (N, m) -> (N, r)`` by one ``bmm`` (the numbers of
    ``einsum("nij,nj->ni")``, without its per-call planning: 3 against 12 us at N = 8)."""
    return torch.bmm(A, x.unsqueeze(-1)).squeeze(-1)


def fixed_sum(x: torch.Tensor) -> torch.Tensor:
    """Sum over the last axis in a fixed order (an agent's answer must not depend on its batch:
    torch's reductions may group the terms differently for another batch size)."""
    acc = x[..., 0]
    for i in range(1, x.shape[-1]):
        acc = acc + x[..., i]
    return acc


def convexify(H: torch.Tensor):
    """PSD part of symmetric H: eigenvalues clipped at 0.

    Returns (Hc, convexified_mask). Agents without a negative eigenvalue keep H bit-for-bit.
    """
    N, m, _ = H.shape
    if N == 0:
        return H.clone(), torch.zeros(0, dtype=torch.bool, device=H.device)
    scale = H.abs().flatten(1).amax(-1)
    diag = torch.diagonal(H, dim1=-2, dim2=-1)
    # Diagonal H (the identity for the paper's agents) needs no eigh: its eigenvalues are the
    # diagonal, and clipping them is the exact PSD projection. At 1e5 agents eigh on every 2x2
    # block was a third of the filter's time.
    is_diag = (H - torch.diag_embed(diag)).abs().flatten(1).amax(-1) == 0
    min_eval = diag.amin(-1)
    rest = (~is_diag).nonzero().squeeze(-1)
    evals = evecs = None
    if rest.numel():
        evals, evecs = torch.linalg.eigh(H.index_select(0, rest))
        min_eval = min_eval.index_copy(0, rest, evals.amin(-1))
    neg = min_eval < -1e-13 * (1.0 + scale)
    Hc = H.clone()
    if bool(neg.any()):
        neg_diag = neg & is_diag
        if bool(neg_diag.any()):
            Hc[neg_diag] = torch.diag_embed(diag[neg_diag].clamp(min=0))
        if evals is not None:
            sel = neg.index_select(0, rest)
            if bool(sel.any()):
                e = evals[sel].clamp(min=0)
                V = evecs[sel]
                Hn = V @ torch.diag_embed(e) @ V.transpose(-1, -2)
                Hc[rest[sel]] = 0.5 * (Hn + Hn.transpose(-1, -2))
    return Hc, neg


def scalar_part(Hc: torch.Tensor):
    """(h, is_scalar): Hc ≈ h I with h >= 0, checked as |Hc - h I| <= 1e-12 |Hc| (entries'
    largest magnitude). Relative, not ``1e-12 (1 + |h|)``: with that, every H of ~1e-13 passed
    for ``h I`` (a rank-one rule at a rule scale of 1e-6 and lengths of 1e4 got the closed form
    of ``trace(H)/m I``: a certified "feasible" answer where the rule's value was 6.7e-4 > 0)."""
    N, m, _ = Hc.shape
    h = torch.diagonal(Hc, dim1=-2, dim2=-1).mean(-1)
    eye = torch.eye(m, dtype=Hc.dtype, device=Hc.device)
    dev = (Hc - h[:, None, None] * eye).abs().flatten(1).amax(-1) if N else h
    top = Hc.abs().flatten(1).amax(-1) if N else h
    ok = (dev <= 1e-12 * top) & (h >= -1e-12 * top)
    return h.clamp(min=0), ok


def _validate_bounds(bounds: InputBounds, N: int, m: int, dev):
    """``(lower (N, m), upper (N, m), radius (N,))`` of ``bounds`` as float64 (``None`` where
    the kind has none), checked finite, ``lower <= upper``, ``radius > 0``."""
    lo = hi = r = None
    if bounds.kind == "box":
        lo = _broadcast("bounds.lower", as_float64("bounds.lower", bounds.lower, dev), (N, m), "(N, m)")
        hi = _broadcast("bounds.upper", as_float64("bounds.upper", bounds.upper, dev), (N, m), "(N, m)")
        check_finite("bounds.lower", lo)
        check_finite("bounds.upper", hi)
        badb = lo > hi
        if bool(badb.any()):
            i, j = (int(x) for x in badb.nonzero()[0])
            raise ValueError(
                f"Invalid value for bounds.lower/bounds.upper: lower[{i}, {j}] = {lo[i, j].item()} "
                f"> upper[{i}, {j}] = {hi[i, j].item()}"
            )
    elif bounds.kind == "norm":
        r = _broadcast("bounds.radius", as_float64("bounds.radius", bounds.radius, dev), (N,), "(N,)")
        check_finite("bounds.radius", r)
        badr = r <= 0
        if bool(badr.any()):
            i = int(badr.nonzero()[0])
            raise ValueError(f"Invalid value for bounds.radius: radius[{i}] = {r[i].item()}, expected > 0")
    return lo, hi, r


def _validate_rows(A, b, N: int, m: int, dev):
    """Extra rows ``A: (N, k, m), b: (N, k)`` as float64, checked, each row normalised to unit
    length (scale-invariant tolerances); ``(None, None)`` without rows."""
    if (A is None) != (b is None):
        raise ValueError("A and b must be given together (got only " + ("A" if b is None else "b") + ")")
    if A is not None:
        A = as_float64("A", A, dev)
        b = as_float64("b", b, dev)
        if A.dim() != 3:
            raise ValueError(f"Invalid shape for A: got {_shape(A)}, expected (N, k, m)")
        k = A.shape[1]
        _check_shape("A", A, (N, k, m), "(N, k, m)")
        _check_shape("b", b, (N, k), "(N, k)")
        check_finite("A", A)
        check_finite("b", b)
        if k == 0:
            A = b = None
        else:
            # normalise rows (scale-invariant feasibility/KKT tolerances)
            nrm = torch.linalg.vector_norm(A, dim=-1)
            if bool((nrm == 0).any()):
                i, j = (int(x) for x in (nrm == 0).nonzero()[0])
                raise ValueError(f"Invalid value for A: row A[{i}, {j}] is zero")
            A = A / nrm.unsqueeze(-1)
            b = b / nrm
    return A, b


def validate(H, p, s, u_nom, bounds, A, b, tol, max_iter) -> Problem:
    """The arguments of :func:`netalt.qp.solve` as a :class:`Problem`: float64 tensors,
    shapes ``H: (N, m, m)``, ``p: (N, m)``, ``s: (N,)``, ``u_nom: (N, m)``, ``A: (N, k, m)``,
    ``b: (N, k)`` checked, ``H`` symmetrised and convexified. Raises ``ValueError`` or
    ``TypeError`` naming the field and the value."""
    if not isinstance(bounds, InputBounds):
        raise TypeError(f"Invalid type for bounds: got {type(bounds).__name__}, expected InputBounds")
    u_nom = as_float64("u_nom", u_nom)
    dev = u_nom.device
    if u_nom.dim() != 2:
        raise ValueError(f"Invalid shape for u_nom: got {_shape(u_nom)}, expected (N, m)")
    N, m = u_nom.shape
    if m < 1:
        raise ValueError(f"Invalid shape for u_nom: got {_shape(u_nom)}, expected m >= 1")
    H = as_float64("H", H, dev)
    p = as_float64("p", p, dev)
    s = as_float64("s", s, dev)
    _check_shape("H", H, (N, m, m), "(N, m, m)")
    _check_shape("p", p, (N, m), "(N, m)")
    _check_shape("s", s, (N,), "(N,)")
    for name, t in (("H", H), ("p", p), ("s", s), ("u_nom", u_nom)):
        check_finite(name, t)
    asym = (H - H.transpose(-1, -2)).abs().flatten(1).amax(-1) if N else torch.zeros(0)
    hs = H.abs().flatten(1).amax(-1) if N else torch.zeros(0)
    bad = asym > 1e-10 * (1.0 + hs)
    if bool(bad.any()):
        i = int(bad.nonzero()[0])
        raise ValueError(
            f"Invalid value for H: H[{i}] is not symmetric (max |H - H^T| = {asym[i].item():.3g})"
        )
    H = 0.5 * (H + H.transpose(-1, -2))

    lo, hi, r = _validate_bounds(bounds, N, m, dev)
    A, b = _validate_rows(A, b, N, m, dev)

    if not (isinstance(tol, (int, float)) and tol > 0 and tol == tol and tol != float("inf")):
        raise ValueError(f"Invalid value for tol: got {tol!r}, expected a finite float > 0")
    if not (isinstance(max_iter, int) and not isinstance(max_iter, bool) and max_iter >= 1):
        raise ValueError(f"Invalid value for max_iter: got {max_iter!r}, expected an int >= 1")

    Hc, conv = convexify(H)
    h, is_scalar = scalar_part(Hc)
    return Problem(H=H, Hc=Hc, p=p, s=s, u_nom=u_nom, kind=bounds.kind, lo=lo, hi=hi, r=r,
                   A=A, b=b, convexified=conv, h_scalar=h, is_scalar=is_scalar)
