# ---
# jupyter:
#   jupytext:
#     formats: py:percent,ipynb
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Your own dynamics, coupling and certificate, from scratch
#
# netalt takes every Lie derivative of the collaborative CLF by autograd, so a new model is
# just its vector fields (see `docs/custom_dynamics.md`).  We write three classes:
#
# 1. an **agent**: a drone-like point mass with linear drag, `p' = v`, `v' = -c v + u`
#    (subclass `netalt.Agent`);
# 2. a **certificate that sees the velocity**: a position-only goal has `L_g V = 0` for a
#    double integrator (relative degree two), so we look ahead along the velocity and add a
#    braking term (subclass `netalt.Certificate`);
# 3. a **coupling**: a soft, *natural* repulsion that pushes on the velocity (an acceleration)
#    with a Gaussian kernel and a smooth compact cutoff (subclass `netalt.Coupling`);
#
# then run `HamiltonFilter` + `simulate` on a two-drone head-on swap, plot it, and check the rule.
# At the end, a unicycle written from scratch through a look-ahead point is checked against
# netalt's built-in `Unicycle` and driven through a short swap.

# %%
# %matplotlib inline
import math
import time

import matplotlib.pyplot as plt
import numpy as np
import torch
from IPython.display import display

import netalt
from netalt import HamiltonFilter, InputBounds, Network, simulate
from netalt.edges import EdgeIndex
from netalt.metrics import compute_metrics
from netalt.neighbors import radius_edges
from netalt.plots import plot_phi2, plot_trajectories
from netalt.terms import lie_terms


def show(fig):  # netalt.plots switches to the Agg backend: display figures explicitly
    display(fig)
    plt.close(fig)


# %% [markdown]
# ## 1. The agent
#
# State `x = (p, v)` in `R^4`, input `u` in `R^2` (an acceleration command), output `p`.
# Every method works on a batch of `N` agents: `x: (N, 4) -> f: (N, 4), g: (N, 4, 2)`.  Use
# torch operations only (no `torch.tensor([...])` of values computed from `x`), and the
# dtype of `x`.

# %%
class DragDrone(netalt.Agent):
    """Planar point mass with linear drag: p' = v, v' = -c v + u."""

    state_dim, input_dim, output_dim = 4, 2, 2

    def __init__(self, drag=0.5):
        self.drag = float(drag)

    def f(self, x):
        v = x[:, 2:]
        return torch.cat([v, -self.drag * v], dim=-1)

    def g(self, x):
        eye = torch.eye(2, dtype=x.dtype, device=x.device)
        return torch.cat([torch.zeros_like(eye), eye], dim=0).expand(x.shape[0], 4, 2)

    def output(self, x):
        return x[:, :2]


# %% [markdown]
# ## 2. The certificate
#
# `V_i = 0.5 |y_i* - p_i - tau v_i|^2 + 0.5 beta |v_i|^2`: zero exactly at the goal at rest,
# and `L_g V_i = dV/dv = -tau (y* - p - tau v) + beta v`, which is nonzero away from the goal
# (relative degree one).  `V` gets the whole batch `x: (B, n, d)`, `y: (B, n, p)` and returns
# `(B, n)`; row `i` may only use agent `i`'s state.

# %%
class BrakingGoal(netalt.Certificate):
    """0.5 |y* - (p + tau v)|^2 + 0.5 beta |v|^2."""

    def __init__(self, goals, *, tau=0.6, beta=0.2, **gains):
        super().__init__(**gains)
        self.goals = torch.as_tensor(goals, dtype=torch.float64)
        self.tau, self.beta = float(tau), float(beta)

    def goal_output(self):  # lets Network check the goals' shape; used by metrics and plots
        return self.goals

    def V(self, x, y):
        p, v = x[..., :2], x[..., 2:4]
        e = self.goals.to(x) - (p + self.tau * v)
        return 0.5 * (e * e).sum(-1) + 0.5 * self.beta * (v * v).sum(-1)


