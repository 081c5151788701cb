"""Training: the jitted step (step.py), the loop (loop.py), losses, sharding over devices and
processes, the XLA:CPU memory options (host_memory.py) and the run's metrics log (run_log.py)."""
