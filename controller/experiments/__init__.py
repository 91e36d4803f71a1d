"""The paper's experiments as library code: pure functions that return results and draw
figures, with no printing and no command-line handling (``bldgctl experiment`` wraps them).

* :mod:`controller.experiments.sysid` — Fig. 1: online system identification of a
  simulated 2R1C house with known parameters (imitation, imitation + exploration, random
  seeds; unconstrained and bounded parameterisation);
* :mod:`controller.experiments.calibration` — Fig. 2: imitation against initial and online
  calibration of θ_cost under a perfect model, and the discomfort-price sweep.
"""