# %% [markdown]
# ## 3. The coupling
#
# A *natural* coupling returns a state-space drift for every edge, `(E, d)`; these add up in
# `fbar_dst`.  Ours pushes the velocity of `dst` away from `src` with
# `a = gamma (y_dst - y_src) / ell^2 exp(-r^2 / (2 ell^2)) (1 - r^2/R^2)^3`: finite at `r = 0`
# (soft), and twice differentiable at the cutoff `R` (so the Lie derivatives stay valid when
# agents enter or leave each other's neighbourhood, docs/theory.md erratum 4).  `edges` says who
# interacts (edge `(src, dst)`: src affects dst); `radius_edges` gives both directions of every
# pair closer than `R`, so the graph is undirected and we say so in `is_symmetric`.

# %%
class GaussianRepulsion(netalt.Coupling):
    kind = "natural"

    def __init__(self, gamma=1.0, ell=0.3, radius=0.9):
        self.gamma, self.ell, self.radius = float(gamma), float(ell), float(radius)

    def is_symmetric(self):
        return True

    def edges(self, x, y):
        return radius_edges(y.detach(), self.radius, strict=True)

    def pair(self, x_dst, x_src, y_dst, y_src, edges: EdgeIndex):
        diff = y_dst - y_src
        r2 = (diff * diff).sum(-1, keepdim=True)
        bump = torch.clamp(1.0 - r2 / self.radius**2, min=0.0) ** 3
        accel = self.gamma / self.ell**2 * diff * torch.exp(-r2 / (2 * self.ell**2)) * bump
        return torch.cat([torch.zeros_like(accel), accel], dim=-1)  # (E, 4): acts on v only

    def __repr__(self):
        return f"GaussianRepulsion(gamma={self.gamma}, ell={self.ell}, radius={self.radius})"


# %% [markdown]
# ## The team
#
# Two drones at rest swap places head-on (with a small lateral offset).  Drone 0 (blue) gets
# importance 10, drone 1 (orange) 1.  `Network` probes the shapes of `f`, `g` and `output` on
# random states when it is built.

# %%
starts = torch.tensor([[-1.0, 0.0], [1.0, 0.05]], dtype=torch.float64)
goals = torch.tensor([[1.0, 0.0], [-1.0, 0.05]], dtype=torch.float64)
x0 = torch.cat([starts, torch.zeros(2, 2, dtype=torch.float64)], dim=-1)  # (n, d) = (2, 4): at rest
weights = torch.tensor([10.0, 1.0], dtype=torch.float64)

net = Network(DragDrone(drag=0.5), n=2, couplings=[GaussianRepulsion()],
              certificate=BrakingGoal(goals, sigma1=1.0, sigma2=1.0))
print(net)

terms = lie_terms(net, x0[None])
print("L_g V at the start (B, n, m):\n", terms.LgV[0].numpy())
print("L_g^2 V of drone 0 (= (tau^2 + beta) I):\n", terms.Lg2V[0, 0].numpy())

# %% [markdown]
# ## Filter and simulate
#
# The default nominal controller is the min-norm CLF input (it only needs `L_f V`, `L_g V`),
# the default rule is the CCLF rule with `u^T L_g^2 V u` kept; inputs (accelerations) are
# bounded by `|u| <= 2`.

# %%
STEPS = 800
filt = HamiltonFilter(net, weights=weights, dt=0.01, bounds=InputBounds("norm", radius=2.0))
t0 = time.perf_counter()
traj = simulate(filt, x0, steps=STEPS, progress=False)
print(f"{STEPS} steps in {time.perf_counter() - t0:.1f} s")

base = HamiltonFilter(net, weights=weights, dt=0.01, bounds=InputBounds("norm", radius=2.0),
                      rule=netalt.RuleOptions(enabled=False))
traj_base = simulate(base, x0, steps=STEPS, progress=False)

m, mb = compute_metrics(traj), compute_metrics(traj_base)
print("with the rule:  arrival", m["arrival_time"], " detour", np.round(m["detour"], 3),
      f" min separation {m['min_separation']:.3f}")
