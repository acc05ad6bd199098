"""Compiled or pure: the loop's modules as mypyc-compiled C, and the guard that keeps them true to their source.

``setup.py`` compiles the modules of :data:`GROUPS` with mypyc when it can (``pip install -e .``): each
group is one shared library beside its package, and a manifest ``<group>.sources.json`` beside it holds
the SHA-256 of every source it was compiled from. The C runs the same IEEE double arithmetic in the same
order (no FMA contraction: ``-ffp-contract=off``), so a compiled run is bit-identical to a pure one
(tests/test_native.py); it is only faster (``rideblend bench``: ``sil_speedup``, ``native``).

A compiled module calls the others of its group directly, past their module objects, so a group runs
compiled as a whole or not at all. :func:`guard` (from each package's ``__init__``) runs a whole group as
Python, from its ``.py`` files, when

* ``RIDEBLEND_PURE=1`` is in the environment (also at build time: nothing is compiled), or
* any of its sources differs from its manifest: an edit since the build. A warning names the file; the
  next ``pip install -e .`` compiles it again. Without this an edit would silently not run (and a
  campaign would file the old code's figures under the new code's version).

This package imports nothing of ours: the firmware and the plant both use it and nothing of each other.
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

#: The compiled groups: shared-library module name -> its modules (each package's hot loop; the modules
#: a group's code calls at every step). setup.py compiles exactly these.
GROUPS: dict[str, tuple[str, ...]] = {
    "firmware_py._native": (
        "firmware_py.core", "firmware_py.estimator", "firmware_py.filters", "firmware_py.gain",
        "firmware_py.laws", "firmware_py.lookup", "firmware_py.safety.limiter", "firmware_py.safety.monitor",
        "firmware_py.safety.rx", "firmware_py.safety.torque_check", "firmware_py.safety.transmit"),
    "plant_sim._native": ("plant_sim.body", "plant_sim.inverter", "plant_sim.plant"),
    "rideblend_dbc._native": ("rideblend_dbc.codec", "rideblend_dbc.e2e"),
    "rideblend_vbus._native": ("rideblend_vbus.framing",),
}
#: The environment variable that runs (and builds) everything as Python.
PURE_ENV = "RIDEBLEND_PURE"
MANIFEST_SUFFIX = ".sources.json"

#: package -> {"group": ..., "compiled": bool, "reason": str}, filled by :func:`guard`
_STATUS: dict[str, dict] = {}


def source_digest(path: str | Path) -> str:
    """SHA-256 (hex) of a source file's bytes: what the manifest records and the guard compares."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def module_source(package_dir: Path, module: str) -> Path:
    """The ``.py`` file of ``module`` (dotted) whose top package is the directory ``package_dir`` (which
    need not bear the package's name: ``rideblend_dbc`` is ``dbc/``)."""
    return Path(package_dir).joinpath(*module.split(".")[1:]).with_suffix(".py")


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


def _group_state(package_dir: Path, group: str) -> tuple[bool, str]:
    """(compiled, why not) for one group of the package in ``package_dir``."""
    if os.environ.get(PURE_ENV, "") == "1":
        return False, f"{PURE_ENV}=1"
    leaf = group.rsplit(".", 1)[1]
    manifest = package_dir / f"{leaf}{MANIFEST_SUFFIX}"
    if not manifest.is_file():
        return False, "not compiled (no C compiler or mypyc at install, or RIDEBLEND_PURE=1 then)"
    try:
        recorded = json.loads(manifest.read_text())["sources"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return False, f"{manifest.name} unreadable ({exc})"
    for module in GROUPS[group]:
        src = module_source(package_dir, module)
        want = recorded.get(module)
        if want is None or not src.is_file() or source_digest(src) != want:
            return False, f"{package_dir.name}/{src.relative_to(package_dir).as_posix()} changed since it was compiled"
        if not _extension(src.parent, module.rsplit(".", 1)[1]):
            return False, f"{module}: no compiled extension beside {src.name}"
    if not _extension(package_dir, f"{leaf}__mypyc"):
        return False, f"no {leaf}__mypyc extension in {package_dir.name}/"
    return True, ""


def _extension(directory: Path, name: str) -> bool:
    """True if ``directory`` holds an extension module ``name`` this interpreter can load."""
    return any((directory / f"{name}{suffix}").is_file() for suffix in importlib.machinery.EXTENSION_SUFFIXES)


def guard(package: str, package_path: list[str]) -> None:
    """Decide, once per package at its import, whether its group runs compiled; if not, make every module
    of the group import from its ``.py`` file. Call from the package's ``__init__`` before any submodule."""
    if package in _STATUS:
        return
    package_dir = Path(package_path[0])
    for group, modules in GROUPS.items():
        if group.split(".", 1)[0] != package:
            continue
        compiled, reason = _group_state(package_dir, group)
        _STATUS[package] = {"group": group, "compiled": compiled, "reason": reason}
        if compiled:
            continue
        if "changed" in reason or "unreadable" in reason:
            warnings.warn(f"{package}: {reason}: running {group}'s modules as Python "
                          "(`pip install -e .` compiles them again)", RuntimeWarning, stacklevel=3)
        sys.meta_path.insert(0, _SourceFirst({m: module_source(package_dir, m) for m in modules}))


def slot_names(cls: type) -> tuple[str, ...]:
    """The attribute names of a class with ``__slots__``, compiled or not (a class compiled by mypyc has no
    ``__slots__``; it lists its attributes in ``__mypyc_attrs__``)."""
    names = getattr(cls, "__slots__", None)
    if names is None:
        names = getattr(cls, "__mypyc_attrs__", None)
    if names is None:
        raise TypeError(f"{cls.__qualname__} has neither __slots__ nor __mypyc_attrs__")
    return (names,) if isinstance(names, str) else tuple(names)


def status() -> dict[str, dict]:
    """Per package imported so far: its group, whether it runs compiled and, if not, why."""
    return {k: dict(v) for k, v in _STATUS.items()}
