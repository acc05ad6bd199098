"""The live view beside a HIL run: the command that attaches one, or (``rideblend hil --view``) a view
started as one more child of the run, stopped with it.

The view child runs niced and, where the machine has a CPU the run's children are not pinned to, on
that CPU only, so it takes no time from the loop (the plant and controller hand the loop over on
one core); it is a display, so it never holds the run up: the run does not wait for it to start,
and a dead view fails nothing but itself (it is not watched by the run).
"""
from __future__ import annotations

import re
import shlex
import sys
import threading
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rideblend.hil.processes import Child, ProcessGroup

#: The view child's niceness: the recorder's, below the loop's processes.
VIEW_NICE = 10

_URL = re.compile(r"http://127\.0\.0\.1:\d+/")


def attach_argv(interface: str, channel: str | None) -> list[str]:
    """``rideblend view`` arguments that attach to this bus."""
    return ["view", "-i", interface] + (["-c", channel] if channel else [])


def attach_view(view: bool, progress: bool, run_cpus: set[int] | None, group: "ProcessGroup",
                interface: str, channel: str | None) -> None:
    """With ``view``: start the view as a child of ``group`` on the run's bus and print its URL on stderr
    once it serves (from a thread: the run does not wait for the view to start); else print the command
    that attaches one (when ``progress``)."""
    from rideblend.hil.processes import STARTUP_TIMEOUT_S, cpus_beside, rideblend_argv  # rideblend.hil imports this module

    args = attach_argv(interface, channel)
    if not view:
        if progress:
            print(f"live view: rideblend {shlex.join(args)}", file=sys.stderr, flush=True)
        return
    # niced only once it serves (as the recorder: a Python start-up niced beside busy processes is slow)
    child = group.start("view", rideblend_argv(*args, "--no-browser", "--port", "0"), cpus=cpus_beside(run_cpus))
    child.expected_exit = True  # a display: its end fails nothing
    threading.Thread(target=_announce, args=(child, STARTUP_TIMEOUT_S), name="rideblend-view-url",
                     daemon=True).start()


def _announce(child: "Child", timeout_s: float, poll_s: float = 0.05) -> None:
    """Print the view child's URL once it has printed it (or why it did not start), and nice it then."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        found = _URL.search(child.text("stdout"))
        if found is not None:
            from rideblend.hil.processes import renice_below_us

            renice_below_us(child.proc.pid, VIEW_NICE)  # relative to ours, as the recorder's
            print(f"live view: {found.group(0)}", file=sys.stderr, flush=True)
            return
        if child.proc.poll() is not None:
            break
        time.sleep(poll_s)
    tail = " | ".join(child.text().strip().splitlines()[-2:]) or "no output"
    print(f"live view: did not start ({tail})", file=sys.stderr, flush=True)
