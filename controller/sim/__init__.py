"""Simulation: the true house, weather, tariffs, overrides, closed-loop runs, the PI
thermostat, the LP oracle, the simulated controllers and their plots.

No library layer (model, solver, mpc, learning, agent) imports this package; it sits on
its own branch above the agent. Import its modules directly (``controller.sim.simulator``).
"""
