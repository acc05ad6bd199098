"""rideblend's bus contract: the CAN database and what every node needs to talk on the bus.

On a car the controller and the inverters share only this: the frames, their protection and the
hardware they drive. So the firmware (``firmware_py``) and the plant simulator (``plant_sim``) both
build on this package and on nothing of each other; it imports nothing of ours but ``rideblend_native``,
which decides at import whether its codec runs compiled (setup.py).

* ``rideblend.dbc`` -- every frame, signal, range, cycle time, sender and value table;
* :mod:`rideblend_dbc.codec` -- pack/parse by signal name, E2E counter and CRC filled in one place,
  :meth:`~rideblend_dbc.codec.Codec.clip` to the DBC ranges, the frames a node may send;
* :mod:`rideblend_dbc.e2e` -- AUTOSAR E2E Profile 2: CRC-8H2F and the alive-counter check;
* :mod:`rideblend_dbc.enums` -- the DBC's value tables and fault bit fields as IntEnum/IntFlag;
* :mod:`rideblend_dbc.hardware` -- the motor behind the torque signals (``hardware.toml``);
* :mod:`rideblend_dbc.busconfig` -- which python-can bus a node opens;
* :mod:`rideblend_dbc.timing` -- fixed-step pacing on absolute deadlines, percentiles;
* :mod:`rideblend_dbc.config` -- the one reader and error format of every data file.
"""
from pathlib import Path

import rideblend_native

# before any submodule: the compiled group runs only if it is true to its sources (else as Python)
rideblend_native.guard(__name__, __path__)

#: Path of the DBC file that defines every frame on the bus.
DBC_PATH = Path(__file__).with_name("rideblend.dbc")
