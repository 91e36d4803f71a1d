"""The hourly cycle: telemetry becomes a plan, every hour, for every building.

:func:`~service.cycle.runner.run_cycle` does the database I/O around the pure agent of
:mod:`controller.agent`; :class:`~service.cycle.scheduler.HourlyScheduler` runs it every
hour inside ``bldgctl serve``.
"""
