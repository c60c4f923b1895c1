"""lie_terms' backward passes take the gradient of a scalar (``sum(output * grad_output)``)
instead of passing ``grad_outputs``: the same numbers bit for bit, first and second
derivatives, and no import of torch's symbolic-shapes machinery (sympy, seconds of start-up)."""
import subprocess
import sys

import networkx as nx
import torch

import netalt.terms as T
from netalt import (DoubleIntegrator, Formation, LookaheadGoal, Network, QuadraticGoal, Repulsion, SingleIntegrator,
                    Unicycle)
from netalt.terms import lie_terms

f64 = torch.float64
FIELDS = ("V", "LfV", "LgV", "LfLgV", "Lg2V")


def _plain_vjp(output, grad_output, inputs, *, create_graph):
    return torch.autograd.grad(output, inputs, grad_output, retain_graph=True, create_graph=create_graph,
                               allow_unused=True)


def _terms(net, x, create_graph):
    xx = x.clone().requires_grad_(create_graph)
    lt = lie_terms(net, xx, create_graph=create_graph)
    vals = [getattr(lt, k) for k in FIELDS if getattr(lt, k, None) is not None]
    if create_graph:
        (gx,) = torch.autograd.grad(sum((v * (1 + i)).sum() for i, v in enumerate(vals)), xx, allow_unused=True)
        vals.append(gx)
    return [v.detach() for v in vals]


def test_scalar_backward_gives_the_grad_outputs_numbers(monkeypatch):
    g = torch.Generator().manual_seed(2)
    n = 12
    pos = torch.rand(n, 2, generator=g, dtype=f64) * 1.5
    goals = torch.zeros(n, 2, dtype=f64)
    cases = [
        (Network(SingleIntegrator(), n=n, couplings=[Repulsion(0.1, 0.5)], certificate=QuadraticGoal(goals)), pos),
        (Network(Unicycle(0.1), n=n, couplings=[Repulsion(0.1, 0.5), Formation(nx.cycle_graph(n), goals,
                 nodelist=list(range(n)), gain=0.2)], certificate=QuadraticGoal(goals)),
         torch.cat([pos, torch.rand(n, 1, generator=g, dtype=f64) * 6], -1)),
        (Network(DoubleIntegrator(), n=n, couplings=[Repulsion(0.1, 0.5)], certificate=LookaheadGoal(goals, tau=0.5)),
         torch.cat([pos, torch.randn(n, 2, generator=g, dtype=f64)], -1)),
    ]
    for net, x in cases:
        for cg in (False, True):
            new = _terms(net, x[None], cg)
            monkeypatch.setattr(T, "_vjp", _plain_vjp)
            old = _terms(net, x[None], cg)
            monkeypatch.undo()
            assert len(new) == len(old) and all(torch.equal(a, b) for a, b in zip(new, old)), (net, cg)


def test_lie_terms_do_not_import_sympy():
    code = ("import sys, torch\nfrom netalt import Network, QuadraticGoal, Repulsion, Unicycle\n"
            "from netalt.terms import lie_terms\n"
            "net = Network(Unicycle(0.1), n=3, couplings=[Repulsion(0.1, 0.5)], "
            "certificate=QuadraticGoal(torch.zeros(3, 2, dtype=torch.float64)))\n"
            "x = torch.tensor([[[0.0, 0.0, 0.1], [0.3, 0.0, 1.0], [0.0, 0.3, 2.0]]], dtype=torch.float64)\n"
            "lie_terms(net, x)\nlie_terms(net, x.requires_grad_(True), create_graph=True)\n"
            "print('sympy' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out[-1] == "False"