print("without a rule: arrival", mb["arrival_time"], " detour", np.round(mb["detour"], 3),
      f" min separation {mb['min_separation']:.3f}")
assert m["all_arrived"] and m["detour"][0] < m["detour"][1]  # the important drone detours less

# %%
fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
plot_trajectories(traj.x[:, 0, :, :2], traj.goals[0], ax=axes[0], title="Hamilton's rule (w_0 = 10)")
plot_trajectories(traj_base.x[:, 0, :, :2], traj_base.goals[0], ax=axes[1], title="no rule")
speed = np.linalg.norm(traj.x[:, 0, :, 2:], axis=-1)
for i in range(2):
    axes[2].plot(traj.t, speed[:, i], color=f"C{i}", label=f"drone {i}")
axes[2].set_xlabel("t [s]")
axes[2].set_ylabel("|v|")
axes[2].set_title("speeds (with the rule)")
axes[2].grid(alpha=0.3)
axes[2].legend(fontsize=8)
fig.tight_layout()
show(fig)

show(plot_phi2(traj.t[:-1], traj.phi2[:, 0], traj.sum_w_phi2[:, 0], title="custom drones: phi2"))

# %% [markdown]
# The important drone flies almost straight and the other one swerves; without the rule both
# swerve symmetrically and arrive later.
#
# ## Does the rule hold?
#
# Where an agent's rule was feasible (and solved without fallback), its left-hand side at the
# applied input must be `<= 0`; on steps where every rule held and the graph was undirected,
# Theorem 1 says `sum_i w_i phi2_i <= 0`, and `simulate` checks it.

# %%
ok = traj.feasible[:, 0] & (traj.fallback[:, 0] == 0)
print(f"rule feasible on {ok.mean():.1%} of agent-steps; max lhs there {traj.rule_lhs[:, 0][ok].max():.2e}")
print(f"rule active (input changed) on {traj.active[:, 0].mean():.1%} of agent-steps")
checked = traj.consistency_checked[:, 0]
print(f"Theorem 1: {int(checked.sum())} steps checked, {int(traj.consistency_violation[:, 0].sum())} violations, "
      f"max sum_w_phi2 there {traj.sum_w_phi2[checked, 0].max():.2e}")
assert traj.rule_lhs[:, 0][ok].max() <= 1e-8
assert int(traj.consistency_violation.sum()) == 0

# %% [markdown]
# ## A unicycle from scratch, through a look-ahead point
#
# State `(px, py, theta)`, input `(v, omega)`; the output is the point `l` ahead,
# `y = (px + l cos theta, py + l sin theta)`, whose velocity `y' = T(theta) u` is invertible,
# so `V = 0.5 |y* - y|^2` has relative degree one.  `g` depends on the state, so
# `L_g^2 V` has a `dg/dx` part that autograd picks up.  `velocity_to_input` (`T^-1 v`) is
# what *induced* couplings such as `netalt.Repulsion` use to turn their output velocity into
# an input.

# %%
class LookaheadUnicycle(netalt.Agent):
    state_dim, input_dim, output_dim = 3, 2, 2

    def __init__(self, lookahead=0.1):
        self.l = float(lookahead)

    def f(self, x):
        return torch.zeros_like(x)

    def g(self, x):
        c, s = torch.cos(x[:, 2]), torch.sin(x[:, 2])
        z, o = torch.zeros_like(c), torch.ones_like(c)
        return torch.stack([torch.stack([c, z], -1), torch.stack([s, z], -1), torch.stack([z, o], -1)], -2)

    def output(self, x):
        return torch.stack([x[:, 0] + self.l * torch.cos(x[:, 2]), x[:, 1] + self.l * torch.sin(x[:, 2])], -1)

    def velocity_to_input(self, x, v):
        c, s = torch.cos(x[:, 2]), torch.sin(x[:, 2])
        return torch.stack([c * v[:, 0] + s * v[:, 1], (-s * v[:, 0] + c * v[:, 1]) / self.l], -1)


# %% [markdown]
# Same model as the built-in `netalt.Unicycle`, so every Lie term must agree, at a random
# state where the three unicycles all interact.

