"""The safety layer, split by concern; everything here is pure (no I/O, clock or logging).

* :mod:`~firmware_py.safety.rx` -- receive checks, one table row per source (panda's RxCheck):
  E2E CRC, alive counter, timeout, and which fault bit each sets;
* :mod:`~firmware_py.safety.monitor` -- what the sources say (plausibility), the fault bits and the
  INIT/STANDBY/ACTIVE/DEGRADED/FAULT state machine;
* :mod:`~firmware_py.safety.limiter` -- torque limits (peak, thermal I^2t, available torque, rate)
  on one axle, and the exact mirror F_xr = -F_xf;
* :mod:`~firmware_py.safety.torque_check` -- does each inverter apply what was requested of it;
* :mod:`~firmware_py.safety.transmit` -- the transmit allow-list, derived from the DBC's senders.

Every window and timeout is a duration on the monotonic clock (``now_ns``), never a cycle count.
"""
from firmware_py.safety.limiter import TorqueLimiter, is_mirrored, mirror
from firmware_py.safety.monitor import DEGRADING, Monitor
from firmware_py.safety.rx import Diagnostics, RxCheck, RxState, rx_checks
from firmware_py.safety.torque_check import TorqueHistory, torque_plausible
from firmware_py.safety.transmit import ALLOWED_TX_IDS, tx_allowed

__all__ = ["ALLOWED_TX_IDS", "DEGRADING", "Diagnostics", "Monitor", "RxCheck", "RxState", "TorqueHistory", "TorqueLimiter",
           "is_mirrored", "mirror", "rx_checks", "torque_plausible", "tx_allowed"]
