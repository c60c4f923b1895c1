"""The rk4 guard against a fine-step reference computed without it.

Teams like ``benchmarks/general.py``'s (uniform starts at about three neighbours each) with
close pairs put in, single integrators and unicycles, both cutoffs. The guard's answer for
the agents it redoes is compared with 4000 classical RK4 substeps of the same problem (those
agents follow the field, every other agent moves along its own classical step at constant
velocity, the team's own neighbour query at every stage, no Dormand-Prince code, no local
query, no step-size control). The guard holds each substep's estimated error below
``GUARD_RTOL`` of ``min(1 + |x|, the gap to the nearest agent)``; over the few substeps of a
step the outputs must stay within a few of those tolerances of the reference in a smooth
field (a hard cutoff: within 1 % of the gap, see below), and far closer to it than the
classical step it replaces. The agents it does not redo keep the classical step bit for bit.
"""
import math

import pytest
import torch

from netalt import Network, QuadraticGoal, Repulsion, SingleIntegrator, Unicycle
from netalt import integrators
from netalt.integrators import rk4

f64 = torch.float64
DT = 0.01


def _team(agent, n, seed, cutoff):
    g = torch.Generator().manual_seed(seed)
    side = math.sqrt(n * math.pi * 0.5**2 / 3.0)
    pos = torch.rand(1, n, 2, generator=g, dtype=f64) * side
    pos[0, 1] = pos[0, 0] + torch.tensor([3e-3, 1e-3], dtype=f64)  # close pairs, as uniform starts make
    pos[0, 3] = pos[0, 2] + torch.tensor([-2e-2, 1e-2], dtype=f64)
    if agent.state_dim == 2:
        x, u = pos, 0.5 * torch.randn(1, n, 2, generator=g, dtype=f64)
    else:
        x = torch.cat([pos, 2 * math.pi * torch.rand(1, n, 1, generator=g, dtype=f64)], -1)
        x[0, 1, 2] = x[0, 0, 2]  # the look-ahead points as close as the positions
        u = torch.cat([0.5 * torch.randn(1, n, 1, generator=g, dtype=f64), torch.randn(1, n, 1, generator=g, dtype=f64)], -1)
    coupling = Repulsion(0.1, 0.5, cutoff=cutoff)
    coupling.neighbors = None  # the reference searches afresh at every stage
    net = Network(agent, n=n, couplings=[coupling], certificate=QuadraticGoal(torch.zeros(n, 2, dtype=f64)))
    return net, x, u


def _classical(net, x, u, dt, field=None):
    f = field or (lambda z: net.xdot(z, u))
    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)


def _reference(net, x, u, active, vel, substeps=4000):
    """``substeps`` classical RK4 substeps of ``x' = xdot(x)`` for ``active``, ``vel`` elsewhere."""
    def field(z):
        return torch.where(active.unsqueeze(-1), net.xdot(z, u), vel)

    h = DT / substeps
    z = x
    for _ in range(substeps):
        z = _classical(net, z, u, h, field)
    return z


def _gap(net, x):
    """(n,) output distance from each agent to its nearest neighbour within the coupling's radius."""
    y = net.output(x)[0]
    d = (y[:, None] - y[None]).norm(dim=-1) + torch.eye(y.shape[0], dtype=f64) * 1e9
    d = torch.where(d <= net.couplings[0].delta, d, torch.full_like(d, math.inf))
    return d.amin(-1)


@pytest.mark.parametrize("cutoff", ["smooth", "hard"])
@pytest.mark.parametrize("agent", [SingleIntegrator(), Unicycle(0.1)], ids=["single", "unicycle"])
def test_guarded_step_is_within_its_tolerance_of_a_fine_reference(agent, cutoff):
    net, x, u = _team(agent, 48, 11, cutoff)
    classical = _classical(net, x, u, DT)
    edges = net.edges(x)
    k = [net.xdot(x, u)]
    for c in (0.5, 0.5, 1.0):
        k.append(net.xdot(x + c * DT * k[-1], u))
    bad = integrators._troubled(net, k, x, DT, edges)
    assert bad is not None and bool(bad[0, :2].all())  # the closest pair is redone
    active = integrators._with_neighbours(net, bad, edges)
    got = rk4(net, x, u, DT)
    # The agents the guard does not redo: the classical step, bit for bit.
    assert torch.equal(got[~active], classical[~active])
    ref = _reference(net, x, u, active, (classical - x) / DT)
    y0, yg, yr, yc = (net.output(z)[0] for z in (x, got, ref, classical))
    tol = integrators.GUARD_RTOL * torch.minimum(1 + y0.abs().amax(-1), _gap(net, x))
    err = (yg - yr).norm(dim=-1)[active[0]] / tol[active[0]]
    classical_err = (yc - yr).norm(dim=-1)[active[0]] / tol[active[0]]
    print(f"{agent.name} {cutoff}: {int(active.sum())} redone; output error / tolerance: guard max "
          f"{float(err.max()):.3g}, classical max {float(classical_err.max()):.3g}")
    # A smooth field: within a few substeps' tolerances (measured 3.4 and 3.0 here, 4.4 and 5.0
    # with the controller before the first trial was probed). The hard cutoff jumps by gamma /
    # Delta where a pair crosses Delta, and the embedded error estimate can miss such a jump
    # inside a substep (its weights sum to zero): 27.7 here (8.6 before), still 0.3 % of the
    # gap, within the tenth of it that the classical step is trusted to elsewhere.
    assert float(err.max()) <= (10.0 if cutoff == "smooth" else 100.0)
    assert float(err.max()) <= 1e-2 * float(classical_err.max())
