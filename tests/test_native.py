"""The loop's modules compiled by mypyc (``rideblend_native``, setup.py): the same figures as pure Python to
the bit, and the guard that runs them as Python when a source changed since the build.

The compiled and the pure runs are each a fresh interpreter (``RIDEBLEND_PURE=1`` for the pure one), so
neither sees the other's modules. Bit-identical, not close: the C does the same IEEE double operations in
the same order (``-ffp-contract=off``), so any difference is a change of meaning (mypyc enforcing an
annotation, a class attribute read as a descriptor), which is what this test is here to catch.
"""
from __future__ import annotations

import importlib
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import firmware_py  # noqa: F401  (the guard runs at import)
import plant_sim  # noqa: F401
import rideblend_native
from rideblend_native import GROUP, MANIFEST, MODULES, PURE_ENV, source_digest

STATUS = rideblend_native.status()
COMPILED = bool(STATUS) and all(s["compiled"] for s in STATUS.values())
needs_build = pytest.mark.skipif(not COMPILED, reason=f"the loop's modules run as Python here: {STATUS}")

#: Closed loops over every law, both plant models and the gain modes (SIL: firmware core + plant).
SIL_SCRIPT = r"""
import hashlib, json
import numpy as np
import firmware_py.core, plant_sim.plant
from rideblend_analysis.sil import run_sil

out = {"files": [firmware_py.core.__file__, plant_sim.plant.__file__]}
for law, model, gain_mode, k, speed in [("p", "rigid", "fixed", 3.0, 30.0), ("p", "unsprung", "table", 5.0, 20.0),
                                        ("p", "rigid", "budget", 6.0, 30.0), ("skyhook", "rigid", "fixed", 4.0, 25.0),
                                        ("filter", "unsprung", "fixed", 3.0, 30.0), ("preview", "rigid", "fixed", 5.0, 15.0)]:
    r = run_sil(road_k=k, speed_mps=speed, seconds=3.0, seed=3, law=law, model=model, gain_mode=gain_mode,
                kp=300.0 if gain_mode == "fixed" else None)
    h = hashlib.sha256()
    for a in (r.zb_ddot_mps2, r.torque_front_nm, r.k_hat, r.kp):
        h.update(np.ascontiguousarray(a, dtype=float).tobytes())
    out[f"{law}/{model}/{gain_mode}"] = [h.hexdigest(), sorted(int(s) for s in r.states)]
print(json.dumps(out))
"""

#: The core stepped through bad inputs: lost, late, NaN, infinite, out-of-range and repeated samples,
#: E2E failures, inverter states and availabilities, overruns; every output of every cycle.
FAULT_SCRIPT = r"""
import hashlib, json, math, random
from firmware_py import core
from firmware_py.calibration import load_calibration
from rideblend_native import slot_names

rng = random.Random(11)
h = hashlib.sha256()
for law in ("p", "skyhook", "filter", "preview"):
    cal = load_calibration().with_overrides(law=law)
    state, inp = core.make_state(cal), core.Inputs()
    counter, now = 0, 0
    for n in range(4000):
        now += 2_000_000 if rng.random() > 0.02 else rng.choice([1_000_000, 9_000_000, 60_000_000])
        inp.clear()
        inp.imu_new = rng.random() > 0.04
        counter = (counter + (1 if rng.random() > 0.03 else rng.choice([0, 2, 5]))) % 16
        inp.imu_counter = counter
        inp.imu_e2e_ok = rng.random() > 0.02
        inp.imu_status = 0 if rng.random() > 0.01 else rng.choice([1, 2])
        x = rng.gauss(0.0, 1.5)
        inp.imu_zb_ddot_mps2 = x if rng.random() > 0.01 else rng.choice([math.nan, math.inf, -math.inf, 1e9])
        inp.imu_pitch_rate_radps = rng.gauss(0.0, 0.2) if rng.random() > 0.01 else math.nan
        inp.imu_age_ns = rng.choice([0, 0, 0, 3_000_000, 50_000_000])
        if n % 10 == 0:
            inp.speed_new = True
            inp.speed_counter = (n // 10) % 16
            inp.speed_mps = 30.0 if rng.random() > 0.02 else rng.choice([0.5, math.nan, 90.0])
        if n % 5 == 0:
            for j in range(4):
                inp.inv_new[j] = rng.random() > 0.02
                inp.inv_counter[j] = (n // 5) % 16
                inp.inv_e2e_ok[j] = rng.random() > 0.01
                inp.inv_state[j] = 2 if rng.random() > 0.03 else rng.choice([0, 1, 3, 4])
                inp.inv_tq_avail_nm[j] = 1500.0 if rng.random() > 0.05 else rng.choice([0.0, 650.0, math.nan])
                inp.inv_tq_actual_nm[j] = rng.gauss(0.0, 100.0)
        inp.overrun = rng.random() < 0.01
        inp.rej_stale = 1 if rng.random() < 0.01 else 0
        inp.withheld_front = rng.random() < 0.005
        state, out = core.step(state, inp, now)
        h.update(repr([getattr(out, s) for s in slot_names(core.Outputs)]).encode())
print(json.dumps({"faults": h.hexdigest()}))
"""


