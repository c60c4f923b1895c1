"""Small-dimension contractions that are fast on the CPU (internal).

``t.sum(-1)`` over a last axis of size 2 or 3 (an agent's state, input or output) is a
reduction kernel with an inner loop of 2 or 3 elements: on a (600 000, 2) float64 tensor it
costs ~10x an elementwise add.  :func:`rowsum` adds the columns as strided vectors instead,
with a backward that is a free ``expand`` (and differentiable again, so ``create_graph``
keeps working).  The results are those of ``t.sum(-1)`` (same left-to-right additions).
The autograd Functions use the ``forward(ctx, ...)`` form: with a separate ``setup_context``,
``Function.apply`` calls ``inspect.signature`` on every call (~60 us, per-step overhead).

:func:`gather_rows` / :func:`scatter_rows` are ``index_select`` / ``index_add`` along the first
axis of an ``(N, k)`` tensor.  For ``k = 2`` (planar states) the rows are moved as single
``complex`` elements (a reinterpretation of the same 16 bytes, no arithmetic on the gather; the
sums of the scatter are those of ``index_add`` on each column, in the same order): about twice
as fast as the row loop torch runs for a 2-wide last axis, and bit-identical.
"""
from __future__ import annotations

import torch

__all__ = ["rowsum", "dot", "scale_rows", "vec_mat", "mat_vec", "constant_matrix", "gather_rows", "scatter_rows", "vjp", "ones"]

_UNROLL = 4  # last-axis sizes up to this are unrolled


def _rowsum_impl(t: torch.Tensor) -> torch.Tensor:
    k = t.shape[-1]
    if k == 0 or k > _UNROLL:
        return t.sum(-1)
    out = t[..., 0]
    for j in range(1, k):
        out = out + t[..., j]
    return out if k > 1 else out.clone()


class _RowSum(torch.autograd.Function):
    @staticmethod
    def forward(ctx, t):
        ctx.shape = t.shape
        return _rowsum_impl(t)

    @staticmethod
    def backward(ctx, grad):
        return grad.unsqueeze(-1).expand(ctx.shape)


def rowsum(t: torch.Tensor) -> torch.Tensor:
    """``t.sum(-1)``, fast for a short last axis; differentiable (any order)."""
    if t.shape[-1] > _UNROLL or t.shape[-1] == 0:
        return t.sum(-1)
    if t.requires_grad and torch.is_grad_enabled():
        return _RowSum.apply(t)
    return _rowsum_impl(t)


