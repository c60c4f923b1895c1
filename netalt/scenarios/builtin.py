"""The paper's scenarios (Figs. 2 and 3), built in."""
from __future__ import annotations

import math

from ..suggest import suggest

__all__ = ["BUILTIN", "get_builtin"]

_REPULSION = {"type": "repulsion", "gamma": 0.1, "delta": 0.5, "cutoff": "hard"}
# The paper bounds the filtered input u_i in U_i (the modification of the induced behaviour),
# not the total command u_i + u_N the robot receives (netalt's default, docs/rule.md).
_PAPER_BOUNDS = {"kind": "norm", "radius": 1.0, "on": "input"}


def _swap8(weights, name, description, jitter=0.0):
    n, R = 8, 1.0
    init = [[R * math.cos(2 * math.pi * k / n), R * math.sin(2 * math.pi * k / n)] for k in range(n)]
    goals = [[-a, -b] for a, b in init]
    return {
        "name": name,
        "description": description,
        "dt": 0.01,
        "steps": 1000,
        "seed": 1,
        "agents": {"type": "single_integrator", "initial": init, "goals": goals, "weights": weights, "jitter": jitter},
        "certificate": {"sigma1": 1.0, "sigma2": 1.0},
        "couplings": [dict(_REPULSION)],
        "bounds": dict(_PAPER_BOUNDS),
    }


def _swap2(weights, offset, name, description):
    return {
        "name": name,
        "description": description,
        "dt": 0.01,
        "steps": 800,
        "colors": ["tab:blue", "tab:red"],
        "agents": {
            "type": "single_integrator",
            "initial": [[-1.0, 0.0], [1.0, offset]],
            "goals": [[1.0, 0.0], [-1.0, offset]],
            "weights": weights,
        },
        "certificate": {"sigma1": 1.0, "sigma2": 1.0},
        "couplings": [dict(_REPULSION)],
        "rule": {"order": "first"},
        "nominal": {"type": "goto", "gain": 2.0, "vmax": 1.0},
        "bounds": dict(_PAPER_BOUNDS),
    }


BUILTIN = {
    "swap2": _swap2([1.0, 1.0], 0.02, "swap2", "Fig. 1a: two agents swap places, equal importance (first-order rule)"),
    "swap2-weighted": _swap2([1.0, 10.0], 0.02, "swap2-weighted", "Fig. 1b: w_blue < w_red; blue yields (first-order rule)"),
    "swap2-offset": _swap2([1.0, 10.0], 0.2, "swap2-offset", "Fig. 1c: slightly offset swap, w_blue < w_red (first-order rule)"),
    # Equal weights leave the 8-fold symmetry intact, which the rule cannot break (docs/theory.md
    # erratum 5): a 1 cm jitter of the starts (seed 1) breaks it; agents.jitter=0 shows the deadlock.
    "swap8": _swap8([1.0] * 8, "swap8", "Fig. 2a: eight agents swap to antipodal goals, equal importance, starts jittered by 1 cm (CCLF rule)", jitter=0.01),
    "swap8-weighted": _swap8([1e6, 1e3] + [1.0] * 6, "swap8-weighted", "Fig. 2b / Fig. 3: w_blue = 1e6, w_orange = 1e3, others 1 (CCLF rule)"),
}


def _platoon(weights, name, description):
    # Single file, leader (index 0, 3 W/kg) at the back behind three domestiques (4.5 W/kg)
    # who would rather cruise at 10.5 m/s; the leader wants 14 m/s. docs/platoon.md.
    n, spacing = 4, 2.3
    return {
        "name": name,
        "description": description,
        "dt": 0.1,
        "steps": 1100,
        "arrive_tol": 1.0,
        "colors": ["tab:red", "tab:blue", "tab:green", "tab:purple"],
        "agents": {"type": "rider", "initial": [[k * spacing, 10.5] for k in range(n)],
                   "goals": [[1000.0]] * n, "weights": weights},
        "certificate": {"type": "cruise", "speeds": [14.0] + [10.5] * (n - 1), "sigma1": 0.5, "sigma2": 0.5},
        "couplings": [{"type": "drafting", "r_max": 0.45, "decay": 3.0, "bike_length": 1.8, "range": 10.0,
                       "mode": "all", "guard_gap": 0.3, "guard_decel": 3.0}],
        "bounds": {"kind": "box", "lower": 0.0, "upper": [[3.0]] + [[4.5]] * (n - 1)},
    }


def _formation_chain():
    # Leader-follower chain 0 -> 1 -> 2 -> 3 -> 4 (a DiGraph: i pulls i+1), line formation,
    # individual way-points on a V that disagree with the line.
    n = 5
    return {
        "name": "formation-chain",
        "description": "Directed leader-follower chain (Formation on a DiGraph) with individual way-points",
        "dt": 0.01,
        "steps": 800,
        "agents": {"type": "single_integrator",
                   "initial": [[-1.0 + 0.1 * k, -0.5 + 0.25 * k * (-1) ** k] for k in range(n)],
                   "goals": [[1.0 - 0.3 * k, 0.3 * k * (-1) ** k] for k in range(n)],
                   "weights": [10.0, 1.0, 1.0, 1.0, 1.0]},
        "certificate": {"sigma1": 1.0, "sigma2": 1.0},
        "couplings": [{"type": "formation", "gain": 0.5, "offsets": [[-0.3 * k, 0.0] for k in range(n)],
                       "edges": [[k, k + 1] for k in range(n - 1)], "directed": True}],
        "bounds": {"kind": "norm", "radius": 1.0},
    }


BUILTIN.update({
    "platoon": _platoon([1e3, 1.0, 1.0, 1.0], "platoon", "Bicycle platoon (drafting, directed): leader w = 1e3, three domestiques w = 1"),
    "platoon-equal": _platoon([1.0] * 4, "platoon-equal", "Bicycle platoon (drafting, directed), equal weights"),
    "formation-chain": _formation_chain(),
})


def get_builtin(name: str) -> dict:
    import copy
    if name not in BUILTIN:
        raise KeyError(f"unknown scenario {name!r}{suggest(name, BUILTIN)} (built in: {sorted(BUILTIN)})")
    return copy.deepcopy(BUILTIN[name])
