"""The build: pyproject.toml holds the project's metadata; this adds the loop's modules compiled by mypyc.

The modules are ``rideblend_native.MODULES`` (tools/native), compiled as one group: one shared library in
``rideblend_native`` plus a manifest of the sources it was compiled from, which the packages' import guard
checks (an edited source runs the loop as Python until the next build). Every build first removes what an
earlier one left in the tree, so no extension of another build or of a module no longer compiled stays
beside its source. Where no C compiler works the build warns and installs pure Python, which gives the same
figures, slower; ``RIDEBLEND_PURE=1`` builds pure on purpose.
"""
from __future__ import annotations

import importlib.machinery
import importlib.util
import json
import os
import sys
import tomllib
from pathlib import Path

from setuptools import setup
from setuptools.command.build_ext import build_ext

ROOT = Path(__file__).resolve().parent


def _native():
    """tools/native as a module, by its path: the build runs before anything is installed."""
    spec = importlib.util.spec_from_file_location("rideblend_native", ROOT / "tools" / "native" / "__init__.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


native = _native()

#: top package -> its directory in the tree (pyproject.toml's package-dir: rideblend_dbc is dbc/)
PACKAGE_DIRS: dict[str, Path] = {
    name: ROOT / d for name, d in tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"].items()}


def _clean_tree() -> None:
    """Remove every build product of an earlier build from the tree: the extensions in the compiled
    packages and in rideblend_native (our tree has no other C), and the manifest."""
    for package in (*native.PACKAGES, "rideblend_native"):
        for suffix in importlib.machinery.EXTENSION_SUFFIXES:
            for f in PACKAGE_DIRS[package].rglob(f"*{suffix}"):
                f.unlink()
    (PACKAGE_DIRS["rideblend_native"] / native.MANIFEST).unlink(missing_ok=True)


def _sources() -> list[str]:
    """The compiled sources as mypy must see them: under a directory named as their package. A package
    whose directory has another name (dbc/ for rideblend_dbc) is seen through a link build/native_src/<name>,
    made again on every build (a copied tree's old link would point at the other tree)."""
    seen_as: dict[str, Path] = {}  # package -> the directory mypy reads it from (relative to ROOT)
    for package in native.PACKAGES:
        directory = PACKAGE_DIRS[package]
        if directory.name != package:
            link = ROOT / "build" / "native_src" / package
            link.parent.mkdir(parents=True, exist_ok=True)
            if link.is_symlink() or link.exists():
                link.unlink()
            link.symlink_to(directory, target_is_directory=True)
            directory = link
        seen_as[package] = directory.relative_to(ROOT)
    return [native.module_source(seen_as[m.split(".")[0]], m).as_posix() for m in native.MODULES]


class BuildExt(build_ext):
    """build_ext that clears the tree of earlier builds, writes the manifest beside the library, and falls
    back to pure Python (a warning, no manifest: the guard then imports the sources) when the C compiler
    fails."""

    def _manifest(self) -> Path:
        return Path(self.get_ext_fullpath(native.LIBRARY)).parent / native.MANIFEST

    def run(self) -> None:
        _clean_tree()
        try:
            super().run()
        except Exception as exc:  # no compiler, no Python headers, a failed link: pure Python is still whole
            print(f"warning: rideblend: compiling the loop's modules failed ({type(exc).__name__}: {exc}); "
                  "installing them as pure Python (same figures, slower)", file=sys.stderr)
            _clean_tree()
            return
        sources = {m: native.source_digest(native.module_source(PACKAGE_DIRS[m.split(".")[0]], m))
                   for m in native.MODULES}
        self._manifest().write_text(json.dumps({"group": native.GROUP, "sources": sources}, indent=1, sort_keys=True) + "\n")

    def get_outputs(self) -> list[str]:
        # the manifest goes into the wheel (and the editable install) with the library, if the build made one
        manifest = self._manifest()
        return [*super().get_outputs(), *([str(manifest)] if manifest.is_file() else [])]


def ext_modules() -> list:
    if os.environ.get(native.PURE_ENV, "") == "1":
        _clean_tree()  # pure on purpose: no earlier build's extension may stay and run
        return []
    try:
        from mypyc.build import mypycify
    except ImportError:
        print("warning: rideblend: mypyc is not installed: the loop's modules stay pure Python", file=sys.stderr)
        _clean_tree()
        return []
    # --no-site-packages: the types of our sources alone, whatever else is installed, so every build
    # compiles alike; its own cache: a mypy run of the developer's with other options does not leak in
    exts = mypycify(["--ignore-missing-imports", "--follow-imports=silent", "--no-site-packages",
                     "--cache-dir", "build/mypyc_cache", *_sources()], group_name=native.GROUP, opt_level="3")
    for ext in exts:
        # no fused multiply-add: the C must round as the Python does, for bit-identical figures
        ext.extra_compile_args = [*ext.extra_compile_args, "-ffp-contract=off"]
    return exts


setup(ext_modules=ext_modules(), cmdclass={"build_ext": BuildExt})
