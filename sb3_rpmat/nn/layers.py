"""Small layer stacks of the encoder and decoder, each with its folded form for incremental decoding.

A module's ``folded()`` returns its weights as plain tensors (with what its activation and
normalisation need), so that :mod:`sb3_rpmat.nn.incremental` can run it through
``torch.nn.functional`` without module dispatch and without reaching into the module. Both
classes are ``nn.Sequential`` subclasses with the same children as before, so parameter names
(``mlp.0.weight``, ...) and checkpoints are unchanged, and :func:`sb3_rpmat.nn.init.mat_init_`
sees the same Linear -> activation pairs.
"""

from __future__ import annotations

from typing import NamedTuple, cast

import torch as th
import torch.nn.functional as F
from torch import nn

#: ``F.layer_norm``'s arguments after the input: normalized shape, weight, bias, eps
NormArgs = tuple


def layer_norm_args(ln: nn.LayerNorm) -> NormArgs:
    """A LayerNorm's ``F.layer_norm`` arguments after the input."""
    return ln.normalized_shape, ln.weight, ln.bias, ln.eps


class FoldedMLP(NamedTuple):
    """``Linear -> GELU -> Linear`` as tensors: ``F.linear(F.gelu(F.linear(x, *first), approximate), *second)``."""

    first: tuple[th.Tensor, th.Tensor]
    approximate: str
    second: tuple[th.Tensor, th.Tensor]

    def __call__(self, x: th.Tensor) -> th.Tensor:
        return F.linear(F.gelu(F.linear(x, *self.first), approximate=self.approximate), *self.second)


class MLP(nn.Sequential):
    """Linear -> GELU -> Linear."""

    def __init__(self, in_dim: int, out_dim: int, hidden: int) -> None:
        super().__init__(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, out_dim))

    def folded(self) -> FoldedMLP:
        first, act, second = (cast(nn.Linear, self[0]), cast(nn.GELU, self[1]), cast(nn.Linear, self[2]))
        return FoldedMLP((first.weight, first.bias), act.approximate, (second.weight, second.bias))


def mlp(in_dim: int, out_dim: int, hidden: int) -> MLP:
    """Linear -> GELU -> Linear."""
    return MLP(in_dim, out_dim, hidden)


class FoldedGELULayer(NamedTuple):
    """``Linear -> GELU (-> LayerNorm)`` as tensors."""

    weight: th.Tensor  # (out, in)
    bias: th.Tensor | None
    approximate: str
    norm: NormArgs | None

    def activate(self, pre: th.Tensor) -> th.Tensor:
        """GELU, then the LayerNorm if any, of pre-activations ``pre``."""
        x = F.gelu(pre, approximate=self.approximate)
        return x if self.norm is None else F.layer_norm(x, *self.norm)

    def __call__(self, x: th.Tensor) -> th.Tensor:
        return self.activate(F.linear(x, self.weight, self.bias))


class GELULayer(nn.Sequential):
    """Linear -> GELU, with a LayerNorm after when ``norm`` (the decoder's token embedding and head).

    :param bias: the linear layer's bias
    :param norm: a LayerNorm after the activation
    """

    def __init__(self, in_dim: int, out_dim: int, bias: bool = True, norm: bool = False) -> None:
        layers: list[nn.Module] = [nn.Linear(in_dim, out_dim, bias=bias), nn.GELU()]
        if norm:
            layers.append(nn.LayerNorm(out_dim))
        super().__init__(*layers)

    def folded(self) -> FoldedGELULayer:
        linear, act = cast(nn.Linear, self[0]), cast(nn.GELU, self[1])
        norm = layer_norm_args(cast(nn.LayerNorm, self[2])) if len(self) > 2 else None
        return FoldedGELULayer(linear.weight, linear.bias, act.approximate, norm)
