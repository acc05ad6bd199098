"""Compiled or pure: the loop's modules as mypyc-compiled C, and the guard that keeps them true to their source.

``setup.py`` compiles the modules of :data:`MODULES` with mypyc when it can (``pip install -e .``) as one
group: one shared library, :data:`LIBRARY` (in this package), plus a small extension beside each module's
``.py``, and a manifest ``_loop.sources.json`` here with the SHA-256 of every source it was compiled from.
The C runs the same IEEE double operations in the same order (no FMA contraction: ``-ffp-contract=off``),
so a compiled run is bit-identical to a pure one (tests/test_native.py); it is only faster
(``rideblend bench``: ``sil_speedup``, ``native``).

A compiled module calls the others directly and checks their compiled types (the firmware's and the
plant's code test for the compiled codec's ``Decoded`` and ``Codec``), so the modules run compiled all
together or not at all. :func:`guard` (from each package's ``__init__``, before any submodule) decides
once, for all of them, and runs every one as Python, from its ``.py`` file, when

* ``RIDEBLEND_PURE=1`` is in the environment (also at build time: nothing is compiled), or
* any source differs from the manifest: an edit since the build. A warning names the file; the next
  ``pip install -e .`` compiles again. Without this an edit would silently not run (and a campaign
  would file the old code's figures under the new code's version), or
* the build is missing or damaged (no manifest, no library, a module's extension missing).

This package imports nothing of ours: every package of the loop uses it.
"""
from __future__ import annotations

import hashlib
import importlib.abc
import importlib.machinery
import importlib.util
import json
import os
import sys
import warnings
from pathlib import Path

#: The compiled modules (the ones every cycle of the loop runs through). setup.py compiles exactly these.
MODULES: tuple[str, ...] = (
    "firmware_py.core", "firmware_py.estimator", "firmware_py.filters", "firmware_py.gain",
    "firmware_py.laws", "firmware_py.lookup", "firmware_py.safety.limiter", "firmware_py.safety.monitor",
    "firmware_py.safety.rx", "firmware_py.safety.torque_check", "firmware_py.safety.transmit",
    "plant_sim.body", "plant_sim.inverter", "plant_sim.plant",
    "rideblend_dbc.codec", "rideblend_dbc.e2e",
    "rideblend_vbus.framing", "rideblend_vbus.interface", "rideblend_vbus.broker",
    "firmware_py.frames",
    "rideblend_analysis.sil",
)
#: The group's shared library (mypyc's group name; the file is ``_loop__mypyc.<suffix>`` in this package).
GROUP = "rideblend_native._loop"
LIBRARY = f"{GROUP}__mypyc"
#: The packages whose modules are compiled.
PACKAGES: tuple[str, ...] = tuple(dict.fromkeys(m.split(".")[0] for m in MODULES))
#: The environment variable that runs (and builds) everything as Python.
PURE_ENV = "RIDEBLEND_PURE"
#: The manifest, beside the library: {"group": GROUP, "sources": {module: sha256 of its source}}.
MANIFEST = "_loop.sources.json"

#: {"compiled": bool, "reason": str} once :func:`guard` has decided (None before)
_VERDICT: dict | None = None


