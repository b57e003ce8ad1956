from nmpc_jax.sweep.cli import main

main()
