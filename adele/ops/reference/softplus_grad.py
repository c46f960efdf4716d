"""Reference of :func:`adele.ops.softplus_grad.softplus_grad`: torch's own ``aten.softplus_backward`` (tests).

``g * sigmoid(beta h)`` (``g`` where ``beta h > threshold``), any dtype and shape, differentiable any number of
times; the tests compare the Warp kernel and its one-kernel double backward against it in float64.
"""

from __future__ import annotations

import torch


def softplus_grad_ref(g: torch.Tensor, h: torch.Tensor, beta: float, threshold: float = 20.0) -> torch.Tensor:
    """torch's own op (any dtype, differentiable any number of times): the reference."""
    return torch.ops.aten.softplus_backward(g, h, beta, threshold)
