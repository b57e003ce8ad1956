"""Structured QP solver: Riccati recursion + Mehrotra interior point for the OCP QP (20)."""

from nmpc_jax.qp.ipm import IPMOptions, solve_qp
from nmpc_jax.qp.types import OCPQP, QPIterate, QPSolution

__all__ = ["IPMOptions", "OCPQP", "QPIterate", "QPSolution", "solve_qp"]
