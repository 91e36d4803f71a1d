"""The cycle's database I/O: the inputs of an hour (one read transaction), late samples
folded into hourly rows, and the one write transaction of its results."""