def _dot_impl(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    if a.shape[-1] == 2:
        # One product, then p0 + p1 per row (the same single rounding as the loop below): a
        # matrix-vector product with (1, 1) for small tensors (two calls instead of seven), a
        # strided add for large ones (where gemv is the slower kernel).
        p = a * b
        if p.numel() <= 16384:
            return torch.matmul(p, _ones(2, a.dtype, a.device))
        return p[..., 0] + p[..., 1]
    out = a[..., 0] * b[..., 0]
    for j in range(1, a.shape[-1]):
        out = out + a[..., j] * b[..., j]
    return out


def _scale_impl(v: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    if v.shape[-1] == 2 and _complex_view(v):
        # Each row (v0, v1) as one complex number times the real s: (v0 s, v1 s) exactly (the
        # product with a zero imaginary part adds nothing), in one vectorized call.
        return torch.view_as_real(torch.view_as_complex(v) * s)
    if v.dim() == 2 and s.shape == v.shape[:1]:
        out = torch.empty_like(v)
        for j in range(v.shape[-1]):
            torch.mul(v[:, j], s, out=out[:, j])
        return out
    return v * s.unsqueeze(-1)


class _Dot(torch.autograd.Function):
    @staticmethod
    def forward(ctx, a, b):
        ctx.save_for_backward(a, b)
        return _dot_impl(a, b)

    @staticmethod
    def backward(ctx, grad):
        a, b = ctx.saved_tensors
        ga = scale_rows(b, grad) if ctx.needs_input_grad[0] else None
        gb = scale_rows(a, grad) if ctx.needs_input_grad[1] else None
        return ga, gb


class _SqNorm(torch.autograd.Function):
    """``dot(a, a)``: the backward is one ``scale_rows(a, 2 grad)`` instead of two products
    and their sum (the same numbers: doubling is exact)."""

    @staticmethod
    def forward(ctx, a):
        ctx.save_for_backward(a)
        return _dot_impl(a, a)

    @staticmethod
    def backward(ctx, grad):
        (a,) = ctx.saved_tensors
        return scale_rows(a, 2.0 * grad)


class _Scale(torch.autograd.Function):
    @staticmethod
    def forward(ctx, v, s):
        ctx.save_for_backward(v, s)
        return _scale_impl(v, s)

    @staticmethod
    def backward(ctx, grad):
        v, s = ctx.saved_tensors
        gv = scale_rows(grad, s) if ctx.needs_input_grad[0] else None
        gs = dot(grad, v) if ctx.needs_input_grad[1] else None
        return gv, gs


def _simple(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a.shape == b.shape and a.dtype == b.dtype and 0 < a.shape[-1] <= _UNROLL


def dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``(a * b).sum(-1)`` for same-shape ``a, b``; differentiable (any order)."""
    if not _simple(a, b):
        return (a * b).sum(-1)
    if torch.is_grad_enabled() and (a.requires_grad or b.requires_grad):
        return _SqNorm.apply(a) if a is b else _Dot.apply(a, b)
    return _dot_impl(a, b)


def scale_rows(v: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """``v * s[..., None]``: ``(..., k), (...) -> (..., k)``; differentiable (any order)."""
    if s.shape != v.shape[:-1] or s.dtype != v.dtype or not (0 < v.shape[-1] <= _UNROLL):
        return v * s.unsqueeze(-1)
    if torch.is_grad_enabled() and (v.requires_grad or s.requires_grad):
        return _Scale.apply(v, s)
    return _scale_impl(v, s)


def vec_mat(v: torch.Tensor, M: torch.Tensor, M0: torch.Tensor | None = None, eye: bool = False) -> torch.Tensor:
    """``v^T M`` over leading axes: ``(..., d), (..., d, m) -> (..., m)``.

    ``M0: (d, m)``: every ``M[...]`` equals ``M0`` (a constant input matrix, see
    :func:`constant_matrix`); ``eye``: ``M0`` is the identity, so the result is ``v``.
    """
    if M0 is not None:
        return v if eye else v @ M0
    return rowsum((v.unsqueeze(-1) * M).transpose(-1, -2))


def mat_vec(M: torch.Tensor, u: torch.Tensor, M0: torch.Tensor | None = None, eye: bool = False) -> torch.Tensor:
    """``M u`` over leading axes: ``(..., d, m), (..., m) -> (..., d)``."""
    if M0 is not None:
        return u if eye else u @ M0.transpose(0, 1)
    return rowsum(M * u.unsqueeze(-2))


def constant_matrix(M: torch.Tensor):
    """``(M0, is_eye)`` if ``M: (..., d, m)`` is one constant matrix broadcast over its leading
    axes (stride 0, no autograd history, as ``SingleIntegrator.g`` returns), else ``(None, False)``."""
    if M.requires_grad or M.dim() < 2:
        return None, False
    if any(M.stride(k) != 0 for k in range(M.dim() - 2) if M.shape[k] > 1):
        return None, False
    d, m = M.shape[-2:]
    if d == m and M.numel():
        # The cached identity itself, broadcast (SingleIntegrator.g), never written to: no
        # element comparison needed.
        I = _eye(d, M.dtype, M.device)
        if M.data_ptr() == I.data_ptr() and M.stride()[-2:] == I.stride() and not I._version:
            return I, True
    M0 = M[(0,) * (M.dim() - 2)] if M.numel() else None
    if M0 is None:
        return None, False
    d, m = M0.shape
    eye = d == m and bool(torch.equal(M0, _eye(d, M0.dtype, M0.device)))
    return M0, eye


_EYES: dict = {}
_ONES: dict = {}


def _ones(k, dtype, device) -> torch.Tensor:
    """Cached ``torch.ones(k)`` (``k = ()``: a scalar); remade if it was ever written to."""
    key = (k, dtype, device)
    t = _ONES.get(key)
    if t is None or t._version:
        t = _ONES[key] = torch.ones(k, dtype=dtype, device=device)
    return t


def _eye(d: int, dtype, device) -> torch.Tensor:
    """Cached ``torch.eye(d)``; remade if it was ever written to."""
    key = (d, dtype, device)
    t = _EYES.get(key)
    if t is None or t._version:
        t = _EYES[key] = torch.eye(d, dtype=dtype, device=device)
    return t


_COMPLEX = (torch.float64, torch.float32)


def _complex_view(t: torch.Tensor) -> bool:
    """``t: (..., 2)`` real, viewable as ``(...)`` complex (``view_as_complex``)."""
    if t.dtype not in _COMPLEX or t.stride(-1) != 1 or t.storage_offset() % 2:
        return False
    return all(st % 2 == 0 for st in t.stride()[:-1])


def _pairs(t: torch.Tensor) -> bool:
    """``t: (N, 2)`` real, viewable as ``(N,)`` complex (``view_as_complex``)."""
    return t.dim() == 2 and t.shape[1] == 2 and _complex_view(t)


def gather_rows(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x.index_select(0, idx)`` for ``x: (N, ...)``, ``idx: (E,)`` int64.

    Differentiable to any order (plain torch ops: ``view_as_complex``, ``index_select`` and
    ``view_as_real`` are all differentiable, and the backward is a complex ``index_add``)."""
    if _pairs(x):
        return torch.view_as_real(torch.view_as_complex(x).index_select(0, idx))
    return x.index_select(0, idx)


def scatter_rows(v: torch.Tensor, idx: torch.Tensor, N: int) -> torch.Tensor:
    """``zeros(N, ...).index_add(0, idx, v)`` for ``v: (E, ...)``: row ``e`` of ``v`` added to row
    ``idx[e]``.  Differentiable to any order (the backward is a gather)."""
    if v.dim() == 2 and v.shape[1] == 2 and v.dtype in _COMPLEX:
        vc = torch.view_as_complex(v if _pairs(v) else v.contiguous())
        return torch.view_as_real(vc.new_zeros(N).index_add(0, idx, vc))
    return v.new_zeros((N, *v.shape[1:])).index_add(0, idx, v)


def ones(shape, like: torch.Tensor) -> torch.Tensor:
    """A read-only tensor of ones of ``shape`` (an expanded cached scalar: no allocation)."""
    return _ones((), like.dtype, like.device).expand(shape)


def vjp(outputs, grad_outputs, inputs, *, retain_graph: bool, create_graph: bool):
    """``torch.autograd.grad(outputs, inputs, grad_outputs, retain_graph, create_graph,
    allow_unused=True)`` (tuples; ``None`` for an input the outputs do not depend on).

    On the CPU the autograd engine is called directly: ``torch.autograd.grad``'s argument
    handling costs about as much as a small backward pass itself (~50 us a call on the
    benchmark machine, four calls per :func:`netalt.terms.lie_terms`).
    """
    if _ENGINE is not None and all(t.device.type == "cpu" for t in outputs) and not torch.overrides.has_torch_function(
        tuple(outputs) + tuple(inputs)
    ):
        return _ENGINE.run_backward(tuple(outputs), tuple(grad_outputs), retain_graph, create_graph, tuple(inputs),
                                    True, False)
    return torch.autograd.grad(
        outputs, inputs, grad_outputs, retain_graph=retain_graph, create_graph=create_graph, allow_unused=True
    )


def _private_engine():
    """The engine ``torch.autograd.grad`` itself calls (torch/autograd/graph.py), if this torch
    has it with the expected signature and answer; else ``None`` (the public API is used)."""
    try:
        from torch.autograd import Variable

        engine = Variable._execution_engine
        a = torch.tensor([1.5, -2.0], dtype=torch.float64, requires_grad=True)
        (ga,) = engine.run_backward((a * a,), (torch.ones(2, dtype=torch.float64),), False, False, (a,), True, False)
        return engine if torch.equal(ga, 2 * a.detach()) else None
    except Exception:  # a private entry point: any change in a torch release disables it
        return None


_ENGINE = _private_engine()
