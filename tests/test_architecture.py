"""The package's shape (issue 11): short functions, short modules, no private names across modules.

Scans every module of ``netalt/`` with ``ast``, excluding nothing:

- no function or method longer than 80 lines (``def`` line to last line, docstring included);
- no module longer than 400 lines;
- no private name (``_x``) imported from another module, and no private attribute read off
  anything but ``self`` / ``cls`` (another object's internals).

A private *module* of a package (``netalt/qp/_common.py``) may be imported by its own package;
from outside the package only its public re-exports are used.
"""
from __future__ import annotations

import ast
import pathlib

import pytest

PKG = pathlib.Path(__file__).resolve().parent.parent / "netalt"
MAX_FUNCTION = 80
MAX_MODULE = 400
MODULES = sorted(PKG.rglob("*.py"))


def _rel(p: pathlib.Path) -> str:
    return str(p.relative_to(PKG.parent))


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def test_the_scan_sees_the_package():
    # A scan of nothing would pass: the package has dozens of modules, thousands of lines.
    assert len(MODULES) > 50
    assert sum(len(p.read_text().splitlines()) for p in MODULES) > 5000


def long_functions(tree: ast.AST, limit: int) -> list[tuple[str, int, int]]:
    out = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            n = node.end_lineno - node.lineno + 1
            if n > limit:
                out.append((node.name, node.lineno, n))
    return out


def test_long_functions_are_found():
    # The scan measures what it claims: a 90-line function is reported, an 80-line one is not.
    body = "\n".join(f"    x{k} = {k}" for k in range(88))
    tree = ast.parse(f"def f():\n{body}\n    return 0\n\ndef g():\n    return 1\n")
    assert long_functions(tree, MAX_FUNCTION) == [("f", 1, 90)]
    assert long_functions(tree, 90) == []


@pytest.mark.parametrize("path", MODULES, ids=_rel)
def test_functions_and_module_are_short(path):
    src = path.read_text()
    lines = len(src.splitlines())
    assert lines <= MAX_MODULE, f"{_rel(path)} has {lines} lines (at most {MAX_MODULE}): split it by concept"
    long = long_functions(ast.parse(src), MAX_FUNCTION)
    assert not long, "; ".join(f"{_rel(path)}:{line} {name} is {n} lines (at most {MAX_FUNCTION})"
                               for name, line, n in long)


def private_uses(tree: ast.AST, package: str) -> list[str]:
    """Private names taken from other modules in ``tree``, a module of the package ``package``
    (dotted, e.g. ``netalt.qp``)."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            target = _absolute(node, package)
            out += [f"{node.lineno}: from {'.' * node.level}{node.module or ''} import {a.name}"
                    for a in node.names if _private(a.name) and not _own_module(target, a.name, package)]
            # A private module of another package (netalt.qp._common imported by netalt/filter.py).
            parts = target.split(".")
            for i, part in enumerate(parts):
                if _private(part) and ".".join(parts[:i]) != package:
                    out.append(f"{node.lineno}: from {'.' * node.level}{node.module or ''} import ... "
                               f"(private module {'.'.join(parts[:i + 1])} of another package)")
                    break
        elif isinstance(node, ast.Attribute) and _private(node.attr):
            if not (isinstance(node.value, ast.Name) and node.value.id in ("self", "cls")):
                out.append(f"{node.lineno}: {ast.unparse(node)}")
    return out


def _own_module(target: str, name: str, package: str) -> bool:
    """``from . import _x`` in a module of ``package``, ``_x`` a module file of that package."""
    folder = PKG.parent.joinpath(*target.split("."))
    return target == package and ((folder / f"{name}.py").exists() or (folder / name).is_dir())


def _absolute(node: ast.ImportFrom, package: str) -> str:
    if node.level == 0:
        return node.module or ""
    base = package.split(".")
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def test_private_uses_are_found():
    src = ("from .a import _x\nfrom ..qp._common import Problem\nfrom ._base import save\n"
           "from . import _base\nfrom ..qp import _exact\n"
           "def f(net, self):\n    return net._nodes, self._ok\n")
    found = private_uses(ast.parse(src), "netalt.plots")
    assert found == ["1: from .a import _x",
                     "2: from ..qp._common import ... (private module netalt.qp._common of another package)",
                     "5: from ..qp import _exact",
                     "7: net._nodes"]


@pytest.mark.parametrize("path", MODULES, ids=_rel)
def test_no_private_names_across_modules(path):
    package = ".".join(path.relative_to(PKG.parent).parts[:-1])  # netalt/qp/_ipm.py -> netalt.qp
    found = private_uses(ast.parse(path.read_text()), package)
    assert not found, f"{_rel(path)} uses private names of other modules: " + "; ".join(found)
