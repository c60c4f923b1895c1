"""A team of agents, their couplings and certificates: the stacked ``fbar(X)``, ``g(X)``."""
from __future__ import annotations

from typing import Callable, Sequence

import torch

from .agents.base import Agent
from .agents.group import AgentGroup
from .certificates import Certificate
from .checks import as_float64
from .couplings.base import Coupling, coupling_pair
from .edges import EdgeIndex, scatter_nodes
from .ops import gather_rows
from .probes import check_certificate, check_coupling

__all__ = ["Network", "AgentGroup"]


class Network:
    """Agents + couplings + a certificate, evaluated for a batch of scenarios.

    States are stored batch first as ``x: (B, n, d)``.  A heterogeneous team (say single
    integrators and unicycles) is padded to the largest state size ``d`` and input size ``m``;
    an agent's padding coordinates have zero drift and zero input columns, so they stay put
    and carry no input.  All agents share the output size ``p`` (the space couplings and
    goals live in).

    Parameters
    ----------
    agents : Agent, or sequence of Agent, or sequence of (Agent, count)
        One agent type for all ``n`` agents (then give ``n``), one entry per agent, or
        groups of ``count`` consecutive agents.
    couplings : sequence of Coupling
        Interactions; their effects add up.
    certificate : Certificate
        Goal certificates ``V_i`` and gains ``sigma1, sigma2``.
    n : int, optional
        Team size when ``agents`` is a single type.
    dtype, device :
        Of every tensor netalt makes (float64 on the CPU by default).

    Attributes
    ----------
    groups : list of AgentGroup
        One per agent type, in order of first appearance.
    agent_types : list of Agent
        ``[g.agent for g in groups]``.
    type_index : (n,) int64
        The group of each agent.
    """

    def __init__(
        self,
        agents: Agent | Sequence[Agent] | Sequence[tuple[Agent, int]],
        *,
        couplings: Sequence[Coupling] = (),
        certificate: Certificate,
        n: int | None = None,
        dtype: torch.dtype = torch.float64,
        device: str | torch.device = "cpu",
    ):
        per_agent = _expand_agents(agents, n)
        if not per_agent:
            raise ValueError("Network needs at least one agent, got an empty team")
        types: list[Agent] = []
        type_of: list[int] = []
        for a in per_agent:
            k = next((k for k, t in enumerate(types) if t is a), None)
            if k is None:
                types.append(a)
                k = len(types) - 1
            type_of.append(k)
        for t in types:
            t.check(dtype=dtype)
        ps = {t.output_dim for t in types}
        if len(ps) != 1:
            raise ValueError(f"all agent types must share output_dim, got {sorted(ps)} from {types}")
        if not isinstance(certificate, Certificate):
            raise TypeError(f"certificate must be a netalt Certificate, got {type(certificate).__name__}")
        for c in couplings:
            if not isinstance(c, Coupling):
                raise TypeError(f"couplings must be netalt Coupling objects, got {type(c).__name__}")
            if c.kind not in ("induced", "natural"):
                raise ValueError(f"{c!r}.kind must be 'induced' or 'natural', got {c.kind!r}")
            c.check(len(per_agent), next(iter(ps)))
        self.n = len(per_agent)
        self.d = max(t.state_dim for t in types)
        self.m = max(t.input_dim for t in types)
        self.p = ps.pop()
        self.type_index = torch.tensor(type_of, dtype=torch.int64, device=device)
        self.groups = [AgentGroup(t, torch.nonzero(self.type_index == k).flatten(), self.d, self.m, self.p)
                       for k, t in enumerate(types)]
        self.agent_types = types
        self.couplings = list(couplings)
        self.certificate = certificate
        self.dtype, self.device = dtype, torch.device(device)
        self._G0 = _common_constant_g(self.groups, dtype, self.device)
        # Some type computes its output (a unicycle's look-ahead point): compute it once per node.
        self._custom_output = any(type(t).output is not Agent.output for t in types)
        self._g_eye = self._G0 is not None and self.d == self.m and torch.equal(
            self._G0, torch.eye(self.d, dtype=dtype, device=self.device))
        self._check_certificate()

    def _check_certificate(self) -> None:
        goals = self.certificate.goal_output()
        if goals is not None and goals.shape[-2:] != (self.n, self.p):
            raise ValueError(
                f"certificate goals have shape {tuple(goals.shape)}, expected (n, p) = ({self.n}, {self.p}) "
                "or (B, n, p)"
            )
        # Random states (seeded): V >= 0, V_i depends on agent i only, no graph breaks; and the
        # same for each coupling's pair on a few random edges.
        B = goals.shape[0] if goals is not None and goals.ndim == 3 else 1
        gen = torch.Generator().manual_seed(0)
        x = torch.randn(B, self.n, self.d, generator=gen, dtype=self.dtype).to(self.device)
        check_certificate(self, x)
        for c in self.couplings:
            check_coupling(self, c, x[:1])

    # ------------------------------------------------------------------ helpers
    @property
    def homogeneous(self) -> bool:
        return len(self.groups) == 1

    def constant_g(self) -> torch.Tensor | None:
        """``(d, m)``: the input matrix every agent shares, if every agent type declares a
        constant one (:meth:`~netalt.agents.Agent.constant_g`) and they agree; else ``None``."""
        return self._G0

    @property
    def g_is_identity(self) -> bool:
        """True when :meth:`constant_g` is the identity (single integrators): ``g(x) u = u``."""
        return self._g_eye

    def input_mask(self) -> torch.Tensor:
        """(n, m) bool: which padded input slots are real inputs of each agent."""
        mask = torch.zeros(self.n, self.m, dtype=torch.bool, device=self.device)
        for grp in self.groups:
            mask[grp.index, : grp.agent.input_dim] = True
        return mask

    def rows(self, fn: Callable[..., torch.Tensor], x: torch.Tensor, agent: torch.Tensor | None, *extra: torch.Tensor):
        """Apply ``fn(group, rows, *extra_rows)`` (an :class:`AgentGroup` method) to each
        group's rows of ``x: (R, d)`` and stack the results back in row order.

        ``agent: (R,)`` is the team index of each row (unused for a homogeneous team).
        """
        if self.homogeneous:
            return fn(self.groups[0], x, *extra)
        tid = self.type_index[agent]
        out = None
        for k, grp in enumerate(self.groups):
            sel = torch.nonzero(tid == k).flatten()
            if sel.numel() == 0:
                continue
            val = fn(grp, x[sel], *[e[sel] for e in extra])
            if out is None:
                out = x.new_zeros((x.shape[0], *val.shape[1:]))
            out = out.index_put((sel,), val)
        return out

    def nodes(self, fn: Callable[..., torch.Tensor], x: torch.Tensor, *extra: torch.Tensor) -> torch.Tensor:
        """:meth:`rows` over every agent of every scenario: ``x: (B, n, d)``, ``extra: (B, n, ...)``."""
        B, n = x.shape[:2]
        agent = None if self.homogeneous else torch.arange(n, device=x.device).repeat(B)
        flat = self.rows(fn, x.reshape(B * n, -1), agent, *[e.reshape(B * n, *e.shape[2:]) for e in extra])
        return flat.reshape(B, n, *flat.shape[1:])

    # ------------------------------------------------------------------ pieces of the dynamics
    def output(self, x: torch.Tensor) -> torch.Tensor:
        """Agent outputs. ``x: (B, n, d) -> (B, n, p)``."""
        return self.nodes(AgentGroup.output, x)

    def wrap_state(self, x: torch.Tensor) -> torch.Tensor:
        """Every agent's :meth:`Agent.wrap_state` (angles in their principal range). ``x: (B, n, d) -> (B, n, d)``."""
        B = x.shape[0]
        out = x
        for grp in self.groups:
            t, idx = grp.agent, grp.index
            if type(t).wrap_state is Agent.wrap_state:
                continue
            # Only this type's rows and state slots: padding coordinates are left as they are.
            k = t.state_dim
            rows = x[:, idx, :k].reshape(B * len(idx), k)
            new = t.wrap_state(rows).reshape(B, len(idx), k)
            if out is x:
                out = x.clone()
            out[:, idx, :k] = new
        return out

    def f(self, x: torch.Tensor) -> torch.Tensor:
        """Uncoupled drift. ``x: (B, n, d) -> (B, n, d)``."""
        return self.nodes(AgentGroup.f, x)

    def g(self, x: torch.Tensor) -> torch.Tensor:
        """Input matrices. ``x: (B, n, d) -> (B, n, d, m)``."""
        if self._G0 is not None:
            return self._G0.to(x.dtype).expand(*x.shape[:2], self.d, self.m)
        return self.nodes(AgentGroup.g, x)

    def velocity_to_input(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """The inputs that move the outputs with velocities ``v``. ``x: (B, n, d), v: (B, n, p) -> (B, n, m)``."""
        return self.nodes(AgentGroup.velocity_to_input, x, v)

    def g_times(self, x: torch.Tensor, u: torch.Tensor, *, g: torch.Tensor | None = None) -> torch.Tensor:
        """``g(x) u``: ``(B, n, d), (B, n, m) -> (B, n, d)``; ``g: (B, n, d, m)`` is ``g(x)`` if
        the caller has it."""
        if self._g_eye:
            return u
        if self._G0 is not None:
            return u @ self._G0.to(u.dtype).transpose(0, 1)
        return ((self.g(x) if g is None else g) @ u.unsqueeze(-1)).squeeze(-1)

    def V(self, x: torch.Tensor, *, y: torch.Tensor | None = None) -> torch.Tensor:
        """Certificates. ``x: (B, n, d) -> (B, n)``; ``y: (B, n, p)`` the outputs at ``x`` if the caller has them."""
        v = self.certificate.V(x, self.output(x) if y is None else y)
        if not isinstance(v, torch.Tensor) or tuple(v.shape) != tuple(x.shape[:2]):
            got = tuple(v.shape) if isinstance(v, torch.Tensor) else type(v).__name__
            raise ValueError(
                f"Invalid shape for V(x, y) of {type(self.certificate).__name__}: got {got}, "
                f"expected (B, n) = {tuple(x.shape[:2])}"
            )
        if v.dtype != x.dtype:
            raise ValueError(f"Invalid dtype for V(x, y) of {type(self.certificate).__name__}: got {v.dtype}, expected {x.dtype}")
        return v

    def edges(self, x: torch.Tensor) -> list[EdgeIndex]:
        """Who interacts, one :class:`EdgeIndex` per coupling. ``x: (B, n, d)``."""
        with torch.no_grad():
            xd = x.detach()
            y = self.output(xd)
            return [c.edges(xd, y) for c in self.couplings]

    def drift(
        self,
        x: torch.Tensor,
        edges: Sequence[EdgeIndex],
        *,
        src_states: Sequence[torch.Tensor] | None = None,
        g: torch.Tensor | None = None,
        y: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The coupled drift ``fbar(X)`` of ``eq:induced_coupled_dynamics``.

        Parameters
        ----------
        x : (B, n, d)
        edges : one EdgeIndex per coupling
        src_states : one (E_c, d) tensor per coupling, optional
            The source states of each edge. By default gathered from ``x``; the term
            computation passes separate leaves here to read off per-edge derivatives.
        g : (B, n, d, m), optional
            ``g(x)`` if the caller has it (not evaluated again for an induced coupling).
        y : (B, n, p), optional
            The outputs at ``x`` if the caller has them.

        Returns
        -------
        (B, n, d)
        """
        return self.drift_and_induced(x, edges, src_states=src_states, g=g, y=y)[0]

    def drift_and_induced(self, x: torch.Tensor, edges: Sequence[EdgeIndex], *, src_states=None, g=None, y=None):
        """:meth:`drift` (the same arguments) and the induced input command it contains, from one
        evaluation of the couplings: ``fbar: (B, n, d)`` and ``u_N: (B, n, m)``, what
        :meth:`induced_input` returns (None when no coupling is induced)."""
        fbar, induced = self._drift_parts(x, edges, src_states, y)
        if induced is not None:
            fbar = fbar + self.g_times(x, induced, g=g)
        return fbar, self._no_edges_induced(x, induced)

    def _drift_parts(self, x: torch.Tensor, edges: Sequence[EdgeIndex], src_states=None, y=None, *, natural=True):
        """``(f + natural couplings: (B, n, d) or None if not natural, induced command: (B, n, m) or None)``."""
        fbar, induced = self.f(x) if natural else None, None
        use = [natural or c.kind == "induced" for c in self.couplings]
        yf = self._flat_outputs(x, [e for e, ok in zip(edges, use) if ok], y)
        for k, (c, e) in enumerate(zip(self.couplings, edges)):
            if e.num_edges == 0 or not use[k]:
                continue
            agg = self._coupling_sum(c, e, x, None if src_states is None else src_states[k], yf)
            if c.kind == "induced":
                induced = agg if induced is None else induced + agg
            else:
                fbar = fbar + agg
        if induced is not None:
            induced = self.nodes(AgentGroup.coupling_input, x, induced)
        return fbar, induced

    def _no_edges_induced(self, x: torch.Tensor, induced: torch.Tensor | None) -> torch.Tensor | None:
        """``induced``, or zeros ``(B, n, m)`` when a coupling is induced but none has an edge."""
        none = induced is None and any(c.kind == "induced" for c in self.couplings)
        return x.new_zeros(*x.shape[:2], self.m) if none else induced

    def induced_input(self, x: torch.Tensor, edges: Sequence[EdgeIndex]) -> torch.Tensor | None:
        """The input command ``u_N(x)`` the induced couplings add (``eq:induced_net_dyn``).

        An agent's robot receives ``u + u_N``: the filtered input plus its couplings'
        velocity mapped through the part of :meth:`Agent.velocity_to_input` linear in it
        (:meth:`AgentGroup.coupling_input`, the same input :meth:`drift` adds).
        :func:`~netalt.terms.lie_terms` has it too (``LieTerms.induced``).

        Parameters
        ----------
        x : (B, n, d)
        edges : one EdgeIndex per coupling

        Returns
        -------
        (B, n, m), or None when no coupling is induced
        """
        return self._no_edges_induced(x, self._drift_parts(x, edges, natural=False)[1])

    def _flat_outputs(self, x: torch.Tensor, edges: Sequence[EdgeIndex], y: torch.Tensor | None = None):
        """The outputs at ``x`` as ``(B n, p)`` rows, computed once for every edge list; None
        without edges, or when every agent type has the default output (the first ``p`` state
        coordinates: a free view of the gathered states, where a gather of outputs would copy)."""
        if not self._custom_output or not any(e.num_edges for e in edges):
            return None
        y = self.output(x) if y is None else y
        return y.reshape(-1, self.p)

    def _coupling_sum(self, c: Coupling, e: EdgeIndex, x: torch.Tensor, x_src: torch.Tensor | None,
                      yf: torch.Tensor) -> torch.Tensor:
        """One coupling's effect summed over each agent's in-edges: ``(B, n, p)`` (induced) or ``(B, n, d)``.

        ``yf: (B n, p)`` or None: the outputs at ``x``; an edge's outputs are gathered from them
        (the same rows :meth:`output` would give), except a source whose state is its own leaf
        ``x_src: (E, d)`` (the term computation's per-edge derivatives), whose output is
        computed from that leaf. Without ``yf`` they are computed from the gathered states."""
        B, n, d = x.shape
        # Gathers along one flattened axis: their backward is an index_add, much cheaper
        # than the accumulating index_put of two-tensor advanced indexing.
        xf = x.reshape(B * n, d)
        x_dst = gather_rows(xf, e.dst_flat)
        y_dst = self.rows(AgentGroup.output, x_dst, e.dst) if yf is None else gather_rows(yf, e.dst_flat)
        if x_src is None:
            x_src = gather_rows(xf, e.src_flat)
            y_src = self.rows(AgentGroup.output, x_src, e.src) if yf is None else gather_rows(yf, e.src_flat)
        else:
            y_src = self.rows(AgentGroup.output, x_src, e.src)
        val = coupling_pair(c, x_dst, x_src, y_dst, y_src, e)
        width = self.p if c.kind == "induced" else d
        if tuple(val.shape) != (e.num_edges, width):
            sym = "(E, p)" if c.kind == "induced" else "(E, d)"
            raise ValueError(
                f"Invalid shape for pair() of {c!r}: got {tuple(val.shape)}, expected {sym} = {(e.num_edges, width)}"
            )
        return scatter_nodes(val, e.dst_flat, B, n)

    def xdot(self, x: torch.Tensor, u: torch.Tensor, edges: Sequence[EdgeIndex] | None = None, *, y=None) -> torch.Tensor:
        """``fbar(x) + g(x) u``. ``x: (B, n, d), u: (B, n, m) -> (B, n, d)``; ``y: (B, n, p)``: the outputs at ``x``, if known."""
        edges = self.edges(x) if edges is None else edges
        # One product with g(x) for the input and the induced command together.
        fbar, induced = self._drift_parts(x, edges, y=y)
        return fbar + self.g_times(x, u if induced is None else u + induced)

    def check_state(self, x: torch.Tensor, name: str = "x") -> torch.Tensor:
        """Validate a state tensor and return it as ``(B, n, d)`` in the network's dtype."""
        x = as_float64(x, name).to(dtype=self.dtype, device=self.device)
        if x.ndim == 2:
            x = x.unsqueeze(0)
        if x.ndim != 3 or x.shape[1:] != (self.n, self.d):
            raise ValueError(f"Invalid shape for {name}: got {tuple(x.shape)}, expected (B, n, d) with (n, d) = ({self.n}, {self.d})")
        if not torch.isfinite(x).all():
            b, i, k = torch.nonzero(~torch.isfinite(x))[0].tolist()
            raise ValueError(f"{name} must be finite, got {x[b, i, k].item()} at scenario {b}, agent {i}, coordinate {k}")
        return x

    def __repr__(self) -> str:
        team = ", ".join(f"{g.agent.name} x{len(g)}" for g in self.groups)
        return f"Network(n={self.n}, d={self.d}, m={self.m}, p={self.p}; {team}; couplings={self.couplings})"


def _common_constant_g(groups: list[AgentGroup], dtype, device) -> torch.Tensor | None:
    mats = [grp.constant_g() for grp in groups]
    if any(M is None for M in mats):
        return None
    G0 = mats[0].to(dtype=dtype, device=device)
    return G0 if all(torch.equal(M.to(dtype=dtype, device=device), G0) for M in mats[1:]) else None


def _expand_agents(agents, n):
    if isinstance(agents, Agent):
        if n is None or not isinstance(n, int) or n < 1:
            raise ValueError(f"give the team size n (a positive int) with a single agent type, got n={n!r}")
        return [agents] * n
    out = []
    for item in agents:
        if isinstance(item, Agent):
            out.append(item)
        elif isinstance(item, tuple) and len(item) == 2 and isinstance(item[0], Agent):
            if not isinstance(item[1], int) or item[1] < 0:
                raise ValueError(f"agent count must be an int >= 0, got {item[1]!r} for {item[0]!r}")
            out.extend([item[0]] * item[1])
        else:
            raise TypeError(f"agents entries must be Agent or (Agent, count), got {item!r}")
    if n is not None and n != len(out):
        raise ValueError(f"n={n} but the agents list describes {len(out)} agents")
    return out
