"""Running normalisation of value targets (MAT's ValueNorm), kept in the policy's state dict."""

from __future__ import annotations

import torch as th
from torch import nn


class ValueNormalizer(nn.Module):
    """Running mean / variance of the value targets.

    The value head predicts normalised values; :meth:`denormalize` turns them into returns. The
    statistics are buffers, so they are saved with the policy and ``PPO.load`` restores them.
    Until :meth:`update` is called they are the identity (mean 0, variance 1).

    :param epsilon: variance floor
    """

    mean: th.Tensor
    var: th.Tensor
    count: th.Tensor

    def __init__(self, epsilon: float = 1e-5) -> None:
        super().__init__()
        self.epsilon = epsilon
        self.register_buffer("mean", th.zeros(()))
        self.register_buffer("var", th.ones(()))
        self.register_buffer("count", th.zeros(()))

    @th.no_grad()
    def update(self, targets: th.Tensor) -> None:
        """Merge the mean/variance of ``targets`` (any shape) into the running statistics."""
        batch_mean = targets.mean()
        batch_var = targets.var(unbiased=False)
        n = float(targets.numel())
        total = self.count + n
        delta = batch_mean - self.mean
        self.mean += delta * n / total
        self.var = (self.var * self.count + batch_var * n + delta.pow(2) * self.count * n / total) / total
        self.count = total

    def stats(self) -> tuple[th.Tensor, th.Tensor]:
        """A copy of the current ``(mean, var)``, for :meth:`normalize` after later updates."""
        return self.mean.clone(), self.var.clone()

    def normalize(self, x: th.Tensor, mean: th.Tensor | None = None, var: th.Tensor | None = None) -> th.Tensor:
        """``(x - mean) / std`` with the running statistics, or with given ones (see :meth:`stats`)."""
        mean = self.mean if mean is None else mean
        var = self.var if var is None else var
        return (x - mean) / th.sqrt(var + self.epsilon)

    def denormalize(self, x: th.Tensor) -> th.Tensor:
        return x * th.sqrt(self.var + self.epsilon) + self.mean
