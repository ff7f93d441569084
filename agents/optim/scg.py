"""Scaled conjugate gradient (Moller 1993) for many independent problems at once.

Every problem in a batch (one per element of the leading ``batch_ndim`` dimensions of the
parameters: seeds x members, say) keeps its own scale, success flag, restart counter and search
direction; the arithmetic for all of them runs in one set of tensor operations.

Two scale-update rules are offered (see ``docs/scg.md``):

* ``"nabney"`` -- NETLAB's ``scg.m``, which Anderson's and the paper's authors' code follow: the
  scale is multiplied by 4 (capped) when the comparison ratio is below 0.25 and halved (floored)
  above 0.75.
* ``"moller"`` -- Moller's original: raised by ``delta * (1 - Delta) / |p|^2`` below 0.25 and
  divided by 4 above 0.75.

Both restart the search direction at the steepest descent every N (number of weights)
successful steps, and whenever the direction stops being a descent direction.

The Hessian-vector product along the search direction is the usual finite difference of two
gradients, at ``w`` and at ``w + sigma * p`` with ``sigma = sigma0 / |p|``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["SCG", "SCGResult", "scg", "autograd_value_and_grad", "default_sigma0"]

ValueAndGrad = Callable[..., tuple[Tensor, list[Tensor]]]

_RULES = ("nabney", "moller")


@dataclass
class SCGResult:
    """What :func:`scg` returns."""

    params: list[Tensor]
    """The minimised parameters (new tensors, shaped like the inputs)."""
    loss: Tensor
    """The loss of every problem at ``params`` (batch shape)."""
    initial_loss: Tensor
    """The loss of every problem at the starting parameters (batch shape)."""
    iterations: Tensor
    """How many iterations each problem ran before it stopped (batch shape, int64)."""
    converged: Tensor
    """Whether each problem stopped early: zero gradient or a vanishing search direction."""


def autograd_value_and_grad(loss_fn: Callable[..., Tensor]) -> ValueAndGrad:
    """Turn ``loss_fn(*params) -> loss[batch]`` into a function returning the loss and gradients.

    The problems in a batch are independent, so the gradient of the summed loss with respect to
    each parameter holds, element by element, every problem's own gradient.
    """

    def value_and_grad(*params: Tensor) -> tuple[Tensor, list[Tensor]]:
        with torch.enable_grad():
            leaves = [p.detach().requires_grad_(True) for p in params]
            loss = loss_fn(*leaves)
            grads = torch.autograd.grad(loss.sum(), leaves, allow_unused=True)
        grads = [torch.zeros_like(p) if g is None else g for p, g in zip(params, grads)]
        return loss.detach(), grads

    return value_and_grad


class _Flattener:
    """Maps a list of ``[*batch, ...]`` tensors to one ``[*batch, P]`` tensor and back."""

    def __init__(self, params: Sequence[Tensor], batch_ndim: int):
        self.batch_shape = params[0].shape[:batch_ndim]
        for p in params:
            if p.shape[:batch_ndim] != self.batch_shape:
                raise ValueError(
                    f"every parameter must share the batch shape {tuple(self.batch_shape)}; "
                    f"got {tuple(p.shape)}"
                )
        self.shapes = [p.shape[batch_ndim:] for p in params]
        self.sizes = [s.numel() for s in self.shapes]

    def flatten(self, tensors: Sequence[Tensor]) -> Tensor:
        return torch.cat(
            [t.reshape((*self.batch_shape, n)) for t, n in zip(tensors, self.sizes)], dim=-1
        )

    def unflatten(self, flat: Tensor) -> list[Tensor]:
        parts = torch.split(flat, self.sizes, dim=-1)
        return [p.reshape((*self.batch_shape, *s)) for p, s in zip(parts, self.shapes)]


def default_sigma0(dtype: torch.dtype) -> float:
    """The finite-difference step :func:`scg` uses for ``dtype`` when none is given."""
    return 1e-6 if dtype == torch.float64 else 1e-3


def _dot(a: Tensor, b: Tensor) -> Tensor:
    return (a * b).sum(-1)


def scg(
    loss_fn: Callable[..., Tensor] | None,
    params: Sequence[Tensor],
    *,
    iterations: int,
    batch_ndim: int = 0,
    rule: str = "nabney",
    sigma0: float | None = None,
    lambda0: float = 1e-6,
    lambda_min: float = 1e-15,
    lambda_max: float = 1e20,
    value_and_grad: ValueAndGrad | None = None,
) -> SCGResult:
    """Minimise ``loss_fn`` by scaled conjugate gradient, independently for every batch element.

    Args:
        loss_fn: ``loss_fn(*params) -> Tensor`` of the batch shape; differentiated by autograd
            unless ``value_and_grad`` is given (then it may be ``None``).
        params: tensors sharing the leading ``batch_ndim`` dimensions; not modified.
        iterations: the number of SCG iterations (each costs about two gradient evaluations).
        batch_ndim: how many leading dimensions index independent problems.
        rule: ``"nabney"`` (NETLAB) or ``"moller"`` (Moller's original scale update).
        sigma0: length of the finite-difference step for the curvature estimate. ``None``
            picks it by dtype: 1e-6 in float64 (Moller's and NETLAB's value), 1e-3 in lower
            precision, where a 1e-6 step is lost in rounding (docs/scg.md has the measurement).
        lambda0: initial scale (NETLAB's beta).
        lambda_min, lambda_max: bounds on the scale under the ``"nabney"`` rule.
        value_and_grad: optional ``f(*params) -> (loss, grads)``, e.g. a hand-written gradient.

    Returns:
        An :class:`SCGResult`.
    """
    if rule not in _RULES:
        raise ValueError(f"unknown SCG rule {rule!r}; choose one of {', '.join(_RULES)}")
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    if not params:
        raise ValueError("scg needs at least one parameter tensor")
    if value_and_grad is None:
        if loss_fn is None:
            raise ValueError("give loss_fn or value_and_grad")
        value_and_grad = autograd_value_and_grad(loss_fn)

    shape = _Flattener(params, batch_ndim)

    def evaluate(flat: Tensor) -> tuple[Tensor, Tensor]:
        loss, grads = value_and_grad(*shape.unflatten(flat))
        return loss.detach(), shape.flatten([g.detach() for g in grads])

    x = shape.flatten([p.detach() for p in params]).clone()
    dtype, device = x.dtype, x.device
    if sigma0 is None:
        sigma0 = default_sigma0(dtype)
    n_weights = x.shape[-1]
    tiny = torch.finfo(dtype).tiny
    # NETLAB's absolute threshold on |p|^2 (double-precision eps), whatever the dtype.
    eps = 2.220446049250313e-16

    f_old, g_new = evaluate(x)
    f_start = f_old.clone()
    g_old = g_new.clone()
    d = -g_new
    batch = f_old.shape
    scale = torch.full(batch, lambda0, dtype=dtype, device=device)
    success = torch.ones(batch, dtype=torch.bool, device=device)
    n_success = torch.zeros(batch, dtype=torch.long, device=device)
    done = _dot(g_new, g_new) == 0
    ran = torch.zeros(batch, dtype=torch.long, device=device)
    mu = torch.zeros(batch, dtype=dtype, device=device)
    kappa = torch.ones(batch, dtype=dtype, device=device)
    theta = torch.zeros(batch, dtype=dtype, device=device)

    for _ in range(iterations):
        if bool(done.all()):
            break
        active = ~done
        ran += active.long()

        # Curvature along d, recomputed only after a successful step (else kept from before).
        mu_s = _dot(d, g_new)
        not_descent = mu_s >= 0
        d = torch.where(not_descent.unsqueeze(-1), -g_new, d)
        mu_s = torch.where(not_descent, _dot(d, g_new), mu_s)
        kappa_s = _dot(d, d)
        # A vanishing direction means the problem has converged: freeze it.
        vanished = success & active & (kappa_s < eps)
        done = done | vanished
        active = ~done
        step_ok = success & active
        safe_kappa = torch.where(step_ok, kappa_s, torch.ones_like(kappa_s))
        sigma = torch.where(step_ok, sigma0 / safe_kappa.sqrt(), torch.zeros_like(kappa_s))
        _, g_plus = evaluate(x + sigma.unsqueeze(-1) * d)
        theta_s = _dot(d, g_plus - g_new) / torch.where(step_ok, sigma, torch.ones_like(sigma))
        mu = torch.where(step_ok, mu_s, mu)
        kappa = torch.where(step_ok, safe_kappa, kappa)
        theta = torch.where(step_ok, theta_s, theta)

        # Make the scaled curvature positive.
        delta = theta + scale * kappa
        indefinite = delta <= 0
        if rule == "nabney":
            raised = scale - theta / kappa
        else:
            raised = -2 * theta / kappa
        scale = torch.where(indefinite & active, raised, scale)
        delta = torch.where(indefinite, theta + scale * kappa, delta)

        # Step and comparison ratio.
        safe_delta = torch.where(active & (delta > 0), delta, torch.ones_like(delta))
        alpha = torch.where(active, -mu / safe_delta, torch.zeros_like(mu))
        x_new = x + alpha.unsqueeze(-1) * d
        f_new, g_at_new = evaluate(x_new)
        denom = alpha * mu
        ratio = 2 * (f_new - f_old) / torch.where(denom != 0, denom, torch.full_like(denom, -tiny))
        ratio = torch.where(torch.isfinite(ratio), ratio, torch.full_like(ratio, -1.0))
        success = active & (ratio >= 0)

        # Accept the successful steps.
        keep = success.unsqueeze(-1)
        x = torch.where(keep, x_new, x)
        f_old = torch.where(success, f_new, f_old)
        g_old = torch.where(keep, g_new, g_old)
        g_new = torch.where(keep, g_at_new, g_new)
        n_success = n_success + success.long()
        done = done | (success & (_dot(g_new, g_new) == 0))

        # Adjust the scale.
        low, high = ratio < 0.25, ratio > 0.75
        if rule == "nabney":
            scale = torch.where(active & low, (4 * scale).clamp(max=lambda_max), scale)
            scale = torch.where(active & high, (0.5 * scale).clamp(min=lambda_min), scale)
        else:
            scale = torch.where(active & high, scale / 4, scale)
            raised = (scale + delta * (1 - ratio) / kappa).clamp(max=lambda_max)
            scale = torch.where(active & low, raised, scale)

        # New search direction: restart every n_weights successes, else Polak-Ribiere-like.
        restart = success & (n_success >= n_weights)
        n_success = torch.where(restart, torch.zeros_like(n_success), n_success)
        safe_mu = torch.where(mu != 0, mu, torch.ones_like(mu))
        gamma = _dot(g_old - g_new, g_new) / safe_mu
        conjugate = gamma.unsqueeze(-1) * d - g_new
        d = torch.where(restart.unsqueeze(-1), -g_new, torch.where(keep, conjugate, d))

    return SCGResult(
        params=shape.unflatten(x),
        loss=f_old,
        initial_loss=f_start,
        iterations=ran,
        converged=done,
    )


@dataclass(frozen=True)
class SCG:
    """An SCG optimiser with fixed settings: ``SCG(iterations=20)(params, value_and_grad)``.

    Each call is a fresh minimisation from ``params`` (no state is kept between calls), as a
    learner's replay wants; it is :func:`scg` with these settings.
    """

    iterations: int
    """SCG iterations per call."""
    rule: str = "nabney"
    """Scale-update rule, ``"nabney"`` or ``"moller"``."""
    batch_ndim: int = 0
    """Leading dimensions of the parameters that index independent problems."""
    sigma0: float | None = None
    """Finite-difference step (``None``: :func:`default_sigma0` of the dtype)."""

    def __post_init__(self) -> None:
        if self.rule not in _RULES:
            raise ValueError(f"unknown SCG rule {self.rule!r}; choose one of {', '.join(_RULES)}")
        if self.iterations < 0:
            raise ValueError(f"iterations must be >= 0, got {self.iterations}")

    def __call__(self, params: Sequence[Tensor], value_and_grad: ValueAndGrad) -> SCGResult:
        """Minimise from ``params``; ``value_and_grad(*params) -> (loss, grads)``."""
        return scg(None, params, iterations=self.iterations, batch_ndim=self.batch_ndim,
                   rule=self.rule, sigma0=self.sigma0, value_and_grad=value_and_grad)
