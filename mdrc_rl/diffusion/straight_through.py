"""A clamp whose gradient is the identity (BPDA, Athalye et al. 2018, sec. 4.1).

The recovery clamps twice: the sampler bounds every x_0 estimate, and counts are cut at 0.
A clamp's true gradient is 0 wherever it bites, so an attacker differentiating the
recovery would see no signal exactly where the defense is active. Backward Pass
Differentiable Approximation replaces such a step by the identity on the backward pass
only: the forward is the clamp itself, bit for bit, so a differentiable run returns the
same values as a plain one.

Examples:
    >>> import torch
    >>> x = torch.tensor([-2.0, 0.5, 3.0], requires_grad=True)
    >>> y = straight_through_clamp(x, -1.0, 1.0)
    >>> y.tolist()
    [-1.0, 0.5, 1.0]
    >>> y.sum().backward(); x.grad.tolist()
    [1.0, 1.0, 1.0]
"""

from __future__ import annotations

import torch


class _StraightThroughClamp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, low, high):
        return x.clamp(low, high)

    @staticmethod
    def backward(ctx, grad):
        return grad, None, None


def straight_through_clamp(x: torch.Tensor, low=None, high=None) -> torch.Tensor:
    """``x.clamp(low, high)`` forward, identity backward; bounds are numbers, tensors or None."""
    return _StraightThroughClamp.apply(x, low, high)


def clamp(x: torch.Tensor, low=None, high=None, straight_through: bool = False) -> torch.Tensor:
    """``x.clamp(low, high)``; with ``straight_through``, its gradient is the identity."""
    return straight_through_clamp(x, low, high) if straight_through else x.clamp(low, high)