# %%
u_goals = torch.tensor([[1.0, 0.0], [-1.0, 0.05], [0.0, -1.0]], dtype=torch.float64)
cert = netalt.QuadraticGoal(u_goals)
rep = netalt.Repulsion(gamma=0.1, delta=0.5, cutoff="smooth")
gen = torch.Generator().manual_seed(1)
xs = torch.cat([0.2 * torch.randn(1, 3, 2, generator=gen, dtype=torch.float64),
                math.pi * torch.rand(1, 3, 1, generator=gen, dtype=torch.float64)], -1)
mine = lie_terms(Network(LookaheadUnicycle(0.1), n=3, couplings=[rep], certificate=cert), xs)
ref = lie_terms(Network(netalt.Unicycle(0.1), n=3, couplings=[rep], certificate=cert), xs)
print("edges:", mine.edges.num_edges)
for name in ("V", "LfV", "LgV", "Lf2V", "LgLfV", "LfLgV", "Lg2V", "cross_f", "cross_g"):
    a, b = getattr(mine, name), getattr(ref, name)
    print(f"{name:>8}: max |difference| {float((a - b).abs().max()):.1e}")
    assert torch.allclose(a, b, atol=1e-12)
print("L_g^2 V of unicycle 0 (not symmetric, not a multiple of I):\n", mine.Lg2V[0, 0].numpy())

# %% [markdown]
# Two of them swap places (slightly offset) under the smooth repulsion, the first one with
# importance 5.  Their `L_g^2 V` is not a multiple of the identity, so with the quadratic term
# kept the rule is a general quadratic constraint, which goes to the batched qpth solver; that
# path currently takes seconds per step, so here we use the paper's linear rule
# (`RuleOptions(quadratic=False)`, a half-space, solved exactly).  Theorem 1's monitor is off
# for that rule (it speaks of a `phi2` without `u^T L_g^2 V u`), but the rule itself must hold.

# %%
uni_x0 = torch.tensor([[-1.0, 0.0, 0.0], [1.0, 0.05, math.pi]], dtype=torch.float64)
uni_net = Network(LookaheadUnicycle(0.1), n=2, couplings=[netalt.Repulsion(0.1, 0.5, cutoff="smooth")],
                  certificate=netalt.QuadraticGoal([[1.0, 0.0], [-1.0, 0.05]]))
uni_filt = HamiltonFilter(uni_net, weights=[5.0, 1.0], dt=0.01, rule=netalt.RuleOptions(quadratic=False),
                          bounds=InputBounds("box", lower=[-1.0, -4.0], upper=[1.0, 4.0]))
t0 = time.perf_counter()
uni = simulate(uni_filt, uni_x0, steps=800, progress=False)
print(f"800 steps in {time.perf_counter() - t0:.1f} s")
y_uni = np.stack([uni_net.output(torch.as_tensor(x)).numpy() for x in uni.x])  # look-ahead points (T+1, 1, n, 2)
mu = compute_metrics(uni, outputs=y_uni[:, 0])
print("arrival", mu["arrival_time"], " detour", np.round(mu["detour"], 3), f" min separation {mu['min_separation']:.3f}")
ok = uni.feasible & (uni.fallback == 0)
print(f"rule feasible on {ok.mean():.1%} of agent-steps; max lhs there {uni.rule_lhs[ok].max():.2e}")
assert uni.rule_lhs[ok].max() <= 1e-8

fig, ax = plt.subplots(figsize=(6, 3))
plot_trajectories(y_uni[:, 0], uni.goals[0], ax=ax, colors=["tab:blue", "tab:red"], title="look-ahead unicycles (w = 5, 1)")
ax.set_aspect("auto")
fig.tight_layout()
show(fig)

# %% [markdown]
# The loops at the ends are the look-ahead point overshooting its goal at full speed: the
# unicycle then has to turn around with `|omega| <= 4 rad/s`.  A gentler nominal controller
# (e.g. `netalt.GoToGoal(gain=1.0, vmax=0.5)`) or a smaller speed bound removes them.
