"""Shared builders and fixtures of the test modules; no test module imports another.

``api`` (request helpers), ``database`` (back-ends, schemas, raw rows), ``cycle`` (the
simulated house's telemetry, fast settings, a fitted database), ``faults`` (fault
scenarios through the cycle), ``mpc`` (random MPC cases), ``dashboard`` (a demo-like
database), ``bad_input`` (bodies and checks of the bad-input tests), ``homeassistant``
(the shipped package read as Home Assistant reads it). ``tests/conftest.py`` stays the
entry of the shared fixtures.
"""