def _env(pure: bool) -> dict[str, str]:
    """This environment, with ``RIDEBLEND_PURE=1`` for a pure run and without it otherwise."""
    env = {k: v for k, v in os.environ.items() if k != PURE_ENV}
    if pure:
        env[PURE_ENV] = "1"
    return env


def _run(script: str, pure: bool) -> dict:
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=_env(pure), timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@needs_build
def test_compiled_sil_is_bit_identical_to_pure_python():
    compiled, pure = _run(SIL_SCRIPT, pure=False), _run(SIL_SCRIPT, pure=True)
    assert all(f.endswith(".so") for f in compiled.pop("files")), "the compiled run imported Python sources"
    assert all(f.endswith(".py") for f in pure.pop("files")), f"{PURE_ENV}=1 still imported the extensions"
    assert compiled == pure
    # the loops did act: a law that saw only zeros would match trivially
    assert all(states != [0] for _, states in compiled.values())


@needs_build
def test_compiled_core_is_bit_identical_to_pure_python_through_bad_inputs():
    assert _run(FAULT_SCRIPT, pure=False) == _run(FAULT_SCRIPT, pure=True)


def test_pure_env_runs_every_compiled_module_as_python():
    code = "import firmware_py.core, plant_sim.plant, rideblend_native, json; " \
           "print(json.dumps([firmware_py.core.__file__, plant_sim.plant.__file__, rideblend_native.status()]))"
    files_core, files_plant, status = _run(code, pure=True)
    assert files_core.endswith("core.py") and files_plant.endswith("plant.py")
    assert {s["reason"] for s in status.values()} == {f"{PURE_ENV}=1"}


