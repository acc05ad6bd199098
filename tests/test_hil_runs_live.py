"""HIL runs that are atomic, on the real processes (``pytest -m hil``; short runs, ~1 min in all).

- two `rideblend hil` on the same --out: the second is refused at once naming the first, whose
  report then matches its own log;
- Ctrl-C or SIGTERM into an existing --out: the previous run stays byte for byte, no cut-off log,
  no temp dir, no staging, no child left;
- a bus that does not cross processes (python-can's `virtual`, let through the API past the
  up-front refusal) ends a phase within seconds with a clear error instead of crawling.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import can
import pytest

from hil_runs_support import none_left, start_hil_and_wait_for_children
from rideblend import hil
from rideblend.hil.outputs import MANIFEST
from rideblend.hil.phases import PEER_TIMEOUT_S, LogTail, run_phase

pytestmark = pytest.mark.hil

#: A short run: SETTLE_S (2 s) + the 1 s a_w needs at least, plus margin.
SECONDS = "4"
#: A refused second run does nothing but start Python, import and check (~2 s here with two
#: CPU-bound processes beside it); a run that started children first would take > 10 s.
REFUSAL_MAX_S = 10.0


def _env(tmpdir: Path) -> dict:
    tmpdir.mkdir(exist_ok=True)
    return {**os.environ, "TMPDIR": str(tmpdir)}


def _snapshot(*roots: Path) -> dict[str, str]:
    files = {}
    for root in roots:
        paths = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
        files.update({str(p): hashlib.sha256(p.read_bytes()).hexdigest() for p in paths})
    return files


def _staging_left(*dirs: Path) -> list[str]:
    return sorted(str(p) for d in dirs for p in d.iterdir() if "rideblend-partial" in p.name or "rideblend-lock" in p.name)


def _wait_for_lock_holder(lock: Path, timeout_s: float = 60.0) -> dict:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        try:
            return json.loads(lock.read_text())
        except (OSError, ValueError):
            time.sleep(0.05)
    raise AssertionError(f"no run took {lock}")


def _wait_for_staged_log(base: Path, timeout_s: float = 30.0) -> Path:
    """The staged open-loop log of the run writing ``base/out``, once it holds a plant frame (the
    plant's loop runs: before, it is still starting up, and the controller alone may have sent)."""
    t_end = time.monotonic() + timeout_s
    tails: dict[Path, LogTail] = {}
    while time.monotonic() < t_end:
        for p in base.glob(".out.rideblend-partial-*/hil_open.log"):
            if tails.setdefault(p, LogTail(p)).read()[0]:
                return p
        time.sleep(0.1)
    raise AssertionError(f"no plant frame in a staged log under {base} after {timeout_s:g} s")


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    """Run 1 into --out; while it runs, run 2 on the same --out. Both outcomes and where they went."""
    base = tmp_path_factory.mktemp("two_runs")
    out, systmp = base / "out", base / "systmp"
    env = _env(systmp)
    first = subprocess.Popen(hil.rideblend_argv("hil", "--seconds", SECONDS, "--out", str(out), "-q"),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        holder = _wait_for_lock_holder(base / ".out.rideblend-lock")
        t0 = time.monotonic()
        second = subprocess.run(hil.rideblend_argv("hil", "--seconds", SECONDS, "--out", str(out), "-q"),
                                capture_output=True, text=True, env=env, timeout=120)
        refusal_s = time.monotonic() - t0
        first_out, first_err = first.communicate(timeout=300)
    finally:
        if first.poll() is None:
            first.kill()
    return {"base": base, "out": out, "systmp": systmp, "first": first, "first_err": first_err, "holder": holder,
            "second": second, "refusal_s": refusal_s}


def test_a_second_run_on_the_same_out_is_refused_at_once_naming_the_first(two_runs):
    second, first = two_runs["second"], two_runs["first"]
    assert two_runs["holder"]["pid"] == first.pid
    assert second.returncode == 2
    err = second.stderr.strip()
    assert "\n" not in err and err.startswith(
        f"error: --out {two_runs['out']}: in use by another rideblend hil run (pid {first.pid}, started "), err
    assert two_runs["refusal_s"] < REFUSAL_MAX_S


def test_the_first_run_ends_whole_and_its_report_matches_its_own_log(two_runs):
    first, out = two_runs["first"], two_runs["out"]
    assert first.returncode == 0, two_runs["first_err"]
    report = json.loads((out / "hil.json").read_text())
    manifest = json.loads((out / MANIFEST).read_text())
    assert manifest["pid"] == first.pid
    assert sorted(manifest["files"]) == sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.name != MANIFEST)
    log = Path(report["log"])
    assert log.parent == out and set(report["logs"].values()) == {str(out / "hil_open.log"), str(out / "hil_closed.log")}
    # Every frame of the log is in the report's count, and no other: the report is this log's.
    assert report["frames"]["tx"] + report["frames"]["rx"] == sum(1 for _ in can.LogReader(str(log))) > 1000
    assert (out / "report.md").read_text().count(str(log)) == 1
    assert _staging_left(two_runs["base"]) == [] and list(two_runs["systmp"].iterdir()) == []


def test_the_peer_answered_well_within_its_timeout(two_runs):
    # The margin behind PEER_TIMEOUT_S: from the plant's first step to its first frame and the
    # controller's answer in the recorder's log. Seen here: 0.2-0.6 s, with two CPU-bound
    # processes beside the run; the bound is half the timeout, so a pass leaves a 2x margin.
    report = json.loads((two_runs["out"] / "hil.json").read_text())
    delays = report["peer_answer_s"]
    assert set(delays) == {"open", "closed"} and all(d is not None for d in delays.values())
    assert max(delays.values()) < PEER_TIMEOUT_S / 2, delays


@pytest.mark.parametrize("signum, to_group", [(signal.SIGINT, False), (signal.SIGINT, True), (signal.SIGTERM, False)],
                         ids=["ctrl-c", "ctrl-c-to-the-terminal-group", "sigterm"])
def test_a_stopped_run_leaves_the_previous_one_byte_for_byte(signum, to_group, two_runs, tmp_path):
    out, js = tmp_path / "out", tmp_path / "h.json"
    shutil.copytree(two_runs["out"], out)
    shutil.copy(two_runs["out"] / "hil.json", js)
    before = _snapshot(out, js)
    systmp = tmp_path / "systmp"
    proc, kids = start_hil_and_wait_for_children(
        ["--seconds", "60", "--mode", "realtime", "--out", str(out), "--json", str(js), "-q"], _env(systmp),
        new_session=to_group)
    try:
        _wait_for_staged_log(tmp_path)  # a cut-off log exists in the new run's staging
        if to_group:  # as a terminal's Ctrl-C: every process of the foreground group at once
            os.killpg(proc.pid, signum)
        else:
            proc.send_signal(signum)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    name = "" if signum == signal.SIGINT else " (SIGTERM)"
    assert proc.returncode == 128 + signum and err.strip().splitlines()[-1] == f"error: interrupted{name}"
    assert none_left(kids) == []
    assert _snapshot(out, js) == before
    assert _staging_left(tmp_path) == [] and list(systmp.iterdir()) == []


def test_a_plant_stopped_from_outside_is_not_taken_for_a_result(tmp_path):
    # SIGTERM to the plant alone ends its loop early and cleanly (exit 0, record written): the
    # run must say so, not report a shorter road as the asked one.
    systmp = tmp_path / "systmp"
    proc, kids = start_hil_and_wait_for_children(
        ["--seconds", "60", "--mode", "realtime", "--out", str(tmp_path / "out"), "-q"], _env(systmp))
    try:
        plant = next(p for p, c in kids.items() if " plant " in c)
        _wait_for_staged_log(tmp_path)  # its loop runs (a signal during its start-up would simply kill it)
        os.kill(plant, signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    last = err.strip().splitlines()[-1]
    assert proc.returncode == 2 and last.startswith("error: open phase: the plant stopped after ") \
        and last.endswith("it was stopped from outside"), err
    assert none_left(kids) == []
    assert not (tmp_path / "out").exists() and _staging_left(tmp_path) == [] and list(systmp.iterdir()) == []


def test_a_bus_that_does_not_cross_processes_fails_the_phase_within_seconds(tmp_path):
    # `-i virtual` is refused up front (tests/test_hil_runs.py); here it is let through to the phase
    # to show the watch that catches any such bus (before the plant's own lockstep timeout, which
    # could only blame the controller).
    cfg = hil.HilConfig(seconds=30, mode="lockstep", progress=False)
    cfg.validate()
    with hil.ProcessGroup(tmp_path) as group:
        with pytest.raises(hil.HilError) as info:
            run_phase(cfg, "closed", group, ["--interface", "virtual", "--channel", "rb_runs_test"], tmp_path, tmp_path,
                      "virtual:rb_runs_test")
        kids = {c.proc.pid: c.name for c in group.children}
    assert len(kids) == 3 and all(c.proc.poll() is not None for c in group.children)  # recorder, controller, plant: reaped
    assert str(info.value) == (f"closed phase: no frame of the plant reached the recorder within {PEER_TIMEOUT_S:g} s "
                               f"of its first step: the bus virtual:rb_runs_test does not carry frames between processes")
    assert none_left(kids) == []
