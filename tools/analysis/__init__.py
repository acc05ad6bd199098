"""rideblend's analysis: the computations the CLI and the tests call, compute only (no printing, no
plotting, no files, no bus).

It stands on the firmware (``firmware_py``) and the plant (``plant_sim``) and is used by the CLI
(``rideblend``), never the other way round:

* :mod:`~rideblend_analysis.study` -- the seed paper's frequency-domain study (Tables 3-9);
* :mod:`~rideblend_analysis.prediction` -- the closed loop through the HIL chain (IMU filter, loop
  delay, motor lag), on the paper's model and on the plant simulator's own;
* :mod:`~rideblend_analysis.sil` -- software in the loop: the firmware core and the plant in one
  process;
* :mod:`~rideblend_analysis.estimator_table` -- the road estimator's band-pass and reference table;
* :mod:`~rideblend_analysis.limits` -- the motor's limits as axle forces.
"""
import rideblend_native

# before any submodule: the compiled group runs only if it is true to its sources (else as Python)
rideblend_native.guard(__name__, __path__)
