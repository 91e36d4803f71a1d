"""The operator dashboard: static pages under ``static/`` and the read-only data behind them.

The pages are plain HTML, CSS and ES modules (no build step); charts use the vendored
uPlot in ``static/vendor/``. The JSON they read comes from
:mod:`service.api.routers.dashboard`, built by the modules here from the repositories.
"""

from pathlib import Path

STATIC_DIR = Path(__file__).resolve().parent / "static"
