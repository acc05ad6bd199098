"""The tree's arrows run one way: contract <- firmware, plant <- analysis <- CLI.

On a car the controller and the inverters share only the bus contract (the DBC, its codec, E2E,
the hardware), so the firmware and the plant simulator import the contract package and nothing of
each other; the analysis stands on both; only the CLI may use everything. The embedded bus is a
python-can plugin that imports nothing of ours (the firmware and the plant reach it only through
python-can's entry point). ``rideblend_native`` (which of the loop's modules run compiled, and the guard
that keeps them true to their sources) imports nothing of ours, and the firmware and the plant call it
at their import. Checked twice: every import statement in the source (including those
inside functions and under TYPE_CHECKING), and what a fresh interpreter has loaded after importing
every module of a package.
"""
from __future__ import annotations

import ast
import importlib
import importlib.util
import json
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

from rideblend_native import module_source

OURS = ("rideblend_dbc", "rideblend_vbus", "rideblend_native", "firmware_py", "plant_sim", "rideblend_analysis",
        "rideblend")

#: package -> the packages of ours it may import (itself included)
ALLOWED = {
    "rideblend_dbc": {"rideblend_dbc", "rideblend_native"},
    "rideblend_vbus": {"rideblend_vbus", "rideblend_native"},
    # which of the loop's modules run compiled (the build's guard): imports nothing of ours
    "rideblend_native": {"rideblend_native"},
    "firmware_py": {"firmware_py", "rideblend_dbc", "rideblend_native"},
    "plant_sim": {"plant_sim", "rideblend_dbc", "rideblend_native"},
    "rideblend_analysis": {"rideblend_analysis", "firmware_py", "plant_sim", "rideblend_dbc", "rideblend_native"},
    "rideblend": set(OURS),
}


def _package_dir(name: str) -> Path:
    return Path(importlib.import_module(name).__path__[0])


def _imported_packages(path: Path) -> set[tuple[str, int]]:
    """(top-level package of ours, line) of every import in a source file; relative imports are its own."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: inside its own package
                continue
            names = [node.module or ""]
        else:
            continue
        for n in names:
            top = n.split(".")[0]
            if top in OURS:
                found.add((top, node.lineno))
    return found


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_no_import_statement_runs_the_wrong_way(package):
    wrong = []
    for path in sorted(_package_dir(package).rglob("*.py")):
        for top, line in _imported_packages(path):
            if top not in ALLOWED[package]:
                wrong.append(f"{path.name}:{line} imports {top}")
    assert not wrong, f"{package} may import only {sorted(ALLOWED[package])}: " + "; ".join(wrong)


_PROBE = """
import importlib, json, pkgutil, sys
pkg = importlib.import_module(sys.argv[1])
for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
    importlib.import_module(m.name)
print(json.dumps(sorted({k.split(".")[0] for k in sys.modules})))
"""


@pytest.mark.parametrize("package", ["rideblend_dbc", "rideblend_vbus", "rideblend_native", "firmware_py", "plant_sim",
                                     "rideblend_analysis"])
def test_importing_every_module_loads_nothing_it_may_not(package, tmp_path):
    # run outside the source tree so that only installed packages can be found
    out = subprocess.run([sys.executable, "-c", _PROBE, package], capture_output=True, text=True, timeout=120,
                         cwd=tmp_path, check=True)
    loaded = {m for m in json.loads(out.stdout) if m in OURS}
    assert loaded <= ALLOWED[package], f"importing {package} loaded {sorted(loaded - ALLOWED[package])}"


def test_every_module_says_what_it_is():
    """One concept per module, said in its first line: every module of ours has a docstring."""
    missing = []
    for package in ALLOWED:
        pkg = importlib.import_module(package)
        for m in [pkg.__name__, *(i.name for i in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."))]:
            if m.endswith("__mypyc"):
                continue  # a compiled group's shared library (setup.py): a build product with no source
            origin = Path(importlib.util.find_spec(m).origin)
            # from the source: a module compiled by mypyc keeps no docstring of its own
            source = origin if origin.suffix == ".py" else module_source(Path(pkg.__path__[0]), m)
            doc = ast.get_docstring(ast.parse(source.read_text()))
            if not doc or not doc.strip():
                missing.append(m)
    assert not missing, f"modules without a docstring: {missing}"
