"""Optimisers that torch does not ship."""

from agents.optim.scg import SCG, SCGResult, autograd_value_and_grad, default_sigma0, scg

__all__ = ["SCG", "SCGResult", "autograd_value_and_grad", "default_sigma0", "scg"]
