"""Multi-head attention with an optional causal mask and an incremental key/value cache."""

from __future__ import annotations

import torch as th
import torch.nn.functional as F
from torch import nn


class KVCache:
    """Preallocated keys and values of one attention layer during incremental decoding.

    Keys and values share one buffer ``(batch, 2, n_head, max_len, head_dim)`` so that a new
    position is stored with a single copy (decoding is bound by the number of tensor operations
    per position, not by arithmetic, at MAT's sizes).

    :param batch: batch size
    :param n_head: number of heads
    :param max_len: sequence length to reserve
    :param head_dim: size of one head
    :param like: a tensor whose dtype and device the cache takes
    """

    def __init__(self, batch: int, n_head: int, max_len: int, head_dim: int, like: th.Tensor) -> None:
        self.kv = like.new_empty(batch, 2, n_head, max_len, head_dim)
        self.length = 0
        self._slots = self.kv.unbind(3)  # per position (batch, 2, n_head, head_dim)
        self._keys, self._values = self.kv.unbind(1)  # (batch, n_head, max_len, head_dim)

    @property
    def keys(self) -> th.Tensor:
        """``(batch, n_head, length, head_dim)``."""
        return self._keys.narrow(2, 0, self.length)

    @property
    def values(self) -> th.Tensor:
        """``(batch, n_head, length, head_dim)``."""
        return self._values.narrow(2, 0, self.length)

    def append(self, key_value: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Store one position; return all keys/values so far.

        :param key_value: ``(batch, 2 * n_embd)`` as :class:`MultiHeadAttention`'s ``key_value``
            layer outputs it (keys first, then values, heads contiguous inside each)
        :return: keys and values ``(batch, n_head, length, head_dim)``
        """
        slot = self._slots[self.length]
        slot.copy_(key_value.view(slot.shape))
        self.length += 1
        return self._keys.narrow(2, 0, self.length), self._values.narrow(2, 0, self.length)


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

    # incremental decoding ----------------------------------------------------------------------
    def fused_self_weights(self) -> tuple[th.Tensor, th.Tensor]:
        """Query and key/value weights stacked, for self-attention: one matmul gives ``[q, k, v]``.

        :return: weight ``(3 * n_embd, in_dim)`` and bias ``(3 * n_embd,)``
        """
        if self.query.in_features != self.key_value.in_features:
            raise ValueError("fused query/key/value weights need query_dim == kv_dim (self-attention)")
        return (
            th.cat([self.query.weight, self.key_value.weight]),
            th.cat([self.query.bias, self.key_value.bias]),
        )

    def step(self, q: th.Tensor, key_value: th.Tensor, cache: KVCache) -> th.Tensor:
        """One decoding position: store its keys/values in ``cache`` and attend to everything cached.

        :param q: projected query heads ``(batch, n_head, 1, head_dim)``
        :param key_value: the position's projected keys/values ``(batch, 2 * n_embd)`` (the
            output of ``self.key_value``)
        :return: ``(batch, n_embd)``
        """
        keys, values = cache.append(key_value)
        out = F.scaled_dot_product_attention(q, keys, values)  # (batch, n_head, 1, head_dim)
        return F.linear(out.reshape(q.shape[0], -1), self.proj.weight, self.proj.bias)
