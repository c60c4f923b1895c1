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
# # Tuning importance weights by gradient descent (`netalt.diff`)
#
# A run of the filtered team is differentiable: `netalt.diff.rollout` keeps the autograd graph
# through every Lie-derivative computation, the exact QP solver (implicit derivative of the
# optimum, `docs/differentiable.md`) and the integrator.  Here we **choose the importance
# weights** `w_i` of a three-agent swap by gradient descent:
#
# * agent 0 (blue) carries something urgent: we penalise its time-weighted squared distance
#   to its goal, `sum_t t V_0(x_t) dt`;
# * but not at any price: everyone's **detour** (path length beyond the straight line, plus the
#   distance still left at the end) is penalised too.
#
# Only the ratios `r_ij = w_j / w_i` enter the rule, so the weights are parametrised as
# `w = exp(theta - mean(theta))`.  Runs as a notebook or as a script
# (`.venv/bin/python examples/tune_weights.py`, about 30 s).

# %%
# %matplotlib inline
import time

import matplotlib.pyplot as plt
import torch

from netalt import HamiltonFilter, InputBounds, Network, QuadraticGoal, Repulsion, SingleIntegrator
from netalt.diff import rollout

torch.set_num_threads(1)  # tiny tensors: one thread is fastest
DT = torch.float64


def show(fig, name):
    """Inline in a notebook; saved as a PNG when run as a script."""
    try:
        from IPython import get_ipython
        from IPython.display import display

        if get_ipython() is not None:
            display(fig)
            plt.close(fig)
            return
    except ImportError:
        pass
    fig.savefig(name, dpi=110)
    plt.close(fig)
    print(f"wrote {name}")


# %% [markdown]
# ## The scenario
#
# Three single integrators cross the unit disk, `|u| <= 1`, smooth repulsion (`gamma = 0.1`,
# `Delta = 0.8`, `cutoff="smooth"`, so the dynamics are `C^2` when the neighbour set changes),
# min-norm CLF nominal input, CCLF rule solved by the exact solver (the differentiable one),
# 60 steps of `dt = 0.05`.

# %%
x0 = torch.tensor([[-1.0, 0.05], [1.0, -0.05], [0.05, 1.0]], dtype=DT)
goals = torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, -1.0]], dtype=DT)
dt, steps = 0.05, 60
net = Network(SingleIntegrator(), n=3, couplings=[Repulsion(gamma=0.1, delta=0.8, cutoff="smooth")],
              certificate=QuadraticGoal(goals, sigma1=1.0, sigma2=1.0))
bounds = InputBounds("norm", radius=1.0)
straight = (goals - x0).norm(dim=-1)  # (n,) straight-line distances
DETOUR_WEIGHT = 0.5


def weights_of(theta):
    return torch.exp(theta - theta.mean())


def loss_fn(theta):
    w = weights_of(theta)
    filt = HamiltonFilter(net, weights=w, dt=dt, solver="exact", bounds=bounds)
    run = rollout(filt, x0, steps=steps)
    t = run["t"][1:]
    urgency = dt * (t * run["V"][1:, 0, 0]).sum()  # sum_t t V_0(x_t) dt
    path = (run["x"][1:] - run["x"][:-1]).norm(dim=-1).sum(0)[0]  # (n,) path lengths
    left = torch.sqrt(2 * run["V"][-1, 0] + 1e-12)  # distance still to go at the end
    detour = (path - straight).clamp(min=0) + left
    return urgency + DETOUR_WEIGHT * detour.sum(), urgency, detour, run


# %% [markdown]
# ## Gradient descent (Adam) on `theta`

# %%
theta = torch.zeros(3, dtype=DT, requires_grad=True)
opt = torch.optim.Adam([theta], lr=0.2)
history, best = [], (float("inf"), None)
t0 = time.perf_counter()
for it in range(15):
    opt.zero_grad()
    loss, urgency, detour, _ = loss_fn(theta)
    loss.backward()
    w = weights_of(theta).detach()
    history.append(loss.item())
    if loss.item() < best[0]:
        best = (loss.item(), theta.detach().clone())
    print(f"iter {it:2d}  loss {loss.item():.4f}  (urgency {urgency.item():.4f}, detours "
          f"{', '.join(f'{d:.3f}' for d in detour.tolist())})  w = "
          f"[{', '.join(f'{v:.3f}' for v in w.tolist())}]  |grad| {theta.grad.norm().item():.3f}")
    opt.step()
print(f"{len(history)} iterations in {time.perf_counter() - t0:.1f} s; best loss {best[0]:.4f} "
      f"(equal weights: {history[0]:.4f})")

# %% [markdown]
# ## Loss per iteration, and the runs before and after
#
# The loss is piecewise smooth: where a rule switches between active and inactive, or an agent's
# rule becomes infeasible, the gradient jumps (it is exact on each piece, see the gradient check
# in `docs/differentiable.md`), which is why Adam's steps are kept small.

# %%
with torch.no_grad():
    runs = {"equal weights": loss_fn(torch.zeros(3, dtype=DT))[3], "tuned weights": loss_fn(best[1])[3]}
w_best = weights_of(best[1])

fig, axes = plt.subplots(1, 3, figsize=(13, 4))
axes[0].plot(history, "o-")
axes[0].set_xlabel("iteration")
axes[0].set_ylabel("loss")
axes[0].set_title("loss per iteration")
colors = ["tab:blue", "tab:orange", "tab:green"]
for ax, (name, run) in zip(axes[1:], runs.items()):
    x = run["x"][:, 0].detach()
    for i in range(3):
        ax.plot(x[:, i, 0], x[:, i, 1], color=colors[i], label=f"agent {i}")
        ax.plot(*goals[i], "x", color=colors[i])
    ax.set_aspect("equal")
    ax.set_title(name)
axes[1].legend(loc="lower left", fontsize=8)
axes[2].set_title("tuned weights w = [" + ", ".join(f"{v:.2f}" for v in w_best.tolist()) + "]")
fig.tight_layout()
show(fig, "tune_weights.png")

# %% [markdown]
# Time for agent 0 to come within 0.05 of its goal, before and after:

# %%
for name, run in runs.items():
    dist = torch.sqrt(2 * run["V"][:, 0, 0])
    inside = (dist < 0.05).nonzero()
    arrival = f"{float(run['t'][inside[0, 0]]):.2f} s" if inside.numel() else f"not within {steps * dt:.1f} s"
    print(f"{name:14s}: agent 0 arrives at {arrival}; final distances "
          f"{', '.join(f'{d:.3f}' for d in torch.sqrt(2 * run['V'][-1, 0]).tolist())}")
