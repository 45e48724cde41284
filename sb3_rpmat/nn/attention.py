"""Multi-head attention with an optional causal mask (incremental decoding: :mod:`sb3_rpmat.nn.incremental`)."""

from __future__ import annotations

import torch as th
import torch.nn.functional as F
from torch import nn


class MultiHeadAttention(nn.Module):
    """Scaled dot-product attention (Eq 9) with separate query and key/value inputs.

    :param query_dim: size of the query input
    :param kv_dim: size of the key/value input
    :param n_embd: model width (split across heads)
    :param n_head: number of heads
    """

    def __init__(self, query_dim: int, kv_dim: int, n_embd: int, n_head: int) -> None:
        super().__init__()
        if n_embd % n_head:
            raise ValueError(f"n_embd={n_embd} must be divisible by n_head={n_head}")
        self.n_head = n_head
        self.head_dim = n_embd // n_head
        self.query = nn.Linear(query_dim, n_embd)
        self.key_value = nn.Linear(kv_dim, 2 * n_embd)
        self.proj = nn.Linear(n_embd, n_embd)

    def _heads(self, x: th.Tensor) -> th.Tensor:
        # (batch, length, n_embd) -> (batch, n_head, length, head_dim)
        b, length, _ = x.shape
        return x.view(b, length, self.n_head, self.head_dim).transpose(1, 2)

    def _merge(self, x: th.Tensor) -> th.Tensor:
        b, _, length, _ = x.shape
        return self.proj(x.transpose(1, 2).reshape(b, length, self.n_head * self.head_dim))

    def project_queries(self, query_in: th.Tensor) -> th.Tensor:
        """Queries for every position at once: ``(batch, length, query_dim)`` -> heads."""
        return self._heads(self.query(query_in))

    def forward(self, query_in: th.Tensor, kv_in: th.Tensor, causal: bool = False) -> th.Tensor:
        """:param query_in: ``(batch, Lq, query_dim)``; :param kv_in: ``(batch, Lk, kv_dim)``.

        :return: ``(batch, Lq, n_embd)``
        """
        q = self.project_queries(query_in)
        k, v = self._split_kv(kv_in)
        out = F.scaled_dot_product_attention(q, k, v, is_causal=causal)
        return self._merge(out)

    def _split_kv(self, kv_in: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        k, v = self.key_value(kv_in).chunk(2, dim=-1)
        return self._heads(k), self._heads(v)
