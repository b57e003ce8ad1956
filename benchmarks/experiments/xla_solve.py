"""python -m benchmarks.experiments.xla_solve ARGS: nmpc-bench with ``linalg.solve`` by XLA's
solver (cuSOLVER / cuBLAS on a GPU) instead of its Pallas kernel (the A/B of session 17)."""
import sys

from nmpc_jax import linalg

linalg._use_pallas = lambda: False
from benchmarks.cli import main  # noqa: E402

raise SystemExit(main(sys.argv[1:]))
