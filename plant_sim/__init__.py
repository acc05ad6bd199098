"""Plant simulator: the half-car, ISO 8608 roads, ISO 2631-1 comfort, L1500 inverters, the IMU.

It builds on the bus contract (``rideblend_dbc``) and nothing else of ours (never the firmware) but
``rideblend_native``, which decides at import whether its hot loop runs compiled (setup.py):

* :mod:`~plant_sim.vehicle` -- the paper's half-car, re-derived (state space, frequency responses,
  time response); :mod:`~plant_sim.discretize` -- its one exact discretisation;
* :mod:`~plant_sim.model` -- the simulator's body (rigid or unsprung wheels) with its IMU filter;
* :mod:`~plant_sim.body`, :mod:`~plant_sim.inverter`, :mod:`~plant_sim.plant` -- road response and
  forces per period, one L1500 inverter, all of it together (pure, one period per step);
* :mod:`~plant_sim.config` -- ``plant.toml``; :mod:`~plant_sim.process` -- the plant on a bus;
* :mod:`~plant_sim.iso8608`, :mod:`~plant_sim.iso2631` -- roads and comfort.
"""
import rideblend_native

# before any submodule: the compiled group runs only if it is true to its sources (else as Python)
rideblend_native.guard(__name__, __path__)
