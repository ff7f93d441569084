"""Optimisers that torch does not ship."""

from agents.optim.scg import SCGResult, autograd_value_and_grad, default_sigma0, scg

__all__ = ["SCGResult", "autograd_value_and_grad", "default_sigma0", "scg"]
