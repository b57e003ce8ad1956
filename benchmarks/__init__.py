"""nmpc-bench: timing of nmpc_jax's RTI and SQP, batched throughput, compile times, and the
CasADi peers (HPIPM RTI, IPOPT) on the same problems.  ``python -m benchmarks --help``; the
results and how to reproduce them are in ``benchmarks/README.md``."""
