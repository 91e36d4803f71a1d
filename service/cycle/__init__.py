"""The hourly cycle: telemetry becomes a plan, every hour, for every building.

``storage`` reads an hour's inputs and writes its results, ``planning`` computes on them
with the pure agent of :mod:`controller.agent`, and ``scheduling`` runs it every hour
(:class:`~service.cycle.scheduling.scheduler.HourlyScheduler`).
"""
