"""The MAT encoder: observation representations and per-agent values (Eq 3).

Each agent's observation is embedded, then ``n_block`` unmasked self-attention blocks mix
information across agents (no positional encoding: agents are a set; identity comes from the
one-hot id the joint env appends). The outputs ``o_hat`` feed RGCA and the decoder, and a value
head gives ``V(o_hat_i)`` for every agent, which plays the centralized critic.
"""

from __future__ import annotations

import torch as th
from torch import nn

from sb3_rpmat.nn.attention import MultiHeadAttention
from sb3_rpmat.nn.layers import mlp

__all__ = ["EncoderBlock", "MATEncoder", "mlp"]  # mlp: imported from here by the role encoder and RGCA


class EncoderBlock(nn.Module):
    """Post-LayerNorm self-attention block: ``x = ln1(x + attn(x)); x = ln2(x + mlp(x))``."""

    def __init__(self, n_embd: int, n_head: int) -> None:
        super().__init__()
        self.attn = MultiHeadAttention(n_embd, n_embd, n_embd, n_head)
        self.ln1 = nn.LayerNorm(n_embd)
        self.mlp = mlp(n_embd, n_embd, n_embd)
        self.ln2 = nn.LayerNorm(n_embd)

    def forward(self, x: th.Tensor) -> th.Tensor:
        x = self.ln1(x + self.attn(x, x))
        return self.ln2(x + self.mlp(x))


class MATEncoder(nn.Module):
    """Observation encoder and per-agent value head.

    :param obs_dim: per-agent observation size (with the agent id)
    :param n_embd: model width
    :param n_head: attention heads
    :param n_block: number of self-attention blocks
    """

    def __init__(self, obs_dim: int, n_embd: int = 64, n_head: int = 1, n_block: int = 1) -> None:
        super().__init__()
        self.embed = nn.Sequential(
            nn.LayerNorm(obs_dim), nn.Linear(obs_dim, n_embd), nn.GELU(), nn.LayerNorm(n_embd)
        )
        self.blocks = nn.ModuleList(EncoderBlock(n_embd, n_head) for _ in range(n_block))
        self.value_head = nn.Sequential(
            nn.Linear(n_embd, n_embd), nn.GELU(), nn.LayerNorm(n_embd), nn.Linear(n_embd, 1)
        )

    def forward(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """:param obs: ``(batch, n_agents, obs_dim)``.

        :return: ``o_hat`` ``(batch, n_agents, n_embd)`` and values ``(batch, n_agents)``
        """
        x = self.embed(obs)
        for block in self.blocks:
            x = block(x)
        return x, self.value_head(x).squeeze(-1)
