"""Child processes of a HIL run that are always stopped: start, watch, stop (SIGTERM, then SIGKILL).

Every child also gets PR_SET_PDEATHSIG, so even a SIGKILL of the orchestrator leaves no orphan;
the children run on the CPUs :func:`pick_cpus` chooses (one core by default, see there why), the
recorder and the live view beside them (:func:`cpus_beside`).
"""
from __future__ import annotations

import contextlib
import ctypes
import functools
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from rideblend.options import OptionError

log = logging.getLogger(__name__)

#: how long a child may take to come up (s) -- Python start-up plus bus connection
STARTUP_TIMEOUT_S = 30.0


class HilError(RuntimeError):
    """A HIL run could not complete (a child died or timed out)."""


_PR_SET_PDEATHSIG = 1


def _find_prctl():
    """libc's prctl, resolved here in the parent: a dlopen between fork and exec is not safe where the parent
    has threads (a campaign worker has), since another thread may have held the loader's lock at the fork."""
    try:
        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):  # not Linux / no prctl: timeouts still bound the children
        return None


_PRCTL = _find_prctl()


def die_with_parent() -> Callable[[], None]:
    """A ``preexec_fn`` for a child of this process: SIGTERM to the child when this process dies (Linux prctl
    PR_SET_PDEATHSIG), so a parent stopped by any signal, SIGKILL included, leaves no orphan (a ``rideblend
    hil`` so stopped stops its own children in turn). The child exits at once if this process died before the
    prctl took effect (it would then never get the signal). Call it in the parent: ``preexec_fn=die_with_parent()``.

    Linux sends the signal when the *thread* that forked the child ends, not only the process: start the child
    from a thread that outlives it (every caller here waits for its child in the thread that started it)."""
    parent = os.getpid()

    def in_child() -> None:
        if _PRCTL is None:
            return
        _PRCTL(_PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() != parent:
            os._exit(1)
    return in_child


def pick_cpus(spec: str) -> set[int] | None:
    """CPU set for the HIL children: "one" (default) -> the last CPU we may use; "all" -> no pinning;
    or a comma list like "1" or "0,1".

    Why one core: bus, plant and controller pass the loop along one after another (the plant waits
    for the controller, which waits for the plant), so a second core buys nothing, while every
    hand-over between cores costs a cross-core wake-up. Measured on this 2-core machine, lockstep ran
    at 5.6-5.9x real time on one core against 2.8-4.4x spread over two. The recorder, which is not
    in the loop, goes beside it (:func:`cpus_beside`).
    """
    if spec == "all":
        return None
    allowed = sorted(os.sched_getaffinity(0))
    if spec == "one":
        return {allowed[-1]}
    try:
        cpus = {int(x) for x in spec.split(",") if x.strip()}
    except ValueError:
        raise OptionError(f"--cpus: expected one, all or a list like 0,1, got {spec!r}") from None
    if not cpus or not cpus <= set(allowed):
        raise OptionError(f"--cpus: CPUs {sorted(cpus)} not all available (allowed {allowed})")
    return cpus


def cpus_beside(run_cpus: set[int] | None) -> set[int] | None:
    """The CPUs a child that is not in the loop may use (the recorder, the live view): those the run's
    loop children are not pinned to; None (no pinning) when the run is not pinned or leaves no CPU.

    The recorder only has to keep up on average and reads in batches (``record --batch-ms``): asleep on
    another core, it takes no CPU time from the loop's core and costs the broker no wake-up. Measured on
    this 2-core machine (30 s lockstep, both phases, 5 runs each): median 7.2x real time (5.4-8.5x)
    against 6.1x (4.9-6.9x) with the recorder on the loop's core, waking for every frame.
    """
    if not run_cpus:
        return None
    free = set(os.sched_getaffinity(0)) - run_cpus
    return free or None


def _child_setup(dies_with_parent: Callable[[], None], nice: int, cpus: set[int] | None) -> None:  # in the child
    dies_with_parent()
    if nice:
        os.nice(nice)
    if cpus:
        try:
            os.sched_setaffinity(0, cpus & os.sched_getaffinity(0) or os.sched_getaffinity(0))
        except OSError:
            pass


def renice_below_us(pid: int, nice: int) -> None:
    """Give process ``pid`` the niceness ``nice`` steps below this process's own (its peers' too: they
    inherit ours). An absolute value would put a recorder of a run started at nice -5 fifteen steps below
    its peers, and "back to 0" still five below. A process that has just exited is left alone."""
    try:
        os.setpriority(os.PRIO_PROCESS, pid, min(19, os.getpriority(os.PRIO_PROCESS, 0) + nice))
    except OSError:
        pass


@dataclass
class Child:
    """A started child process with its captured stdout/stderr files."""

    name: str
    proc: subprocess.Popen
    stdout_path: Path
    stderr_path: Path
    expected_exit: bool = False

    def text(self, which: str = "stderr") -> str:
        path = self.stderr_path if which == "stderr" else self.stdout_path
        try:
            return path.read_text(errors="replace")
        except OSError:
            return ""


class ProcessGroup(contextlib.AbstractContextManager):
    """Children that are always stopped: SIGTERM, then SIGKILL after a grace period.

    Children also get PR_SET_PDEATHSIG, so even a SIGKILL of the orchestrator leaves no orphan.
    """

    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        self.children: list[Child] = []

    def start(self, name: str, argv: list[str], env: dict | None = None, nice: int = 0,
              cpus: set[int] | None = None) -> Child:
        out = self.workdir / f"{name}.stdout"
        err = self.workdir / f"{name}.stderr"
        log.info("starting %s: %s", name, " ".join(argv))
        with open(out, "wb") as fout, open(err, "wb") as ferr:  # the child keeps its own copies
            proc = subprocess.Popen(
                argv, stdout=fout, stderr=ferr, stdin=subprocess.DEVNULL,
                preexec_fn=functools.partial(_child_setup, die_with_parent(), nice, cpus), env=env,
            )
        child = Child(name, proc, out, err)
        self.children.append(child)
        return child

    def check(self) -> None:
        """Raise HilError if a child that should still run has exited."""
        for c in self.children:
            rc = c.proc.poll()
            if rc is not None and not c.expected_exit:
                tail = c.text().strip().splitlines()[-3:]
                raise HilError(f"{c.name} exited unexpectedly (code {rc}): {' | '.join(tail) or 'no output'}")

    def stop(self, child: Child, timeout_s: float = 5.0) -> int:
        child.expected_exit = True
        if child.proc.poll() is None:
            child.proc.send_signal(signal.SIGTERM)
            try:
                child.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                log.warning("%s ignored SIGTERM for %.1f s: killing", child.name, timeout_s)
                child.proc.kill()
                child.proc.wait()
        return child.proc.returncode

    def stop_all(self) -> None:
        for c in reversed(self.children):
            self.stop(c)

    def __exit__(self, *exc) -> None:
        self.stop_all()


def rideblend_argv(*args: str) -> list[str]:
    """argv running a rideblend subcommand with this interpreter (works without the console script)."""
    return [sys.executable, "-m", "rideblend.cli", *args]


def wait_for(predicate, timeout_s: float, group: ProcessGroup, what: str, poll_s: float = 0.02) -> None:
    """Poll ``predicate`` until true; HilError if a child dies first or ``timeout_s`` passes."""
    t_end = time.monotonic() + timeout_s
    while not predicate():
        group.check()
        if time.monotonic() > t_end:
            raise HilError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(poll_s)
