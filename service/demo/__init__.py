"""The embedded demo: a simulated house behind a virtual gateway, driven through the API.

* :mod:`service.demo.house` — the true house (``controller.sim.simulator``) stepped 5 minutes
  at a time on the epoch-seconds clock of the service, with a record for KPIs;
* :mod:`service.demo.gateway_loop` — the virtual gateway: posts telemetry and forecasts,
  reads ``/action`` and applies it (planned powers, or a local thermostat on fallback);
* :mod:`service.demo.transport` — an in-process ``httpx.Client`` over the ASGI app;
* :mod:`service.demo.setup` — the demo building, its keys and its simulated history;
* :mod:`service.demo.run` — ``bldgctl serve --demo``.

The same gateway loop serves the demo, the closed-loop API test and ``bench/closed_loop.py``.
"""
