"""Independent CasADi implementations of the same NLP, for verification and benchmarks.

``casadi_nlp``: the NLP (1) built from the paper's equations, and IPOPT on it.
``casadi_rti``: a real-time iteration on that model, its Gauss-Newton QP solved by CasADi's
``hpipm`` conic plugin.

Both need CasADi (``pip install casadi``; it is in the ``dev`` extra); nothing here is imported
by ``import nmpc_jax``.
"""
