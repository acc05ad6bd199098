"""The HIL's child-process helpers (rideblend.hil.processes) on their own, without a HIL run."""
from __future__ import annotations

import subprocess
import sys

import pytest

from rideblend.hil import processes

#: A child that prints the parent-death signal the kernel holds for it (prctl PR_GET_PDEATHSIG = 2).
_PRINT_PDEATHSIG = (
    "import ctypes; v = ctypes.c_int(-1); "
    "ctypes.CDLL(None, use_errno=True).prctl(2, ctypes.byref(v)); print(v.value)"
)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_child_started_with_die_with_parent_holds_sigterm_as_its_parent_death_signal():
    """The setting survives exec, so the child itself can read it. Without the call (``preexec_fn=
    die_with_parent``, the factory instead of its function) the child would print 0: no signal, an orphan."""
    out = subprocess.run([sys.executable, "-c", _PRINT_PDEATHSIG], capture_output=True, text=True, check=True,
                         preexec_fn=processes.die_with_parent())
    assert out.stdout.strip() == "15"  # SIGTERM
    plain = subprocess.run([sys.executable, "-c", _PRINT_PDEATHSIG], capture_output=True, text=True, check=True)
    assert plain.stdout.strip() == "0"  # the control: nothing set by default
