"""Registries of the kinds a scenario file names, and how a user's own class joins them.

A scenario names every pluggable object by a string: a registered name (``"unicycle"``,
``"repulsion"``, ``"cruise"``, ``"goto"``, ``"qpth"``, ``"rk4"``) or, for agents, couplings,
certificates and nominal controllers, an import path ``"package.module:ClassName"``. The
same validation applies to both: the class must be a subclass of the kind's base class and
the table's keys must be parameters of its constructor.

>>> from netalt.scenarios import register
>>> register("agent", "my_robot", MyRobot)      # doctest: +SKIP
"""
from __future__ import annotations

import importlib
import inspect

from ..agents import AGENTS, Agent
from ..agents.rider import CruiseGoal
from ..barriers import BARRIERS, Barrier
from ..certificates import Certificate, LookaheadGoal, QuadraticGoal
from ..couplings import COUPLINGS, Coupling, Formation
from ..integrators import INTEGRATORS
from ..nominal import NOMINALS, NominalController
from ..qp import SOLVERS
from .errors import ScenarioError, suggest

__all__ = ["CERTIFICATES", "REGISTRIES", "register", "resolve", "table_params"]

#: Goal certificates by scenario name (``certificate.type``).
CERTIFICATES = {"quadratic": QuadraticGoal, "lookahead": LookaheadGoal, "cruise": CruiseGoal}

#: kind -> (registry, base class or None for plain callables / solver entries).
REGISTRIES = {
    "agent": (AGENTS, Agent),
    "coupling": (COUPLINGS, Coupling),
    "barrier": (BARRIERS, Barrier),
    "certificate": (CERTIFICATES, Certificate),
    "nominal": (NOMINALS, NominalController),
    "solver": (SOLVERS, None),
    "integrator": (INTEGRATORS, None),
}
#: Kinds a scenario may name by ``"package.module:ClassName"``.
IMPORTABLE = ("agent", "coupling", "barrier", "certificate", "nominal")


def _kind(kind: str):
    if kind not in REGISTRIES:
        raise ValueError(f"kind must be one of {sorted(REGISTRIES)}, got {kind!r}")
    return REGISTRIES[kind]


def register(kind: str, name: str, obj) -> None:
    """Make ``obj`` reachable from scenario files as ``name``.

    Parameters
    ----------
    kind : {'agent', 'coupling', 'barrier', 'certificate', 'nominal', 'solver', 'integrator'}
    name : str
        The name a TOML file uses (``type = name``, ``solver = name``, ``integrator = name``).
    obj :
        A subclass of :class:`~netalt.Agent`, :class:`~netalt.Coupling`, :class:`~netalt.barriers.Barrier`,
        :class:`~netalt.Certificate` or :class:`~netalt.nominal.NominalController`; for
        ``'solver'`` an entry of the form :data:`netalt.qp.SOLVERS` holds; for
        ``'integrator'`` a function ``(net, x: (B, n, d), u: (B, n, m), dt) -> (B, n, d)``.

    Registering replaces an earlier entry of the same name (an explicit call, never done at import).
    """
    table, base = _kind(kind)
    if not isinstance(name, str) or not name or ":" in name:
        raise ValueError(f"register: name must be a non-empty string without ':', got {name!r}")
    if base is not None and not (inspect.isclass(obj) and issubclass(obj, base)):
        raise TypeError(f"register({kind!r}, {name!r}, ...): expected a subclass of {base.__name__}, got {obj!r}")
    if base is None and not callable(obj):
        raise TypeError(f"register({kind!r}, {name!r}, ...): expected a callable, got {obj!r}")
    table[name] = obj


def resolve(kind: str, name, field: str):
    """The class (or function) that ``name`` stands for; ``field`` names the spec field in errors.

    Raises :class:`ScenarioError` naming the field, the value and the registered names.
    """
    table, base = _kind(kind)
    if isinstance(name, str) and name in table:
        return table[name]
    if isinstance(name, str) and ":" in name and kind in IMPORTABLE:
        return _import(name, base, field)
    hint = suggest(name, table)
    extra = " or 'package.module:ClassName'" if kind in IMPORTABLE else ""
    raise ScenarioError(f"{field} must be one of {sorted(table)}{extra}, got {name!r}{hint}")


def _import(path: str, base, field: str):
    mod_name, _, attr = path.partition(":")
    try:
        mod = importlib.import_module(mod_name)
    except Exception as exc:  # any import failure of user code is the user's field
        raise ScenarioError(f"{field} = {path!r}: cannot import module {mod_name!r} ({type(exc).__name__}: {exc})") from None
    obj = mod
    for part in attr.split("."):
        if not part or not hasattr(obj, part):
            raise ScenarioError(f"{field} = {path!r}: module {mod_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if not (inspect.isclass(obj) and issubclass(obj, base)):
        raise ScenarioError(f"{field} = {path!r}: expected a subclass of netalt's {base.__name__}, got {obj!r}")
    return obj


#: Constructor parameters the builder fills from elsewhere in the spec, never keys of the table.
CONTEXT = {"certificate": {"goals"}}
#: Built-in classes whose TOML table is not their constructor's signature; the builder
#: translates (key -> default, ``inspect.Parameter.empty`` where required).
TOML_KEYS = {
    Formation: {"gain": 1.0, "offsets": None, "edges": inspect.Parameter.empty, "directed": False},
    CruiseGoal: {"speeds": inspect.Parameter.empty, "sigma1": 1.0, "sigma2": 1.0},
}


def table_params(kind: str, cls) -> tuple[dict, bool]:
    """What a TOML table of ``kind`` may set for ``cls``: ``({key: default}, takes_any_key)``.

    The keys are ``cls.__init__``'s keyword parameters (``inspect.Parameter.empty`` as the
    default where one is required), minus those the builder supplies (``goals`` of a
    certificate), or the translation table of a built-in class.
    """
    if cls in TOML_KEYS:
        return dict(TOML_KEYS[cls]), False
    if cls.__init__ is object.__init__:
        return {}, False
    try:
        sig = inspect.signature(cls.__init__)
    except (TypeError, ValueError):  # pragma: no cover - callables without a signature
        return {}, True
    out, var_kw = {}, False
    for p in list(sig.parameters.values())[1:]:
        if p.kind is p.VAR_KEYWORD:
            var_kw = True
        elif p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and p.name not in CONTEXT.get(kind, ()):
            out[p.name] = p.default
    return out, var_kw
