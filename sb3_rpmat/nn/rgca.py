"""Decision-priority scorers: Role-Guided Cross-Attention (Eq 8-10) and PMAT's observation-only MLP.

RGCA queries the observation representations with the agents' role vectors::

    Q = G W_Q,  K = O_hat W_K,  V = O_hat W_V               (Eq 8)
    Att = softmax(Q K^T / sqrt(d_k)) V                       (Eq 9)
    S = sigmoid(MLP(Att + O_hat))                            (Eq 10)

so agent i's priority depends on what its role finds salient in the whole team's observations.
"""

from __future__ import annotations

import torch as th
from torch import nn

from sb3_rpmat.nn.attention import MultiHeadAttention
from sb3_rpmat.nn.encoder import mlp


class RGCA(nn.Module):
    """Role-Guided Cross-Attention scorer.

    :param role_dim: size of the role vectors ``g`` (the query input)
    :param n_embd: size of the observation representations
    :param n_head: attention heads
    """

    def __init__(self, role_dim: int, n_embd: int, n_head: int = 1) -> None:
        super().__init__()
        self.attn = MultiHeadAttention(role_dim, n_embd, n_embd, n_head)
        self.mlp = mlp(n_embd, 1, n_embd)

    def forward(self, roles: th.Tensor, o_hat: th.Tensor) -> th.Tensor:
        """:param roles: ``(batch, n_agents, role_dim)``; :param o_hat: ``(batch, n_agents, n_embd)``.

        :return: priority scores in (0, 1), ``(batch, n_agents)``
        """
        att = self.attn(roles, o_hat)  # Eq 8-9, (batch, n_agents, n_embd)
        return th.sigmoid(self.mlp(att + o_hat)).squeeze(-1)  # Eq 10


class ObservationScorer(nn.Module):
    """PMAT-style scores from the observation representations alone: ``sigmoid(MLP(o_hat))``."""

    def __init__(self, n_embd: int) -> None:
        super().__init__()
        self.mlp = mlp(n_embd, 1, n_embd)

    def forward(self, roles: th.Tensor | None, o_hat: th.Tensor) -> th.Tensor:
        return th.sigmoid(self.mlp(o_hat)).squeeze(-1)
