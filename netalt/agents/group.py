"""One agent type of a team: its agents' indices and its functions padded to the team's sizes."""
from __future__ import annotations

import torch

from .base import Agent

__all__ = ["AgentGroup"]


class AgentGroup:
    """The agents of one type in a team, and that type's functions padded to the team's sizes.

    A heterogeneous team is padded to the largest state size ``d`` and input size ``m``: the
    padding coordinates of an agent have zero drift and zero input columns, so they stay put
    and carry no input.  Every method takes the rows of this group's agents only.

    Attributes
    ----------
    agent : Agent
        The agent type.
    index : (n_k,) int64
        The team indices of the agents of this type, increasing.
    d, m, p : int
        The team's (padded) state, input and output sizes.
    """

    def __init__(self, agent: Agent, index: torch.Tensor, d: int, m: int, p: int):
        self.agent, self.index = agent, index
        self.d, self.m, self.p = d, m, p

    def __len__(self) -> int:
        return int(self.index.numel())

    def _own(self, x: torch.Tensor) -> torch.Tensor:
        sd = self.agent.state_dim
        return x if x.shape[1] == sd else x[:, :sd]

    def output(self, x: torch.Tensor) -> torch.Tensor:
        """``x: (N, d) -> (N, p)``."""
        return self.agent.output(self._own(x))

    def f(self, x: torch.Tensor) -> torch.Tensor:
        """Drift, zero in the padding. ``x: (N, d) -> (N, d)``."""
        return _pad_to(self.agent.f(self._own(x)), (self.d,))

    def g(self, x: torch.Tensor) -> torch.Tensor:
        """Input matrices, zero in the padding. ``x: (N, d) -> (N, d, m)``."""
        return _pad_to(self.agent.g(self._own(x)), (self.d, self.m))

    def velocity_to_input(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """``x: (N, d), v: (N, p) -> (N, m)``."""
        return _pad_to(self.agent.velocity_to_input(self._own(x), v), (self.m,))

    def coupling_input(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """The agent's :meth:`~netalt.agents.Agent.coupling_input` (the part of
        :meth:`velocity_to_input` linear in ``v``), padded. ``x: (N, d), v: (N, p) -> (N, m)``."""
        return _pad_to(self.agent.coupling_input(self._own(x), v), (self.m,))

    def constant_g(self) -> torch.Tensor | None:
        """The type's :meth:`~netalt.agents.Agent.constant_g`, padded to ``(d, m)``, or ``None``."""
        G0 = self.agent.constant_g()
        return None if G0 is None else _pad_to(G0.unsqueeze(0), (self.d, self.m))[0]


def _pad_to(val: torch.Tensor, shape) -> torch.Tensor:
    """Zero-pad the trailing axes of ``val: (N, ...)`` to ``shape`` (no copy when they fit)."""
    if tuple(val.shape[1:]) == tuple(shape):
        return val
    pads = []
    for have, want in zip(reversed(val.shape[1:]), reversed(shape)):
        pads += [0, want - have]
    return torch.nn.functional.pad(val, pads)