def _copy_packages(tmp_path: Path, *packages: str) -> dict[str, Path]:
    """The installed packages (sources, extensions; rideblend_native with the library and the manifest)
    copied under tmp_path as top-level packages: with tmp_path first on sys.path the guard decides there
    as it would in the tree."""
    out = {}
    for package in ("rideblend_native", *packages):
        src = Path(importlib.import_module(package).__path__[0])
        shutil.copytree(src, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__"))
        out[package] = tmp_path / package
    return out


def _import_status(tmp_path: Path, modules: tuple[str, ...], then: str = "") -> tuple[list[str], dict, str]:
    """In a fresh interpreter with tmp_path first on sys.path: import ``modules`` (and run ``then``);
    their files, the guard's verdict and the interpreter's stderr."""
    code = textwrap.dedent(f"""
        import sys, json, warnings
        sys.path.insert(0, {str(tmp_path)!r})
        warnings.simplefilter("always")
        import importlib, rideblend_native
        files = [importlib.import_module(m).__file__ for m in {list(modules)!r}]
        {then}
        print(json.dumps([files, rideblend_native.status()["plant_sim"]]))
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env(False), timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    files, status = json.loads(proc.stdout.strip().splitlines()[-1])
    return files, status, proc.stderr


@needs_build
def test_an_edited_source_runs_every_compiled_module_as_python_with_a_warning(tmp_path):
    pkg = _copy_packages(tmp_path, "plant_sim")["plant_sim"]
    (f,), status, _ = _import_status(tmp_path, ("plant_sim.plant",))
    assert f.startswith(str(pkg)) and f.endswith(".so") and status["compiled"], "the unedited copy runs compiled"
    inverter = pkg / "inverter.py"
    inverter.write_text(inverter.read_text() + "\n# an edit\n")
    (f,), status, err = _import_status(tmp_path, ("plant_sim.plant",))
    # plant.py itself is unchanged, but it calls the edited inverter's compiled code directly
    assert f == str(pkg / "plant.py")
    assert not status["compiled"] and status["reason"] == "plant_sim/inverter.py changed since it was compiled"
    assert "RuntimeWarning" in err and "plant_sim/inverter.py changed since it was compiled" in err


@needs_build
def test_an_edit_to_the_codec_runs_the_firmware_and_the_plant_as_python_too(tmp_path):
    """Review: the firmware's and the plant's compiled code checks for the compiled codec's types, so an
    edited codec running as Python under a compiled firmware failed every call (``Codec object expected;
    got Codec``). One group, one verdict: the firmware and the plant start, as Python, and run."""
    copies = _copy_packages(tmp_path, "rideblend_dbc", "plant_sim", "firmware_py")
    e2e = copies["rideblend_dbc"] / "e2e.py"
    e2e.write_text(e2e.read_text() + "\n# an edit\n")
    run = ("from firmware_py import core; from firmware_py.calibration import load_calibration; "
           "core.step(core.make_state(load_calibration()), core.Inputs(), 0); "
           "from plant_sim.config import load_plant_config; from plant_sim.body import make_road; "
           "from plant_sim.plant import Plant; c = load_plant_config(); "
           "Plant(c, make_road(c, 3.0, 30.0, 1, 2.0), speed_mps=30.0, seed=1).step()")
    files, status, err = _import_status(tmp_path, ("firmware_py.core", "plant_sim.plant", "rideblend_dbc.codec"), run)
    assert all(f.endswith(".py") for f in files), files
    assert status["reason"] == "rideblend_dbc/e2e.py changed since it was compiled", status
    assert "rideblend_dbc/e2e.py changed since it was compiled" in err


@needs_build
@pytest.mark.parametrize("damage", ["no manifest", "bad manifest", "another list", "no library", "no module extension"])
def test_a_damaged_build_runs_as_python(tmp_path, damage):
    copies = _copy_packages(tmp_path, "plant_sim")
    native_dir, pkg = copies["rideblend_native"], copies["plant_sim"]
    manifest = native_dir / MANIFEST
    if damage == "no manifest":
        manifest.unlink()
    elif damage == "bad manifest":
        manifest.write_text("{not json")
    elif damage == "another list":  # a build of another module list (the manifest of another version)
        m = json.loads(manifest.read_text())
        m["sources"].pop("plant_sim.body")
        manifest.write_text(json.dumps(m))
    elif damage == "no library":
        next(native_dir.glob("_loop__mypyc*.so")).unlink()
    else:
        next(pkg.glob("body*.so")).unlink()
    (f,), status, _ = _import_status(tmp_path, ("plant_sim.plant",))
    assert f == str(pkg / "plant.py") and not status["compiled"], status


@needs_build
def test_the_manifest_names_exactly_the_compiled_modules_and_their_sources():
    recorded = json.loads((Path(rideblend_native.__path__[0]) / MANIFEST).read_text())
    assert recorded["group"] == GROUP and sorted(recorded["sources"]) == sorted(MODULES)
    for module, digest in recorded["sources"].items():
        package_dir = Path(importlib.import_module(module.split(".")[0]).__path__[0])
        assert digest == source_digest(rideblend_native.module_source(package_dir, module))


#: Entry points called with the values a notebook or another bus may pass (review: compiled, an
#: annotation is a run-time check, and these raised TypeError where Python gave the documented result).
ENTRY_SCRIPT = r"""
import json
import numpy as np
from rideblend_dbc.codec import default_codec
from plant_sim.config import load_plant_config
from plant_sim.body import make_road
from plant_sim.plant import Plant

codec = default_codec()
out = []
def call(label, fn):
    try:
        r = fn()
        out.append([label, "ok", repr(r)])
    except Exception as exc:
        out.append([label, type(exc).__name__, str(exc)])
imu = codec.encode("RB_IMU", {n: 0 for n in codec.signal_names("RB_IMU")})
for fid in (None, 1.5, "0x100", np.int64(codec.frame_ids["RB_IMU"]), -1, 1 << 40):
    call(f"decode {fid!r}", lambda: codec.decode(fid, imu).fault)
call("decode bytearray", lambda: codec.decode(codec.frame_ids["RB_IMU"], bytearray(imu)).ok)
call("decode list", lambda: codec.decode(codec.frame_ids["RB_IMU"], list(imu)).fault)
call("decode None data", lambda: codec.decode(codec.frame_ids["RB_IMU"], None).fault)
for name in (None, np.int64(codec.frame_ids["RB_IMU"]), 3.0):
    call(f"encode {name!r}", lambda: codec.encode(name, {}))
    call(f"spec {name!r}", lambda: codec.spec(name).name)
    call(f"signal {name!r}", lambda: codec.signal(name).name)
sigs = {n: 0 for n in codec.signal_names("RB_IMU")}
for ctr in (3.0, np.int64(3), "3", 16, -1):
    call(f"counter {ctr!r}", lambda: codec.encode("RB_IMU", sigs, counter=ctr).hex())
for v in (5, np.float32(0.5), 10 ** 400, float("nan")):
    call(f"clip {v!r}", lambda: codec.clip("RB_Status_Kp", v))
c = load_plant_config()
road = make_road(c, 3.0, 30.0, 1, 2.0)
for seed in (np.int64(1), 1):
    def run(seed=seed):
        p = Plant(c, road, speed_mps=30.0, seed=seed)
        for inv in p.inverters:
            inv.accept(np.bool_(True), 100.0, 0)
        p.step()
        return float(p.imu_zb_ddot_mps2).hex()
    call(f"plant seed {seed!r}", run)
for speed in (np.float32(30.0), "30", -5.0):
    call(f"plant speed {speed!r}", lambda: Plant(c, road, speed_mps=speed, seed=1).speed_mps)
print(json.dumps(out))
"""


@needs_build
def test_entry_points_take_what_python_took_compiled_or_not():
    compiled, pure = _run(ENTRY_SCRIPT, pure=False), _run(ENTRY_SCRIPT, pure=True)
    assert compiled == pure
    got = {label: kind for label, kind, _ in compiled}
    # the documented behaviour, not only the same one: decode never raises, a bad name or counter is the
    # codec's own error, a numpy seed is a seed
    assert all(kind == "ok" for label, kind in got.items() if label.startswith("decode")), got
    assert got["encode None"] == "UnknownMessageError" and got["counter 3.0"] == "SignalRangeError"
    assert got["plant seed np.int64(1)"] == "ok" and got["plant speed '30'"] == "PlantConfigError"


def test_bench_reports_what_the_loop_ran_on():
    from rideblend.bench import native_status

    got = native_status()
    assert set(got) >= {"firmware_py", "plant_sim"}
    for package, s in rideblend_native.status().items():
        assert got[package] == ("compiled" if s["compiled"] else f"pure: {s['reason']}")