def source_digest(path: str | Path) -> str:
    """SHA-256 (hex) of a source file's bytes: what the manifest records and the guard compares."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def module_source(package_dir: Path, module: str) -> Path:
    """The ``.py`` file of ``module`` (dotted) whose top package is the directory ``package_dir`` (which
    need not bear the package's name: ``rideblend_dbc`` is ``dbc/``)."""
    return Path(package_dir).joinpath(*module.split(".")[1:]).with_suffix(".py")


def _extension(directory: Path, name: str) -> bool:
    """True if ``directory`` holds an extension module ``name`` this interpreter can load."""
    return any((directory / f"{name}{suffix}").is_file() for suffix in importlib.machinery.EXTENSION_SUFFIXES)


class _SourceFirst(importlib.abc.MetaPathFinder):
    """Finds the listed modules as their ``.py`` files, ahead of the compiled extension beside them."""

    def __init__(self, sources: dict[str, Path]) -> None:
        self.sources = sources

    def find_spec(self, fullname, path=None, target=None):
        src = self.sources.get(fullname)
        if src is None:
            return None
        return importlib.util.spec_from_file_location(
            fullname, src, loader=importlib.machinery.SourceFileLoader(fullname, str(src)))


def _package_dirs(first: str, first_dir: Path) -> dict[str, Path]:
    """Each compiled package's directory, found without importing the others (``find_spec`` of a top
    package runs no code of it)."""
    dirs = {first: first_dir}
    for package in PACKAGES:
        if package not in dirs:
            spec = importlib.util.find_spec(package)
            if spec is None or not spec.submodule_search_locations:
                raise ImportError(f"rideblend_native: package {package} not found")
            dirs[package] = Path(list(spec.submodule_search_locations)[0])
    return dirs


def _state(dirs: dict[str, Path]) -> tuple[bool, str, bool]:
    """(compiled, why not, whether to warn: a build that no longer matches its sources) for the group, the
    packages being in ``dirs``."""
    if os.environ.get(PURE_ENV, "") == "1":
        return False, f"{PURE_ENV}=1", False
    here = Path(__file__).parent
    manifest = here / MANIFEST
    if not manifest.is_file():
        return False, "not compiled (no C compiler or mypyc at install, or RIDEBLEND_PURE=1 then)", False
    try:
        recorded = json.loads(manifest.read_text())["sources"]
        if not isinstance(recorded, dict):
            raise TypeError("'sources' is no table")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return False, f"{MANIFEST} unreadable ({exc})", True
    if sorted(recorded) != sorted(MODULES):
        return False, "the list of compiled modules changed since the build", True
    for module in MODULES:
        package_dir = dirs[module.split(".")[0]]
        src = module_source(package_dir, module)
        if not src.is_file() or source_digest(src) != recorded[module]:
            return False, f"{package_dir.name}/{src.relative_to(package_dir).as_posix()} changed since it was compiled", True
        if not _extension(src.parent, module.rsplit(".", 1)[1]):
            return False, f"{module}: no compiled extension beside {src.name}", True
    if not _extension(here, LIBRARY.rsplit(".", 1)[1]):
        return False, f"no {LIBRARY} extension", True
    return True, "", False


def guard(package: str, package_path: list[str]) -> None:
    """Decide, at the first compiled package's import, whether the group runs compiled; if not, make every
    compiled module import from its ``.py`` file. Call from the package's ``__init__`` before any submodule."""
    global _VERDICT
    if _VERDICT is not None:
        return
    dirs = _package_dirs(package, Path(package_path[0]))
    compiled, reason, warn = _state(dirs)
    _VERDICT = {"compiled": compiled, "reason": reason}
    if compiled:
        return
    if warn:
        warnings.warn(f"rideblend_native: {reason}: running the loop's modules as Python "
                      "(`pip install -e .` compiles them again)", RuntimeWarning, stacklevel=3)
    sys.meta_path.insert(0, _SourceFirst({m: module_source(dirs[m.split(".")[0]], m) for m in MODULES}))


def slot_names(cls: type) -> tuple[str, ...]:
    """The attribute names of a class with ``__slots__``, compiled or not, sorted (a class compiled by mypyc
    has no ``__slots__`` and lists its attributes in ``__mypyc_attrs__``, in another order)."""
    names = getattr(cls, "__slots__", None)
    if names is None:
        names = getattr(cls, "__mypyc_attrs__", None)
    if names is None:
        raise TypeError(f"{cls.__qualname__} has neither __slots__ nor __mypyc_attrs__")
    return tuple(sorted((names,) if isinstance(names, str) else names))


def status() -> dict[str, dict]:
    """Per compiled package: whether it runs compiled and, if not, why (the same for all: one group); empty
    before the first of them is imported."""
    if _VERDICT is None:
        return {}
    return {package: {"group": GROUP, **_VERDICT} for package in PACKAGES}
