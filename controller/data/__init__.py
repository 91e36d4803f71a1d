"""Data files shipped with the controller library (the example house)."""
