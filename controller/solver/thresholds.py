"""Batch sizes at which the solver changes its method, in one place.

Each is read at call time (``thresholds.NAME``), so a test or a benchmark can move one with
``monkeypatch.setattr(thresholds, NAME, value)`` and every module sees the change. Where
each crossover lies on a given machine is measured by ``bench/mpc_vs_reference.py``.
"""

SMALL_BATCH = 16
"""Up to this batch size per-call overhead dominates the Newton step's linear algebra, and
the formulation with the fewest operations wins (:mod:`controller.solver.newton`)."""

NUMPY_MAX_BATCH = SMALL_BATCH
"""Up to this batch size (on the CPU) the iterations and the KKT backward run in NumPy
(:mod:`controller.solver.box_qp_numpy`); 0 sends every solve down the torch path."""

ZOH_FUSED_MAX_BATCH = SMALL_BATCH
"""Up to this many buildings (on the CPU) the discretisation is one fused autograd node
with a NumPy backward (:mod:`controller.model.zoh`)."""

SINGLE_THREAD_MAX_BATCH = 16
"""Up to this many buildings a solve runs with one intra-op thread
(:mod:`controller.solver.threads`)."""

DENSE_CHAIN_MAX_BATCH = 128
"""Below this batch size one dense batched kernel beats T small vector operations for the
state chain (:mod:`controller.solver.state_chain`)."""

SHRINK_MIN_BATCH = 64
"""From this working-set size on, converged buildings are dropped from the iterations
(:mod:`controller.solver.box_qp`)."""
