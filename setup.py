"""The build: pyproject.toml holds the project's metadata; this adds the loop's modules compiled by mypyc.

The groups are ``rideblend_native.GROUPS`` (tools/native): each becomes one shared library beside its
package plus a manifest of the sources it was compiled from, which the packages' import guard checks
(an edited source runs as Python until the next build). Where no C compiler works the build warns and
installs pure Python, which gives the same figures, slower; ``RIDEBLEND_PURE=1`` builds pure on purpose.
"""
from __future__ import annotations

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
PACKAGE_DIRS: dict[str, str] = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]


def _package_dir(group: str) -> Path:
    return ROOT / PACKAGE_DIRS[group.split(".")[0]]


def _files(group: str) -> list[str]:
    """The group's sources as mypy must see them: under a directory named as their package. A package
    whose directory has another name (dbc/ for rideblend_dbc) is seen through a link build/native_src/<name>."""
    package = group.split(".")[0]
    directory = Path(PACKAGE_DIRS[package])
    if directory.name != package:
        link = Path("build", "native_src", package)
        link.parent.mkdir(parents=True, exist_ok=True)
        if not link.is_symlink():
            link.symlink_to(ROOT / directory, target_is_directory=True)
        directory = link
    return [native.module_source(directory, m).as_posix() for m in native.GROUPS[group]]


class BuildExt(build_ext):
    """build_ext that writes each group's source manifest beside its library, and falls back to pure
    Python (a warning, no manifest: the guard then imports the sources) when the C compiler fails."""

    def run(self) -> None:
        try:
            super().run()
        except Exception as exc:  # no compiler, no Python headers, a failed link: pure Python is still whole
            print(f"warning: rideblend: compiling the loop's modules failed ({type(exc).__name__}: {exc}); "
                  "installing them as pure Python (same figures, slower)", file=sys.stderr)
            return
        for group, modules in native.GROUPS.items():
            lib = Path(self.get_ext_fullpath(f"{group}__mypyc"))
            manifest = lib.parent / f"{group.rsplit('.', 1)[1]}{native.MANIFEST_SUFFIX}"
            sources = {m: native.source_digest(native.module_source(_package_dir(group), m)) for m in modules}
            manifest.write_text(json.dumps({"group": group, "sources": sources}, indent=1, sort_keys=True) + "\n")

    def get_outputs(self) -> list[str]:
        # the manifests go into the wheel (and the editable install) with the libraries
        outs = list(super().get_outputs())
        for group in native.GROUPS:
            lib = Path(self.get_ext_fullpath(f"{group}__mypyc"))
            outs.append(str(lib.parent / f"{group.rsplit('.', 1)[1]}{native.MANIFEST_SUFFIX}"))
        return outs


def ext_modules() -> list:
    if os.environ.get(native.PURE_ENV, "") == "1":
        return []
    try:
        from mypyc.build import mypycify
    except ImportError:
        print("warning: rideblend: mypyc is not installed: the loop's modules stay pure Python", file=sys.stderr)
        return []
    groups = [(_files(g), g) for g in native.GROUPS]
    # --no-site-packages: the types of our sources alone, whatever else is installed, so every build compiles alike
    exts = mypycify(["--ignore-missing-imports", "--follow-imports=silent", "--no-site-packages",
                     "--cache-dir", "build/mypyc_cache", *(f for files, _ in groups for f in files)],
                    separate=groups, opt_level="3")
    for ext in exts:
        # no fused multiply-add: the C must round as the Python does, for bit-identical figures
        ext.extra_compile_args = [*ext.extra_compile_args, "-ffp-contract=off"]
    return exts


setup(ext_modules=ext_modules(), cmdclass={"build_ext": BuildExt})
