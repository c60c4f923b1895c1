"""Hamilton's rule as a per-agent constraint ``u^T H u + p.u + s <= 0``.

Agent ``i``'s rule (``eq:hamiltons_rule_CCLF``)::

    b_i(u_i, u_i') + sum_{j in N_i^-} r_ij a_ji(u_i) <= 0,        r_ij = w_j / w_i

involves only ``u_i`` once the input rate ``u_i'`` is estimated from ``u_i`` (Assumption 3),
so the ``n`` rules are independent given the state and are solved in one batched call.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

import torch

from .cclf import q_c
from .checks import is_choice
from .edges import scatter_nodes
from .ops import dot
from .suggest import suggest
from .terms import LieTerms

__all__ = ["RuleOptions", "RuleRows", "rule_rows", "input_rate", "rule_lhs"]

_CHOICES = {
    "order": ("second", "first"),
    "rate": ("backward", "nominal"),
    "accounting": ("out", "in_out", "in"),
    "team": ("off", "global", "connected"),
    "cross_drift": ("source", "receiver"),
}


@dataclass(frozen=True)
class RuleOptions:
    """How the rule is built.

    Parameters
    ----------
    enabled : bool
        False gives the no-rule baseline: the nominal input (within bounds) is applied.
    order : {"second", "first"}
        ``"second"``: the CCLF rule ``eq:hamiltons_rule_CCLF`` (default).  ``"first"``: the
        Section II rule ``eq:alt_cond_example`` generalised with ``r_ij`` and all
        out-neighbours: ``L_g V_i u_i + sum_{j in N_i^-} r_ij a_ji(u_i) <= 0`` (cost
        ``C_i = -P_i``, benefit ``B_j = -a_ji``).
    quadratic : bool
        Keep ``u^T L_g^2 V u`` in ``b_i`` (default, docs/theory.md erratum 1).  False drops it as the
        paper's simulation section does; the recorded ``phi2`` always keeps it, because it is
        part of the true ``V''``.
    rate : {"backward", "nominal"}
        The estimate of ``u_i'`` (docs/theory.md erratum 3): ``"backward"`` ``(u_i - u_i^prev)/dt``
        (default); ``"nominal"`` ``(u_nom_i - u_i)/dt``, the printed ``(u_0 - u_i)/dt`` with
        ``u_0`` the nominal input.
    accounting : {"out", "in_out"}
        ``"out"``: agent ``i`` weighs its effect on ``N_i^-`` (the paper).  ``"in_out"``: it
        also adds ``r_ij a_ij`` for its in-neighbours ``j in N_i^+`` at their previous inputs,
        a variant studied for directed graphs (see docs/experiments.md).  ``"in"``: an agent
        that only knows its in-neighbours ``N_i^+`` (whom it senses): it weighs its effect
        ``r_ij a_ji(u_i)`` exactly, but only on the ``j in N_i^+ cap N_i^-``; an out-edge
        ``i -> j`` whose reverse ``j -> i`` is missing is unknown to it and dropped.  Equal to
        ``"out"`` on undirected graphs; on a directed chain every agent ignores its follower.
    team : {"off", "global", "connected"}
        ``"off"``: the paper's filter, each agent alone (default).  ``"global"``: the team rule
        of :mod:`netalt.team`: where some agents cannot meet their own rule, the others meet a
        shared budget so that ``sum_i w_i phi2_i <= max(0, sum_i w_i m_i)`` (``m_i`` the least
        value agent ``i``'s rule can take in ``U``); identical to ``"off"`` on steps where every
        rule is feasible.  ``"connected"``: one budget per connected component of the step's
        interaction graph (budget moves only along edges).  Needs ``enabled=True``; a non-scalar
        ``L_g^2 V`` (unicycles) is taken with its PSD part, as the solver takes it.
    damping : float >= 0
        Beyond the paper: the filter minimises ``|u - u_nom|^2 + damping |u - u_prev|^2``
        (default 0, the paper's objective).  Damps the period-2 input zig-zag that the ``1/dt``
        rate term invites; equivalent to tracking ``(u_nom + damping u_prev) / (1 + damping)``.
    cross_drift : {"source", "receiver"}
        Who carries an edge's drift-only cross term ``L_fj L_fi V_i`` (edge ``j -> i``, the part of
        ``a_ij`` no input of ``j`` changes).  ``"source"``: agent ``j``, as ``r_ji L_fj L_fi V_i``
        inside ``r_ji a_ij(u_j)`` (the paper, default).  ``"receiver"``: agent ``i`` adds
        ``L_fj L_fi V_i`` to its own rule and ``j`` keeps only ``r_ji L_gj L_fi V_i u_j``.
        Since ``w_j r_ji = w_i``, ``sum_i w_i l_i(u_i)`` is the same for every ``u`` (so is
        Theorem 1's ``sum_i w_i phi2_i <= 0`` when every rule holds); only who is responsible
        changes (docs/platoon.md, "Drift to the receiver").  Where the dynamics depend on
        positions only through their differences (riders' gaps), every ``"receiver"`` rule is
        the same in any frame moving at constant speed, while the source's ``L_fj L_fi V_i``
        holds ``j``'s speed in the frame (docs/platoon.md, "Why the receiver's accounting").
        Needs ``accounting="out"``.
    sigma2_range : (lo, hi) or None
        Beyond the paper: adaptive ``sigma2_i`` (:mod:`netalt.sigma2`).  ``phi2_i`` is affine in
        ``sigma2_i`` with slope ``phi1_i``; on each step every agent whose rule is infeasible at
        the certificate's ``sigma2_i`` takes the value in ``[lo, hi]`` nearest to it that makes
        its rule feasible (the endpoint with the least deficit if none does).  ``0 < lo <= hi``;
        needs ``order="second"``.  The recorded ``phi2`` uses the chosen value (monitor field
        ``sigma2``).  Default None: the certificate's gains.
    """

    enabled: bool = True
    order: Literal["second", "first"] = "second"
    quadratic: bool = True
    rate: Literal["backward", "nominal"] = "backward"
    accounting: Literal["out", "in_out", "in"] = "out"
    team: Literal["off", "global", "connected"] = "off"
    damping: float = 0.0
    sigma2_range: tuple[float, float] | None = None
    cross_drift: Literal["source", "receiver"] = "source"

    def __post_init__(self):
        for key, allowed in _CHOICES.items():
            val = getattr(self, key)
            if not is_choice(val, allowed):
                raise ValueError(f"rule.{key} must be one of {allowed}, got {val!r}{suggest(val, allowed)}")
        for key in ("enabled", "quadratic"):
            if not isinstance(getattr(self, key), bool):
                raise ValueError(f"rule.{key} must be true or false, got {getattr(self, key)!r}")
        d = self.damping
        if isinstance(d, bool) or not isinstance(d, (int, float)) or not (0 <= d < float("inf")):
            raise ValueError(f"rule.damping must be a finite number >= 0, got {d!r}")
        self._check_sigma2_range()
        if self.cross_drift != "source" and self.accounting != "out":
            raise ValueError(f"rule.cross_drift={self.cross_drift!r} needs rule.accounting='out', got {self.accounting!r}")
        if self.team != "off" and not self.enabled:
            raise ValueError(f"rule.team={self.team!r} needs rule.enabled=true (the baseline has no rule to share)")

    def _check_sigma2_range(self) -> None:
        rng = self.sigma2_range
        if rng is None:
            return
        bad = f"rule.sigma2_range must be two finite numbers 0 < lo <= hi, got {rng!r}"
        try:  # a 0-d array has __len__ and raises on it
            pair = not isinstance(rng, (str, bytes)) and len(rng) == 2
        except TypeError:
            pair = False
        if not pair:
            raise ValueError(bad)
        if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in rng):
            raise ValueError(bad)
        lo, hi = float(rng[0]), float(rng[1])
        if not (0 < lo <= hi < float("inf")):
            raise ValueError(bad)
        if self.order != "second" or not self.enabled:
            raise ValueError(f"rule.sigma2_range needs rule.order='second' and rule.enabled=true (sigma2 enters only "
                             f"the second-order CCLF rule), got order={self.order!r}, enabled={self.enabled!r}")
        object.__setattr__(self, "sigma2_range", (lo, hi))  # a TOML list becomes a tuple

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class RuleRows:
    """Every agent's rule as ``u^T H u + p.u + s <= 0``.

    Attributes
    ----------
    H : (B, n, m, m) symmetric
    p : (B, n, m)
    s : (B, n)
    r : (E,)  ``r = w_dst / w_src`` of every edge (the relatedness of ``src`` to ``dst``)
    """

    H: torch.Tensor
    p: torch.Tensor
    s: torch.Tensor
    r: torch.Tensor

    def value(self, u: torch.Tensor) -> torch.Tensor:
        """``u^T H u + p.u + s``. ``u: (B, n, m) -> (B, n)``."""
        return torch.einsum("bnk,bnkl,bnl->bn", u, self.H, u) + (self.p * u).sum(-1) + self.s


def relatedness(terms: LieTerms, weights: torch.Tensor) -> torch.Tensor:
    """``r_{src,dst} = w_dst / w_src`` per edge. ``weights: (B, n) -> (E,)``."""
    e = terms.edges
    w = weights.reshape(-1)
    return w.index_select(0, e.dst_flat) / w.index_select(0, e.src_flat)


def rule_rows(
    terms: LieTerms,
    weights: torch.Tensor,
    sigma1: torch.Tensor,
    sigma2: torch.Tensor,
    *,
    u_prev: torch.Tensor,
    u_nom: torch.Tensor,
    dt: float,
    options: RuleOptions = RuleOptions(),
) -> RuleRows:
    """Build every agent's rule.

    Parameters
    ----------
    terms : LieTerms at the current state
    weights : (B, n) importance ``w_i > 0``
    sigma1, sigma2 : (B, n)
    u_prev : (B, n, m) the inputs applied at the previous step
    u_nom : (B, n, m) the nominal inputs now
    dt : float, the step the rate estimate uses
    options : RuleOptions

    Returns
    -------
    RuleRows
    """
    B, n, m = terms.LgV.shape
    e = terms.edges
    r = relatedness(terms, weights)
    if options.accounting == "in":
        # Only out-edges that are also in-edges (the reverse edge exists) are known to the source.
        r = r * e.has_reverse().to(r.dtype)
    # Out-neighbour effects, collected at the source: sum_{j in N_i^-} r_ij a_ji(u_i).
    # One scatter of [r cross_g, r cross_f] (the same additions, in the same order, as two).
    receiver = options.cross_drift == "receiver"
    both = torch.cat([terms.cross_g * r.unsqueeze(-1), (r * terms.cross_f).unsqueeze(-1)], -1)
    if receiver:  # the drift-only part goes to the destination's own row below
        both = both[..., :m]
    agg = scatter_nodes(both, e.src_flat, B, n)
    p_out = agg[..., :m]
    # w_src r = w_dst: the receiver's own L_fs L_fd V_d weighs the same in sum_i w_i l_i.
    s_out = scatter_nodes(terms.cross_f, e.dst_flat, B, n) if receiver else agg[..., m]
    if options.accounting == "in_out":
        # In-neighbour effects on i, a_ij(u_j^prev), weighted like the out-terms by w_j / w_i.
        a_in = terms.cross_f + (terms.cross_g * u_prev[e.batch, e.src]).sum(-1)
        r_in = weights[e.batch, e.src] / weights[e.batch, e.dst]
        s_out = s_out + scatter_nodes(r_in * a_in, e.dst_flat, B, n)
    if options.order == "first":
        H = terms.LgV.new_zeros(B, n, m, m)
        return RuleRows(H=H, p=terms.LgV + p_out, s=s_out, r=r)
    q, c = q_c(terms, sigma1, sigma2)
    inv_dt = 1.0 / dt
    if options.rate == "backward":
        p_rate, s_rate = inv_dt * terms.LgV, -inv_dt * dot(terms.LgV, u_prev)
    else:
        p_rate, s_rate = -inv_dt * terms.LgV, inv_dt * dot(terms.LgV, u_nom)
    if options.quadratic:
        H = 0.5 * (terms.Lg2V + terms.Lg2V.transpose(-1, -2))
    else:
        H = terms.Lg2V.new_zeros(B, n, m, m)
    return RuleRows(H=H, p=q + p_out + p_rate, s=c + s_out + s_rate, r=r)


def input_rate(u: torch.Tensor, *, u_prev: torch.Tensor, u_nom: torch.Tensor, dt: float, options: RuleOptions) -> torch.Tensor:
    """The rule's estimate of ``u'`` at the chosen ``u``. All ``(B, n, m)``."""
    if options.rate == "backward":
        return (u - u_prev) / dt
    return (u_nom - u) / dt


def rule_lhs(rows: RuleRows, u: torch.Tensor) -> torch.Tensor:
    """The rule's left-hand side at ``u`` (``<= 0`` means the rule holds). ``(B, n, m) -> (B, n)``."""
    return rows.value(u)
