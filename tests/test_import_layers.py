"""The import graph of jaxca/ and calibrate/ has no cycle, and jaxca/ never reaches up to calibrate/.

No cycle: imports inside functions included.  No upward dependency: no
module of jaxca/ imports calibrate, and none names it in a string its code
uses (a subprocess's ``-m calibrate``, ``"calibrate"`` in an argv list,
``import_module("calibrate.fit")``, a script run by ``python -c``); prose
that only documents (docstrings, comments) may name it.

Run as a script (``python tests/test_import_layers.py``) to print the layers:
layer 0 imports no module of the project, layer k only modules of lower
layers.  An edge is a module named by an ``import`` or ``from ... import``
anywhere in a file; ``from pkg import sub`` names the submodule ``pkg.sub``
where there is one.  The implicit import of a module's parent packages is not
an edge (a package's ``__init__`` that re-exports its submodules is no cycle).
"""
from __future__ import annotations

import ast
import pathlib
import re
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
PACKAGES = ("jaxca", "calibrate")


def modules() -> dict[str, pathlib.Path]:
    """Module name -> file, for every ``.py`` file of the packages."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def imports(name: str, path: pathlib.Path, known) -> set[str]:
    """The project modules that ``name`` (at ``path``) imports anywhere in its code."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()

    def resolve(dotted):
        while dotted and dotted not in known:
            dotted = dotted.rpartition(".")[0]
        return dotted

    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(resolve(a.name) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            for a in node.names:
                sub = f"{base}.{a.name}"
                found.add(sub if sub in known else resolve(base))
    found.discard("")
    found.discard(name)
    return found


def graph() -> dict[str, set[str]]:
    known = modules()
    return {name: imports(name, path, known) for name, path in known.items()}


def cycles(g) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(g[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def layers(g) -> dict[str, int]:
    """Layer of every module of an acyclic graph: 0 for no project imports, else 1 + its deepest import."""
    out = {}

    def layer(v):
        if v not in out:
            out[v] = 1 + max((layer(w) for w in g[v]), default=-1)
        return out[v]

    for v in g:
        layer(v)
    return out


def test_no_import_cycle():
    assert cycles(graph()) == []


def test_jaxca_imports_nothing_of_calibrate():
    g = graph()
    up = {m: sorted(w for w in g[m] if w.split(".")[0] == "calibrate") for m in g if m.split(".")[0] == "jaxca"}
    assert {m: w for m, w in up.items() if w} == {}


NAMES_CALIBRATE = re.compile(r"(?<![\w.])calibrate(?![\w])")
"""The package's name as a word of its own: ``calibrate``, ``calibrate.fit``, ``-m calibrate`` (not "calibrated")."""


def strings_naming(source: str, pattern=NAMES_CALIBRATE) -> list[tuple[int, str]]:
    """``(line, text)`` of every string in the code ``source`` that matches ``pattern``, by line.

    A string that stands alone as a statement (a module's, class's,
    function's or attribute's docstring) documents and is not counted;
    every other string is, f-strings' parts included.
    """
    tree = ast.parse(source)
    prose = {id(node.value) for node in ast.walk(tree)
             if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)}
    return sorted((node.lineno, node.value) for node in ast.walk(tree)
                  if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in prose
                  and pattern.search(node.value))


def test_jaxca_names_calibrate_in_no_string():
    """No subprocess command, argv list, module name or script string of jaxca/ reaches calibrate/."""
    found = {str(path.relative_to(ROOT)): hits for path in sorted((ROOT / "jaxca").rglob("*.py"))
             if (hits := strings_naming(path.read_text()))}
    assert found == {}


PROBE = '''"""Timed against :mod:`calibrate.fit` (documentation only)."""
import importlib, subprocess, sys
X = 1
"""An attribute docstring naming calibrate."""
def f(d):
    """python -m calibrate fit, documented."""
    subprocess.run([sys.executable, "-m", "calibrate", "fit"])
    subprocess.run(f"{sys.executable} -m calibrate fit --out {d}", shell=True)
    importlib.import_module("calibrate.judge")
    note = "calibrated and calibration are other words"
    return {"command": "python -m calibrate fit", "script": "from calibrate import bench"}
'''
"""Every way a module names the package in code, and the prose that may (:func:`strings_naming`'s own test)."""


def test_the_string_check_sees_what_it_must():
    """An argv list, an f-string command, a module name, a dict value and a script are found; prose is not."""
    assert [line for line, _ in strings_naming(PROBE)] == [7, 8, 9, 11, 11]


def main():
    g = graph()
    found = cycles(g)
    if found:
        for comp in found:
            print("CYCLE:", " <-> ".join(comp))
        return 1
    lay = layers(g)
    for k in range(max(lay.values()) + 1):
        print(f"layer {k}:")
        for v in sorted(m for m in lay if lay[m] == k):
            print(f"  {v}" + (f"  <- {', '.join(sorted(g[v]))}" if g[v] else ""))
    print(f"{len(g)} modules, no cycle")
    return 0


if __name__ == "__main__":
    sys.exit(main())
