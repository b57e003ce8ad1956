"""nmpc_jax: the legged-locomotion NMPC of Rathod et al. (IEEE Access 2021) in JAX."""
