"""Ride-blending controller firmware: a pure step core inside a thin I/O shell.

It builds on the bus contract (``rideblend_dbc``) and nothing else of ours but ``rideblend_native``, which
decides at import whether its hot loop runs compiled (setup.py):

* :mod:`~firmware_py.core` -- ``step(state, inputs, now_ns) -> (state, outputs)``, no I/O;
* :mod:`~firmware_py.laws` -- the control laws (p, skyhook, filter, preview): F_xf from the IMU;
* :mod:`~firmware_py.safety` -- receive checks, monitor and state machine, torque limiter, transmit
  allow-list;
* :mod:`~firmware_py.estimator`, :mod:`~firmware_py.gain`, :mod:`~firmware_py.lookup` -- the road
  estimate, the gain schedule, table look-up;
* :mod:`~firmware_py.filters` -- cascaded biquads and a slew limit in time (shared by the laws, the
  estimator and the gain schedule);
* :mod:`~firmware_py.calibration` -- every tunable, from ``calibration.toml``, validated at load;
* :mod:`~firmware_py.frames` -- frames to Inputs, Outputs to frames;
* :mod:`~firmware_py.runner` -- the shell: the loops on a python-can bus, zero torque on every exit.
"""
import rideblend_native

# before any submodule: the compiled group runs only if it is true to its sources (else as Python)
rideblend_native.guard(__name__, __path__)
