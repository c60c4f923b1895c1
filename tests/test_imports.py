"""Import structure: `netalt list` needs no torch; the lazy package still exposes every public name."""
import subprocess
import sys
import types


def _run(code: str) -> str:
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    return res.stdout


def test_netalt_list_imports_neither_torch_nor_matplotlib():
    out = _run("import sys, contextlib, io\n"
               "from netalt.cli import main\n"
               "with contextlib.redirect_stdout(io.StringIO()) as buf:\n"
               "    assert main(['list']) == 0\n"
               "assert 'swap8-weighted' in buf.getvalue()\n"
               "print(sorted(m for m in ('torch', 'matplotlib', 'networkx', 'scipy', 'cvxpy') if m in sys.modules))")
    assert out.strip() == "[]"


def test_every_public_name_resolves_and_simulate_stays_the_function():
    import netalt
    import netalt.simulate  # noqa: F401  (binds the submodule: must not hide the function)

    assert isinstance(netalt.simulate, types.FunctionType) and netalt.simulate.__module__ == "netalt.simulate"
    for name in netalt.__all__:
        obj = getattr(netalt, name)
        assert getattr(obj, "__name__", name) == name, name
    assert set(netalt.__all__) <= set(dir(netalt))
    out = _run("import netalt.simulate, netalt; from netalt import *; "
               "print(simulate.__module__, Network.__module__, callable(netalt.simulate))")
    assert out.split() == ["netalt.simulate", "netalt.network", "True"]


def test_scenarios_package_resolves_lazily():
    import netalt.scenarios as S

    for name in S.__all__:
        assert getattr(S, name) is not None, name
    try:
        S.no_such_name
    except AttributeError as exc:
        assert "no_such_name" in str(exc)
    else:  # pragma: no cover
        raise AssertionError("expected an AttributeError")
