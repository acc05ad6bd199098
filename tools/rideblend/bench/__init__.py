"""`rideblend bench`: speed and timing targets, measured and printed as JSON.

Every benchmark lives in this package: :mod:`rideblend.bench.loops` (analysis, codec, controller
step, plant step, SIL, HIL) and :mod:`rideblend.bench.bus` (the bus's round trip). Each section is
a function ``(quick: bool) -> dict`` named in :data:`SECTIONS` as ``"module:function"``; their dicts
are merged into one JSON object. Timing here is noisy: the per-step sections report percentiles
over many steps and the codec and analysis sections medians of repeats; the HIL runs and the
controller's peak RSS are one run each (say so when you quote them). On a shared machine compare
ratios within one run, and commits by ``sil_bytecodes_per_cycle``, which the load does not move.

How long it takes (measured on the team's 2-core machine beside other engineers' work, load average
3-8): the whole default run about 10 min -- every section but ``campaign`` 2.5 min (the ``hil``
section alone is a 60 s real-time run and a 30 s lockstep run), ``campaign`` 7.5 min (a 1000-point
``model`` grid and a 50-point ``sil`` grid, each on 1 and on 2 workers); ``--only campaign --quick``
2.5 min. ``--only SECTION ...`` runs some sections (``--json FILE`` then keeps the other keys).
"""
from __future__ import annotations

import argparse
import importlib
import json
import logging
from pathlib import Path

from rideblend.progress import Progress

log = logging.getLogger(__name__)

#: Bench sections in run order: name -> "module:function" inside the rideblend package.
SECTIONS: dict[str, str] = {
    "analyze": "rideblend.bench.loops:analyze_bench",
    "bus": "rideblend.bench.bus:bus_bench",
    "codec": "rideblend.bench.loops:codec_bench",
    "controller": "rideblend.bench.loops:controller_bench",
    "plant": "rideblend.bench.loops:plant_bench",
    "sil": "rideblend.bench.loops:sil_bench",
    "hil": "rideblend.bench.loops:hil_bench",
    "campaign": "rideblend.bench.campaign:campaign_bench",
}


def run_sections(names: list[str], quick: bool, progress: Progress | None = None) -> dict:
    """Run the sections in order and merge their dicts; *progress* (default: a line on stderr when
    it is a terminal) gets one step per section, so a run of minutes is not silent."""
    prog = progress or Progress(len(names), "bench")
    result: dict = {}
    for name in names:
        module_name, func_name = SECTIONS[name].split(":")
        log.info("bench section %s", name)
        prog.step(f"section {name}")
        func = getattr(importlib.import_module(module_name), func_name)
        result.update(func(quick))
    prog.done()
    return result


def native_status() -> dict[str, str]:
    """Whether the loop's modules ran compiled, per package: ``"compiled"`` or ``"pure: <why>"``
    (``rideblend_native``): a figure means little without it, the compiled loop being about 2x faster."""
    import firmware_py  # noqa: F401  (their import decides it)
    import plant_sim  # noqa: F401
    import rideblend_native

    return {pkg: "compiled" if s["compiled"] else f"pure: {s['reason']}" for pkg, s in rideblend_native.status().items()}


def _run(args: argparse.Namespace) -> int:
    names = args.only or list(SECTIONS)
    unknown = [n for n in names if n not in SECTIONS]
    if unknown:
        raise ValueError(f"--only: unknown section {unknown[0]!r} (choose from {', '.join(SECTIONS)})")
    result = run_sections(names, args.quick)
    result["native"] = native_status()  # what every figure of the report ran on
    text = json.dumps(result, indent=2, sort_keys=True)
    if args.json:
        path = Path(args.json)
        merged = {}
        if path.exists() and args.only:
            # --only refreshes some keys of an existing report and keeps the others
            try:
                merged = json.loads(path.read_text())
            except json.JSONDecodeError:
                merged = {}
        merged.update(result)
        path.write_text(json.dumps(merged, indent=2, sort_keys=True) + "\n")
    print(text)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="speed and timing benchmarks, printed as JSON")
    p.add_argument("--json", metavar="FILE", help="also write the JSON to FILE")
    p.add_argument("--quick", action="store_true", help="shorter runs for a first look")
    p.add_argument("--only", nargs="+", metavar="SECTION", help=f"run only these sections ({', '.join(SECTIONS)})")
    p.set_defaults(func=_run)
