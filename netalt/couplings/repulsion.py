"""The paper's repelling field, ``eq:repelling_feild``."""
from __future__ import annotations

import math
import sys
from typing import Literal

import torch

from ..checks import is_choice
from ..edges import EdgeIndex
from ..ops import dot
from .base import Coupling

__all__ = ["Repulsion"]


class Repulsion(Coupling):
    """Induced repulsion ``u_{N_i} = gamma sum_{|y_i - y_j| <= Delta} (y_i - y_j) / |y_i - y_j|^2``.

    Parameters
    ----------
    gamma : float
        Strength, ``> 0``.
    delta : float
        Interaction radius ``Delta > 0``.
    cutoff : {"hard", "smooth"}
        ``"hard"`` is the field as printed: it jumps from ``gamma/Delta`` to 0 at ``Delta``
        (docs/theory.md erratum 4), so Lie derivatives hold only inside the disk.  ``"smooth"``
        multiplies it by ``(1 - (r/Delta)^2)^3``, which is twice differentiable everywhere and
        vanishes with its first two derivatives at ``Delta``.
    eps : float
        Softening of the inverse square, ``|y_i - y_j|^2 + eps^2``, default 0 (as printed).
        Coincident agents with ``eps = 0`` get a zero field rather than a NaN.
    closed_form : bool
        Differentiate the field by its closed-form derivatives (:meth:`pair_vjp`, one autograd
        node per evaluation; about 1.3x faster terms at 10^4 agents) rather than by autograd of
        :meth:`pair`. Default True; ignored (autograd is used) when ``gamma`` is a tensor.
        ``tests/test_couplings_vjp.py`` checks both give the same values and derivatives.
    """

    kind = "induced"

    def __init__(self, gamma: float = 0.1, delta: float = 0.5, *, cutoff: Literal["hard", "smooth"] = "hard", eps: float = 0.0,
                 closed_form: bool = True):
        # gamma may be a 0-d tensor (e.g. with requires_grad, for netalt.diff): kept as is.
        g_val = gamma.item() if isinstance(gamma, torch.Tensor) and gamma.ndim == 0 and gamma.is_floating_point() else gamma
        for name, val in (("gamma", g_val), ("delta", delta)):
            # r^2 <= delta^2 is tested: delta^2 must be a normal float (1e308 overflowed, 1e-300 underflowed)
            ok = isinstance(val, (int, float)) and math.isfinite(val) and val > 0
            if ok and name == "delta":
                ok = math.isfinite(val * val) and val * val >= sys.float_info.min
            if not ok:
                raise ValueError(f"Repulsion: {name} must be a finite number > 0, got {val!r}")
        if not is_choice(cutoff, ("hard", "smooth")):
            raise ValueError(f"Repulsion: cutoff must be 'hard' or 'smooth', got {cutoff!r}")
        try:  # the field divides by r^2 + eps^2: eps^2 must be finite too (1e308 overflowed)
            ok = not isinstance(eps, bool) and eps >= 0 and math.isfinite(float(eps) ** 2)
        except (TypeError, ValueError, RuntimeError, OverflowError):  # strings, arrays, tensors
            ok = False
        if not ok:
            raise ValueError(f"Repulsion: eps must be a finite number >= 0, got {eps!r}")
        self.gamma = gamma if isinstance(gamma, torch.Tensor) else float(gamma)
        self.delta, self.cutoff, self.eps = float(delta), cutoff, float(eps)
        # The closed form covers a float gamma; a tensor gamma (a parameter of netalt.diff)
        # needs its own derivative, which autograd of pair gives.
        self.use_pair_vjp = bool(closed_form) and not isinstance(self.gamma, torch.Tensor)
        # A Verlet list: the neighbour search is rebuilt only when an agent moved more than
        # half the skin (0.25 delta) since the last build; answers are bit-identical to a fresh
        # radius_edges. Set ``self.neighbors = None`` to search afresh at every call.
        from ..neighbors import NeighborCache

        self.neighbors = NeighborCache(skin=0.25)

    def is_symmetric(self) -> bool:
        return True

    def edges(self, x: torch.Tensor, y: torch.Tensor) -> EdgeIndex:
        from ..neighbors import radius_edges

        # The smooth field is zero at Delta itself, so pairs at exactly Delta carry nothing.
        strict = self.cutoff == "smooth"
        if self.neighbors is None:
            return radius_edges(y.detach(), self.delta, strict=strict)
        return self.neighbors(y.detach(), self.delta, strict=strict)

    def pair(self, x_dst, x_src, y_dst, y_src, edges: EdgeIndex) -> torch.Tensor:
        z = y_dst - y_src
        s, _ = self._profile(dot(z, z), slope=False)
        return z * (self.gamma * s).unsqueeze(-1)

    def pair_forward(self, x_dst, x_src, y_dst, y_src, edges: EdgeIndex):
        z = y_dst - y_src
        s, ds = self._profile(dot(z, z), slope=True)
        gs = self.gamma * s
        return z * gs.unsqueeze(-1), (z, gs, (2.0 * self.gamma) * ds)

    def pair_vjp(self, saved, edges: EdgeIndex, grad: torch.Tensor):
        """Closed form: the field is ``gamma s(|z|^2) z`` with ``z = y_dst - y_src``, so its
        Jacobian in ``z`` is ``gamma (s I + 2 s' z z^T)`` (symmetric) and the cotangent of
        ``z`` is ``gamma s grad + 2 gamma s' (z . grad) z``; ``y_src`` gets its negative."""
        z, gs, g2ds = saved
        gz = z * (g2ds * dot(z, grad)).unsqueeze(-1) + grad * gs.unsqueeze(-1)
        return None, None, gz, -gz

    def _profile(self, r2: torch.Tensor, *, slope: bool):
        """``s(r2)`` with ``field = gamma s z``, and ``ds/dr2`` if ``slope`` (else None)."""
        denom = r2 + self.eps**2 if self.eps else r2
        # Below this the slope 1/denom^2 overflows float64 (and 0 * inf gives NaN in the terms).
        tiny = 1e-150
        if denom.numel() and bool(denom.min() >= tiny):
            inv = torch.reciprocal(denom)
        else:
            # Coincident agents (or closer than 1e-75): the printed field is singular; the mask
            # gives 0 there (instead of NaN) and the clamp keeps the division and its gradient finite.
            inv = (denom >= tiny).to(r2.dtype) / denom.clamp(min=tiny)
        if self.cutoff == "hard":
            return inv, (-inv * inv if slope else None)
        w = torch.clamp(1.0 - r2 / self.delta**2, min=0.0)
        w2 = w * w
        s = w2 * w * inv
        if not slope:
            return s, None
        return s, -(3.0 / self.delta**2) * w2 * inv - s * inv

    def __repr__(self) -> str:
        gamma = float(self.gamma.detach()) if isinstance(self.gamma, torch.Tensor) else self.gamma
        return f"Repulsion(gamma={gamma}, delta={self.delta}, cutoff={self.cutoff!r}, eps={self.eps})"
