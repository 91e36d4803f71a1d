"""When and where the cycle runs: the hourly scheduler, leadership across processes, the
fleet's hour in chunks, the child process and the cycle's metrics."""
