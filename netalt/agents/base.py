"""The :class:`Agent` abstraction: one agent *type*, vectorized over many agents."""
from __future__ import annotations

from abc import ABC, abstractmethod

import torch

from ..probes import check_graph

__all__ = ["Agent"]


class Agent(ABC):
    """Control-affine dynamics ``x' = f(x) + g(x) u`` of one agent type.

    Subclass it and set :attr:`state_dim` and :attr:`input_dim`, then write :meth:`f` and
    :meth:`g`.  Every method works on a batch of ``N`` agents of this type at once (batch
    first).  Write them with torch operations only (``torch.stack``, not ``torch.tensor([...])``,
    which would cut the autograd graph netalt differentiates through).

    The coupling between agents (repulsion, formation springs, drafting) is *not* part of
    ``f``: it lives in a :class:`~netalt.couplings.Coupling`, so that netalt knows which
    neighbour enters which agent's dynamics.

    Attributes
    ----------
    state_dim : int
        ``d``, the size of one agent's state.
    input_dim : int
        ``m``, the size of one agent's input.
    output_dim : int
        ``p``, the size of :meth:`output` (the point that goals, certificates and couplings
        use; by default the first ``p`` state coordinates). Default 2.
    """

    state_dim: int
    input_dim: int
    output_dim: int = 2

    @property
    def name(self) -> str:
        return type(self).__name__

    @abstractmethod
    def f(self, x: torch.Tensor) -> torch.Tensor:
        """Drift. ``x: (N, d) -> (N, d)``."""

    @abstractmethod
    def g(self, x: torch.Tensor) -> torch.Tensor:
        """Input matrix. ``x: (N, d) -> (N, d, m)``."""

    def constant_g(self) -> torch.Tensor | None:
        """``(d, m)``: the input matrix, if ``g(x)`` is this one matrix for every state; else
        ``None`` (the default).

        Optional: declaring it lets netalt skip the per-agent products with ``g`` (a
        speed-up for large teams). :meth:`check` verifies that ``g(x)`` equals it.
        """
        return None

    def output(self, x: torch.Tensor) -> torch.Tensor:
        """The agent's position-like output. ``x: (N, d) -> (N, p)``; default ``x[:, :p]``."""
        return x if x.shape[1] == self.output_dim else x[:, : self.output_dim]

    def velocity_to_input(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """The input that moves :meth:`output` with velocity ``v`` (induced couplings use it).

        ``x: (N, d), v: (N, p) -> (N, m)``.  The default is ``v`` itself, right when the input
        *is* the output velocity (single integrators); override it otherwise.  It must be
        affine in ``v``: induced couplings add only its part linear in ``v``,
        ``k(x, v) - k(x, 0)``, so that the velocity commands of the couplings and of a
        nominal controller add up (a double integrator tracks their sum).
        """
        if self.input_dim != self.output_dim:
            raise NotImplementedError(
                f"{self.name}.velocity_to_input: input_dim={self.input_dim} differs from "
                f"output_dim={self.output_dim}; override velocity_to_input to use induced couplings"
            )
        return v

    def coupling_input(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """The part of :meth:`velocity_to_input` linear in ``v``: ``k(x, v) - k(x, 0)``, the
        input an induced coupling's velocity ``v`` adds. ``x: (N, d), v: (N, p) -> (N, m)``.

        Optional override, for speed: the default evaluates :meth:`velocity_to_input` twice
        (at ``v`` and at 0), every step and in every derivative netalt takes.  An agent whose
        ``velocity_to_input`` is linear in ``v`` can return ``velocity_to_input(x, v)``
        itself; :meth:`check` verifies an override against the default.
        """
        if type(self).velocity_to_input is Agent.velocity_to_input:
            return self.velocity_to_input(x, v)
        return self.velocity_to_input(x, v) - self.velocity_to_input(x, torch.zeros_like(v))

    def wrap_state(self, x: torch.Tensor) -> torch.Tensor:
        """The state with periodic coordinates (angles) in their principal range.

        ``x: (N, d) -> (N, d)``; the default returns ``x``.  :func:`~netalt.simulate` applies
        it after every step, so an override must describe the same physical state: ``f``,
        ``g``, :meth:`output` and the certificates must not change under it.
        """
        return x

    # ------------------------------------------------------------------ validation
    def check(self, *, dtype: torch.dtype = torch.float64, device: str | torch.device = "cpu") -> None:
        """Probe ``f``, ``g``, ``output`` and ``velocity_to_input`` on random states.

        Raises ``ValueError`` with the offending function, the shape or dtype it returned and
        the one expected, e.g. ``Invalid shape for g(x) of Unicycle: got (5, 3), expected
        (N, d, m) = (5, 3, 2)``; or when a function changes with its input in a way autograd
        does not see (:func:`netalt.probes.check_graph`), or ``g(x)`` differs from a declared
        :meth:`constant_g`.
        """
        for attr in ("state_dim", "input_dim", "output_dim"):
            val = getattr(self, attr, None)
            if not isinstance(val, int) or isinstance(val, bool) or val < 1:
                raise ValueError(f"{self.name}.{attr} must be a positive int, got {val!r}")
        n, d, m, p = 5, self.state_dim, self.input_dim, self.output_dim
        gen = torch.Generator(device="cpu").manual_seed(0)
        x = torch.randn(n, d, generator=gen, dtype=dtype).to(device)
        v = torch.randn(n, p, generator=gen, dtype=dtype).to(device)
        probes = [
            ("f(x)", lambda: self.f(x), (n, d), "(N, d)"),
            ("g(x)", lambda: self.g(x), (n, d, m), "(N, d, m)"),
            ("output(x)", lambda: self.output(x), (n, p), "(N, p)"),
        ]
        if m == p or type(self).velocity_to_input is not Agent.velocity_to_input:
            probes.append(("velocity_to_input(x, v)", lambda: self.velocity_to_input(x, v), (n, m), "(N, m)"))
        for label, call, shape, sym in probes:
            out = call()
            if not isinstance(out, torch.Tensor):
                raise ValueError(f"{label} of {self.name} must return a torch.Tensor, got {type(out).__name__}")
            if tuple(out.shape) != shape:
                raise ValueError(
                    f"Invalid shape for {label} of {self.name}: got {tuple(out.shape)}, "
                    f"expected {sym} = {shape}"
                )
            if out.dtype != dtype:
                raise ValueError(f"Invalid dtype for {label} of {self.name}: got {out.dtype}, expected {dtype}")
        self._check_coupling_input(x, v)
        G0 = self.constant_g()
        if G0 is not None:
            if not isinstance(G0, torch.Tensor) or tuple(G0.shape) != (d, m):
                got = tuple(G0.shape) if isinstance(G0, torch.Tensor) else type(G0).__name__
                raise ValueError(f"Invalid shape for constant_g() of {self.name}: got {got}, expected (d, m) = {(d, m)}")
            gx0 = self.g(x)
            if not torch.allclose(gx0, G0.to(dtype=gx0.dtype, device=gx0.device).expand(n, d, m), rtol=1e-12, atol=1e-12):
                raise ValueError(f"g(x) of {self.name} differs from its constant_g() on random states")
        # A function cut from the autograd graph (torch.tensor([...]) of computed values) returns
        # the right values but zero derivatives: every second-order term would be wrong.
        check_graph(self.f, [x], f"f(x) of {self.name}")
        check_graph(self.g, [x], f"g(x) of {self.name}")
        check_graph(self.output, [x], f"output(x) of {self.name}")
        if m == p or type(self).velocity_to_input is not Agent.velocity_to_input:
            check_graph(self.velocity_to_input, [x, v], f"velocity_to_input(x, v) of {self.name}")

    def _check_coupling_input(self, x: torch.Tensor, v: torch.Tensor) -> None:
        """An overridden :meth:`coupling_input` must equal the default ``k(x, v) - k(x, 0)``."""
        if type(self).coupling_input is Agent.coupling_input:
            return
        if self.input_dim != self.output_dim and type(self).velocity_to_input is Agent.velocity_to_input:
            raise ValueError(f"{self.name} overrides coupling_input but not velocity_to_input (input_dim="
                             f"{self.input_dim} differs from output_dim={self.output_dim}): override both")
        got = self.coupling_input(x, v)
        want = Agent.coupling_input(self, x, v)
        if not isinstance(got, torch.Tensor) or got.shape != want.shape:
            shape = tuple(got.shape) if isinstance(got, torch.Tensor) else type(got).__name__
            raise ValueError(f"Invalid shape for coupling_input(x, v) of {self.name}: got {shape}, "
                             f"expected (N, m) = {tuple(want.shape)}")
        if not torch.allclose(got, want, rtol=1e-12, atol=1e-12 * float(want.abs().max().clamp(min=1.0))):
            raise ValueError(f"coupling_input(x, v) of {self.name} differs from velocity_to_input(x, v) - "
                             f"velocity_to_input(x, 0) on random states (largest difference "
                             f"{float((got - want).abs().max()):.3g})")
        check_graph(self.coupling_input, [x, v], f"coupling_input(x, v) of {self.name}")

    def __repr__(self) -> str:
        return f"{self.name}(d={self.state_dim}, m={self.input_dim}, p={self.output_dim})"
