"""What every part of the service shares: settings, clocks, time and units at the edge,
typed errors and the metrics registry. It imports neither the API nor the cycle."""
